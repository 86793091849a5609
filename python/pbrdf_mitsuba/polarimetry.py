"""Mueller polarimetry of the dual-rotating-retarder rig (paper §3, Eq. 2–4)
through the Rust core (ctypes): least-squares reconstruction with a
precomputed pseudo-inverse, and Azzam's Fourier method for comparison; the
design rows of arbitrary optics settings (a capture's images) and the check
that a design determines all 16 entries; and in numpy, the Mueller matrices
of the rig's optics and of Fresnel reflection (the workbench's analytic
models)."""

from __future__ import annotations

import ctypes
import dataclasses
import warnings

import numpy as np

from .core import DesignInfo, check
from .core import library as _core


def uniform_angles(k: int, jitter_deg: float = 0.0, seed: int = 0) -> np.ndarray:
    """K light-side retarder angles uniformly on [0, π) (the paper's
    [0, π/2] is ill-conditioned), optionally jittered by N(0, jitter_deg):
    the samples Azzam's Fourier method assumes."""
    t = np.pi * np.arange(k) / k
    if jitter_deg:
        t = t + np.radians(jitter_deg) * np.random.default_rng(seed).normal(size=k)
    return t


# The intensity of a dual-rotating-retarder setting (camera QWP at 5θ) is a
# trigonometric polynomial in 2θ of degree 12: 25 coefficients.
UNIFORM_FROM = 25


def retarder_angles(k: int) -> np.ndarray:
    """The rig's K retarder angles, a design of rank 16 for every K ≥ 16.
    From K = 25 on, uniform on [0, π): samples every harmonic exactly
    (condition 13.0 at quarter-wave retardance). Fewer uniform samples alias
    harmonics onto each other and lose rank (K = 16: rank 14, 20: 12, 24:
    15), so below 25 the angles are π·frac(k·(√2 − 1)), pairwise
    incommensurate, where no harmonic aliases onto another (condition 67 at
    K = 16 falling to 28 at K = 24)."""
    if k >= UNIFORM_FROM:
        return uniform_angles(k)
    return np.pi * ((np.arange(k) * (np.sqrt(2.0) - 1.0)) % 1.0)


