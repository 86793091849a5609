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

import numpy as np

from .. import capture as cap
from .. import geometry as geo
from .. import polarimetry as pm
from ..acquire.photos import interior, pixel_geometry, require_center, setting_stack, settings, sphere_window, usable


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


def optics_offsets(c: cap.Capture, center=None, search_deg: float = 5.0, band=None) -> dict:
    """The four optics' rotational offsets (degrees, in the order of
    ``capture.OPTICS``): what to add to the capture's nominal angles."""
    center = require_center(c, center)
    # Per (light, band), its settings (a bracket's exposures merged) at the
    # usable pixels of the sphere's window that have every setting (none
    # saturated): for (1) their radiances' Gram matrix (settings × settings),
    # for (2) the radiances and Stokes frames of those along the plane of
    # incidence. Only these are kept: a whole capture's radiances are not.
    window = sphere_window(c, center)
    px = c.sphere_radius * c.camera.fx / np.linalg.norm(c.camera.position - center)  # the radius in pixels
    stats, rows, geometry = [], [], {}
    for (lid, b), ims in c.groups().items():
        if band is not None and b != band:
            continue
        sets = settings(c, lid, b, ims)
        optics = [o for o, _ in sets]
        st = setting_stack(c, sets, window)
        if lid not in geometry:  # once per light, for every band
            pos = c.lights[lid]
            _, n, a, v, _ = pixel_geometry(c, pos, center, window)
            pn = geo.normalize(np.cross(pos - center, c.camera.position - center)[:, None])[:, 0]
            geometry = {lid: (n, a, v, np.abs(pn @ n) < 1.0 / px, interior(c, pos, center, window=window))}
        n, a, v, plane, inside = geometry[lid]
        ok = (usable(c, lid, center, [b], window, inside) & st.valid.all(-1)).ravel()
        f = st.f.reshape(-1, len(optics))
        if len(optics) > 16:  # (1) needs a residual to see anything in
            g = f[ok].astype(np.float64)
            stats.append((optics, c.retardance[b], g.T @ g))
        near = ok & plane
        if near.sum() >= 3:
            an, vn = a[:, near], v[:, near]
            c_in, c_out = geo.table_rotations(an, vn, geo.horizontal_frame_x(-an), c.camera.stokes_x(vn))  # Eq. 6
            rows.append((optics, c.retardance[b], f[near].astype(np.float64).T, np.transpose(c_out, (0, 2, 1)),
                         np.transpose(c_in, (0, 2, 1))))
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
            "pixels_in_plane": int(sum(r[2].shape[1] for r in rows))}
