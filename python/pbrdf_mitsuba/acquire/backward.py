"""The backward mapping (paper §5.4): for each table entry, the
photographs' pixels that see it.

For each entry, a few jittered points of its cell (the paper: 10); for
each, a photograph that sees the point's θd and the point of the sphere
whose normal sees the point's (θh, φd) in it (``solve_points``: found from
the half vector and refined for the finite distances of camera and light),
valid where that point's own θd is in the entry's cell; its Mueller matrix
interpolated bilinearly from the pixels (``corners``), turned into the table's frames
(Eq. 6) and divided by cos θi and the light's falloff (``to_table``). Per
entry the median of its valid lookups, NaN where none is valid, zero below
the horizon (``tabulate_nodes``), and its standard error from the pixels'
variances (``median_stderr``).
"""

from __future__ import annotations

import numpy as np

from .. import capture as cap
from .. import geometry as geo
from .photos import Photos, theta_d_ranges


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


#: How closely a solved point's own (φd, θh) must match its target: the
#: change of the normal (radians) in the last iteration.
SOLVE_TOL = 1e-9


def solve_points(phi_d, theta_h, light_pos, cam_pos, center, radius, max_iterations: int = 100, tol: float = SOLVE_TOL):
    """The sphere's points whose normal sees (θh, φd) between the light and
    the camera (the inverse of the Rusinkiewicz coordinates about the normal,
    ``python_tests``' oracle convention): from the half vector h and the
    light's direction a, t = cos φd·u − sin φd·(h × u) with u the part of a
    normal to h, and n = cos θh·h − sin θh·t; repeated with the point's own
    directions (finite distances) until the normal moves by less than
    ``tol``. Returns the points, normals, directions to light and camera,
    the points' θd, and whether each converged: the point's own (φd, θh)
    are the target's within ``tol`` (near the camera and the light the
    iteration need not converge, and such a point is not the entry's)."""
    n_pts = phi_d.size
    a = np.repeat(geo.normalize((light_pos - center)[:, None]), n_pts, 1)
    b = np.repeat(geo.normalize((cam_pos - center)[:, None]), n_pts, 1)
    n = np.zeros((3, n_pts))
    moved = np.full(n_pts, np.inf)
    for _ in range(max_iterations):
        h = geo.normalize(a + b)
        u = geo.normalize(a - geo.dot(a, h) * h)
        t = np.cos(phi_d) * u - np.sin(phi_d) * geo.cross(h, u)
        new = np.cos(theta_h) * h - np.sin(theta_h) * t
        moved = np.linalg.norm(new - n, axis=0)
        n = new
        x = center[:, None] + radius * n
        a = geo.normalize(light_pos[:, None] - x)
        b = geo.normalize(cam_pos[:, None] - x)
        if not (moved >= tol).any():  # every point converged (NaN only where a direction is undefined)
            break
    h = geo.normalize(a + b)
    return x, n, a, b, np.arccos(np.clip(geo.dot(a, h), -1, 1)), moved < tol


def corners(u, v, mask):
    """Bilinear interpolation at pixel coordinates (u, v): the four
    neighbouring pixels' flat indices (n, 4) and weights (n, 4), and
    whether all four are in ``mask``."""
    h, w = mask.shape
    i0, j0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    ok = (i0 >= 0) & (j0 >= 0) & (i0 + 1 < w) & (j0 + 1 < h)
    i0, j0 = np.where(ok, i0, 0), np.where(ok, j0, 0)
    fu, fv = u - i0, v - j0
    idx = np.stack([j0 * w + i0, j0 * w + i0 + 1, (j0 + 1) * w + i0, (j0 + 1) * w + i0 + 1], -1)
    wts = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], -1)
    ok &= mask.ravel()[idx].all(-1)
    return idx, wts, ok


#: var(median) / var(mean) of n independent normal samples (n = 1, 2, …;
#: Monte Carlo, 4·10⁵ draws), 1.5 beyond: for even n the median averages
#: the two middle values, hence the zigzag.
MEDIAN_EFFICIENCY = (1.0, 1.0, 1.34, 1.20, 1.43, 1.29, 1.47, 1.35, 1.49, 1.38, 1.52, 1.40, 1.52, 1.43, 1.53, 1.44)


