"""Analytic pBRDFs on the table's frames, and tabulation of Mitsuba's own
polarized BSDFs.

Geometry (docs/ARCHITECTURE.md, "Conventions"): a table node (φd, θd, θh)
is a pair of directions with φh = 0: ``a`` toward the light (Mitsuba's
``wo`` in radiance mode) and ``b`` toward the viewer (``si.wi``); the
table's Stokes frames have their vertical axis in the plane of a and b, so
that the microfacet's s (perpendicular to that plane) is the frames' x axis
and a specular Fresnel matrix needs no rotation. Matrices are stored
without the cosine that Mitsuba's ``eval`` includes.

Models (parameters per band):

* ``hyde2009`` (Hyde, Schmidt & Havrilla 2009): a Beckmann microfacet lobe
  with the Torrance–Sparrow V-groove shadowing and the Fresnel Mueller
  matrix of a complex index at θd, plus unpolarized diffuse ρd/π and
  volumetric 2ρv/(π(cosθi + cosθo)) terms (M00 only).
* ``baek2018`` (Baek et al. 2018): a GGX lobe with Smith shadowing and the
  Fresnel matrix at θd, plus polarized diffuse reflection: light refracts in
  (Fresnel transmission at θi), is depolarized, and refracts out
  (transmission at θo), on the bases of the macro-surface's planes of
  incidence and exitance.
"""

from __future__ import annotations

import numpy as np

from ..geometry import cross, dot, normalize, rotator, rusinkiewicz_directions, stokes_basis, table_frame_x
from ..polarimetry import fresnel_amplitudes, fresnel_mueller

N = np.array([0.0, 0.0, 1.0])[:, None]


def grid_nodes(grids):
    """All (φd, θd, θh) nodes of grids, φd-major: 3 arrays of n."""
    P, D, H = np.meshgrid(*grids[:3], indexing="ij")
    return P.ravel(), D.ravel(), H.ravel()


# ------------------------------------------------------------------ Fresnel

def _transmission_row(cos_t, eta):
    """First row (= first column) of the Fresnel transmission Mueller matrix,
    (T00, T01), on the s/p basis: the light that enters (or leaves) the surface."""
    rs, rp = fresnel_amplitudes(np.clip(cos_t, 0, 1), eta)
    ts, tp = 1 - np.abs(rs) ** 2, 1 - np.abs(rp) ** 2
    return 0.5 * (ts + tp), 0.5 * (ts - tp)


# ------------------------------------------------------------------- models

def _beckmann(cos_h, alpha):
    c2 = np.clip(cos_h, 1e-6, 1) ** 2
    return np.exp(-(1 - c2) / (c2 * alpha ** 2)) / (np.pi * alpha ** 2 * c2 * c2)


def _ggx(cos_h, alpha):
    c2 = np.clip(cos_h, 0, 1) ** 2
    a2 = alpha ** 2
    return a2 / (np.pi * (c2 * (a2 - 1) + 1) ** 2)


def _smith_ggx(cos_v, alpha):
    c2 = np.clip(cos_v, 1e-9, 1) ** 2
    return 2 / (1 + np.sqrt(1 + alpha ** 2 * (1 - c2) / c2))


def hyde2009(a, b, ks, alpha, n, k=0.0, rho_d=0.0, rho_v=0.0):
    """Hyde et al. 2009 on table frames: (n, 4, 4) without the cosine."""
    h = normalize(a + b)
    ci, co, ch, cd = a[2], b[2], h[2], np.clip(dot(a, h), 0, 1)
    g = np.minimum(1, np.minimum(2 * ch * co / np.maximum(cd, 1e-9), 2 * ch * ci / np.maximum(cd, 1e-9)))
    spec = ks * _beckmann(ch, alpha) * g / (4 * np.maximum(ci * co, 1e-9))
    m = spec[:, None, None] * fresnel_mueller(np.arccos(cd), complex(n, k))
    m[:, 0, 0] += rho_d / np.pi + 2 * rho_v / (np.pi * np.maximum(ci + co, 1e-9))
    return np.where(((ci > 0) & (co > 0))[:, None, None], m, 0.0)


