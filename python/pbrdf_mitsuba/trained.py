"""Tables trained by inverse rendering.

``physical_parameters`` and ``physical_table`` parameterize a table so that
every value an optimizer reaches is a physically realizable one: per node
(and band or channel) the coherency matrix H = L·Lᴴ/‖L‖ of the Mueller
matrix (Cloude's: M = A·(Σ H_ab σ_a ⊗ σ_b*)·A⁻¹, so M is a sum of pure
Mueller matrices, Givens–Kostinski valid, with M00 = tr H = ‖L‖ ≥ 0), L
lower triangular with a real diagonal: 16 real numbers, as many as M has.
Dividing by ‖L‖ makes M proportional to L's scale, so that a step moves a
dim entry as far as a bright one (with L·Lᴴ alone, an entry near zero
crawls). Tables of M00 alone (unpolarized variants) are M00 = |p|. The
table follows from the parameters by Dr.Jit operations, so gradients reach
them on Mitsuba's standard route::

    opt = mi.ad.Adam(lr=0.01)
    opt['p'] = pbrdf_mitsuba.physical_parameters(params['ball.bsdf.data'])
    for it in range(100):
        params['ball.bsdf.data'] = pbrdf_mitsuba.physical_table(opt['p'])
        params.update()
        loss = ...  # a render's error
        dr.backward(loss)
        opt.step()

``save_table`` writes what a ``pbrdf`` BSDF's ``data`` holds after an
optimization as a ``.pbsdf`` that any variant (and the built-in
``measured_polarized``) loads::

    pbrdf_mitsuba.save_table(params, "fitted.pbsdf")
"""

from __future__ import annotations

import pathlib
import re

import numpy as np

from . import tensor_file


def _coherency_map() -> np.ndarray:
    """The real 16 × 16 map from H's components (the diagonal, then Re and
    Im of H_ab for a < b: 01, 02, 03, 12, 13, 23) to M's entries, row-major."""
    a = np.array([[1, 0, 0, 1], [1, 0, 0, -1], [0, 1, 1, 0], [0, 1j, -1j, 0]])
    pauli = [np.eye(2), np.diag([1.0, -1.0]), np.array([[0, 1], [1, 0]]), np.array([[0, -1j], [1j, 0]])]

    def mueller(h):
        return (a @ sum(h[i, j] * np.kron(pauli[i], pauli[j].conj()) for i in range(4) for j in range(4))
                @ np.linalg.inv(a)).real

    basis = []
    for i in range(4):
        basis.append(np.zeros((4, 4), complex))
        basis[-1][i, i] = 1
    for i, j in PAIRS:
        for v in (1, 1j):
            basis.append(np.zeros((4, 4), complex))
            basis[-1][i, j], basis[-1][j, i] = v, np.conj(v)
    return np.stack([mueller(e).ravel() for e in basis], 1)


#: The pairs a < b of H's (and L's, transposed) off-diagonal components, in their order.
PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
COHERENCY = _coherency_map()
#: Eigenvalues of H (and |p|) are kept at least this fraction of the table's
#: largest by ``physical_parameters``: a node the start made invalid or zero
#: still moves (its L is small, not 0).
FLOOR = 1e-5


def coherency(m) -> np.ndarray:
    """The coherency matrices H (n, 4, 4), complex Hermitian, of Mueller
    matrices ``m`` (n, 16): M is physically realizable where H ⪰ 0."""
    h = np.linalg.solve(COHERENCY, np.asarray(m, np.float64).reshape(-1, 16).T).T
    out = np.zeros((len(h), 4, 4), complex)
    for i in range(4):
        out[:, i, i] = h[:, i]
    for k, (i, j) in enumerate(PAIRS):
        out[:, i, j] = h[:, 4 + 2 * k] + 1j * h[:, 5 + 2 * k]
        out[:, j, i] = np.conj(out[:, i, j])
    return out


def physical_parameters(table):
    """The parameters (the table's shape) of the physically realizable
    table nearest ``table`` in its coherency matrices (negative eigenvalues
    raised to the floor), for ``physical_table``: per node the 16 real
    numbers of L (L00, L11, L22, L33, then Re and Im of L10, L20, L30, L21,
    L31, L32), or M00 for tables of M00 alone. Refuses non-finite values."""
    import mitsuba as mi

    m = np.array(table, np.float64)
    if not np.isfinite(m).all():
        raise ValueError(f"{int((~np.isfinite(m)).sum())} values of the table are not finite (a table with holes is "
                         "filled first: pbrdf-table fill)")
    if m.shape[-1] == 1:
        floor = FLOOR * max(float(np.abs(m).max()), 1e-30)
        return mi.TensorXf(np.maximum(m, floor).astype(np.float32))
    if m.shape[-1] != 16:
        raise ValueError(f"a table's last axis holds 16 entries (or M00 alone), not {m.shape[-1]}")
    flat = m.reshape(-1, 16)
    w, v = np.linalg.eigh(coherency(flat))
    floor = FLOOR * max(float(np.abs(w).max()), 1e-30)
    w = np.maximum(w, floor)
    # L·Lᴴ/‖L‖ = H for L = √(tr H)·chol(H).
    l_ = np.linalg.cholesky((v * w[:, None, :]) @ np.conj(np.swapaxes(v, 1, 2))) * np.sqrt(w.sum(1))[:, None, None]
    out = np.empty_like(flat)
    for i in range(4):
        out[:, i] = l_[:, i, i].real
    for k, (i, j) in enumerate(PAIRS):
        out[:, 4 + 2 * k], out[:, 5 + 2 * k] = l_[:, j, i].real, l_[:, j, i].imag
    return mi.TensorXf(out.reshape(m.shape).astype(np.float32))