def median_stderr(var, keys, coefs, valid, block: int = 4096):
    """Per entry, the standard error (E, C) of the median of its valid
    lookups (E, J), each of variance ``var`` (E, J, C) and interpolated from
    the pixels ``keys`` (E, J, 4; unique per photograph) with bilinear
    weights ``coefs``: lookups that share pixels share their noise, so the
    variance of their mean is Σ ρ σ σ′ / n², ρ the two lookups' pixel
    weights' overlap (exact where neighbouring pixels' variances are
    equal); the median's is that times ``MEDIAN_EFFICIENCY`` for
    independent lookups, falling to 1 as they become one (J_eff, the
    number of independent lookups they are worth, from 1 to n). NaN
    where an entry has no valid lookup."""
    E, J, C = var.shape
    out = np.full((E, C), np.nan, np.float32)
    n = valid.sum(1)
    eff = np.array((1.0,) + MEDIAN_EFFICIENCY + (1.5,) * max(J - len(MEDIAN_EFFICIENCY), 0))[n]
    some = np.flatnonzero(n > 0)  # the measured entries only (most of a column is not)
    for a in range(0, len(some), block):
        sl = some[a:a + block]
        ok, k, c = valid[sl], keys[sl], coefs[sl].astype(np.float64)
        same = k[:, :, None, :, None] == k[:, None, :, None, :]  # (e, j, j', a, b)
        o = (same * (c[:, :, None, :, None] * c[:, None, :, None, :])).sum((-1, -2))
        q = np.sqrt(np.einsum("eja,eja->ej", c, c))
        rho = o / np.maximum(q[:, :, None] * q[:, None, :], 1e-300) * (ok[:, :, None] & ok[:, None, :])
        sig = np.sqrt(np.where(ok[..., None], var[sl].astype(np.float64), 0.0))
        nn = np.maximum(n[sl], 1).astype(np.float64)
        v_mean = np.einsum("ejk,ejc,ekc->ec", rho, sig, sig) / (nn ** 2)[:, None]
        j_eff = nn ** 2 / np.maximum(rho.sum((1, 2)), 1e-300)
        f = np.where(nn > 1, 1 + (eff[sl] - 1) * (j_eff - 1) / np.maximum(nn - 1, 1), 1.0)
        out[sl] = np.sqrt(f[:, None] * v_mean)
    return out


def spread_stderr(vals, valid):
    """Per entry, the standard error (E, C) of the median of its valid
    lookups (E, J, C) from their spread alone (as if independent; NaN with
    fewer than two): where the photographs' noise is not known."""
    n = valid.sum(1)
    eff = np.array((1.0,) + MEDIAN_EFFICIENCY + (1.5,) * max(vals.shape[1] - len(MEDIAN_EFFICIENCY), 0))[n]
    out = np.full(vals.shape[::2], np.nan, np.float32)
    two = n > 1
    if two.any():
        s2 = np.nanvar(vals[two].astype(np.float64), axis=1, ddof=1)
        out[two] = np.sqrt(eff[two, None] * s2 / n[two, None])
    return out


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


def cell_index(g, x):
    """The index of the node whose cell (midpoints to its neighbours) holds each x."""
    g = np.asarray(g)
    return np.clip(np.searchsorted(0.5 * (g[1:] + g[:-1]), x), 0, len(g) - 1)


def usable_pixel_angles(c: cap.Capture, photos: Photos, light: str, mask) -> np.ndarray:
    """(φd, θd, θh) (3, n, float32) at the centres of ``light``'s usable
    pixels: the pixel and its eight neighbours in ``mask`` (its usable
    pixels, ``Photos.get``'s), so that a lookup anywhere within the pixel
    is valid (its 2 × 2 pixels lit)."""
    rows, cols = photos.window
    ok = np.zeros_like(mask)
    ok[1:-1, 1:-1] = mask[1:-1, 1:-1]
    for dj in (-1, 0, 1):
        for di in (-1, 0, 1):
            ok[1:-1, 1:-1] &= mask[1 + dj:mask.shape[0] - 1 + dj, 1 + di:mask.shape[1] - 1 + di]
    j, i = np.nonzero(ok)
    if not j.size:
        return np.zeros((3, 0), np.float32)
    x, _ = geo.sphere_hit(c.camera.position, c.camera.rays(i + cols.start, j + rows.start), photos.center,
                          c.sphere_radius)
    n = (x - photos.center[:, None]) / c.sphere_radius
    a = geo.normalize(np.asarray(c.lights[light])[:, None] - x)
    b = geo.normalize(c.camera.position[:, None] - x)
    return np.stack(geo.rusinkiewicz_angles(n, a, b)).astype(np.float32)


