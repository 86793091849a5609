"""Polarimetric calibration from a capture (paper §6): ``optics_offsets``,
the rotational offsets of the four optics (light polarizer, light QWP,
camera QWP, camera polarizer) from a capture of a polarizing sphere, in two
steps. (1) A QWP's offset relative to its arm's
  polarizer changes the settings' intensities in a way no Mueller matrix
  reproduces: with K > 16 settings the least-squares residual is smallest
  at the true relative offsets (minimized over the per-pixel intensity
  stacks through their K × K scatter matrices, so each trial is one
  projection). (2) Rotating a whole arm only rotates its Stokes frame,
  which no residual sees; but where the surface normal lies in the plane of
  the light, the camera and the sphere's centre, an isotropic material's
  matrix in the table's frames has no terms coupling (s0, s1) with (s2, s3)
  (mirror symmetry about the plane of incidence): the arms' rotations are
  those that make these terms vanish on the pixels along that plane.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import capture as cap
from .. import geometry as geo
from .. import polarimetry as pm
from ..acquire.photos import interior, pixel_geometry, require_center, setting_planes, settings, sphere_window, usable


def _search(f, lo: float, hi: float, steps=(1.0, 0.25, 0.05), dims: int = 2):
    """Minimizes f over a box [lo, hi]^dims by a grid, then a finer grid around the best point."""
    best = np.zeros(dims)
    span = hi - lo
    for k, step in enumerate(steps):
        half = span / 2 if k == 0 else steps[k - 1] * 1.5
        axes = [np.arange(c - half, c + half + step / 2, step) for c in (best if k else np.full(dims, (lo + hi) / 2))]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dims)
        vals = np.array([f(p) for p in grid])
        best = grid[np.argmin(vals)]
    return best, float(vals.min())


def _sensitive(c, f, best, search_deg: float, what: str) -> None:
    """Refuses a minimum on the search box's edge, or one that 1° either way
    barely changes (a sample that polarizes too little to see the optics
    by, such as a diffuse reference): an offset no datum determines."""
    if np.abs(best).max() >= search_deg - 0.05:
        raise cap.CaptureError(f"{c.path}: calibrating {what}: the best offset ({best[0]:+.2f}°, {best[1]:+.2f}°) lies on "
                               f"the edge of the ±{search_deg:g}° searched (raise --search, or check the optics angles)")
    base = f(np.asarray(best))
    rise = min(f(np.asarray(best) + d) for d in ((1, 0), (-1, 0), (0, 1), (0, -1))) - base
    if not rise > 0.1 * base:  # a diffuse reference rises by a few percent, a metal by tens (bench/results.md)
        raise cap.CaptureError(f"{c.path}: calibrating {what}: 1° changes the fit by {rise / max(base, 1e-300):.1%} of "
                               "its misfit only: the sample polarizes too little to calibrate the optics with (use a "
                               "strongly polarizing one, e.g. a metal sphere)")


@dataclasses.dataclass(frozen=True)
class LightData:
    """What the offsets are fitted to from one light position's photographs
    (``light_data``): a job of the engine (``jobs.map_calls``)."""

    c: cap.Capture
    light: str
    center: tuple
    band: float | None = None  # the band to use; None: every band

    @property
    def key(self) -> str:
        return f"light {self.light}"


def light_data(job: LightData) -> tuple:
    """Per band of the light, its settings (a bracket's exposures merged) at
    the usable pixels of the sphere's window that have every setting (none
    saturated): for (1) their radiances' Gram matrix (settings × settings),
    for (2) the radiances and Stokes frames of those along the plane of
    incidence. Only these are kept: a whole capture's radiances are not.
    Returns the two lists and this process's peak memory."""
    from ..jobs import peak_memory

    c, lid, center = job.c, job.light, np.asarray(job.center)
    window = sphere_window(c, center)
    px = c.sphere_radius * c.camera.fx / np.linalg.norm(c.camera.position - center)  # the radius in pixels
    pos = c.lights[lid]
    _, n, a, v, _ = pixel_geometry(c, pos, center, window)  # once per light, for every band
    pn = geo.normalize(np.cross(pos - center, c.camera.position - center)[:, None])[:, 0]
    plane, inside = np.abs(pn @ n) < 1.0 / px, interior(c, pos, center, window=window)
    stats, rows, groups = [], [], c.groups()
    for b in c.bands:
        if (lid, b) not in groups or (job.band is not None and b != job.band):
            continue
        sets = settings(c, lid, b, groups[(lid, b)])
        optics = [o for o, _ in sets]
        f, every = np.empty((len(sets),) + n.shape[1:], np.float32), True  # setting-major: each photograph one plane
        for k, (fk, has) in enumerate(setting_planes(c, sets, window)):
            f[k], every = fk.ravel(), every & has
        ok = (usable(c, lid, center, [b], window, inside) & every).ravel()
        if len(optics) > 16:  # (1) needs a residual to see anything in
            stats.append((optics, c.retardance[b], _gram(f, ok)))
        near = ok & plane
        if near.sum() >= 3:
            an, vn = a[:, near], v[:, near]
            c_in, c_out = geo.table_rotations(an, vn, geo.horizontal_frame_x(-an), c.camera.stokes_x(vn))  # Eq. 6
            rows.append((optics, c.retardance[b], f[:, near].astype(np.float64), np.transpose(c_out, (0, 2, 1)),
                         np.transpose(c_in, (0, 2, 1))))
    return stats, rows, peak_memory()


