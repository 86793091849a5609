"""An independent float64 numpy implementation of the lookup
(docs/ARCHITECTURE.md), written from the conventions, not from the Rust
core nor from the package's geometry: the ground truth that the tests hold
both plugins (and the built-in) to where they disagree, the reference for
grid-less files, and the benchmarks' accuracy yardstick (bench/ puts this
folder on its path). Also the random queries they share. It lives with the
tests, out of the package, so that no product code can come to depend on
it."""

from __future__ import annotations

import numpy as np

from pbrdf_mitsuba import tensor_file


def normalize(v):
    return v / np.linalg.norm(v, axis=0)


def cross(a, b):
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def dot(a, b):
    return (a * b).sum(0)


def rotate_z(v, angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def stokes_basis(w):
    """Mitsuba's implicit Stokes basis: Duff et al.'s first tangent."""
    sign = np.where(w[2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + w[2])
    b = w[0] * w[1] * a
    return np.stack([1 + sign * w[0] ** 2 * a, sign * b, -sign * w[0]])


def rotator(fwd, cur, tgt):
    """Mueller rotation taking Stokes basis `cur` to `tgt` about `fwd`: (n, 4, 4)."""
    theta = np.arctan2(dot(fwd, cross(cur, tgt)), dot(cur, tgt))
    c, s = np.cos(2 * theta), np.sin(2 * theta)
    r = np.zeros(theta.shape + (4, 4))
    r[:, 0, 0] = r[:, 3, 3] = 1
    r[:, 1, 1] = r[:, 2, 2] = c
    r[:, 1, 2], r[:, 2, 1] = s, -s
    return r


class Table:
    def __init__(self, path, implicit_grids: bool = False):
        f = tensor_file.read(path)
        self.m = f["M"].astype(np.float64)
        if implicit_grids or f["phi_d"].size == 0:
            self.grids = [g.astype(np.float64) for g in tensor_file.kaist_grids(*self.m.shape[:3])]
        else:
            self.grids = [f[k].astype(np.float64).ravel() for k in ("phi_d", "theta_d", "theta_h")]
        self.grids.append(f["wvls"].astype(np.float64))

    def locate(self, coords):
        """Per axis of ``coords`` (φd, θd, θh[, λ]): the cell's lower node and
        the clamped weight of its upper one."""
        idx, wts = [], []
        for g, x in zip(self.grids, coords):
            i = np.clip(np.searchsorted(g, x, side="left") - 1, 0, len(g) - 2)
            idx.append(i)
            wts.append(np.clip((x - g[i]) / (g[i + 1] - g[i]), 0, 1))
        return idx, wts

    def interpolate(self, coords):
        """Multilinear interpolation with clamping; coords: 4 arrays (φd, θd, θh, λ)."""
        idx, wts = self.locate(coords)
        out = 0
        for corner in range(16):
            bits = [(corner >> k) & 1 for k in range(4)]
            w = np.prod([t if b else 1 - t for t, b in zip(wts, bits)], axis=0)
            v = self.m[tuple(i + b for i, b in zip(idx, bits))]
            out = out + w[:, None, None] * v
        nan = np.isnan(out[:, 0, 0])
        out = np.nan_to_num(out)
        out[nan] = 0
        out[:, 0, 0] = np.maximum(out[:, 0, 0], 0)
        return out

    @staticmethod
    def coords(a, b):
        """Rusinkiewicz (φd, θd, θh) of light arriving along −a, leaving along b,
        both rotated so that b has azimuth 0, and the halfway vector."""
        h = normalize(a + b)
        n = np.array([0.0, 0.0, 1.0])[:, None]
        bb = normalize(cross(n, h))
        t = normalize(cross(bb, h))
        theta_d = np.arccos(np.clip(dot(h, a), -1, 1))
        theta_h = np.arccos(np.clip(h[2], -1, 1))
        ip = normalize(a - dot(a, h) * h)
        phi_d = np.arctan2(dot(bb, ip), dot(t, ip))
        return phi_d, theta_d, theta_h

    def cell(self, wi, wo):
        """The (φd, θd, θh) cell of each radiance-mode query (`locate`)."""
        phi = np.mod(np.arctan2(wi[1], wi[0]), 2 * np.pi)
        return self.locate(self.coords(rotate_z(wo, -phi), rotate_z(wi, -phi)))

    def cell_nodes(self, wi, wo):
        """The table's nodes (all bands) at the 8 corners of the cell of each
        radiance-mode query: (n, 8·bands, 4, 4)."""
        idx, _ = self.cell(wi, wo)
        nodes = [self.m[idx[0] + (c >> 2 & 1), idx[1] + (c >> 1 & 1), idx[2] + (c & 1)] for c in range(8)]
        return np.concatenate(nodes, axis=1)

    def eval(self, wi, wo, wavelengths, importance=False):
        """BSDF·cosθo as (n, 4 wavelengths, 4, 4) for unit wi, wo of shape (3, n)."""
        wo_hat, wi_hat = (wi, wo) if importance else (wo, wi)
        phi = np.mod(np.arctan2(wi_hat[1], wi_hat[0]), 2 * np.pi)
        a, b = rotate_z(wo_hat, -phi), rotate_z(wi_hat, -phi)
        phi_d, theta_d, theta_h = self.coords(a, b)
        # Table frames (paper §4): vertical axis in the plane of a and b.
        z1 = -a
        x1 = cross(normalize(cross(normalize(cross(a - b, z1)), z1)), z1)
        z2 = b
        x2 = cross(normalize(cross(normalize(cross(b - a, z2)), z2)), z2)
        x1, x2 = rotate_z(x1, phi), rotate_z(x2, phi)
        r_in = rotator(-wo_hat, x1, stokes_basis(-wo_hat))
        r_out = rotator(wi_hat, x2, stokes_basis(wi_hat))
        out = []
        for k in range(wavelengths.shape[0]):
            m = self.interpolate([phi_d, theta_d, theta_h, wavelengths[k]])
            m = r_out @ m @ np.transpose(r_in, (0, 2, 1))
            out.append(m * wo[2][:, None, None])
        valid = (wi[2] > 0) & (wo[2] > 0)
        return np.stack(out, axis=1) * valid[:, None, None, None]


def proxy_pdf(wi, wo, alpha, normalize_inputs=True):
    """The sampling proxy's density in float64."""
    if normalize_inputs:
        wi, wo = normalize(wi), normalize(wo)
    h = normalize(wi + wo)
    a2 = alpha * alpha
    k = (h[0] ** 2 + h[1] ** 2) / a2 + h[2] ** 2
    d = 1 / (np.pi * a2 * k * k)
    g1 = 2 / (1 + np.sqrt(1 + a2 * (wi[0] ** 2 + wi[1] ** 2) / wi[2] ** 2))
    ggx = d * g1 * np.abs(dot(wi, h)) / wi[2] / (4 * dot(wo, h))
    return np.where((wi[2] > 0) & (wo[2] > 0), 0.1 * wo[2] / np.pi + 0.9 * ggx, 0.0)


def conditioning(table, wi, wo):
    """Per transport mode and query: the largest |node| of its cell (all
    bands and entries), and whether the query is well-conditioned: finite,
    no subnormal component, both directions more than 1e-5 above the horizon
    and more than 1e-3 rad from the sets where the lookup is discontinuous
    (h = n, where φd is undefined; a = b, where d is; φd = ±π, the periodic
    axis's seam), and θd < 84°, where h becomes ill-conditioned. Off that set float32 and float64 inputs pick the same cell;
    on it an ulp may move a query across a discontinuity of a measured table,
    which no precision fixes. Also the largest |node| of the table."""
    ref = Table(table)
    tiny = np.finfo(np.float32).tiny
    cell, good = {}, {}
    with np.errstate(all="ignore"):
        i, o = normalize(wi.astype(np.float64)), normalize(wo.astype(np.float64))
        ok = np.isfinite(i).all(0) & np.isfinite(o).all(0) & (i[2] > 1e-5) & (o[2] > 1e-5)
        # Subnormal components: the core flushes them, a GPU's float32 often does.
        ok &= ~(((wi != 0) & (np.abs(wi) < tiny)).any(0) | ((wo != 0) & (np.abs(wo) < tiny)).any(0))
        i, o = np.where(ok, i, [[0], [0], [1]]), np.where(ok, o, [[0], [0], [1]])
        for mode, (x, y) in {"radiance": (i, o), "importance": (o, i)}.items():
            # reference.py's radiance-mode (wi, wo); in importance mode the two swap.
            h = normalize(x + y)
            theta_h = np.arctan2(np.hypot(h[0], h[1]), h[2])
            theta_d = np.arctan2(np.linalg.norm(x - y, axis=0), np.linalg.norm(x + y, axis=0))
            phi = np.mod(np.arctan2(x[1], x[0]), 2 * np.pi)
            phi_d = ref.coords(rotate_z(y, -phi), rotate_z(x, -phi))[0]
            # |a + b| = 2 cos θd: h = (a + b) / |a + b| amplifies a float32
            # normalization's 1-ulp length error of a or b by tan θd.
            good[mode] = ok & (theta_h > 1e-3) & (theta_d > 1e-3) & (np.abs(phi_d) < np.pi - 1e-3) & (
                np.linalg.norm(x + y, axis=0) > 0.2)
            cell[mode] = np.abs(ref.cell_nodes(x, y)).max(axis=(1, 2, 3))
    return cell, good, np.abs(ref.m[np.isfinite(ref.m)]).max()


def random_queries(n: int, seed: int):
    """Random direction pairs over the upper hemisphere (a fifth of them near
    the mirror direction, where specular tables peak) and random wavelengths
    covering the bands and beyond (clamping)."""
    rng = np.random.default_rng(seed)

    def hemi(k):
        v = rng.normal(size=(3, k))
        v[2] = np.abs(v[2]) + 1e-3
        return v / np.linalg.norm(v, axis=0)

    wi, wo = hemi(n), hemi(n)
    k = n // 5
    mirror = np.stack([-wi[0, :k], -wi[1, :k], wi[2, :k]]) + 0.05 * rng.normal(size=(3, k))
    mirror[2] = np.abs(mirror[2]) + 1e-3
    wo[:, :k] = mirror / np.linalg.norm(mirror, axis=0)
    wl = rng.uniform(400, 700, size=(4, n))
    return wi, wo, wl, rng.uniform(size=n), rng.uniform(size=(2, n))