def physical_table(parameters):
    """The table of ``physical_parameters``' parameters, in Dr.Jit
    operations (differentiable): per node M of H = L·Lᴴ/‖L‖ (or M00 = |p|)."""
    import drjit as dr
    import mitsuba as mi

    if parameters.shape[-1] == 1:
        return dr.abs(parameters)
    flat = parameters.array
    n = dr.width(flat) // 16
    idx = dr.arange(mi.UInt32, n) * 16
    p = [dr.gather(type(flat), flat, idx + k) for k in range(16)]
    zero = dr.zeros(type(flat), n)
    # L's real and imaginary parts by (row, column); zero above the diagonal.
    lr = {(i, i): p[i] for i in range(4)}
    li = {(i, i): zero for i in range(4)}
    for k, (i, j) in enumerate(PAIRS):
        lr[(j, i)], li[(j, i)] = p[4 + 2 * k], p[5 + 2 * k]
    h = [sum(lr[(i, k)] ** 2 + li[(i, k)] ** 2 for k in range(i + 1)) for i in range(4)]
    for i, j in PAIRS:  # H_ij = Σ_k L_ik · conj(L_jk), k ≤ i < j
        h.append(sum(lr[(i, k)] * lr[(j, k)] + li[(i, k)] * li[(j, k)] for k in range(i + 1)))
        h.append(sum(li[(i, k)] * lr[(j, k)] - lr[(i, k)] * li[(j, k)] for k in range(i + 1)))
    norm = dr.rsqrt(h[0] + h[1] + h[2] + h[3] + 1e-30)  # 1/‖L‖: ‖L‖² = tr L·Lᴴ
    h = [x * norm for x in h]
    out = dr.zeros(type(flat), 16 * n)
    for e in range(16):
        terms = [float(c) * h[k] for k, c in enumerate(COHERENCY[e]) if c]
        dr.scatter(out, sum(terms[1:], terms[0]), idx + e)
    return type(parameters)(out, parameters.shape)


def save_table(obj, path, key: str | None = None) -> pathlib.Path:
    """Writes the table a ``pbrdf`` BSDF's ``data`` holds now to ``path``:
    the loaded file's fields (grids, wavelengths, …) with ``M`` replaced
    and an entry appended to its ``history`` (the file it was loaded from,
    the variant, the values' range). ``obj``: the BSDF, or
    ``mi.SceneParameters`` (``key``: which ``….data`` where the scene has
    several). Only spectral polarized variants hold the table as stored:
    RGB and mono variants hold its bands integrated into their colour
    channels and unpolarized ones M00 alone, so saving from them is refused,
    saying so; the values must be finite (what ``update()`` accepts)."""
    import mitsuba as mi

    data, node, name = _data(obj, key)
    source = re.search(r'filename = "(.*)",', str(node))
    if source is None:
        raise ValueError(f"{name}: not the data of a pbrdf BSDF")
    source, out = pathlib.Path(source.group(1)), pathlib.Path(path)
    if out.exists() and out.resolve() == source.resolve():
        raise ValueError(f"{out}: the table {name} was loaded from: write the trained one elsewhere")
    variant = mi.variant()
    if not ("spectral" in variant and "polarized" in variant):
        held = "M00 alone" if "spectral" in variant else "its bands integrated into colour channels"
        raise ValueError(f"{name}: variant {variant} holds {source.name}'s table as {held}, not as stored: optimize "
                         "in a spectral polarized variant (e.g. llvm_ad_spectral_polarized) to save a table")
    values = np.array(data, np.float32)
    fields = tensor_file.read(source)
    shape = fields["M"].shape  # [φd, θd, θh, bands, 4, 4]
    if values.shape != (*shape[:4], 16):
        raise ValueError(f"{source}: its table is {list(shape)}, {name} holds {list(values.shape)}: the file changed "
                         "since the scene was loaded")
    if not np.isfinite(values).all():
        raise ValueError(f"{name}: {int((~np.isfinite(values)).sum())} values are not finite: nothing written")
    entry = {"step": "save_table", "source": str(source), "variant": variant,
             "m00_min": float(values[..., 0].min()), "m00_max": float(values[..., 0].max())}
    tensor_file.write(out, tensor_file.with_history({**fields, "M": values.reshape(shape)}, entry))
    return out


def _data(obj, key):
    """(the data, its BSDF, a name for errors) from a BSDF or scene parameters."""
    import mitsuba as mi

    params = obj if isinstance(obj, mi.SceneParameters) else mi.traverse(obj)
    keys = [k for k in params.keys() if k == "data" or k.endswith(".data")]
    if key is None:
        if len(keys) != 1:
            raise ValueError(f"{len(keys)} tables among the parameters ({', '.join(keys) or 'none'}): name one (key=)"
                             if keys else "no table among the parameters (a pbrdf BSDF in an AD variant, symbolic "
                                          "path, single precision, exposes 'data')")
        key = keys[0]
    elif key not in keys:
        raise ValueError(f"{key!r} is not a table among the parameters ({', '.join(keys) or 'none'})")
    return params[key], params.properties[key][2], key
