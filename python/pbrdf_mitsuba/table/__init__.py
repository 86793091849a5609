"""The material workbench: inspect, validate, repair, fill, tabulate, fit and
look at pBRDF tables (``python -m pbrdf_mitsuba.table --help``).

Tables are read through the Rust core (the same checks as rendering) and
the heavy numerics run there (validity, repair, hole filling). Every
function that writes a table writes a new file, atomically, and appends
what it did to the output's ``history`` field (shown by ``info``)."""

from __future__ import annotations

import ctypes
import dataclasses
import datetime
import os
import pathlib
import time

import numpy as np

from .. import tensor_file
from .._cli import Progress, busy
from ..core import Bsdf, FillProgress, FillReport, FillShape, check, library

FAILURES = ("valid", "not finite", "complex eigenvalues", "space-like eigenvector", "negative intensity")
GRID_FIELDS = ("phi_d", "theta_d", "theta_h")


@dataclasses.dataclass
class Table:
    """A table as the core loads it: grids (radians; bands in nm), their
    spacings, whether each grid field was empty (the implicit KAIST grid),
    the matrices (φd, θd, θh, bands, 4, 4) float32, the file's fields and
    its recorded history."""

    path: pathlib.Path
    grids: list
    spacings: list
    implicit: list
    m: np.ndarray
    fields: list
    history: list

    @property
    def bands(self) -> np.ndarray:
        return self.grids[3]

    @property
    def periodic_phi(self) -> bool:
        p = self.grids[0]
        return len(p) > 2 and abs(p[0] + np.pi) < 1e-4 and abs(p[-1] - np.pi) < 1e-4


def load(path) -> Table:
    """Loads ``path`` through the core; a bad file raises CoreError naming it."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such table")
    with busy(f"loading {path.name}"):
        grids, spacings, m = Bsdf(path).table()
    fields = tensor_file.header(path)
    # A grid field that is missing or empty means the implicit KAIST grid.
    given = {f["name"] for f in fields if int(np.prod(f["shape"]))}
    hist = tensor_file.history(tensor_file.read(path, mmap=True))
    return Table(path, grids, spacings, [g not in given for g in GRID_FIELDS], m, fields, hist)


# ------------------------------------------------------------------ writing

def check_output(inp, out, force: bool = False) -> pathlib.Path:
    """``out`` as a path that may be written (its folder made if missing):
    never the input, and not an existing file unless ``force``."""
    out = pathlib.Path(out)
    if inp is not None and out.exists() and os.path.samefile(inp, out):
        raise ValueError(f"{out}: is the input table; the workbench never writes in place")
    if out.exists() and not force:
        raise ValueError(f"{out}: exists; choose another name or pass --force")
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def history_entry(command: str, inp, parameters: dict, result: dict) -> dict:
    from .. import __version__

    return {"command": command, "tool": f"pbrdf_mitsuba.table {__version__}",
            "time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "input": str(pathlib.Path(inp).resolve()) if inp else None, "parameters": parameters, "result": result}


def filled_mask(holes, m, t: Table | None = None) -> np.ndarray:
    """The ``filled`` field (uint8, φd × θd × θh × bands): 1 where a fill
    supplied the bin (a hole before, ``holes``, and finite in ``m`` now),
    and where ``t``'s own ``filled`` field already said so."""
    mask = holes & np.isfinite(m).all((-1, -2))
    if t is not None:
        src = tensor_file.read(t.path, mmap=True)
        if "filled" in src and tuple(src["filled"].shape) == mask.shape:
            mask |= np.asarray(src["filled"]) != 0
    return mask.astype(np.uint8)


def write_table(out, t: Table | None, m: np.ndarray, entry: dict, grids=None, bands=None, explicit: bool = False,
                extra: dict | None = None):
    """Writes matrices ``m`` with ``t``'s grid fields (or ``grids``/``bands``;
    ``explicit`` writes implicit grids into their fields) and other fields,
    ``extra`` fields, the input's history and ``entry``."""
    if t is not None:
        src = tensor_file.read(t.path, mmap=True)
        fields = {k: np.asarray(v) for k, v in src.items() if k not in ("M", "history")}
        fields = {**fields, "history": src.get("history", np.zeros(0, np.uint8))}
        if explicit:
            for name, g in zip(GRID_FIELDS, t.grids):
                fields[name] = g.astype(np.float32)[None]
    else:
        fields = {name: np.asarray(g, np.float32)[None] for name, g in zip(GRID_FIELDS, grids)}
        fields["wvls"] = np.asarray(bands).astype(np.uint16)
    fields.update(extra or {})
    fields["M"] = np.ascontiguousarray(m, np.float32)
    tensor_file.write(out, tensor_file.with_history(fields, entry))