def seen_entries(angles, grids, cell) -> np.ndarray:
    """The (φd, θh) entries (bool, Nφ × Nθh) of a θd node that usable pixels
    (``usable_pixel_angles``) see with their own θd in the node's ``cell``:
    what a photograph could measure, found forward (pixel → entry),
    independently of the backward lookups."""
    phi_d, theta_d, theta_h = angles
    inside = (theta_d >= cell[0]) & (theta_d <= cell[1])
    seen = np.zeros((len(grids[0]), len(grids[2])), bool)
    seen[cell_index(grids[0], phi_d[inside]), cell_index(grids[2], theta_h[inside])] = True
    if len(grids[0]) > 2 and np.isclose(grids[0][-1] - grids[0][0], 2 * np.pi):  # φd's two ends are one angle
        seen[0] |= seen[-1]
        seen[-1] = seen[0]
    return seen


def tabulate_nodes(c: cap.Capture, s, theta_d_nodes, photos: Photos | None = None):
    """With ``s`` the acquisition's ``job.Settings``: the raw table's slab
    (Nφ, len(theta_d_nodes), Nθh, bands, 4, 4), its entries' standard
    errors (same shape: from the pixels' variances, ``median_stderr``, or
    where these are unknown from the lookups' spread, ``spread_stderr``),
    the valid lookups per entry (Nφ, len, Nθh), the entries the
    photographs' usable pixels see (same shape, ``seen_entries``), and
    ``stats``: the lookups whose solve did not converge (``rejected``) and,
    per light and band used, the pixels that lack a setting because every
    exposure of it saturated (``saturated``) and the least squares'
    residuals (``fit``, ``residual``, ``negative``, ``alike``:
    ``photos.Solved``'s). ``photos``: the Mueller images of ``c`` already
    solved for ``s`` (``job.run_chunk`` keeps them across the chunks a
    worker runs)."""
    phi_g, td_g, th_g = (np.asarray(g) for g in s.grids)
    center = np.asarray(s.center) if s.center else c.sphere_center
    photos = photos or Photos(c, s, center)
    rows, cols = photos.window
    ranges = theta_d_ranges(c, center)
    # The candidates of a θd cell are the photographs whose lit, visible part
    # reaches into it (θd varies over the sphere); each lookup goes to the
    # candidate whose point has its own θd nearest the node, and counts where
    # that θd is in the cell, its solve converged and the 2 × 2 pixels around
    # its image see the sphere lit. An entry no candidate sees is a hole.
    mid = 0.5 * (td_g[1:] + td_g[:-1])
    cell_lo, cell_hi = np.r_[td_g[0], mid] - 1e-9, np.r_[mid, td_g[-1]] + 1e-9
    nb, J = len(s.bands), s.jitter
    shape = (len(phi_g), len(theta_d_nodes), len(th_g))
    out = np.full(shape + (nb, 4, 4), np.nan, np.float32)
    out_se = np.full(shape + (nb, 4, 4), np.nan, np.float32)
    count = np.zeros(shape, np.uint16)
    seen = np.zeros(shape, bool)
    angles = {}  # per light, its usable pixels' angles (the same for every θd node of the chunk)
    rejected = 0
    ok_nodes = geo.above_horizon((phi_g, td_g[list(theta_d_nodes)], th_g))  # this chunk's θd columns only
    for col, jd in enumerate(theta_d_nodes):
        rng = np.random.default_rng([s.seed, jd])
        P, H = np.meshgrid(np.arange(len(phi_g)), np.arange(len(th_g)), indexing="ij")
        pts_phi = jittered(phi_g, P.ravel(), rng, J)
        pts_th = jittered(th_g, H.ravel(), rng, J)
        vals = np.full((P.size, J, nb * 16), np.nan, np.float32)
        var = np.full((P.size, J, nb * 16), np.nan, np.float32)  # each lookup's variance
        keys = np.full((P.size, J, 4), -1, np.int64)  # its pixels (unique per photograph) and their weights
        coefs = np.zeros((P.size, J, 4), np.float32)
        best = np.full(pts_phi.shape, np.inf)  # |θd of the point − the node| of the lookup kept
        unsolved = np.zeros(pts_phi.shape, bool)
        candidates = [k for k, (lo, hi) in ranges.items() if lo <= cell_hi[jd] and hi >= cell_lo[jd]]
        for light in candidates:
            img, img_var, mask, lut = photos.get(light)
            L = c.lights[light]
            x, n, a, b, td_pt, converged = solve_points(pts_phi.ravel(), pts_th.ravel(), L, c.camera.position, center,
                                                        c.sphere_radius)
            u, v, _ = c.camera.project(x)
            idx, wts, good = corners(u - cols.start, v - rows.start, mask)
            good &= (geo.dot(n, a) > 1e-3) & (geo.dot(n, b) > 1e-3) & (td_pt >= cell_lo[jd]) & (td_pt <= cell_hi[jd])
            unsolved |= (good & ~converged).reshape(pts_phi.shape)
            good &= converged
            dist = np.abs(td_pt - td_g[jd])
            better = good & (dist < best.ravel())
            if better.any():
                g = np.nonzero(better)[0]
                ig, wg = idx[g], wts[g]
                rg = lut[ig]  # the corners' rows in the packed matrices (all usable: ``corners``)
                m = sum(wg[:, k, None] * img[rg[:, k]] for k in range(4))
                mt = to_table(m.reshape(len(g), nb, 4, 4).astype(np.float64), x[:, g], a[:, g], b[:, g], n[:, g],
                              L, c.camera)
                vals.reshape(-1, nb * 16)[g] = mt.reshape(len(g), nb * 16)
                best.ravel()[g] = dist[g]
                if img_var is not None:  # the variances are in the table's frames; to_table's scale w squared
                    w2 = (((L[:, None] - x[:, g]) ** 2).sum(0) / geo.dot(n[:, g], a[:, g])) ** 2
                    var.reshape(-1, nb * 16)[g] = w2[:, None] * sum(wg[:, k, None] ** 2 * img_var[rg[:, k]]
                                                                    for k in range(4))
                else:
                    var.reshape(-1, nb * 16)[g] = np.nan
                keys.reshape(-1, 4)[g] = ig + photos.key(light)
                coefs.reshape(-1, 4)[g] = wg
            if light not in angles:
                angles[light] = usable_pixel_angles(c, photos, light, mask)
            seen[:, col] |= seen_entries(angles[light], s.grids, (cell_lo[jd], cell_hi[jd]))
        valid = np.isfinite(vals[..., 0])
        rejected += int((unsolved & ~valid).sum())
        cnt = valid.sum(1)
        med = np.full((P.size, nb * 16), np.nan, np.float32)
        some = cnt > 0
        if some.any():
            med[some] = np.nanmedian(vals[some], axis=1)
        se = median_stderr(var, keys, coefs, valid)
        spread = ~np.isfinite(se).all(-1) & some
        if spread.any():  # an entry a photograph of unknown noise measures: its lookups' spread
            se[spread] = spread_stderr(vals[spread], valid[spread])
        med = med.reshape(len(phi_g), len(th_g), nb, 4, 4)
        se = se.reshape(len(phi_g), len(th_g), nb, 4, 4)
        cnt = cnt.reshape(len(phi_g), len(th_g))
        below = ~ok_nodes[:, col, :]
        med[below], cnt[below], se[below] = 0.0, 0, np.nan
        seen[:, col] &= ~below
        out[:, col], out_se[:, col], count[:, col] = med, se, cnt
    return out, out_se, count, seen, {"rejected": rejected, "saturated": photos.saturated, "fit": photos.fit,
                                      "residual": photos.residual, "negative": photos.negative,
                                      "alike": photos.alike}
