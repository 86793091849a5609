"""The backward mapping (paper §5.4): for each table entry, the
photographs' pixels that see it.

For each entry, a few jittered points of its cell (the paper: 10); for
each, a photograph that sees the point's θd and the point of the sphere
whose normal sees the point's (θh, φd) in it (``solve_points``: found from
the half vector and refined for the finite distances of camera and light),
valid where that point's own θd is in the entry's cell; its Mueller matrix
interpolated from the pixels (``bilinear``), turned into the table's frames
(Eq. 6) and divided by cos θi and the light's falloff (``to_table``). Per
entry the median of its valid lookups, NaN where none is valid, zero below
the horizon (``tabulate_nodes``).
"""

from __future__ import annotations

import numpy as np

from .. import capture as cap
from .. import geometry as geo
from .photos import Photos, photo_theta_d


def kaist_grids(shape=(361, 91, 91)):
    """The KAIST grid of ``shape`` nodes (φd, θd, θh), float64."""
    from ..tensor_file import kaist_grids as k

    return tuple(tuple(float(x) for x in g.astype(np.float64)) for g in k(*shape))


def jittered(g, nodes, rng, count: int):
    """``count`` points (len(nodes), count) uniformly in each node's cell
    (midpoints to its neighbours, clipped to the grid); the nodes themselves
    where ``count`` is 1."""
    g = np.asarray(g)
    if count == 1:
        return g[nodes][:, None]
    mid = 0.5 * (g[1:] + g[:-1])
    lo, hi = np.r_[g[0], mid][nodes], np.r_[mid, g[-1]][nodes]
    return rng.uniform(lo[:, None], hi[:, None], (len(nodes), count))


def solve_points(phi_d, theta_h, light_pos, cam_pos, center, radius, iterations: int = 8):
    """The sphere's points whose normal sees (θh, φd) between the light and
    the camera (the inverse of the Rusinkiewicz coordinates about the normal,
    ``python_tests``' oracle convention): from the half vector h and the
    light's direction a, t = cos φd·u − sin φd·(h × u) with u the part of a
    normal to h, and n = cos θh·h − sin θh·t; repeated with the point's own
    directions (finite distances). Returns the points, normals, directions
    to light and camera, and the points' θd."""
    n_pts = phi_d.size
    a = np.repeat(geo.normalize((light_pos - center)[:, None]), n_pts, 1)
    b = np.repeat(geo.normalize((cam_pos - center)[:, None]), n_pts, 1)
    for _ in range(iterations):
        h = geo.normalize(a + b)
        u = geo.normalize(a - geo.dot(a, h) * h)
        t = np.cos(phi_d) * u - np.sin(phi_d) * geo.cross(h, u)
        n = np.cos(theta_h) * h - np.sin(theta_h) * t
        x = center[:, None] + radius * n
        a = geo.normalize(light_pos[:, None] - x)
        b = geo.normalize(cam_pos[:, None] - x)
    h = geo.normalize(a + b)
    return x, n, a, b, np.arccos(np.clip(geo.dot(a, h), -1, 1))


def bilinear(img, u, v, mask):
    """``img`` (H, W, C) at pixel coordinates (u, v) and whether all four
    neighbouring pixels are in ``mask``."""
    h, w = mask.shape
    i0, j0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    ok = (i0 >= 0) & (j0 >= 0) & (i0 + 1 < w) & (j0 + 1 < h)
    i0, j0 = np.where(ok, i0, 0), np.where(ok, j0, 0)
    fu, fv = (u - i0)[:, None], (v - j0)[:, None]
    ok &= mask[j0, i0] & mask[j0, i0 + 1] & mask[j0 + 1, i0] & mask[j0 + 1, i0 + 1]
    out = ((1 - fu) * (1 - fv) * img[j0, i0] + fu * (1 - fv) * img[j0, i0 + 1]
           + (1 - fu) * fv * img[j0 + 1, i0] + fu * fv * img[j0 + 1, i0 + 1])
    return out, ok


def to_table(m_cam, x, a, b, n, light_pos, camera: cap.Camera):
    """Eq. 6: per point, the table's matrix (n, ..., 4, 4) from the measured
    one (light optics' frame → camera optics' frame, per unit intensity):
    C_outᵀ·M·C_inᵀ, divided by cos θi and the falloff 1/d²."""
    c_in, c_out = geo.table_rotations(a, b, geo.horizontal_frame_x(-a), camera.stokes_x(b))
    d2 = ((light_pos[:, None] - x) ** 2).sum(0)
    w = d2 / geo.dot(n, a)
    ci, co = np.transpose(c_in, (0, 2, 1)), np.transpose(c_out, (0, 2, 1))
    extra = m_cam.ndim - 3  # band axes between the point and the matrix
    sh = lambda r: r.reshape((r.shape[0],) + (1,) * extra + (4, 4))
    return sh(co) @ m_cam @ sh(ci) * w.reshape((-1,) + (1,) * (extra + 2))