class Design:
    """Least-squares reconstruction for fixed retarder settings: light QWP at
    θ_k, camera QWP at ``ratio``·θ_k, retardances in radians. ``rcond``
    drops singular directions with σ < rcond·σ_max (truncated SVD): the
    default keeps all that are not numerically zero; about 1e-2 keeps a
    nearly rank-deficient design (e.g. barely jittered angles) from
    amplifying noise a hundredfold."""

    def __init__(self, thetas, ratio: float = 5.0, delta_light: float = np.pi / 2,
                 delta_camera: float = np.pi / 2, warn: bool = True, rcond: float = 1e-6, rows=None):
        self.thetas = np.ascontiguousarray(thetas, dtype=np.float64)
        self.ratio, self.delta_light, self.delta_camera = ratio, delta_light, delta_camera
        lib = _core()
        self._h = ctypes.c_void_p()
        pd = ctypes.POINTER(ctypes.c_double)
        if rows is None:
            check(lib.pbrdf_design_new(self.thetas.ctypes.data_as(pd), len(self.thetas), ratio, delta_light,
                                        delta_camera, rcond, ctypes.byref(self._h)), "design_new")
        else:
            rows = np.ascontiguousarray(rows, dtype=np.float64).reshape(len(self.thetas), 16)
            check(lib.pbrdf_design_from_rows(rows.ctypes.data_as(pd), len(rows), rcond, ctypes.byref(self._h)),
                  "design_from_rows")
        info = DesignInfo()
        check(lib.pbrdf_design_info(self._h, ctypes.byref(info)), "design_info")
        self.rank, self.condition = int(info.rank), float(info.condition)
        self.singular_values = np.array(info.singular_values[:])
        if warn and self.rank < 16:
            warnings.warn(f"retarder design with K = {len(self.thetas)} settings is rank-deficient (rank {self.rank} "
                          f"of 16): some Mueller entries are not determined. Jitter the angles "
                          f"(uniform_angles(k, jitter_deg=1)) or use retarder_angles(k).", stacklevel=2)
        elif warn and self.condition > 100:
            warnings.warn(f"retarder design with K = {len(self.thetas)} settings is ill-conditioned (condition "
                          f"{self.condition:.0f}): noise is amplified accordingly; consider rcond=1e-2.", stacklevel=2)

    @classmethod
    def from_rows(cls, rows, rcond: float = 1e-6) -> Design:
        """The solver of arbitrary settings: ``rows`` (K, 16), row k the
        coefficients of M's entries (row-major) in the k-th intensity,
        ``np.outer(a, p).ravel()`` for the light's Stokes vector p and the
        first row a of the camera optics' Mueller matrix."""
        rows = np.asarray(rows, np.float64).reshape(-1, 16)
        return cls(np.full(len(rows), np.nan), warn=False, rcond=rcond, rows=rows)

    def __del__(self):
        if getattr(self, "_h", None):
            _core().pbrdf_design_free(self._h)

    def solve(self, f) -> np.ndarray:
        """M (..., 4, 4) from intensities f (..., K)."""
        f = np.ascontiguousarray(f, dtype=np.float32)
        if f.shape[-1] != len(self.thetas):
            raise ValueError(f"expected {len(self.thetas)} intensities per pixel, got {f.shape[-1]}")
        n = f.size // len(self.thetas)
        out = np.empty(f.shape[:-1] + (4, 4), np.float32)
        fp = ctypes.POINTER(ctypes.c_float)
        check(_core().pbrdf_design_solve(self._h, n, f.ctypes.data_as(fp), out.ctypes.data_as(fp)), "design_solve")
        return out

    def solve_weighted(self, f, w, frames=None):
        """Weighted least squares per pixel: M (..., 4, 4) from intensities f
        (..., K) with weights w (..., K; the intensities' inverse
        variances, 0 leaving one out), and each entry's variance (..., 16):
        the diagonal of (DᵀWD)⁻¹, or with ``frames`` (..., 2, 4, 4: C_outᵀ,
        C_inᵀ) that of the entries of C_outᵀ·M·C_inᵀ (Eq. 6). NaN at a pixel
        whose weighted settings do not determine M."""
        k = len(self.thetas)
        f = np.ascontiguousarray(f, dtype=np.float32)
        w = np.ascontiguousarray(w, dtype=np.float64)
        if f.shape[-1] != k or w.shape != f.shape:
            raise ValueError(f"expected {k} intensities and as many weights per pixel, got {f.shape} and {w.shape}")
        n = f.size // k
        if frames is not None:
            frames = np.ascontiguousarray(frames, dtype=np.float64)
            if frames.size != 32 * n:
                raise ValueError(f"expected two 4 × 4 frames per pixel, got {frames.shape}")
        m = np.empty(f.shape[:-1] + (4, 4), np.float32)
        var = np.empty(f.shape[:-1] + (16,), np.float32)
        fp, pd = ctypes.POINTER(ctypes.c_float), ctypes.POINTER(ctypes.c_double)
        check(_core().pbrdf_design_solve_weighted(self._h, n, f.ctypes.data_as(fp), w.ctypes.data_as(pd),
                                                  None if frames is None else frames.ctypes.data_as(pd),
                                                  m.ctypes.data_as(fp), var.ctypes.data_as(fp)), "design_solve_weighted")
        return m, var


def require_full_rank(design: Design, what: str, error=ValueError) -> Design:
    """``design``, refused (``error`` naming ``what``) where it does not
    determine all 16 entries: a solve would report the others as 0."""
    if design.rank < 16:
        raise error(f"{what}: the {len(design.thetas)} optics settings determine only {design.rank} of the 16 Mueller "
                    f"entries (rank {design.rank} of 16): add settings or jitter the retarder angles")
    return design


