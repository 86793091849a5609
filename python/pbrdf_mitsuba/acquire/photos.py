"""The photographs of a capture as the acquisition and the calibration
steps use them: per light position and band, the per-pixel Mueller matrices
(least squares over the images' optics settings, paper Eq. 4, in the core),
cropped to the sphere; the pixels a lookup may interpolate; the geometry of
each pixel's view of the sphere; and the checks that the sphere and the
lights are where a photograph can see them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import shutil
import uuid

import numpy as np

from .. import capture as cap
from .. import geometry as geo
from .. import polarimetry as pm


def require_center(c: cap.Capture, center=None) -> np.ndarray:
    """``center`` (a calibrated sphere centre) or the capture's own; refused where neither is known."""
    center = c.sphere_center if center is None else np.asarray(center, np.float64)
    if center is None:
        raise cap.CaptureError(f"{c.path}: the sphere has no centre: estimate it from the silhouette first "
                               "(python -m pbrdf_mitsuba.calibrate sphere CAPTURE --out CAL), then give CAL to the "
                               "acquisition (--calibration CAL) or to the other calibration steps (--out CAL)")
    return center


def settings(c: cap.Capture, light: str, band: float, images=None) -> list:
    """The optics settings of ``light`` at ``band`` (of ``images``, if given:
    that group's), in the file's order, each with its images: photographs
    with the same four optics angles are one setting photographed at
    several exposures (a bracket)."""
    out = {}
    for im in c.groups()[(light, band)] if images is None else images:
        out.setdefault(im.optics, []).append(im)
    return list(out.items())