def baek2018(a, b, ks, alpha, n, rho_d=0.0):
    """Baek et al. 2018 on table frames: (n, 4, 4) without the cosine."""
    h = normalize(a + b)
    ci, co, ch, cd = a[2], b[2], h[2], np.clip(dot(a, h), 0, 1)
    spec = ks * _ggx(ch, alpha) * _smith_ggx(ci, alpha) * _smith_ggx(co, alpha) / (4 * np.maximum(ci * co, 1e-9))
    m = spec[:, None, None] * fresnel_mueller(np.arccos(cd), complex(n, 0.0))
    # Polarized diffuse: (ρd/π)·T(θo)·diag(1,0,0,0)·T(θi) on the planes of
    # incidence and exitance (s axes n × a and n × b), then onto the table frames.
    ti0, ti1 = _transmission_row(ci, n)
    to0, to1 = _transmission_row(co, n)
    d = np.zeros_like(m)
    col = np.stack([to0, to1, 0 * to0, 0 * to0], -1)
    row = np.stack([ti0, ti1, 0 * ti0, 0 * ti0], -1)
    d[:] = col[:, :, None] * row[:, None, :]
    x1 = x2 = table_frame_x(a, b)
    s_in, s_out = _s_axis(a, x1), _s_axis(b, x2)
    d = rotator(b, s_out, x2) @ d @ np.transpose(rotator(-a, s_in, x1), (0, 2, 1))
    m = m + (rho_d / np.pi) * d
    return np.where(((ci > 0) & (co > 0))[:, None, None], m, 0.0)


def _s_axis(w, fallback):
    """The s axis n × w of the plane of incidence of w (the fallback at normal incidence)."""
    s = cross(N * np.ones_like(w), w)
    ok = np.linalg.norm(s, axis=0) > 1e-9
    return np.where(ok, s / np.where(ok, np.linalg.norm(s, axis=0), 1), fallback)


MODELS = {"hyde2009": (hyde2009, ("ks", "alpha", "n", "k", "rho_d", "rho_v")),
          "baek2018": (baek2018, ("ks", "alpha", "n", "rho_d"))}
MEANINGS = {"ks": "specular weight", "alpha": "roughness", "n": "refractive index", "k": "extinction coefficient",
            "rho_d": "diffuse albedo", "rho_v": "volumetric albedo"}
DEFAULTS = {"hyde2009": {"ks": 1.0, "alpha": 0.2, "n": 1.5, "k": 0.0, "rho_d": 0.3, "rho_v": 0.0},
            "baek2018": {"ks": 1.0, "alpha": 0.2, "n": 1.5, "rho_d": 0.3}}
# Each parameter's range, closed: what tabulate and --fix accept and the box
# a fit searches. Finite, so that no parameter can overflow the Fresnel terms
# (η² of a complex index), and physical: albedos of at most 1, roughness from
# what a table's grid resolves to uniformly distributed microfacets (GGX's 1).
RANGES = {"ks": (0.0, 100.0), "alpha": (0.005, 1.0), "n": (1.0, 10.0), "k": (0.0, 10.0),
          "rho_d": (0.0, 1.0), "rho_v": (0.0, 1.0)}
# A conductor's real index may be below 1 (gold's is 0.43 at 550 nm); a
# dielectric's, in air, is not.
CONDUCTOR_N = (0.01, 10.0)


def ranges(model: str, conductor: bool) -> dict:
    """The range of each of ``model``'s parameters."""
    return {n: CONDUCTOR_N if n == "n" and conductor else RANGES[n] for n in MODELS[model][1]}