def optics_row(optics, retardance, offsets=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """The design row (16,) of one image: a ⊗ p with p the Stokes vector the
    light's optics emit from unit unpolarized light and a the first row of the
    camera optics' Mueller matrix. ``optics``: the four angles (degrees, None
    where absent: light polarizer, light QWP, camera QWP, camera polarizer);
    ``retardance``: (light, camera) QWP retardances in degrees; ``offsets``:
    added to present angles (calibration)."""
    pl, ql, qc, pc = (None if x is None else np.radians(x + o) for x, o in zip(optics, offsets))
    dl, dc = np.radians(retardance[0]), np.radians(retardance[1])
    p = np.array([1.0, 0, 0, 0])
    if pl is not None:
        p = linear_polarizer(pl) @ p
    if ql is not None:
        p = retarder(ql, dl) @ p
    a = np.array([1.0, 0, 0, 0])
    if pc is not None:
        a = a @ linear_polarizer(pc)
    if qc is not None:
        a = a @ retarder(qc, dc)
    return np.outer(a, p).ravel()


def optics_design(optics, retardance, offsets=(0.0, 0.0, 0.0, 0.0), what: str = "", error=ValueError) -> Design:
    """The least-squares solver of images with the optics settings
    ``optics`` (``optics_row``'s), refused where rank-deficient."""
    return require_full_rank(Design.from_rows([optics_row(o, retardance, offsets) for o in optics]), what, error)


def azzam(thetas, f, ratio: float = 5.0, delta_light: float = np.pi / 2, delta_camera: float = np.pi / 2):
    """Azzam's Fourier reconstruction, M (..., 4, 4) from f (..., K)."""
    thetas = np.ascontiguousarray(thetas, dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.float32)
    out = np.empty(f.shape[:-1] + (4, 4), np.float32)
    fp = ctypes.POINTER(ctypes.c_float)
    check(_core().pbrdf_azzam_solve(thetas.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), len(thetas), ratio,
                                     delta_light, delta_camera, f.size // len(thetas), f.ctypes.data_as(fp),
                                     out.ctypes.data_as(fp)), "azzam_solve")
    return out


# Mueller matrices of the optics (paper Eq. 2), in numpy, for recordings.
def linear_polarizer(angle):
    c, s = np.cos(2 * angle), np.sin(2 * angle)
    return 0.5 * np.array([[1, c, s, 0], [c, c * c, c * s, 0], [s, c * s, s * s, 0], [0, 0, 0, 0]])


def retarder(angle, delta=np.pi / 2):
    c, s = np.cos(2 * angle), np.sin(2 * angle)
    cd, sd = np.cos(delta), np.sin(delta)
    return np.array([[1, 0, 0, 0], [0, c * c + s * s * cd, c * s * (1 - cd), -s * sd],
                     [0, c * s * (1 - cd), s * s + c * c * cd, c * sd], [0, s * sd, -c * sd, cd]])


def settings(thetas, ratio=5.0, delta_light=np.pi / 2, delta_camera=np.pi / 2):
    """Per setting, (p, a): light Stokes vector after polarizer and QWP, and
    the first row of the camera optics; f = a·M·p."""
    out = []
    for t in thetas:
        p = (retarder(t, delta_light) @ linear_polarizer(0.0))[:, 0]
        a = (linear_polarizer(0.0) @ retarder(ratio * t, delta_camera))[0]
        out.append((p, a))
    return out


# Fresnel reflection, for the analytic models of the workbench.
def fresnel_amplitudes(cos_i, eta: complex):
    """s and p amplitude reflection coefficients (rs, rp) at incidence
    cosine ``cos_i``, from air into a medium of complex index ``eta``."""
    c = np.asarray(cos_i, complex)
    ct = np.sqrt(1 - (1 - c * c) / eta**2)
    return (c - eta * ct) / (c + eta * ct), (eta * c - ct) / (eta * c + ct)


def fresnel_mueller(theta: np.ndarray, eta: complex) -> np.ndarray:
    """Mueller matrix of Fresnel reflection at incidence angle ``theta`` in the
    s/p basis of the plane of incidence (x = s), with Mitsuba's handedness
    (its ``specular_reflection``; the retardance terms' sign checked against
    Mitsuba's ``roughconductor`` by the workbench's tests): (..., 4, 4)."""
    rs, rp = fresnel_amplitudes(np.cos(theta), eta)
    a, b = 0.5 * (abs(rs) ** 2 + abs(rp) ** 2), 0.5 * (abs(rs) ** 2 - abs(rp) ** 2)
    x = np.conj(rs) * rp
    m = np.zeros(theta.shape + (4, 4))
    m[..., 0, 0] = m[..., 1, 1] = a
    m[..., 0, 1] = m[..., 1, 0] = b
    m[..., 2, 2] = m[..., 3, 3] = x.real
    m[..., 2, 3] = x.imag
    m[..., 3, 2] = -x.imag
    return m