def optics_rows(c: cap.Capture, light: str, band: float, sets, optics=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """The design rows (K, 16) of the settings ``sets`` of ``light`` at
    ``band``: of the ideal elements turned by ``optics``, four offsets
    (degrees), or of the calibrated polarimeter where ``optics`` is a band →
    ``polarimetry.Polarimeter`` map (``calibration.optics_model``)."""
    where = f"{c.path}: light {light!r}, {band:g} nm"
    if isinstance(optics, dict):
        try:
            return np.array([optics[band].row(o, where) for o, _ in sets])
        except ValueError as e:
            raise cap.CaptureError(str(e)) from None
    return np.array([pm.optics_row(o, c.retardance[band], optics) for o, _ in sets])


def design(c: cap.Capture, light: str, band: float, optics=(0.0, 0.0, 0.0, 0.0), sets=None) -> pm.Design:
    """The least-squares solver of the settings of ``light`` at ``band``
    (``sets``, if given: ``settings``'), refused where rank-deficient."""
    sets = settings(c, light, band) if sets is None else sets
    return pm.require_full_rank(pm.Design.from_rows(optics_rows(c, light, band, sets, optics)),
                                f"{c.path}: light {light!r}, {band:g} nm", cap.CaptureError)


@dataclasses.dataclass
class Stack:
    """Per pixel (height, width, K settings): each setting's radiance merged
    from its unsaturated exposures (0 where it has none), where it has one,
    the sum of those exposures' exposure (1 / scale), and the sum of their
    read and rounding variances (counts²): what the noise model needs. The
    last two, which only weigh the least squares, are held as float16
    fractions of their largest value per setting (``exposure_scale``,
    ``floor_scale``): a thousandth is precision enough for a weight, and a
    full frame's 36 settings take 0.6 GB less."""

    f: np.ndarray
    valid: np.ndarray
    exposure: np.ndarray
    floor: np.ndarray
    exposure_scale: np.ndarray
    floor_scale: np.ndarray


def setting_stack(c: cap.Capture, sets, window=None) -> Stack:
    """Per pixel (of ``window``), each setting's radiance merged from its
    unsaturated exposures: the photon counts' maximum-likelihood rate, Σ
    (value − black level) / Σ exposure over them, exposure = 1 / scale; a
    pixel every exposure of a setting saturates has no value for it. A
    registered image's interpolation, which reduces its noise by a factor
    s, counts as exposure and read variance divided by s (the
    exposure-weighted mean s of a setting's exposures)."""
    st, block = None, []
    for k, plane in enumerate(_setting_plane(c, ims, window) for _, ims in sets):
        if st is None:
            st = _stack(plane[0].shape, len(sets))
        st.exposure_scale[k], st.floor_scale[k] = plane[4:]
        block.append(plane[:4])
        if len(block) == STACK_BLOCK or k == len(sets) - 1:
            _put(st, k + 1 - len(block), block)
            block = []
    return st


#: Settings gathered before they are written into a ``Stack``: its last
#: axis is the settings', so one setting alone is written with a stride of
#: K elements (measured on a 2448 × 2048 frame's 36 settings: 3.1 s, against
#: 1.3 s for blocks of 8 settings written by rows; bit-identical).
STACK_BLOCK = 8


def _put(st: Stack, k0: int, block) -> None:
    """Writes settings k0 … k0 + len(block) − 1 (each its four planes) into
    ``st``, by blocks of rows that stay in the cache."""
    ks = slice(k0, k0 + len(block))
    rows = max(1, (1 << 16) // max(1, block[0][0].shape[-1]))
    for i, field in enumerate((st.f, st.valid, st.exposure, st.floor)):
        for r in range(0, field.shape[0], rows):
            field[r:r + rows, :, ks] = np.stack([b[i][r:r + rows] for b in block], -1)


def setting_planes(c: cap.Capture, sets, window=None):
    """Each setting's radiance merged from its exposures as in
    ``setting_stack`` (float32, 0 where it has none) and where it has one,
    setting by setting: how what needs no weights (the calibrations) reads
    a light's photographs, one plane at a time."""
    for _, ims in sets:
        yield _setting_plane(c, ims, window, weights=False)


def _setting_plane(c: cap.Capture, ims, window, weights: bool = True) -> tuple:
    """One setting's exposures merged: its radiance (float32), where it has
    one and, with ``weights``, its exposure and read variance as float16
    fractions of their largest values, and those two values."""
    read2 = c.noise.read_noise ** 2
    first = c.exposure(ims[0], window)
    if len(ims) == 1 and np.isscalar(first.spread):  # one exposure, not resampled: its values as they are
        ok, v = first.ok, read2 + first.rounding
        f = np.where(ok, first.radiance, 0.0).astype(np.float32)
        if not weights:
            return f, ok
        some = bool(ok.any())
        return (f, ok, ok.astype(np.float16), (ok if v > 0 else np.zeros_like(ok)).astype(np.float16),
                1.0 / ims[0].scale if some else 1e-300, v if some and v > 0 else 1e-300)
    num = den = var = spread = 0.0
    for im in ims:
        e = first if im is ims[0] else c.exposure(im, window)
        rad, ok, s = e.radiance, e.ok, e.spread
        num = num + np.where(ok, rad / im.scale, 0.0)
        den = den + np.where(ok, 1.0 / im.scale, 0.0)
        if weights:
            var = var + np.where(ok, read2 + e.rounding, 0.0)
            spread = spread + np.where(ok, s / im.scale, 0.0)
    has = den > 0
    out, tops = [np.where(has, num / np.where(has, den, 1.0), 0.0).astype(np.float32), has], []
    if not weights:
        return tuple(out)
    s = np.where(has, spread / np.where(has, den, 1.0), 1.0)
    for x in (den / s, var / s):
        top = max(float(np.max(x)), 1e-300)
        out.append((x / top).astype(np.float16))
        tops.append(top)
    return tuple(out + tops)


def _stack(shape, k: int) -> Stack:
    """An empty ``Stack`` of K settings, filled setting by setting: never the K settings in float64."""
    shape = tuple(shape) + (k,)
    return Stack(np.empty(shape, np.float32), np.empty(shape, bool), np.empty(shape, np.float16),
                 np.empty(shape, np.float16), np.empty(k), np.empty(k))


#: Sub-pixel rays per block where the geometry of a window is made in
#: blocks of rows (a few tens of MB of float64 vectors).
GEOMETRY_SAMPLES = 1 << 20
#: The largest condition number of the settings a pixel that lacks some
#: (saturated) is solved from; beyond it the pixel is not measured (the
#: paper's uniform K = 36 design has 13).
MAX_CONDITION = 50.0
#: A setting's predicted radiance, for its weight, is at least this fraction
#: of the pixel's mean over its settings: the model's variance of a setting
#: the optics nearly extinguish is not trusted to weigh it a hundredfold more.
WEIGHT_FLOOR = 0.01


@dataclasses.dataclass
class Solved:
    """A light's and band's per-pixel Mueller matrices (``mueller_solve``)."""

    m: np.ndarray  # (h, w, 4, 4) float32, per unit light intensity; NaN where not determined
    design: pm.Design
    saturated: int  # pixels lacking a setting (every exposure of it saturated)
    variance: np.ndarray | None = None  # (h, w, 16) float32, each entry's variance (NaN where not weighted); None: unknown
    fit: float | None = None  # the weighted residuals' χ² per degree of freedom against the noise model
    residual: float | None = None  # the unweighted residuals' variance over the photographs' own pixel noise
    negative: float | None = None  # the fraction of the settings' values below zero by more than 3σ of that noise
    alike: list | None = None  # one arm's states photographed alike (``alike_settings``)


def mueller_solve(c: cap.Capture, light: str, band: float, optics=(0.0, 0.0, 0.0, 0.0), intensity=None,
                  window=None, where=None, frames=None) -> Solved:
    """Per pixel (of the rows and columns ``window``), the Mueller matrix
    from the light's optics frame to the camera's, per unit light intensity
    (the capture's, or ``intensity``), by least squares over the settings
    (paper Eq. 4). A pixel lacking a setting (every exposure saturated) is
    solved from those it has where they determine all 16 entries with a
    condition number up to ``MAX_CONDITION`` (NaN where they do not).

    At the pixels ``where`` (bool, h × w) the least squares is weighted by
    the capture's noise model (``capture.Noise``; the weights from the
    unweighted fit's predicted values, so that noise does not bias them),
    and each entry's variance is given: in the table's frames where
    ``frames(flat indices)`` gives the pixels' (C_outᵀ, C_inᵀ) (Eq. 6).
    Without a stated gain, the shot noise's scale is the residuals' χ² per
    degree of freedom pooled over those pixels (unknown with K = 16)."""
    sets = settings(c, light, band)
    rows = optics_rows(c, light, band, sets, optics)
    d = pm.require_full_rank(pm.Design.from_rows(rows), f"{c.path}: light {light!r}, {band:g} nm", cap.CaptureError)
    st = setting_stack(c, sets, window)
    m = np.ascontiguousarray(d.solve(st.f))
    short = ~st.valid.all(-1)
    if short.any():
        patterns, which = np.unique(st.valid[short], axis=0, return_inverse=True)
        got = np.full((short.sum(), 4, 4), np.nan, np.float32)
        for k, keep in enumerate(patterns):
            a = rows[keep]
            sv = np.linalg.svd(a, compute_uv=False)
            if len(sv) < 16 or not sv[15] > sv[0] / MAX_CONDITION:  # too few, or too ill-conditioned, to solve
                continue
            sel = which.ravel() == k
            got[sel] = (st.f[short][sel][:, keep].astype(np.float64) @ np.linalg.pinv(a).T).reshape(-1, 4, 4)
        m[short] = got
    scale = np.float32(c.intensity[band] if intensity is None else intensity)
    out = Solved(m, d, int(short.sum()))
    if where is not None:
        idx = np.flatnonzero(where & np.isfinite(m).all((-1, -2)))
        noise = pixel_noise(st.f, where & st.valid.all(-1))
        if noise is not None and len(idx):
            f_all, ok_all = st.f.reshape(-1, len(rows)), st.valid.reshape(-1, len(rows))
            neg = n_ok = 0
            block = 1 << 16  # in blocks: no copy of the settings at every pixel
            for a in range(0, len(idx), block):
                f, ok = f_all[idx[a:a + block]], ok_all[idx[a:a + block]]
                neg += int(((f < -3 * np.sqrt(noise)) & ok).sum())
                n_ok += int(ok.sum())
            out.negative = neg / n_ok if n_ok else None
            full = idx[ok_all[idx].all(-1)]
            if len(full) >= 50:  # on at most ~20 000 pixels: plenty for a mean squared difference
                out.alike = alike_settings(f_all[full[::max(1, len(full) // 20000)]], noise, [o for o, _ in sets])
        var, chi2, dof, res = _weighted(c.noise, d, rows, st, m.reshape(-1, 16), idx, frames)
        out.fit = float(chi2 / dof) if dof else None
        if dof and noise is not None and noise.mean() > 0:
            out.residual = float(res / dof / noise.mean())
        kappa = 1.0 if c.noise.stated else out.fit
        if kappa is not None:
            out.variance = np.full(m.shape[:2] + (16,), np.nan, np.float32)
            out.variance.reshape(-1, 16)[idx] = var * (kappa / float(scale) ** 2)
    out.m = m / scale
    return out


def _weighted(noise: cap.Noise, d: pm.Design, rows, st: Stack, m, idx, frames, block: int = 32768):
    """The weighted least squares at the pixels ``idx`` (flat), in the core
    (``Design.solve_weighted``): ``m`` (n, 16) replaced in place (NaN where
    the weighted settings do not determine it), and the entries' variances
    (len(idx), 16; with the shot noise's scale 1 where the gain is not
    stated); the residuals' χ² and degrees of freedom summed, and the
    unweighted fit's squared residuals summed."""
    K = len(rows)
    var_out = np.empty((len(idx), 16), np.float32)
    chi2 = dof = res = 0.0
    f_all, v_all = st.f.reshape(-1, K), st.valid.reshape(-1, K)
    t_all, fl_all = st.exposure.reshape(-1, K), st.floor.reshape(-1, K)
    ts, fs = st.exposure_scale[None, :], st.floor_scale[None, :]
    for a in range(0, len(idx), block):
        sel = idx[a:a + block]
        f, ok = f_all[sel].astype(np.float64), v_all[sel]
        t, fl = t_all[sel].astype(np.float64) * ts, fl_all[sel].astype(np.float64) * fs
        pred = m[sel].astype(np.float64) @ rows.T
        res += float((np.where(ok, f - pred, 0.0) ** 2).sum())
        base = WEIGHT_FLOOR * np.abs(np.where(ok, pred, 0).sum(-1) / ok.sum(-1))
        pred = np.maximum(pred, np.where(base > 0, base, 1.0)[:, None])  # a dark pixel: equal weights
        tt = np.where(ok, t, 1.0)
        var = (noise.gain * pred * tt + fl) / tt ** 2 if noise.stated else pred / tt
        w = np.where(ok, 1.0 / var, 0.0)
        sol, var_out[a:a + block] = d.solve_weighted(f_all[sel], w, None if frames is None else np.stack(frames(sel), 1))
        sol = sol.reshape(-1, 16)
        m[sel] = sol
        fine = np.isfinite(sol).all(-1)
        chi2 += float((w[fine] * (f[fine] - sol[fine].astype(np.float64) @ rows.T) ** 2).sum())
        dof += float((ok[fine].sum(-1) - 16).clip(0).sum())
    return var_out, chi2, dof, res


#: Two photographs are alike where their mean squared difference is at
#: most this many times the sum of their pixel noise variances (identical
#: photographs: 1) ...
ALIKE = 3.0
#: ... and the photographs vary with the optics where a third setting
#: differs from them by at least this many times it.
VARIED = 100.0


def alike_settings(f, noise, optics) -> list:
    """One arm's two states, recorded as different, that photograph alike
    through every state of the other arm they were both photographed with
    (two or more), where another state of the first arm does not: the
    element did not move (a stuck rotation stage), or it does not act as
    recorded (a QWP before the polarizer leaves the light linear whatever
    its angle: the direct scheme's circular state then photographs as its
    horizontal one). Only a state as good as the other explains that
    (a material whose response is the same for both under every analyzer
    does not vary with the first arm at all). The least squares cannot see
    it: the direct scheme's 16 settings fit any photographs exactly.
    ``f`` (n pixels, K), ``noise`` (K,) variances, ``optics`` the K
    settings' four angles; returns [["light" or "camera", state, state], ...]
    with each state that arm's two angles."""
    g = f.astype(np.float64).T @ f.astype(np.float64) / len(f)
    d2 = np.diag(g)[:, None] + np.diag(g)[None, :] - 2 * g
    alike = d2 <= ALIKE * (noise[:, None] + noise[None, :])
    varied = d2 > VARIED * (noise[:, None] + noise[None, :])
    out = []
    for arm, mine, other in (("light", slice(0, 2), slice(2, 4)), ("camera", slice(2, 4), slice(0, 2))):
        at = {}  # this arm's state → {the other arm's state: setting index}
        for k, o in enumerate(optics):
            at.setdefault(tuple(o[mine]), {})[tuple(o[other])] = k
        states = list(at)
        for i, s in enumerate(states):
            for t in states[i + 1:]:
                shared = [(at[s][o], at[t][o]) for o in at[s] if o in at[t]]
                if len(shared) < 2 or not all(alike[a, b] for a, b in shared):
                    continue
                rest = [at[u][o] for u in states if u not in (s, t) for o in at[s] if o in at[u]]
                if any(varied[a, k] for a, _ in shared for k in rest if optics[k][other] == optics[a][other]):
                    out.append([arm, list(s), list(t)])
    return out


def pixel_noise(f, where):
    """Per setting, the photographs' own pixel-to-pixel noise variance at the
    pixels ``where`` (and their neighbours along the row): from the
    residual of a fourth-order fit to each pixel's four row neighbours
    (f − (4(f₋₁ + f₊₁) − (f₋₂ + f₊₂)) / 6, variance 35/18 σ² for white noise;
    a smooth image's curvature cancels to fourth order). None with too few
    pixels. What the least squares' residuals are compared with: a model
    that does not describe the photographs (nonlinear values, the wrong
    optics) leaves residuals far above it."""
    ok = where[:, 2:-2] & where[:, 1:-3] & where[:, 3:-1] & where[:, :-4] & where[:, 4:]
    if ok.sum() < 50:
        return None
    out = np.empty(f.shape[-1])
    for k in range(f.shape[-1]):  # a setting at a time: a full frame's settings in float64 would be GBs
        g = f[..., k].astype(np.float64)
        d = g[:, 2:-2] - (4 * (g[:, 1:-3] + g[:, 3:-1]) - (g[:, :-4] + g[:, 4:])) / 6
        out[k] = (d[ok] ** 2).mean() / (35 / 18)
    return out


def mueller_image(c: cap.Capture, light: str, band: float, optics=(0.0, 0.0, 0.0, 0.0), intensity=None,
                  window=None):
    """``mueller_solve`` unweighted: the Mueller matrices (height, width, 4,
    4), the design, and how many pixels lack a setting."""
    r = mueller_solve(c, light, band, optics, intensity, window)
    return r.m, r.design, r.saturated


def interior(c: cap.Capture, light_pos, center, supersample: int = 3, window=None) -> np.ndarray:
    """Pixels (height, width; or of the rows and columns ``window``) whose
    every sub-pixel sample (``supersample``² of them) sees the sphere lit
    (away from silhouette and terminator): those a lookup may interpolate.
    The sub-pixel samples are traced only near the edges: a pixel whose
    centre and the centres of the pixels up to two away all agree (all lit,
    or all not) is taken as its centre is, since the edges (silhouette and
    terminator) curve over hundreds of pixels; in blocks of rows, so that no
    full frame of rays is ever in memory."""
    cam = c.camera
    rows, cols = window or (slice(0, cam.height), slice(0, cam.width))
    light_pos = np.asarray(light_pos, np.float64)

    def lit(u, v):
        x, ok = geo.sphere_hit(cam.position, cam.rays(u, v), center, c.sphere_radius)
        n = (x - center[:, None]) / c.sphere_radius
        ok &= geo.dot(n, geo.normalize(light_pos[:, None] - x)) > 0
        return ok & (geo.dot(n, geo.normalize(cam.position[:, None] - x)) > 0)

    h, w = rows.stop - rows.start, cols.stop - cols.start
    centre = np.zeros((h, w), bool)
    step = max(1, GEOMETRY_SAMPLES // w)
    for r in range(0, h, step):
        j, i = np.mgrid[rows.start + r:min(rows.stop, rows.start + r + step), cols.start:cols.stop]
        centre[r:r + j.shape[0]] = lit(i.ravel(), j.ravel()).reshape(j.shape)
    pad = np.pad(centre, 2)  # beyond the window: not the sphere (its window has a margin)
    every, some = centre.copy(), centre.copy()
    for dj in range(5):
        for di in range(5):
            every &= pad[dj:dj + h, di:di + w]
            some |= pad[dj:dj + h, di:di + w]
    out = every
    j, i = np.nonzero(every != some)  # the edges' pixels: each sub-pixel sample traced
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    per = max(1, GEOMETRY_SAMPLES // supersample ** 2)
    for a in range(0, len(j), per):
        jb, ib = j[a:a + per, None, None], i[a:a + per, None, None]
        u, v = np.broadcast_arrays(ib + cols.start + offs[None, None, :], jb + rows.start + offs[None, :, None])
        out[jb[:, 0, 0], ib[:, 0, 0]] = lit(u.ravel(), v.ravel()).reshape(len(u), -1).all(-1)
    return out


def usable(c: cap.Capture, light: str, center, bands=None, window=None, inside=None) -> np.ndarray:
    """The pixels (height, width; or of ``window``) a lookup or a
    calibration may use for ``light``: ``interior`` (or ``inside``, that
    already made) and not excluded by any exclusion mask of the capture,
    the light or its images (at ``bands``; default all)."""
    ims = [im for im in c.images if im.light == light and (bands is None or im.band in bands)]
    ok = interior(c, c.lights[light], center, window=window) if inside is None else inside
    return ok & ~c.excluded(light, ims)[window or (slice(None), slice(None))]


def pixel_geometry(c: cap.Capture, light_pos, center, window=None):
    """Per pixel centre (3, height·width; or of the rows and columns
    ``window``): the surface point seen, its normal, the directions to the
    light and the camera, and whether the pixel's ray hits the sphere
    (where it misses, the closest approach)."""
    cam = c.camera
    rows, cols = window or (slice(0, cam.height), slice(0, cam.width))
    j, i = np.meshgrid(np.arange(rows.start, rows.stop), np.arange(cols.start, cols.stop), indexing="ij")
    x, hit = geo.sphere_hit(cam.position, cam.rays(i.ravel(), j.ravel()), center, c.sphere_radius)
    n = (x - center[:, None]) / c.sphere_radius
    a = geo.normalize(np.asarray(light_pos)[:, None] - x)
    v = geo.normalize(cam.position[:, None] - x)
    return x, n, a, v, hit


def silhouette_points(c: cap.Capture, center, n: int = 180):
    """Pixel coordinates and depths of n points of the sphere's silhouette: the cone of rays tangent to it."""
    cam = c.camera
    v = center - cam.position
    dist = np.linalg.norm(v)
    v = v / dist
    e1 = geo.normalize(np.cross(v, geo.UP if abs(v[1]) < 0.9 else [1.0, 0, 0]))
    e2 = np.cross(v, e1)
    beta = np.arcsin(min(c.sphere_radius / dist, 1.0))
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rays = np.cos(beta) * v[:, None] + np.sin(beta) * (np.cos(phi) * e1[:, None] + np.sin(phi) * e2[:, None])
    return cam.project(cam.position[:, None] + rays)


def sphere_window(c: cap.Capture, center, margin: int = 2):
    """The pixel rows and columns (slices) holding the sphere's image, with a margin."""
    cam = c.camera
    u, w, _ = silhouette_points(c, center)
    clip = lambda lo, hi, n: slice(max(int(np.floor(lo)) - margin, 0), min(int(np.ceil(hi)) + margin + 1, n))
    return clip(w.min(), w.max(), cam.height), clip(u.min(), u.max(), cam.width)


def check_in_view(c: cap.Capture, center) -> None:
    """Refuses a sphere whose silhouette leaves the image (or lies behind the camera)."""
    cam = c.camera
    if np.linalg.norm(center - cam.position) <= c.sphere_radius:
        raise cap.CaptureError(f"{c.path}: the camera is inside the sphere")
    u, w, z = silhouette_points(c, center)
    if (z <= 0).any() or (u < -0.5).any() or (u > cam.width - 0.5).any() or (w < -0.5).any() or (w > cam.height - 0.5).any():
        raise cap.CaptureError(f"{c.path}: the sphere (centre {np.round(center, 6).tolist()}, radius {c.sphere_radius:g}) "
                               "is not entirely inside the image")


def check_lights(c: cap.Capture, center) -> None:
    """Refuses a light at or inside the sphere, or straight above or below
    it (where the light optics' horizontal reference axis is undefined)."""
    for lid, pos in c.lights.items():
        v = pos - center
        dist = np.linalg.norm(v)
        if not dist > c.sphere_radius * (1 + 1e-6):
            raise cap.CaptureError(f"{c.path}: light {lid!r} at {np.round(pos, 6).tolist()} is {dist:g} from the sphere's "
                                   f"centre, not outside the sphere (radius {c.sphere_radius:g})")
        if abs(v @ geo.UP) > dist * np.cos(np.radians(1.0)):
            raise cap.CaptureError(f"{c.path}: light {lid!r} is within 1° of straight above or below the sphere, where "
                                   "its optics' reference axis (up × direction) is undefined")


def photo_theta_d(c: cap.Capture, center) -> dict:
    """θd (radians) at the sphere's centre of each light position: half the light–camera angle."""
    b = geo.normalize((c.camera.position - center)[:, None])[:, 0]
    return {k: 0.5 * np.arccos(np.clip(geo.normalize((p - center)[:, None])[:, 0] @ b, -1, 1)) for k, p in c.lights.items()}


def theta_d_ranges(c: cap.Capture, center, samples: int = 20000) -> dict:
    """Per light, the range (radians) of θd over the part of the sphere its
    photograph sees lit: at a finite distance θd varies over the sphere
    (±1.3° at 40 radii), so a photograph sees into θd cells other than its
    centre's. From a dense, even sampling of the sphere's normals (a
    Fibonacci lattice), widened by what θd can change between neighbouring
    samples."""
    k = np.arange(samples) + 0.5
    z = 1 - 2 * k / samples
    phi = np.pi * (3 - np.sqrt(5)) * k
    r = np.sqrt(1 - z * z)
    n = np.stack([r * np.cos(phi), r * np.sin(phi), z])
    x = np.asarray(center, np.float64)[:, None] + c.sphere_radius * n
    to_c = geo.normalize(c.camera.position[:, None] - x)
    u, v, depth = c.camera.project(x)
    seen = (geo.dot(n, to_c) > 0) & (depth > 0) & (u > -0.5) & (u < c.camera.width - 0.5) & (v > -0.5) \
        & (v < c.camera.height - 0.5)
    spacing = np.sqrt(4 * np.pi / samples)  # radians between neighbouring samples
    d_cam = np.linalg.norm(c.camera.position - center)
    out = {}
    for lid, pos in c.lights.items():
        to_l = geo.normalize(np.asarray(pos)[:, None] - x)
        ok = seen & (geo.dot(n, to_l) > 0)
        if not ok.any():
            out[lid] = (np.nan, np.nan)
            continue
        td = 0.5 * np.arccos(np.clip(geo.dot(to_l, to_c), -1, 1))
        # θd moves by at most (r/d_light + r/d_camera)/2 per radian of the normal.
        slope = 0.5 * c.sphere_radius * (1 / np.linalg.norm(pos - center) + 1 / d_cam)
        out[lid] = (float(td[ok].min() - slope * spacing), float(td[ok].max() + slope * spacing))
    return out


class Photos:
    """The Mueller matrices (float32, at the usable pixels of the sphere's
    window), their entries' variances in the table's frames and the usable
    masks of the photographs the chunks need, each light's solved once.

    With a ``store`` (a folder), a light's solve is written there
    atomically (``m.npy``, ``var.npy``, ``mask.npy``, ``light.json`` with
    its ``identity`` and the solve's statistics) and read back memory-mapped
    by every chunk, in any worker or shard, that asks for the light: solved
    once per acquisition, not once per chunk, and a chunk holds in memory
    only the pages its lookups read. Without one, the newest lights' are
    kept in memory within ``CACHE_BYTES``."""

    #: The bytes of packed Mueller matrices and variances (or, of stored
    #: lights, of their masks and row maps) the cache keeps.
    CACHE_BYTES = 1 << 30

    def __init__(self, c: cap.Capture, s, center, store=None, identity: str = ""):  # s: the acquisition's job.Settings
        self.c, self.s, self.center, self.cache = c, s, center, {}
        self.store, self.identity = (None if store is None else pathlib.Path(store)), identity
        self.saturated = {}  # "light band" → pixels lacking a setting (every exposure saturated)
        # "light band" → the least squares' residuals: χ² per degree of freedom against the noise model
        # (``fit``), variance against the photographs' own pixel noise (``residual``), and the fraction of
        # values below zero beyond that noise (``negative``); see ``Solved``.
        self.fit, self.residual, self.negative = {}, {}, {}
        self.alike = {}  # "light band" → pairs of settings photographed alike (``alike_settings``)
        self.intensity = dict(zip(s.bands, s.intensity)) if s.intensity else {}
        self.window = sphere_window(c, center)
        self.optics = s.optics()

    def key(self, light: str) -> int:
        """An offset that makes the window's flat pixel indices unique per photograph."""
        rows, cols = self.window
        return list(self.c.lights).index(light) * (rows.stop - rows.start) * (cols.stop - cols.start)

    def frames(self, light: str):
        """Per pixel of the window (flat indices), the rotations (C_outᵀ, C_inᵀ) of Eq. 6 at its centre."""
        rows, cols = self.window
        width = cols.stop - cols.start

        def at(idx):
            j, i = np.divmod(idx, width)
            x, _ = geo.sphere_hit(self.c.camera.position, self.c.camera.rays(i + cols.start, j + rows.start),
                                  self.center, self.c.sphere_radius)
            a = geo.normalize(np.asarray(self.c.lights[light])[:, None] - x)
            b = geo.normalize(self.c.camera.position[:, None] - x)
            c_in, c_out = geo.table_rotations(a, b, geo.horizontal_frame_x(-a), self.c.camera.stokes_x(b))
            return np.transpose(c_out, (0, 2, 1)), np.transpose(c_in, (0, 2, 1))
        return at

    def get(self, light: str):
        """(Mueller matrices (n, 16·bands) of the usable pixels, their
        variances (same shape, or None where the noise is unknown), the
        usable pixels (h, w) and, per pixel of the window (flat), its row in
        the two (−1 where not usable)). Of a stored light, the first two
        are memory-mapped: drop them once read."""
        if light not in self.cache:
            self._keep(light, self._stored(light) or self._solved(light))
        ms, var, mask, lut = self.cache[light]
        if isinstance(ms, pathlib.Path):  # stored: mapped afresh, so that its pages leave with the caller's use
            try:
                ms, var = self._map(ms, var, mask)
            except (OSError, ValueError, EOFError, KeyError):  # removed, damaged or rewritten since: solved again
                self._keep(light, self._solved(light, replace=True))
                ms, var, mask, lut = self.cache[light]
                if isinstance(ms, pathlib.Path):
                    ms, var = self._map(ms, var, mask)
        return ms, var, mask, lut

    def _keep(self, light: str, entry) -> None:
        """Caches a light's entry, dropping the oldest beyond ``CACHE_BYTES``."""
        self.cache.pop(light, None)
        nbytes = lambda v: sum(x.nbytes for x in v if isinstance(x, np.ndarray) and not isinstance(x, np.memmap))
        while self.cache and sum(nbytes(v) for v in self.cache.values()) + nbytes(entry) > self.CACHE_BYTES:
            self.cache.pop(next(iter(self.cache)))
        self.cache[light] = entry

    def _map(self, folder, var, mask):
        """A stored light's matrices and variances, memory-mapped; refused
        (ValueError) unless the folder still holds this identity's solve
        with a row per usable pixel."""
        if json.loads((folder / "light.json").read_text())["identity"] != self.identity:
            raise ValueError(f"{folder}: rewritten by another acquisition")
        out = []
        for path in (folder / "m.npy", var):
            a = None if path is None else np.load(path, mmap_mode="r")
            if a is not None and a.shape != (int(mask.sum()), 16 * len(self.s.bands)):
                raise ValueError(f"{path}: {a.shape}, not a row per usable pixel")
            out.append(a)
        return out

    def _solved(self, light: str, replace: bool = False):
        """A light solved now, and stored where there is a store (mapped
        back from it; kept in memory where it cannot be stored)."""
        entry = self._solve(light)
        if self.store is not None:
            self._write(light, entry, replace)
            return self._stored(light) or entry
        return entry

    def _folder(self, light: str) -> pathlib.Path:
        return self.store / f"light{list(self.c.lights).index(light):04d}"

    def _stored(self, light: str):
        """A stored light's entry (its folder in place of the matrices), its
        statistics taken in; None where it is not stored with this identity."""
        if self.store is None:
            return None
        folder = self._folder(light)
        try:
            meta = json.loads((folder / "light.json").read_text())
            mask = np.load(folder / "mask.npy")
            stats = {name: dict(meta[name]) for name in ("saturated", "fit", "residual", "negative", "alike")}
        except (OSError, ValueError, EOFError, KeyError, TypeError):  # none, or one being written or damaged
            return None
        if meta.get("identity") != self.identity or meta.get("light") != light or mask.shape != self._shape():
            return None
        for name, v in stats.items():
            getattr(self, name).update(v)
        lut = np.full(mask.size, -1, np.int64)
        lut[np.flatnonzero(mask)] = np.arange(int(mask.sum()))
        var = folder / "var.npy"
        return folder, (var if var.is_file() else None), mask, lut

    def _shape(self):
        rows, cols = self.window
        return rows.stop - rows.start, cols.stop - cols.start

    def _write(self, light: str, entry, replace: bool = False) -> None:
        """Stores a light's solve: written to a folder of its own, renamed
        into place. One stored with this identity meanwhile (by a concurrent
        writer: another worker or shard) is kept unless ``replace``. Where
        the store cannot be written (a full disk), nothing is stored: the
        light stays in memory."""
        ms, var, mask, _ = entry
        folder = self._folder(light)
        if not replace and self._stored(light) is not None:
            return
        tmp = folder.with_name(f".tmp-{folder.name}-{os.getpid()}-{uuid.uuid4().hex[:12]}")  # unique across hosts
        try:
            tmp.mkdir(parents=True)
            np.save(tmp / "m.npy", ms)
            if var is not None:
                np.save(tmp / "var.npy", var)
            np.save(tmp / "mask.npy", mask)
            keys = [f"{light} {b:g}" for b in self.s.bands]
            meta = {"identity": self.identity, "light": light,
                    **{name: {k: getattr(self, name)[k] for k in keys}
                       for name in ("saturated", "fit", "residual", "negative", "alike")}}
            (tmp / "light.json").write_text(json.dumps(meta))
            if replace or self._stored(light) is None:  # another identity's, or damaged: replaced
                shutil.rmtree(folder, ignore_errors=True)
                os.rename(tmp, folder)
        except OSError:  # not written (or a concurrent writer renamed its own first)
            pass
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def _solve(self, light: str):
        mask = usable(self.c, light, self.center, self.s.bands, self.window)
        flat = np.flatnonzero(mask)
        ms = np.empty((len(flat), 16 * len(self.s.bands)), np.float32)
        var = np.empty_like(ms)
        for k, b in enumerate(self.s.bands):
            r = mueller_solve(self.c, light, b, self.optics, self.intensity.get(b), self.window, mask,
                              self.frames(light))
            ms[:, 16 * k:16 * (k + 1)] = r.m.reshape(-1, 16)[flat]
            var[:, 16 * k:16 * (k + 1)] = np.nan if r.variance is None else r.variance.reshape(-1, 16)[flat]
            key = f"{light} {b:g}"
            self.saturated[key], self.fit[key], self.residual[key] = r.saturated, r.fit, r.residual
            self.negative[key], self.alike[key] = r.negative, r.alike
        keep = np.isfinite(ms).all(-1)
        mask.ravel()[flat[~keep]] = False
        ms, var = ms[keep], var[keep]
        lut = np.full(mask.size, -1, np.int64)
        lut[flat[keep]] = np.arange(keep.sum())
        return ms, None if np.isnan(var).any() else var, mask, lut