# --------------------------------------------------------------------- info

def info(path) -> dict:
    t = load(path)
    shape = t.m.shape[:4]
    bins = int(np.prod(shape[:3]))
    m = t.m.reshape(bins, shape[3], 16)
    nan = np.isnan(m).any(-1)
    zero = (m == 0).all(-1)
    neg = m[..., 0] < 0
    entries = m.size
    grids = []
    for name, g, sp, imp in zip(("phi_d", "theta_d", "theta_h", "wvls"), t.grids, t.spacings, t.implicit + [False]):
        unit = (lambda x: float(x)) if name == "wvls" else (lambda x: float(np.degrees(x)))
        grids.append({"field": name, "nodes": len(g), "min": unit(g[0]), "max": unit(g[-1]),
                      "spacing": sp, "implicit": bool(imp)})
    per_band = [{"band": float(b), "nan_bins": int(nan[:, k].sum()), "zero_bins": int(zero[:, k].sum()),
                 "negative_m00_bins": int(neg[:, k].sum()), "bins": bins} for k, b in enumerate(t.bands)]
    layouts = {"single": entries * 4, "half": entries * 2, "m00_single": entries // 16 * 4, "m00_half": entries // 16 * 2}
    if shape[3] > 1:  # a fixed wavelength keeps the two bands around it
        layouts["two_bands_single"] = entries // shape[3] * 2 * 4
    return {"file": str(t.path), "size_on_disk": t.path.stat().st_size, "shape": list(shape),
            "fields": [{"name": f["name"], "dtype": str(f["dtype"].newbyteorder("=")), "shape": list(f["shape"])}
                       for f in t.fields],
            "grids": grids, "bands": [float(b) for b in t.bands], "bytes_in_memory": layouts,
            "per_band": per_band, "history": t.history}


# ----------------------------------------------------------------- validity

def _ptr(a, kind=ctypes.c_float):
    return a.ctypes.data_as(ctypes.POINTER(kind))


def givens_kostinski(m, tol: float = 1e-6, progress: str = ""):
    """Per matrix of ``m`` (..., 4, 4): the failure code (0 = valid; see
    FAILURES) and the margin (≥ −tol when valid), from the core."""
    lib = library()
    flat = np.ascontiguousarray(m, np.float32).reshape(-1, 16)
    n = len(flat)
    verdict = np.empty(n, np.uint8)
    margin = np.empty(n, np.float32)
    chunk = 1 << 18
    bar = Progress(-(-n // chunk), "chunks", label=progress) if progress else None
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        check(lib.pbrdf_mueller_validate(_ptr(flat[a:b]), b - a, tol, _ptr(verdict[a:b], ctypes.c_uint8),
                                         _ptr(margin[a:b])), "pbrdf_mueller_validate")
        if bar:
            bar.step()
    shape = np.shape(m)[:-2]
    return verdict.reshape(shape), margin.reshape(shape)


def cloude_repair(m, tol: float = 1e-6, progress: str = ""):
    """``m`` (..., 4, 4) with each invalid finite matrix replaced by its
    Cloude filtering, and a mask of those replaced."""
    lib = library()
    flat = np.ascontiguousarray(m, np.float32).reshape(-1, 16)
    out = np.empty_like(flat)
    changed = np.empty(len(flat), np.uint8)
    chunk = 1 << 17
    bar = Progress(-(-len(flat) // chunk), "chunks", label=progress) if progress else None
    for a in range(0, len(flat), chunk):
        b = min(len(flat), a + chunk)
        check(lib.pbrdf_mueller_repair(_ptr(flat[a:b]), b - a, tol, _ptr(out[a:b]), _ptr(changed[a:b], ctypes.c_uint8)),
              "pbrdf_mueller_repair")
        if bar:
            bar.step()
    return out.reshape(np.shape(m)), changed.reshape(np.shape(m)[:-2]).astype(bool)


def bin_kinds(t: Table) -> dict:
    """Per bin (φd, θd, θh, bands), what it holds: ``below`` the horizon (no
    measurement can see it: a direction strictly below, from the grids'
    geometry; a node exactly on it may hold a value), ``missing`` (NaN),
    ``filled`` (supplied by a fill, where the table records it in its
    ``filled`` field, as ``fill`` and the acquisition write it) and
    ``measured`` (the rest: finite, above the horizon, not all zero, not
    filled)."""
    from ..geometry import above_horizon

    below = np.broadcast_to(~above_horizon(t.grids[:3], -1e-6)[..., None], t.m.shape[:4])
    finite = np.isfinite(t.m).all((-1, -2))
    fields = tensor_file.read(t.path, mmap=True)
    recorded = "filled" in fields and tuple(fields["filled"].shape) == t.m.shape[:4]
    filled = (np.asarray(fields["filled"]) != 0) & ~below if recorded else np.zeros(t.m.shape[:4], bool)
    measured = finite & ~(t.m == 0).all((-1, -2)) & ~below & ~filled
    return {"below": below, "missing": ~finite, "filled": filled, "measured": measured, "fill_recorded": recorded}


def validate(path, tol: float = 1e-6, worst: int = 10, png=None, progress: bool = True) -> dict:
    """Validity by the Givens–Kostinski criterion per band and overall (over
    all bins, as the paper counts, and over measured bins only), the worst
    offenders, the Helmholtz reciprocity of M00 and the directional albedo
    per band; optionally a PNG map of invalid bins over (θh, θd) per band."""
    if png:
        from .. import visualize

        visualize.require_matplotlib()
    t = load(path)
    verdict, margin = givens_kostinski(t.m, tol, "validate" if progress else "")
    ok = verdict == 0
    kinds = bin_kinds(t)
    measured = kinds["measured"]
    missing = verdict == 1
    bands = []
    for k, b in enumerate(t.bands):
        v, ms = ok[..., k], measured[..., k]
        counts = {FAILURES[c]: int((verdict[..., k] == c).sum()) for c in range(1, 5)}
        bands.append({"band": float(b), "valid_all_bins": float(v[~missing[..., k]].mean()) if (~missing[..., k]).any() else None,
                      "valid_measured_bins": float(v[ms].mean()) if ms.any() else None, "failures": counts})
    # Missing bins are counted, not ranked: the worst measured offenders.
    order = np.argsort(np.where(ok | missing, np.inf, margin), axis=None)[:worst]
    offenders = []
    for flat in order:
        idx = np.unravel_index(flat, ok.shape)
        if ok[idx] or missing[idx]:
            break
        p, d, h, k = idx
        offenders.append({"phi_d": float(np.degrees(t.grids[0][p])), "theta_d": float(np.degrees(t.grids[1][d])),
                          "theta_h": float(np.degrees(t.grids[2][h])), "band": float(t.bands[k]),
                          "failure": FAILURES[verdict[idx]], "margin": float(margin[idx]),
                          "index": [int(p), int(d), int(h), int(k)]})
    noise = within_noise(t, ~ok & measured)
    if noise is not None:
        for k, row in enumerate(bands):
            ms = measured[..., k]
            row["valid_within_noise_measured_bins"] = float((ok | noise)[..., k][ms].mean()) if ms.any() else None
    out = {"file": str(t.path), "tolerance": tol,
           "valid_all_bins": float(ok[~missing].mean()) if (~missing).any() else None,
           "valid_measured_bins": float(ok[measured].mean()) if measured.any() else None,
           "bins": int(ok.size), "measured_bins": int(measured.sum()), "missing_bins": int(missing.sum()),
           "filled_bins": int(kinds["filled"].sum()) if kinds["fill_recorded"] else None,
           "below_horizon_bins": int(kinds["below"].sum()),
           "per_band": bands, "worst": offenders, "reciprocity": reciprocity(t),
           "valid_within_noise_measured_bins": float((ok | noise)[measured].mean()) if noise is not None and
           measured.any() else None,
           "invalid_beyond_noise_bins": int((~ok & measured & ~noise).sum()) if noise is not None else None,
           "noise_sigmas": NOISE_SIGMAS}
    with busy("albedo"):
        out["albedo"] = albedo(t)
    if png:
        from .figures import invalid_map

        invalid_map(png, t, ok, kinds, out)
        out["png"] = str(png)
    return out


#: How many standard errors, along its direction, the correction to the
#: nearest valid matrix may take for a bin to count as valid within its
#: noise: nearly pure matrices (conductors) lie on a corner of the valid
#: set, where noise leaves it along several directions at once (measured:
#: 3σ keeps 97–98 % of noisy bins of a valid truth, 2σ 91–92 %).
NOISE_SIGMAS = 3.0


def within_noise(t: Table, which) -> np.ndarray | None:
    """Of the bins ``which`` (φd, θd, θh, bands), those within their
    uncertainty of a physically valid matrix, where the table has one (an
    acquired raw table's per-entry standard errors, its ``stderr`` field;
    None without): with Δ = M − C(M), C the Cloude filtering (the nearest
    realizable, hence valid, matrix), ‖Δ‖ at most ``NOISE_SIGMAS`` times
    the noise's standard deviation along Δ, √(Σ Δ²σ²) / ‖Δ‖. An entry of
    unknown σ that the correction changes makes the bin beyond its noise."""
    fields = tensor_file.read(t.path, mmap=True)
    if "stderr" not in fields or tuple(fields["stderr"].shape) != t.m.shape:
        return None
    out = np.zeros(which.shape, bool)
    if which.any():
        m = t.m[which].astype(np.float64)
        se = np.asarray(fields["stderr"])[which].astype(np.float64)
        d = m - cloude_repair(m)[0]
        d2 = (d * d).sum((-1, -2))
        along = np.where(d == 0, 0.0, d * d * se * se).sum((-1, -2))  # ‖Δ‖²·(σ along Δ)²; NaN where σ is unknown
        with np.errstate(invalid="ignore"):
            out[which] = d2 * d2 <= NOISE_SIGMAS ** 2 * along
    return out


def reciprocity(t: Table) -> dict:
    """Helmholtz reciprocity of M00: swapping the two directions maps
    (φd, θd, θh) to (φd + π, θd, θh), so M00 there should be equal. Compared
    on bins measured at both ends (φd + π interpolated linearly, wrapping)."""
    if not t.periodic_phi:
        return {"note": "the φd grid does not span the full circle"}
    phi = t.grids[0]
    m00 = t.m[..., 0, 0].astype(np.float64)
    target = np.mod(phi + np.pi + np.pi, 2 * np.pi) - np.pi
    i = np.clip(np.searchsorted(phi, target) - 1, 0, len(phi) - 2)
    w = ((target - phi[i]) / (phi[i + 1] - phi[i]))[:, None, None, None]
    swapped = m00[i] * (1 - w) + m00[i + 1] * w
    both = np.isfinite(m00) & np.isfinite(swapped) & (m00 > 0) & (swapped > 0)
    per_band = []
    for k, b in enumerate(t.bands):
        a, s = m00[..., k][both[..., k]], swapped[..., k][both[..., k]]
        rel = np.abs(a - s) / np.maximum(a, s)
        per_band.append({"band": float(b), "relative_l2": float(np.linalg.norm(a - s) / np.linalg.norm(a)) if a.size else None,
                         "median": float(np.median(rel)) if a.size else None,
                         "p95": float(np.percentile(rel, 95)) if a.size else None})
    on_nodes = bool(np.all(np.minimum(np.abs(w), np.abs(w - 1)) < 1e-4))
    return {"per_band": per_band, "pairs": int(both.sum()), "interpolated": not on_nodes}


ALBEDO_THETAS = tuple(range(0, 90, 5))


def albedo(t: Table, thetas_deg=ALBEDO_THETAS, n_theta: int = 90, n_phi: int = 180) -> dict:
    """Directional albedo ρ(θi) = ∫ M00 cosθo dωo per band (midpoint rule in
    cosθo and φo, through the core's lookup); ≤ 1 for a passive material."""
    b = Bsdf(t.path, polarized=False)
    mu = (np.arange(n_theta) + 0.5) / n_theta
    ph = (np.arange(n_phi) + 0.5) / n_phi * 2 * np.pi
    MU, PH = np.meshgrid(mu, ph, indexing="ij")
    s = np.sqrt(1 - MU ** 2)
    wo = np.stack([s * np.cos(PH), s * np.sin(PH), MU]).reshape(3, -1)
    dw = 2 * np.pi / (n_theta * n_phi)
    bands = list(t.bands)
    rho = np.zeros((len(thetas_deg), len(bands)))
    for a, th in enumerate(thetas_deg):
        r = np.radians(th)
        wi = np.repeat(np.array([[np.sin(r)], [0.0], [np.cos(r)]]), wo.shape[1], 1)
        for c in range(0, len(bands), 4):
            chunk = bands[c:c + 4]
            wl = np.array(chunk + [chunk[-1]] * (4 - len(chunk)))[:, None]
            v = b.eval(wi, wo, wl)  # (n, 4 wavelengths)
            rho[a, c:c + len(chunk)] = v[:, :len(chunk)].sum(0) * dw
    return {"theta_i": list(thetas_deg), "per_band": [
        {"band": float(bd), "max": float(rho[:, k].max()), "at_theta_i": float(thetas_deg[int(rho[:, k].argmax())]),
         "values": [float(x) for x in rho[:, k]]} for k, bd in enumerate(bands)],
        "passive": bool((rho <= 1.0).all()), "quadrature": f"{n_theta} × {n_phi} midpoints in (cos θo, φo)"}


# ------------------------------------------------------------------- repair

def repair(path, out, tol: float = 1e-6, force: bool = False, progress: bool = True) -> dict:
    """Writes ``out``: ``path`` with every invalid (finite) matrix replaced by
    its Cloude filtering; reports how many changed and by how much."""
    out = check_output(path, out, force)
    t = load(path)
    fixed, changed = cloude_repair(t.m, tol, "repair" if progress else "")
    d = (fixed - t.m)[changed].reshape(-1, 16).astype(np.float64)
    ref = t.m[changed].reshape(-1, 16).astype(np.float64)
    scale = np.where(ref[:, 0] > 0, ref[:, 0], np.abs(ref).max(1))
    rel = np.linalg.norm(d, axis=1) / np.maximum(scale, 1e-30)
    finite = np.isfinite(t.m).all((-1, -2))
    result = {"changed": int(changed.sum()), "finite_bins": int(finite.sum()),
              "changed_fraction": float(changed.sum() / max(finite.sum(), 1)),
              "relative_change": {"mean": float(rel.mean()) if rel.size else 0.0,
                                  "median": float(np.median(rel)) if rel.size else 0.0,
                                  "max": float(rel.max()) if rel.size else 0.0},
              "per_band": [{"band": float(b), "changed": int(changed[..., k].sum())} for k, b in enumerate(t.bands)]}
    write_table(out, t, fixed, history_entry("repair", path, {"method": "cloude", "tolerance": tol}, result))
    return {"file": str(path), "out": str(out), **result}


# --------------------------------------------------------------------- fill

class FillWatch:
    """The core's per-band progress slots of a running fill, and the status
    line made from them: the band furthest from converging (the largest
    distance of a hole from its neighbours' mean), its iterations, that
    distance against the tolerance, and the iterations and seconds it has
    left at the rate the distance has been falling (a Krylov method's
    residual falls about geometrically)."""

    def __init__(self, bands: int, tol: float, max_sweeps: int):
        self.slots = (FillProgress * bands)()
        self.tol, self.max_sweeps, self.t0 = tol, max_sweeps, time.time()
        self.seen = [[] for _ in range(bands)]  # per band, (seconds, sweeps, update) samples

    def status(self) -> str:
        now = time.time() - self.t0
        for k, s in enumerate(self.slots):
            if s.sweeps:
                self.seen[k].append((now, s.sweeps, s.last_update))
        running = [k for k, s in enumerate(self.slots) if s.sweeps and s.last_update > self.tol]
        if not running:
            return "preparing" if not any(s.sweeps for s in self.slots) else "finishing"
        k = max(running, key=lambda b: self.slots[b].last_update)
        now, n, u = self.seen[k][-1]
        band = f"band {k + 1} of {len(self.slots)}: " if len(self.slots) > 1 else ""
        text = (f"{band}iteration {n} of at most {self.max_sweeps}, largest distance from the neighbours' mean "
                f"{u:.2g} (tolerance {self.tol:g})")
        # The rate over the last half of this band's iterations.
        old = next((p for p in reversed(self.seen[k]) if p[1] <= n / 2), None)
        if old and old[2] > u > 0 and n > old[1]:
            per_sweep = np.log(u / old[2]) / (n - old[1])
            left = min(np.log(self.tol / u) / per_sweep, self.max_sweeps - n)
            text += f", about {left:.0f} iterations ({left * (now - old[0]) / (n - old[1]):.0f} s) left"
        return text


#: How the fill solves the Poisson problem (recorded in the table's history).
FILL_METHOD = "poisson-multigrid-bicgstab"


def poisson_fill(m: np.ndarray, periodic_phi: bool, tol: float = 1e-7, max_sweeps: int = 20000,
                 watch: FillWatch | None = None) -> dict:
    """Fills the NaN bins of ``m`` (φd, θd, θh, bands, 4, 4), in place, in the
    core; returns its report. ``watch``: progress slots the core updates."""
    lib = library()
    if not (m.flags.c_contiguous and m.dtype == np.float32):
        raise ValueError("poisson_fill: needs a C-contiguous float32 array")
    s = FillShape()
    s.nodes[:] = m.shape[:4]
    s.entries, s.periodic_phi = 16, int(bool(periodic_phi))
    r = FillReport()
    slots = None if watch is None else watch.slots
    if slots is not None and len(slots) != m.shape[3]:
        raise ValueError(f"poisson_fill: {len(slots)} progress slots for {m.shape[3]} bands")
    check(lib.pbrdf_table_fill(_ptr(m), ctypes.byref(s), tol, max_sweeps, slots, ctypes.byref(r)), "pbrdf_table_fill")
    return {name: getattr(r, name) for name, _ in FillReport._fields_}


def fill_missing(m: np.ndarray, bands, periodic_phi: bool, where, tol: float = 1e-7, max_sweeps: int = 20000,
                 advice: str = "raise --max-sweeps or --tol", what: str = "", progress: bool = True) -> dict:
    """``poisson_fill`` of ``m``'s NaN bins in place, refusing a band with
    nothing measured to fill from (it would stay NaN) and a fill that did not
    converge; ``where`` names the table in the errors; with ``progress``, a
    status line (iterations, residual, an estimate of what is left) on stderr."""
    empty = [f"{b:g}" for k, b in enumerate(bands) if not np.isfinite(m[..., k, :, :]).any()]
    if empty:
        raise ValueError(f"{where}: no measured bin to fill {what}from at {', '.join(empty)} nm")
    watch = FillWatch(m.shape[3], tol, max_sweeps)
    if progress:
        with busy("fill", watch.status):
            r = poisson_fill(m, periodic_phi, tol, max_sweeps, watch)
    else:
        r = poisson_fill(m, periodic_phi, tol, max_sweeps, watch)
    if not r["converged"]:
        raise RuntimeError(f"{where}: the fill did not converge in {max_sweeps} iterations (largest distance from "
                           f"the neighbours' mean "
                           f"{r['last_update']:.2g}); {advice}")
    return r


def fill(path, out, tol: float = 1e-7, max_sweeps: int = 20000, remove_theta_d: float | None = None,
         force: bool = False) -> dict:
    """Writes ``out``: ``path`` with its missing (NaN) bins filled by the
    Poisson problem. ``remove_theta_d`` (degrees) first marks every bin with
    θd ≤ it as missing (to fill measured data's retro-reflection holes, or to
    test the fill against what was measured)."""
    out = check_output(path, out, force)
    t = load(path)
    m = np.ascontiguousarray(t.m, np.float32).copy()
    if remove_theta_d is not None:
        top = np.degrees(t.grids[1][-1])
        if not 0 <= remove_theta_d < top:
            raise ValueError(f"{path}: --remove-theta-d must be in [0, {top:g}) degrees (θd ≤ {top:g}° is every bin), "
                             f"got {remove_theta_d:g}")
        m[:, t.grids[1] <= np.radians(remove_theta_d) + 1e-9] = np.nan
    holes = np.isnan(m).any((-1, -2))
    r = fill_missing(m, t.bands, t.periodic_phi, path, tol, max_sweeps)
    params = {"method": FILL_METHOD, "tolerance": tol, "max_sweeps": max_sweeps, "remove_theta_d": remove_theta_d}
    write_table(out, t, m, history_entry("fill", path, params, r), extra={"filled": filled_mask(holes, m, t)})
    return {"file": str(path), "out": str(out), **r}


def explicit_grids(path, out, force: bool = False) -> dict:
    """Writes ``out``: ``path`` with its grids (implicit ones included) in its
    grid fields, for readers that do not know the implicit KAIST grid."""
    out = check_output(path, out, force)
    t = load(path)
    written = [g for g, imp in zip(GRID_FIELDS, t.implicit) if imp]
    write_table(out, t, t.m, history_entry("explicit-grids", path, {}, {"grids_written": written}), explicit=True)
    return {"file": str(path), "out": str(out), "grids_written": written}


# ------------------------------------------------------------------ MATLAB

def nan_bins(m: np.ndarray) -> list[int]:
    """Per band of ``m`` (φd, θd, θh, bands, 4, 4): the bins holding a NaN
    (holes), counted one φd slice at a time (no full-size mask)."""
    return [int(x) for x in sum((np.isnan(s).any((-1, -2)).sum((0, 1)) for s in m), np.zeros(m.shape[3], np.int64))]


def from_matlab(path, out, raw: bool = False, force: bool = False) -> dict:
    """Writes ``out``: a MATLAB file of the KAIST pBRDF dataset (v5 or 7.3;
    ``matlab.read``) as a table with explicit grids: its holes-filled
    ``pbrdf_T_f``, or with ``raw`` its measured ``pbrdf_T``, NaN holes kept."""
    from . import matlab

    out = check_output(path, out, force)
    d = matlab.read(path, "raw" if raw else "filled")
    m, bands = d["m"], d["bands"]
    if (np.abs(bands - np.rint(bands)) > 1e-6).any() or bands[-1] > 65535:
        raise ValueError(f"{path}: a table stores its bands as whole nm (uint16); wvls holds "
                         f"{', '.join(f'{b:g}' for b in bands)}")
    for name, g in zip(GRID_FIELDS, d["grids"]):
        if (np.diff(g.astype(np.float32)) <= 0).any():
            raise ValueError(f"{path}: {name} has nodes that single precision does not tell apart")
    big = np.zeros(m.shape[3], bool)
    for s in m:
        big |= (np.abs(s) > 1e30).any((0, 1, 3, 4))  # NaN compares False: a hole is not out of range
    if big.any():
        raise ValueError(f"{path}: {d['variable']} holds values that are infinite or beyond ±1e30 (in single precision) "
                         f"at {', '.join(f'{b:g}' for b in bands[big])} nm")
    holes = nan_bins(m)
    result = {"variable": d["variable"], "mat_version": d["version"], "class": d["class"], "shape": list(m.shape[:4]),
              "bands": [float(b) for b in bands], "nan_bins": holes, "bins": int(np.prod(m.shape[:3]))}
    entry = history_entry("from-matlab", path, {"variable": d["variable"]},
                          {k: result[k] for k in ("mat_version", "class", "nan_bins")})
    write_table(out, None, m, entry, grids=d["grids"], bands=np.rint(bands))
    try:
        Bsdf(out)  # the core's own checks of what was written
    except RuntimeError:
        out.unlink()
        raise
    return {"file": str(path), "out": str(out), **result}


def to_matlab(path, out, filled=None, version: str = "5", force: bool = False, tol: float = 1e-7,
              max_sweeps: int = 20000) -> dict:
    """Writes ``out``: MATLAB file ``version`` ("5" or "7.3") in the KAIST
    pBRDF dataset's layout, with table ``path`` as ``pbrdf_T`` (NaN holes
    kept) and table ``filled`` (same grids and bands) as ``pbrdf_T_f``; with
    no ``filled``, ``path``'s holes Poisson-filled (as ``fill``). Besides the
    dataset's variables, ``path``'s per-entry lookup counts (an acquired raw
    table's ``count``, uint16 φd × θd × θh) and its history with this step
    (``history``, UTF-8 JSON lines as uint8: ``native2unicode(history)``)."""
    from . import matlab

    if version not in matlab.VERSIONS:
        raise ValueError(f"MAT-file version must be 5 or 7.3, got {version!r}")
    matlab.require(version)
    out = check_output(path, out, force)
    if filled is not None:
        check_output(filled, out, force=True)
    t = load(path)
    report = None
    if filled is not None:
        f = load(filled)
        if f.m.shape != t.m.shape:
            raise ValueError(f"{filled}: its shape {' × '.join(map(str, f.m.shape[:4]))} is not {path}'s "
                             f"{' × '.join(map(str, t.m.shape[:4]))}")
        for name, a, b in zip((*GRID_FIELDS, "wvls"), t.grids, f.grids):
            if not np.allclose(a, b, rtol=1e-6, atol=1e-7):
                raise ValueError(f"{filled}: its {name} grid differs from {path}'s (largest difference "
                                 f"{np.abs(a - b).max():.3g}): the two tables must share grids and bands")
        mf = f.m
    else:
        mf = np.ascontiguousarray(t.m, np.float32).copy()
        report = fill_missing(mf, t.bands, t.periodic_phi, path, tol, max_sweeps,
                              "pass --filled with a filled table", "pbrdf_T_f ")
    fields = tensor_file.read(path, mmap=True)
    extra = {"count": np.asarray(fields["count"], np.uint16)} if "count" in fields else {}
    entry = history_entry("to-matlab", path, {"filled": str(filled) if filled is not None else None,
                                              "version": version}, {})
    extra["history"] = tensor_file.with_history(fields, entry)["history"][None]
    with busy(f"writing {out.name}"):
        matlab.write(out, t.m, mf, t.grids[:3], t.bands, version, extra)
    return {"file": str(path), "out": str(out), "filled": str(filled) if filled is not None else None, "fill": report,
            "mat_version": version, "shape": list(t.m.shape[:4]), "bands": [float(b) for b in t.bands],
            "bins": int(np.prod(t.m.shape[:3])), "raw_nan_bins": nan_bins(t.m), "filled_nan_bins": nan_bins(mf),
            "size_on_disk": out.stat().st_size}


# ---------------------------------------------------------------- tabulate

MITSUBA_MODELS = ("roughconductor", "roughdielectric", "pplastic", "conductor", "plastic", "diffuse")
BANDS = (450.0, 500.0, 550.0, 600.0, 650.0)


def tabulate(model: str, out, shape=(91, 46, 46), bands=BANDS, params: dict | None = None, force: bool = False,
             progress: bool = True) -> dict:
    """Writes ``out``: ``model`` on the KAIST grids of ``shape`` (explicit
    grid fields) at ``bands``. ``model`` is one of the analytic models
    (``hyde2009``, ``baek2018``; ``params`` for all bands) or a Mitsuba BSDF
    plugin evaluated through its ``eval`` in llvm_ad_spectral_polarized
    (``params`` are its plugin parameters; reflection only)."""
    from .. import tensor_file
    from . import models

    out = check_output(None, out, force)
    params = dict(params or {})
    grids = list(tensor_file.kaist_grids(*shape)) + [np.asarray(bands, float)]
    g64 = [g.astype(np.float64) for g in grids]
    if model in models.MODELS:
        params = models.check_parameters(model, {**models.DEFAULTS[model], **params}, "tabulate")
        m = models.tabulate_analytic(model, g64, [params] * len(bands))
    else:
        from .. import set_variant

        set_variant("llvm_ad_spectral_polarized")
        bar = Progress(len(bands), "bands", label="tabulate") if progress else None
        m = models.tabulate_mitsuba({"type": model, **params}, g64, bands, bar)
    entry = history_entry("tabulate", None, {"model": model, "shape": list(shape), "bands": list(bands), **params},
                          {"max_m00": float(np.nanmax(m[..., 0, 0]))})
    write_table(out, None, m, entry, grids=grids[:3], bands=bands)
    return {"out": str(out), "model": model, "shape": list(shape), "bands": list(bands), "parameters": params}


# --------------------------------------------------------------------- fit

def fit(path, model: str, bands=None, png=None, light: float = 118.0, res: int = 96, fixed: dict | None = None,
        conductor: bool = False, progress: bool = True) -> dict:
    """Fits ``model`` to each band of ``path`` (or ``bands``); with ``png``,
    writes measured against fitted Mueller images on a sphere at ``light``
    degrees for the first fitted band (paper Fig. 13)."""
    import tempfile

    from . import fitting
    from . import models

    if model not in models.MODELS:
        raise ValueError(f"{model}: not a model that can be fitted; choose {', '.join(models.MODELS)}")
    if png:
        from .. import visualize

        visualize.require_matplotlib()
    t = load(path)
    want = list(t.bands) if bands is None else list(bands)
    idx = []
    for b in want:
        hits = np.flatnonzero(np.abs(t.bands - b) < 0.5)
        if not hits.size:
            raise ValueError(f"{path}: no band at {b:g} nm; it has {', '.join(f'{x:g}' for x in t.bands)}")
        idx.append(int(hits[0]))
    bar = Progress(len(idx), "bands", label="fit") if progress else None
    rows = []
    for k in idx:
        rows.append(fitting.fit_band(model, t, k, fixed, conductor))
        if bar:
            bar.step()
    result = {"file": str(path), "model": model, "per_band": rows}
    if png:
        from .figures import fit_figure
        from .look import sphere_mueller

        k = idx[0]
        with tempfile.TemporaryDirectory() as tmp:
            # The fitted model on the measured table's grid, read back by the
            # same lookup: the figure compares tables, not interpolations.
            p = rows[0]["parameters"]
            m = models.tabulate_analytic(model, [g.astype(np.float64) for g in t.grids[:3]] + [t.bands[k:k + 1]], [p])
            fitted_path = pathlib.Path(tmp) / "fitted.pbsdf"
            write_table(fitted_path, None, m, {}, grids=t.grids[:3], bands=t.bands[k:k + 1])
            measured, g = sphere_mueller(path, res, light, float(t.bands[k]))
            fitted, _ = sphere_mueller(fitted_path, res, light, float(t.bands[k]))
        fit_figure(png, measured, fitted, g["lit"],
                   f"{t.path.name}: {model} fitted at {t.bands[k]:g} nm, seen on a "
                   f"sphere under unpolarized light at {light:g}° from the camera\nrelative RMSE "
                   f"{rows[0]['relative_rmse']:.4f} over {rows[0]['bins']} bins", rows[0]["relative_rmse_per_entry"])
        result["png"] = str(png)
    return result