def tabulate_nodes(c: cap.Capture, s, theta_d_nodes):
    """With ``s`` the acquisition's ``job.Settings``: the raw table's slab (Nφ, len(theta_d_nodes), Nθh, bands, 4, 4) and
    the valid lookups per entry (Nφ, len, Nθh)."""
    phi_g, td_g, th_g = (np.asarray(g) for g in s.grids)
    center = np.asarray(s.center) if s.center else c.sphere_center
    photos = Photos(c, s, center)
    rows, cols = photos.window
    ptd = photo_theta_d(c, center)
    ids = sorted(ptd, key=ptd.get)
    ptd_sorted = np.array([ptd[k] for k in ids])
    # The photographs whose θd (at the sphere's centre) lies in an entry's θd
    # cell measure it, the entry's lookups spread evenly over them; with one
    # lookup (the node itself), the nearest of them. A lookup counts where
    # the point it finds lies in the cell (θd varies over a sphere): an
    # entry no photograph's θd falls into stays a hole.
    mid = 0.5 * (td_g[1:] + td_g[:-1])
    cell_lo, cell_hi = np.r_[td_g[0], mid] - 1e-9, np.r_[mid, td_g[-1]] + 1e-9
    nb, J = len(s.bands), s.jitter
    out = np.full((len(phi_g), len(theta_d_nodes), len(th_g), nb, 4, 4), np.nan, np.float32)
    count = np.zeros((len(phi_g), len(theta_d_nodes), len(th_g)), np.uint16)
    ok_nodes = geo.above_horizon((phi_g, td_g[list(theta_d_nodes)], th_g))  # this chunk's θd columns only
    for col, jd in enumerate(theta_d_nodes):
        rng = np.random.default_rng([s.seed, jd])
        P, H = np.meshgrid(np.arange(len(phi_g)), np.arange(len(th_g)), indexing="ij")
        pts_phi = jittered(phi_g, P.ravel(), rng, J)
        pts_th = jittered(th_g, H.ravel(), rng, J)
        vals = np.full((P.size, J, nb * 16), np.nan, np.float32)
        inside = np.nonzero((ptd_sorted >= cell_lo[jd]) & (ptd_sorted <= cell_hi[jd]))[0]
        if inside.size == 0:  # a photograph just outside the cell may still see into it (θd varies over a sphere)
            inside = np.nonzero((ptd_sorted >= cell_lo[jd] - 0.01) & (ptd_sorted <= cell_hi[jd] + 0.01))[0]
        if inside.size == 0:
            pick = None
        elif J == 1:
            pick = np.full(pts_phi.shape, inside[np.argmin(np.abs(ptd_sorted[inside] - td_g[jd]))])
        else:  # each entry's lookups over the photographs in turn, from a random start
            start = rng.integers(0, inside.size, (P.size, 1))
            pick = inside[(start + np.arange(J)) % inside.size]
        for k in np.unique(pick) if pick is not None else ():
            sel = np.nonzero(pick == k)
            light = ids[k]
            img, mask = photos.get(light)
            L = c.lights[light]
            x, n, a, b, td_pt = solve_points(pts_phi[sel], pts_th[sel], L, c.camera.position, center, c.sphere_radius)
            u, v, _ = c.camera.project(x)
            m, good = bilinear(img, u - cols.start, v - rows.start, mask)
            good &= (geo.dot(n, a) > 1e-3) & (geo.dot(n, b) > 1e-3) & (td_pt >= cell_lo[jd]) & (td_pt <= cell_hi[jd])
            if not good.any():
                continue
            g = np.nonzero(good)[0]
            mt = to_table(m[g].reshape(len(g), nb, 4, 4).astype(np.float64), x[:, g], a[:, g], b[:, g], n[:, g], L,
                          c.camera)
            vals[sel[0][g], sel[1][g]] = mt.reshape(len(g), nb * 16)
        valid = np.isfinite(vals[..., 0])
        cnt = valid.sum(1)
        med = np.full((P.size, nb * 16), np.nan, np.float32)
        some = cnt > 0
        if some.any():
            med[some] = np.nanmedian(vals[some], axis=1)
        med = med.reshape(len(phi_g), len(th_g), nb, 4, 4)
        cnt = cnt.reshape(len(phi_g), len(th_g))
        below = ~ok_nodes[:, col, :]
        med[below], cnt[below] = 0.0, 0
        out[:, col], count[:, col] = med, cnt
    return out, count