# The eigenvalue calibration method (ECM; Compain, Poirier & Drévillon, Appl.
# Opt. 38, 3490, 1999) for the rig's rotating retarders. Any linear element
# turned by θ has the Mueller matrix R(−θ)·M·R(θ), whose entries are
# combinations of 1, cos 2θ, sin 2θ, cos 4θ, sin 4θ; so behind a fixed
# polarizer the light's Stokes vector is p(θ) = G·h(θ) and the camera
# optics' first row a(θ′) = A·h(θ′), with G and A 4 × 5 whatever the
# elements' retardance, diattenuation or offsets. A sample's intensities,
# a(θ′)ᵀ·M·p(θ) = h(θ′)ᵀ·(Aᵀ·M·G)·h(θ), give the 5 × 5 matrix Aᵀ·M·G by
# linear least squares (θ′ = 5θ: its 25 products are distinct harmonics);
# in the rank-4 subspaces all the samples share it is X·M·Y with X, Y
# 4 × 4, and air's (M = I) is X·Y. So (X·Y)⁻¹·(X·M·Y) = Y⁻¹·M·Y has M's
# eigenvalues, which give each reference sample's transmission,
# diattenuation and retardance without a model of the polarimeter; Y
# is the one matrix (up to scale) with M·Y = Y·(Y⁻¹·M·Y) for every sample,
# the samples' orientations being those where such a Y exists.
ECM_HARMONICS = 5
#: How far (degrees) a reference sample's angle may lie from its recording.
SAMPLE_WINDOW_DEG = 20.0


def harmonics(theta_deg) -> np.ndarray:
    """h(θ) (..., 5): 1, cos 2θ, sin 2θ, cos 4θ, sin 4θ of angles in degrees."""
    t = np.radians(np.asarray(theta_deg, np.float64))
    return np.stack([np.ones_like(t), np.cos(2 * t), np.sin(2 * t), np.cos(4 * t), np.sin(4 * t)], -1)


def stokes_rotation(theta):
    """R(θ) (4, 4): a Stokes vector's components in a frame turned by θ (radians)."""
    c, s = np.cos(2 * theta), np.sin(2 * theta)
    return np.array([[1.0, 0, 0, 0], [0, c, s, 0], [0, -s, c, 0], [0, 0, 0, 1]])


def diattenuating_retarder(theta, tau: float, cos2psi: float, retardance: float) -> np.ndarray:
    """The Mueller matrix of a linear diattenuating retarder with its axis at
    θ (radians): transmission τ, diattenuation cos 2ψ, retardance Δ (radians).
    A linear polarizer has cos 2ψ = 1, a retarder cos 2ψ = 0."""
    s = np.sqrt(max(1.0 - cos2psi * cos2psi, 0.0))
    m0 = tau * np.array([[1, cos2psi, 0, 0], [cos2psi, 1, 0, 0],
                         [0, 0, s * np.cos(retardance), s * np.sin(retardance)],
                         [0, 0, -s * np.sin(retardance), s * np.cos(retardance)]])
    return stokes_rotation(-theta) @ m0 @ stokes_rotation(theta)