def check_parameters(model: str, params: dict, where: str, conductor: bool | None = None) -> dict:
    """``params`` as floats, or a ValueError naming ``where``, the parameter
    and its range: unknown names, non-numbers and values out of range (n's
    for a conductor when ``conductor``, by default when ``params`` has k > 0)."""
    names = MODELS[model][1]
    unknown = sorted(set(params) - set(names))
    if unknown:
        raise ValueError(f"{where}: {model} has no parameter {', '.join(unknown)}; it has {', '.join(names)}")
    out = {}
    for name, v in params.items():
        try:
            out[name] = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: {model} parameter {name} = {v!r} is not a number") from None
    if conductor is None:
        conductor = out.get("k", 0.0) > 0
    for name, v in out.items():
        lo, hi = ranges(model, conductor)[name]
        if not lo <= v <= hi:
            also = f" (a dielectric's; with k > 0, a conductor's: [{CONDUCTOR_N[0]:g}, {CONDUCTOR_N[1]:g}])" \
                if name == "n" and not conductor and "k" in names else ""
            raise ValueError(f"{where}: {model} parameter {name} = {v:g} is outside its range [{lo:g}, {hi:g}]{also}")
    return out


def tabulate_analytic(model: str, grids, params_per_band) -> np.ndarray:
    """The model at every node: (φd, θd, θh, bands, 4, 4) float64."""
    fn, _ = MODELS[model]
    a, b = rusinkiewicz_directions(*grid_nodes(grids))
    shape = tuple(len(g) for g in grids[:3])
    return np.stack([fn(a, b, **p).reshape(shape + (4, 4)) for p in params_per_band], axis=3)


# --------------------------------------------------------- Mitsuba's BSDFs

def mitsuba_eval(bsdf_dict: dict, wi, wo, wavelength: float, importance: bool = False) -> np.ndarray:
    """A Mitsuba BSDF's ``eval`` (with the cosine) at local directions wi,
    wo (3, n) and one wavelength, in the current polarized spectral JIT
    variant: (n, 4, 4) on Mitsuba's Stokes bases."""
    import drjit as dr
    import mitsuba as mi

    bsdf = mi.load_dict(bsdf_dict)
    n = wi.shape[1]
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(*[np.ascontiguousarray(x, np.float32) for x in wi])
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.n = mi.Vector3f(0, 0, 1)
    si.wavelengths = mi.UnpolarizedSpectrum(wavelength)
    ctx = mi.BSDFContext(mi.TransportMode.Importance if importance else mi.TransportMode.Radiance)
    v = bsdf.eval(ctx, si, mi.Vector3f(*[np.ascontiguousarray(x, np.float32) for x in wo]))
    # (4, 4, 4 wavelengths, n): all four wavelengths are the same one.
    return np.moveaxis(np.array(v)[:, :, 0], -1, 0).astype(np.float64)


def tabulate_mitsuba(bsdf_dict: dict, grids, bands, progress=None) -> np.ndarray:
    """A Mitsuba polarized BSDF at every node and band, converted from
    Mitsuba's Stokes bases to the table frames and divided by the cosine:
    (φd, θd, θh, bands, 4, 4) float64; zero below the horizon."""
    a, b = rusinkiewicz_directions(*grid_nodes(grids))
    x1 = x2 = table_frame_x(a, b)
    r_in = rotator(-a, x1, stokes_basis(-a))  # table frame → Mitsuba's incident basis
    r_out = rotator(b, x2, stokes_basis(b))
    up = (a[2] > 1e-6) & (b[2] > 1e-6)
    shape = tuple(len(g) for g in grids[:3])
    out = []
    for lam in bands:
        m = mitsuba_eval(bsdf_dict, b[:, up], a[:, up], float(lam))
        # M_mitsuba = R_out·M_table·R_inᵀ: undo it, and the cosine of a.
        m = np.transpose(r_out[up], (0, 2, 1)) @ m @ r_in[up] / a[2, up][:, None, None]
        full = np.zeros((a.shape[1], 4, 4))
        full[up] = m
        out.append(full.reshape(shape + (4, 4)))
        if progress:
            progress.step()
    return np.stack(out, axis=3)