def _gram(f, ok, block: int = 1 << 18) -> np.ndarray:
    """Σ fᵢ fᵢᵀ over the pixels ``ok`` of the settings' planes ``f`` (K ×
    pixels), in float64 by blocks of pixels: never the K planes in float64."""
    g = np.zeros((len(f), len(f)))
    for i in range(0, f.shape[1], block):
        x = f[:, i:i + block][:, ok[i:i + block]].astype(np.float64)
        g += x @ x.T
    return g


def optics_offsets(c: cap.Capture, center=None, search_deg: float = 5.0, band=None, workers: int = 0,
                   scheduler: str | None = None, scratch=None) -> dict:
    """The four optics' rotational offsets (degrees, in the order of
    ``capture.OPTICS``): what to add to the capture's nominal angles. Each
    light's photographs are a job of the engine (``light_data``): in this
    process, in ``workers`` processes or on the Dask ``scheduler``
    (``scratch``: where their results go); the result's
    ``peak_memory_bytes`` is the largest of theirs."""
    from .. import jobs

    center = tuple(float(x) for x in require_center(c, center))
    groups = c.groups()
    todo = [LightData(c, lid, center, band) for lid in c.lights
            if any((lid, b) in groups and (band is None or b == band) for b in c.bands)]
    results = jobs.map_calls(light_data, todo, workers, scheduler, scratch)
    # The light positions and bands photographed through the same settings share their design: their Gram
    # matrices are summed (the residual is linear in them) and their pixels along the plane are pooled, so that
    # each trial of the searches costs a design per distinct set of settings, not per light and band.
    stats, rows = {}, {}
    for r in results:
        for optics, ret, g in r[0]:
            key = (tuple(map(tuple, optics)), tuple(ret))
            stats[key] = (optics, ret, stats[key][2] + g if key in stats else g)
        for optics, ret, f, co, ci in r[1]:
            key = (tuple(map(tuple, optics)), tuple(ret))
            rows.setdefault(key, []).append((optics, ret, f, co, ci))
    stats = list(stats.values())
    rows = [(g[0][0], g[0][1], np.concatenate([x[2] for x in g], 1), np.concatenate([x[3] for x in g]),
             np.concatenate([x[4] for x in g])) for g in rows.values()]
    peak = max((r[2] for r in results), default=0)
    # (1) The QWPs relative to their polarizers, from the least-squares residual.
    if not stats:
        raise cap.CaptureError(f"{c.path}: the optics offsets need more than 16 settings per light and band")
    total = sum(np.trace(s) for _, _, s in stats)

    def residual(e):
        r = 0.0
        for optics, ret, s in stats:
            d = np.array([pm.optics_row(o, ret, (0.0, e[0], e[1], 0.0)) for o in optics])
            q, _ = np.linalg.qr(d)
            r += np.trace(s) - np.trace(q.T @ s @ q)
        return r / total

    (el, ec), res = _search(residual, -search_deg, search_deg)
    _sensitive(c, residual, (el, ec), search_deg, "the QWPs against their polarizers")
    # (2) Each arm's rotation, from the mirror symmetry about the plane of incidence.
    if not rows:
        raise cap.CaptureError(f"{c.path}: no pixels along the plane of incidence to calibrate the polarizers with")

    def coupling(p):
        num = den = 0.0
        for optics, ret, f, co, ci in rows:
            d = np.array([pm.optics_row(o, ret, (p[0], el + p[0], ec + p[1], p[1])) for o in optics])
            t = co @ (np.linalg.pinv(d) @ f).T.reshape(-1, 4, 4) @ ci
            num += (t[:, :2, 2:] ** 2).sum() + (t[:, 2:, :2] ** 2).sum()
            den += (t ** 2).sum()
        return num / den

    (pl, pc), coup = _search(coupling, -search_deg, search_deg)
    _sensitive(c, coupling, (pl, pc), search_deg, "the arms' rotations")
    offsets = [float(pl), float(el + pl), float(ec + pc), float(pc)]
    return {"offsets_deg": offsets, "residual": res, "coupling": coup,
            "pixels_in_plane": int(sum(r[2].shape[1] for r in rows)), "peak_memory_bytes": peak}