@dataclasses.dataclass(frozen=True)
class Polarimeter:
    """One band's calibrated polarimeter: the light's Stokes vector
    ``generator @ harmonics(light QWP angle)`` (in the light's optics frame)
    and the camera optics' first row ``analyzer @ harmonics(camera QWP
    angle)`` (in the camera's), with the polarizers fixed at the angles the
    calibration was photographed with."""

    generator: np.ndarray  # (4, 5)
    analyzer: np.ndarray  # (4, 5)
    light_polarizer_deg: float
    camera_polarizer_deg: float

    def row(self, optics, where: str = "") -> np.ndarray:
        """The design row (16,) of one image's optics (``optics_row``'s order)."""
        pl, ql, qc, pc = optics
        if None in optics or not (np.isclose(pl, self.light_polarizer_deg, atol=1e-6)
                                  and np.isclose(pc, self.camera_polarizer_deg, atol=1e-6)):
            raise ValueError(f"{where}: optics {tuple(optics)}: the polarimeter was calibrated with the polarizers at "
                             f"{self.light_polarizer_deg:g}° (light) and {self.camera_polarizer_deg:g}° (camera) and "
                             "both retarders in the beam; only their retarders' angles may vary")
        return np.outer(self.analyzer @ harmonics(qc), self.generator @ harmonics(ql)).ravel()

    def to_dict(self) -> dict:
        return {"generator": self.generator.tolist(), "analyzer": self.analyzer.tolist(),
                "light_polarizer_deg": self.light_polarizer_deg, "camera_polarizer_deg": self.camera_polarizer_deg}

    @classmethod
    def from_dict(cls, d: dict) -> Polarimeter:
        g, a = np.asarray(d["generator"], np.float64), np.asarray(d["analyzer"], np.float64)
        if g.shape != (4, ECM_HARMONICS) or a.shape != (4, ECM_HARMONICS) or not np.isfinite([*g.ravel(), *a.ravel()]).all():
            raise ValueError("generator and analyzer must be 4 × 5 finite matrices")
        return cls(g, a, float(d["light_polarizer_deg"]), float(d["camera_polarizer_deg"]))


def harmonic_matrix(light_qwp_deg, camera_qwp_deg, f, what: str) -> np.ndarray:
    """A sample's Aᵀ·M·G (5, 5) from its intensities ``f`` at the retarder
    angles (least squares), refused where the angles do not determine it."""
    rows = (harmonics(camera_qwp_deg)[:, :, None] * harmonics(light_qwp_deg)[:, None, :]).reshape(len(f), -1)
    sv = np.linalg.svd(rows, compute_uv=False)
    if len(f) < 25 or sv[-1] < 1e-6 * sv[0]:
        raise ValueError(f"{what}: the {len(f)} retarder settings do not determine the polarimeter (it needs 25 "
                         "harmonics: at least 25 settings with the camera's retarder at 5 × the light's, as the "
                         "paper's uniform K = 36)")
    return np.linalg.lstsq(rows, np.asarray(f, np.float64), rcond=None)[0].reshape(5, 5)


def sample_form(t: np.ndarray):
    """(τ, cos 2ψ, Δ) of a linear diattenuating retarder from the eigenvalues
    of a matrix similar to its Mueller matrix: τ(1 ± cos 2ψ) real,
    τ·sin 2ψ·e^{±iΔ} a conjugate pair."""
    import itertools

    lam = np.linalg.eigvals(t)
    # The split of the four into a real pair (r1, r2) and a conjugate pair
    # (q1, q2) with r1·r2 = q1·q2 that the eigenvalues fit best.
    best = None
    for i, j in itertools.combinations(range(4), 2):
        q1, q2 = np.delete(lam, [i, j])
        r1, r2 = lam[i], lam[j]
        score = abs(q1 - np.conj(q2)) + abs(r1.imag) + abs(r2.imag) + abs(r1 * r2 - q1 * q2) / max(abs(r1), abs(r2))
        if best is None or score < best[0]:
            best = (score, sorted((r1.real, r2.real), reverse=True), q1)
    _, (r1, r2), q1 = best
    tau = float((r1 + r2) / 2)
    return tau, float(np.clip((r1 - r2) / (r1 + r2), -1, 1)), float(np.abs(np.angle(q1)))


def _commutation(ms, ts) -> np.ndarray:
    """Σ_j K_jᵀK_j, K_j the map Y ↦ M_j·Y − Y·T_j (row-major vec)."""
    eye = np.eye(4)
    h = np.zeros((16, 16))
    for m, t in zip(ms, ts):
        k = np.kron(m, eye) - np.kron(eye, t.T)
        h += k.T @ k
    return h


def _ratio(h) -> float:
    w = np.linalg.eigvalsh(h)
    return w[0] / w[1]


