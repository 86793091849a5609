"""Mueller polarimetry of the dual-rotating-retarder rig (paper §3, Eq. 2–4)
through the Rust core (ctypes): least-squares reconstruction with a
precomputed pseudo-inverse, and Azzam's Fourier method for comparison; the
design rows of arbitrary optics settings (a capture's images) and the check
that a design determines all 16 entries; and in numpy, the Mueller matrices
of the rig's optics and of Fresnel reflection (the workbench's analytic
models)."""

from __future__ import annotations

import ctypes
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