def eigenvalue_calibration(samples, what: str = "") -> dict:
    """The polarimeter (``Polarimeter``'s ``generator`` and ``analyzer``, up
    to one common factor) from straight-through intensities of reference
    samples: ``samples`` a list of (kind, angle_deg, light_qwp_deg,
    camera_qwp_deg, f), the first of kind "air", then "polarizer" or
    "retarder"; the first polarizer's angle is taken as exact (it fixes the
    frame: M of air is the identity in the light's optics frame), the
    others' are found. Returns the generator, the analyzer, each sample's
    (τ, cos 2ψ, Δ, angle) and how well one polarimeter explains them all."""
    kinds = [s[0] for s in samples]
    if not kinds or kinds[0] != "air" or "polarizer" not in kinds or "retarder" not in kinds or kinds.count("air") != 1:
        raise ValueError(f"{what}: the eigenvalue calibration needs air (first), at least one polarizer and at least "
                         f"one retarder (got {', '.join(kinds) or 'none'}); air, polarizers at 0° and 90° and a "
                         "retarder at 30° are the classic set")
    cs = [harmonic_matrix(s[2], s[3], s[4], f"{what}: {s[0]} at {s[1]}°" if s[1] is not None else f"{what}: air")
          for s in samples]
    u = np.linalg.svd(np.hstack(cs))[0][:, :4]
    v = np.linalg.svd(np.vstack(cs))[2][:4].T
    b = [u.T @ c @ v for c in cs]
    ts = [np.linalg.solve(b[0], x) for x in b]
    forms = [sample_form(t) for t in ts[1:]]
    fixed = kinds.index("polarizer")
    angles = [np.radians(s[1] or 0.0) for s in samples[1:]]
    free = [j for j in range(len(angles)) if j != fixed - 1]

    def h_at(a):
        ms = [np.eye(4)] + [diattenuating_retarder(a[j], *forms[j]) for j in range(len(forms))]
        return _commutation(ms, ts)

    def search(a, j, lo, hi, n):
        best = None
        for x in np.linspace(lo, hi, n):
            a2 = list(a)
            a2[j] = x
            r = _ratio(h_at(a2))
            if best is None or r < best[0]:
                best = (r, x)
        return best[1]

    # ECM cannot tell the polarimeter from its mirror image (s2, s3 negated),
    # which sees every sample turned by −θ: the recorded angles decide, so
    # one of them must be far from its mirror image, and each found one
    # within SAMPLE_WINDOW_DEG of its recording.
    win = np.radians(SAMPLE_WINDOW_DEG)
    if not any(min(angles[j] % (np.pi / 2), -angles[j] % (np.pi / 2)) >= win for j in free):
        raise ValueError(f"{what}: no reference sample lies {SAMPLE_WINDOW_DEG:g}° or more from 0° and 90°, so the "
                         "calibration cannot tell the polarimeter from its mirror image: photograph the retarder at "
                         "30° (or a polarizer at 45°)")
    a = list(angles)
    for j in free:  # each alone over its window, then all together, finer and finer
        a[j] = search(a, j, angles[j] - win, angles[j] + win, 81)
    for step in np.radians([1.0, 0.1, 0.01, 0.001, 0.0001]):
        for _ in range(50):  # coordinate descent until it rests
            before = list(a)
            for j in free:
                a[j] = search(a, j, a[j] - 2 * step, a[j] + 2 * step, 5)
            if a == before:
                break
    h = h_at(a)
    w, vec = np.linalg.eigh(h)
    if not w[1] > 1e-8 * w[-1]:
        raise ValueError(f"{what}: the reference samples leave the polarimeter undetermined (two solutions): add a "
                         "retarder, or a polarizer at another angle")
    y = vec[:, 0].reshape(4, 4)
    x = b[0] @ np.linalg.inv(y)
    g, an = y @ v.T, (u @ x).T
    ms = [np.eye(4)] + [diattenuating_retarder(a[j], *forms[j]) for j in range(len(forms))]
    misfit = []
    for s, m in zip(samples, ms):
        pred = np.einsum("ki,ij,kj->k", harmonics(s[3]) @ an.T, m, harmonics(s[2]) @ g.T)
        misfit.append(float(np.sqrt(np.mean((pred - s[4]) ** 2)) / np.abs(s[4]).mean()))
    return {"generator": g, "analyzer": an, "misfit": misfit, "separation": float(w[1] / max(w[0], 1e-300)),
            "samples": [{"kind": k, "transmission": f[0], "diattenuation": f[1], "retardance_deg": float(np.degrees(f[2])),
                         "angle_deg": float(np.degrees(t) % 180.0)} for k, f, t in zip(kinds[1:], forms, a)]}
