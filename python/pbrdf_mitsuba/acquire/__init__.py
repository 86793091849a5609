"""Acquisition: from a capture's photographs to a pBRDF table (paper §5.4–5.5).

1. Per light position and band, the per-pixel Mueller matrices by least
   squares over the images' optics settings (paper Eq. 4, in the core),
   in the optics' frames, per unit light intensity (``mueller_image``).
2. Backward mapping (``tabulate_nodes``): for each table entry, a few
   jittered points of its cell (the paper: 10); for each, the photograph
   whose θd is nearest and the point of the sphere that sees the point's
   (θh, φd) in it (valid where that point's own θd is in the entry's
   cell), found from the half vector and refined for the finite distances
   of camera and light; its Mueller matrix interpolated from the pixels, turned
   into the table's frames (Eq. 6: M = C_outᵀ·M_meas·C_inᵀ) and divided by
   cos θi and the light's falloff.
3. Per entry the median of its valid lookups; NaN where none is valid (no
   photograph sees the entry), zero below the horizon; then the Poisson
   fill of the holes (``table.poisson_fill``).

The work splits by θd into independent chunks (each needs the few
photographs near its θd), run by the replica job engine (``replica.run_calls``:
worker processes, Dask, or one shard of a job array) and resumable: each
chunk writes its part atomically under ``OUT.parts/``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import time

import numpy as np

from .. import capture as cap
from .. import geometry as geo
from .. import polarimetry as pm

PARTS_VERSION = 1


# ------------------------------------------------------------------ optics

def optics_row(optics, retardance, offsets=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """The design row (16,) of one image: a ⊗ p with p the Stokes vector the
    light's optics emit from unit unpolarized light and a the first row of the
    camera optics' Mueller matrix. ``optics``: the four angles (degrees, None
    where absent) of ``capture.OPTICS``; ``retardance``: (light, camera) QWP
    retardances in degrees; ``offsets``: added to present angles (calibration)."""
    pl, ql, qc, pc = (None if x is None else np.radians(x + o) for x, o in zip(optics, offsets))
    dl, dc = np.radians(retardance[0]), np.radians(retardance[1])
    p = np.array([1.0, 0, 0, 0])
    if pl is not None:
        p = pm.linear_polarizer(pl) @ p
    if ql is not None:
        p = pm.retarder(ql, dl) @ p
    a = np.array([1.0, 0, 0, 0])
    if pc is not None:
        a = a @ pm.linear_polarizer(pc)
    if qc is not None:
        a = a @ pm.retarder(qc, dc)
    return np.outer(a, p).ravel()


def design(images, retardance, offsets=(0.0, 0.0, 0.0, 0.0), where: str = "") -> pm.Design:
    """The least-squares solver of a group of images; refuses one that does
    not determine all 16 entries (a solve would report the others as 0)."""
    d = pm.Design.from_rows([optics_row(im.optics, retardance, offsets) for im in images])
    if d.rank < 16:
        raise cap.CaptureError(f"{where}: the {len(images)} optics settings determine only {d.rank} of the 16 Mueller "
                               "entries (rank-deficient): add settings or jitter the retarder angles")
    return d


def mueller_image(c: cap.Capture, light: str, band: float, offsets=(0.0, 0.0, 0.0, 0.0), intensity=None,
                  window=None):
    """Per pixel (of the rows and columns ``window``), the Mueller matrix
    (height, width, 4, 4) from the light's optics frame to the camera's, per
    unit light intensity (the capture's, or ``intensity``), and the design."""
    ims = c.groups()[(light, band)]
    d = design(ims, c.retardance[band], offsets, f"{c.path}: light {light!r}, {band:g} nm")
    window = window or (slice(None), slice(None))
    f = np.stack([c.image(im)[window].astype(np.float32) for im in ims], axis=-1)
    return d.solve(f) / np.float32(c.intensity[band] if intensity is None else intensity), d


# ---------------------------------------------------------------- geometry

def _sphere_hit(o, d, center, radius):
    """First intersection of rays (origin o (3,), directions (3, n)) with the sphere; NaN where they miss."""
    oc = o[:, None] - center[:, None]
    t_c = -(oc * d).sum(0)
    p = oc + t_c * d
    h2 = radius ** 2 - (p * p).sum(0)
    t = t_c - np.sqrt(np.where(h2 > 0, h2, np.nan))
    return o[:, None] + t * d


def interior(c: cap.Capture, light_pos, center, supersample: int = 3, window=None) -> np.ndarray:
    """Pixels (height, width; or of the rows and columns ``window``) whose
    every sub-pixel sample sees the sphere lit (away from silhouette and
    terminator): those a lookup may interpolate."""
    cam = c.camera
    rows, cols = window or (slice(0, cam.height), slice(0, cam.width))
    s = supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    j, i, b, a = np.meshgrid(np.arange(rows.start, rows.stop), np.arange(cols.start, cols.stop), offs, offs,
                             indexing="ij")
    x = _sphere_hit(cam.position, cam.rays((i + a).ravel(), (j + b).ravel()), center, c.sphere_radius)
    n = (x - center[:, None]) / c.sphere_radius
    ok = np.isfinite(x[0])
    to_l = geo.normalize(np.asarray(light_pos)[:, None] - x)
    to_c = geo.normalize(cam.position[:, None] - x)
    ok &= (geo.dot(n, to_l) > 0) & (geo.dot(n, to_c) > 0)
    return ok.reshape(j.shape[0], j.shape[1], s * s).all(-1)


def _silhouette(c: cap.Capture, center, n: int = 180):
    """Pixel coordinates and depths of n points of the sphere's silhouette: the cone of rays tangent to it."""
    cam = c.camera
    v = center - cam.position
    dist = np.linalg.norm(v)
    v = v / dist
    e1 = geo.normalize(np.cross(v, [0.0, 1.0, 0.0] if abs(v[1]) < 0.9 else [1.0, 0, 0]))
    e2 = np.cross(v, e1)
    beta = np.arcsin(min(c.sphere_radius / dist, 1.0))
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rays = np.cos(beta) * v[:, None] + np.sin(beta) * (np.cos(phi) * e1[:, None] + np.sin(phi) * e2[:, None])
    return cam.project(cam.position[:, None] + rays)


def check_in_view(c: cap.Capture, center) -> None:
    """Refuses a sphere whose silhouette leaves the image (or lies behind the camera)."""
    cam = c.camera
    if np.linalg.norm(center - cam.position) <= c.sphere_radius:
        raise cap.CaptureError(f"{c.path}: the camera is inside the sphere")
    u, w, z = _silhouette(c, center)
    if (z <= 0).any() or (u < -0.5).any() or (u > cam.width - 0.5).any() or (w < -0.5).any() or (w > cam.height - 0.5).any():
        raise cap.CaptureError(f"{c.path}: the sphere (centre {np.round(center, 6).tolist()}, radius {c.sphere_radius:g}) "
                               "is not entirely inside the image")


def photo_theta_d(c: cap.Capture, center) -> dict:
    """θd (radians) at the sphere's centre of each light position: half the light–camera angle."""
    b = geo.normalize((c.camera.position - center)[:, None])[:, 0]
    return {k: 0.5 * np.arccos(np.clip(geo.normalize((p - center)[:, None])[:, 0] @ b, -1, 1)) for k, p in c.lights.items()}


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
    tx = geo.table_frame_x(a, b)
    c_in = geo.rotator(-a, cap.light_stokes_x(-a), tx)
    c_out = geo.rotator(b, tx, camera.stokes_x(b))
    d2 = ((light_pos[:, None] - x) ** 2).sum(0)
    w = d2 / geo.dot(n, a)
    ci, co = np.transpose(c_in, (0, 2, 1)), np.transpose(c_out, (0, 2, 1))
    extra = m_cam.ndim - 3  # band axes between the point and the matrix
    sh = lambda r: r.reshape((r.shape[0],) + (1,) * extra + (4, 4))
    return sh(co) @ m_cam @ sh(ci) * w.reshape((-1,) + (1,) * (extra + 2))


# ----------------------------------------------------------------- the job

@dataclasses.dataclass(frozen=True)
class Settings:
    """What a tabulation's result depends on besides the capture."""

    grids: tuple  # (φd, θd, θh) node arrays in radians, as tuples
    bands: tuple
    jitter: int = 10  # lookups per entry; 1: the node itself
    seed: int = 0
    offsets: tuple = (0.0, 0.0, 0.0, 0.0)  # optics angle offsets, degrees (calibration)
    intensity: tuple = ()  # per band light intensity (calibration); () = the capture's
    center: tuple = ()  # sphere centre (calibration); () = the capture's

    def ident(self) -> dict:
        return {k: (list(map(list, v)) if k == "grids" else list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}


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


def feasible(grids) -> np.ndarray:
    """(φd, θd, θh) nodes whose light and view directions are both above the horizon."""
    p, d, h = np.meshgrid(*[np.asarray(g) for g in grids], indexing="ij")
    a, b = geo.rusinkiewicz_directions(p, d, h)
    return ((a[2] > 1e-9) & (b[2] > 1e-9)).reshape(p.shape)


@dataclasses.dataclass(frozen=True)
class Chunk:
    capture: str
    settings: Settings
    theta_d: tuple  # node indices
    parts: str  # folder of the parts
    digest: str  # the capture's identity when the acquisition started

    @property
    def key(self) -> str:
        return f"theta_d{self.theta_d[0]:03d}-{self.theta_d[-1]:03d}"

    @property
    def path(self) -> pathlib.Path:
        return pathlib.Path(self.parts) / f"{self.key}.npz"

    @property
    def ident(self) -> str:
        return json.dumps({"version": PARTS_VERSION, "capture": self.digest, "settings": self.settings.ident(),
                           "theta_d": list(self.theta_d)}, sort_keys=True)


def capture_digest(c: cap.Capture) -> str:
    """The capture's identity: its file's bytes and every image's size,
    modification and status-change times and inode. The status-change time
    moves with any write to a file and no tool can set it back, so an image
    rewritten in place (even with its size and modification time kept)
    changes the identity; a copied capture is a new one."""
    h = hashlib.sha256(c.path.read_bytes())
    for im in c.images:
        st = os.stat(c.folder / im.file)
        h.update(f"{im.file}:{st.st_size}:{st.st_mtime_ns}:{st.st_ctime_ns}:{st.st_ino}".encode())
    return h.hexdigest()


def _part_done(chunk: Chunk) -> bool:
    try:
        with np.load(chunk.path) as z:
            return str(z["ident"]) == chunk.ident
    except (OSError, KeyError, ValueError, EOFError):
        return False


def run_chunk(chunk: Chunk) -> str:
    """Tabulates one chunk of θd nodes and writes its part (raw medians and
    counts) atomically; skips a part already written with the same identity."""
    if _part_done(chunk):
        return str(chunk.path)
    c = cap.load(chunk.capture)
    if capture_digest(c) != chunk.digest:
        raise cap.CaptureError(f"{c.path}: the capture changed while it was being acquired; run again")
    m, count = tabulate_nodes(c, chunk.settings, chunk.theta_d)
    tmp = chunk.path.with_name(f".tmp-{chunk.path.stem}-{os.getpid()}.npz")
    np.savez(tmp, m=m, count=count, ident=np.array(chunk.ident))
    os.replace(tmp, chunk.path)
    return str(chunk.path)


def sphere_window(c: cap.Capture, center, margin: int = 2):
    """The pixel rows and columns (slices) holding the sphere's image, with a margin."""
    cam = c.camera
    u, w, _ = _silhouette(c, center)
    clip = lambda lo, hi, n: slice(max(int(np.floor(lo)) - margin, 0), min(int(np.ceil(hi)) + margin + 1, n))
    return clip(w.min(), w.max(), cam.height), clip(u.min(), u.max(), cam.width)


class _Photos:
    """The Mueller images (float32, cropped to the sphere) and interior masks
    of the photographs a chunk needs, each made once, the last few kept."""

    KEEP = 4

    def __init__(self, c: cap.Capture, s: Settings, center):
        self.c, self.s, self.center, self.cache = c, s, center, {}
        self.intensity = dict(zip(s.bands, s.intensity)) if s.intensity else {}
        self.window = sphere_window(c, center)

    def get(self, light: str):
        if light not in self.cache:
            if len(self.cache) >= self.KEEP:
                self.cache.pop(next(iter(self.cache)))
            rows, cols = self.window
            ms = np.empty((rows.stop - rows.start, cols.stop - cols.start, 16 * len(self.s.bands)), np.float32)
            for k, b in enumerate(self.s.bands):
                m, _ = mueller_image(self.c, light, b, self.s.offsets, self.intensity.get(b), self.window)
                ms[..., 16 * k:16 * (k + 1)] = m.reshape(m.shape[:2] + (16,))
            mask = interior(self.c, self.c.lights[light], self.center, window=self.window)
            self.cache[light] = (ms, mask)
        return self.cache[light]


def tabulate_nodes(c: cap.Capture, s: Settings, theta_d_nodes):
    """The raw table's slab (Nφ, len(theta_d_nodes), Nθh, bands, 4, 4) and
    the valid lookups per entry (Nφ, len, Nθh)."""
    phi_g, td_g, th_g = (np.asarray(g) for g in s.grids)
    center = np.asarray(s.center) if s.center else c.sphere_center
    photos = _Photos(c, s, center)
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
    ok_nodes = feasible((phi_g, td_g[list(theta_d_nodes)], th_g))  # this chunk's θd columns only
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


def chunks(capture_path, settings: Settings, parts, per_chunk: int, digest: str) -> list[Chunk]:
    """The tabulation's independent chunks: ``per_chunk`` θd nodes each."""
    n = len(settings.grids[1])
    return [Chunk(str(pathlib.Path(capture_path).resolve()), settings, tuple(range(i, min(i + per_chunk, n))),
                  str(pathlib.Path(parts).resolve()), digest) for i in range(0, n, per_chunk)]


def assemble(all_chunks, settings: Settings):
    """The raw table (Nφ, Nθd, Nθh, bands, 4, 4) and counts from the chunks' parts."""
    shape = tuple(len(g) for g in settings.grids)
    m = np.full(shape + (len(settings.bands), 4, 4), np.nan, np.float32)
    count = np.zeros(shape, np.uint16)
    for ch in all_chunks:
        if not _part_done(ch):
            raise RuntimeError(f"{ch.path}: missing or made from another capture or settings; run again")
        with np.load(ch.path) as z:
            m[:, list(ch.theta_d)] = z["m"]
            count[:, list(ch.theta_d)] = z["count"]
    return m, count


def check_lights(c: cap.Capture, center) -> None:
    """Refuses a light at or inside the sphere, or straight above or below
    it (where the light optics' horizontal reference axis is undefined)."""
    for lid, pos in c.lights.items():
        v = pos - center
        dist = np.linalg.norm(v)
        if not dist > c.sphere_radius * (1 + 1e-6):
            raise cap.CaptureError(f"{c.path}: light {lid!r} at {np.round(pos, 6).tolist()} is {dist:g} from the sphere's "
                                   f"centre, not outside the sphere (radius {c.sphere_radius:g})")
        if abs(v @ cap.UP) > dist * np.cos(np.radians(1.0)):
            raise cap.CaptureError(f"{c.path}: light {lid!r} is within 1° of straight above or below the sphere, where "
                                   "its optics' reference axis (up × direction) is undefined")


def acquire(capture_path, out, grid_shape=(361, 91, 91), bands=None, jitter: int = 10, seed: int = 0,
            calibration=None, workers: int = 0, scheduler: str | None = None, shard=(0, 1), per_chunk: int = 1,
            figures: bool = True, force: bool = False, progress: bool = True) -> dict:
    """Acquires a table from a capture: writes ``out`` (filled), ``out``'s
    ``_raw`` sibling (NaN holes, with the per-entry lookup counts as a
    ``count`` field), ``_acquisition.json`` (the report) and, with
    ``figures``, ``_coverage.png``. With ``shard`` other than (0, 1), runs
    that shard's chunks only (their parts kept under ``out.parts``) and
    returns; a run without ``shard`` then assembles the table."""
    from .. import replica, tensor_file
    from .. import table as tb
    from .._cli import Progress

    t0 = time.time()
    c = cap.load(capture_path)
    out = pathlib.Path(out)
    raw_path = out.with_name(out.stem + "_raw" + out.suffix)
    i, nsh = shard
    if not force and nsh == 1:
        for p in (out, raw_path):
            if p.exists():
                raise FileExistsError(f"{p}: exists (--force replaces it)")
    if not (isinstance(seed, (int, np.integer)) and seed >= 0 and int(jitter) >= 1):
        raise ValueError(f"seed must be a non-negative integer and jitter at least 1 (got {seed!r}, {jitter!r})")
    bands = tuple(float(b) for b in (bands or c.bands))
    missing = [b for b in bands if b not in c.bands]
    if missing:
        raise cap.CaptureError(f"{c.path}: no images at {', '.join(f'{b:g}' for b in missing)} nm (bands: "
                               f"{', '.join(f'{b:g}' for b in c.bands)})")
    odd = [b for b in bands if b != round(b) or not 0 < b < 65536]
    if odd:  # the table stores its bands as whole nanometres
        raise cap.CaptureError(f"{c.path}: band {odd[0]:g} nm is not a whole number of nanometres, which a table's "
                               "wvls field (uint16) cannot hold")
    cal = load_calibration(calibration, bands) if calibration else {}
    center = np.asarray(cal.get("sphere_center", c.sphere_center if c.sphere_center is not None else ()), np.float64)
    if center.shape != (3,):
        raise cap.CaptureError(f"{c.path}: the sphere has no centre: estimate it from the silhouette "
                               "(python -m pbrdf_mitsuba.calibrate sphere) and pass --calibration")
    check_in_view(c, center)
    check_lights(c, center)
    groups = c.groups()
    for lid in c.lights:
        for b in bands:
            if (lid, b) not in groups:
                raise cap.CaptureError(f"{c.path}: light {lid!r} has no images at {b:g} nm")
    offsets = tuple(cal.get("offsets_deg", (0.0,) * 4))
    conditions = []
    for (lid, b), ims in groups.items():  # refuse a rank-deficient group, or a first image of the wrong size, before any work
        if b in bands:
            d = design(ims, c.retardance[b], offsets, f"{c.path}: light {lid!r}, {b:g} nm")
            conditions.append(d.condition)
            c.image(ims[0])
    grids = kaist_grids(grid_shape)
    intensity = tuple(cal["intensity"][format(b, "g")] for b in bands) if "intensity" in cal else ()
    s = Settings(grids, bands, int(jitter), int(seed), offsets, intensity, tuple(float(x) for x in center))
    parts = out.with_name(out.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    digest = capture_digest(c)
    all_chunks = chunks(c.path, s, parts, per_chunk, digest)
    mine = all_chunks[i::nsh]
    todo = [ch for ch in mine if not _part_done(ch)]
    bar = Progress(len(mine), "θd chunks", done=len(mine) - len(todo), label="acquire") if progress else None
    failed = replica.run_calls(run_chunk, todo, workers, scheduler, bar=bar)
    bad = [e for e in failed.values() if isinstance(e, cap.CaptureError)]
    if bad:  # the capture's fault (an image read during the work): running again will not help
        raise bad[0]
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(mine)} chunks failed (run again to retry them): "
                           + "; ".join(f"{k}: {e}" for k, e in list(failed.items())[:3]))
    if nsh > 1:
        return {"shard": list(shard), "chunks": len(mine), "parts": str(parts)}
    raw, count = assemble(all_chunks, s)
    ok = feasible(s.grids)
    if not (count[ok] > 0).any():
        raise cap.CaptureError(f"{c.path}: no photograph measures any entry of the table: check the sphere's radius "
                               f"({c.sphere_radius:g} {c.units}), its centre and the lights against the images")
    report = summary(c, s, raw, count, time.time() - t0)
    report["design"] = {"settings_per_light_and_band": sorted({len(v) for v in groups.values()}),
                        "condition_max": float(max(conditions)), "condition_median": float(np.median(conditions))}
    report["warnings"] = []
    if max(conditions) > 100:  # the paper's uniform K = 36 design: 13
        report["warnings"].append(f"optics settings with condition number up to {max(conditions):.0f}: noise in the "
                                  "photographs is amplified as much in the matrices (retardances in degrees?)")
    if report["coverage"] < 0.05:
        report["warnings"].append(f"only {report['coverage']:.1%} of the feasible entries measured: check the sphere's "
                                  "radius and units, its centre and the lights against the images")
    measured = (count > 0)[..., None] & np.isfinite(raw[..., 0, 0])
    verdict, _ = tb.givens_kostinski(raw)
    report["valid_measured"] = {format(b, "g"): float((verdict[..., k] == 0)[measured[..., k]].mean())
                                if measured[..., k].any() else None for k, b in enumerate(bands)}
    params = {"capture": str(c.path), "capture_identity": digest, **s.ident(), "grids": list(grid_shape),
              "calibration": str(pathlib.Path(calibration).resolve()) if calibration else None}
    params.pop("center")
    entry = tb.history_entry("acquire", c.path, params, {k: report[k] for k in ("coverage", "entries", "measured")})
    fields = {name: np.asarray(g, np.float32)[None] for name, g in zip(tb.GRID_FIELDS, grids)}
    fields["wvls"] = np.asarray(bands).astype(np.uint16)
    # The raw table first: what was measured is kept even if the fill fails.
    tensor_file.write(raw_path, tensor_file.with_history({**fields, "M": raw, "count": count}, entry))
    # Below the horizon the table is zero, and the fill takes it as data: left
    # out, the full grid's fill does not converge in 20 000 sweeps (with it,
    # in ~350; bench/results.md, section 10).
    filled = np.ascontiguousarray(raw).copy()
    fill = tb.fill_missing(filled, bands, True, c.path)
    report["fill"] = {k: (v if isinstance(v, (bool, str)) else float(v)) for k, v in fill.items()}
    entry_f = tb.history_entry("fill", raw_path, {"method": "poisson-gauss-seidel"}, report["fill"])
    tensor_file.write(out, tensor_file.with_history(tensor_file.with_history({**fields, "M": filled}, entry), entry_f))
    report.update(out=str(out), raw=str(raw_path), seconds=time.time() - t0)
    if figures:
        from .figures import coverage_map

        png = out.with_name(out.stem + "_coverage.png")
        coverage_map(png, s, count, ok, c.material)
        report["coverage_png"] = str(png)
    out.with_name(out.stem + "_acquisition.json").write_text(json.dumps(report, indent=1))
    import shutil

    shutil.rmtree(parts, ignore_errors=True)
    return report


def summary(c: cap.Capture, s: Settings, raw, count, seconds) -> dict:
    """Coverage and conditioning of an acquisition."""
    ok = feasible(s.grids)
    measured = count > 0
    td = np.degrees(np.asarray(s.grids[1]))
    per_td = [{"theta_d": float(td[j]), "coverage": float(measured[:, j][ok[:, j]].mean()) if ok[:, j].any() else None}
              for j in range(len(td))]
    seen = [r["theta_d"] for r in per_td if r["coverage"]]
    ptd = list(photo_theta_d(c, np.asarray(s.center)).values())
    return {"capture": str(c.path), "material": c.material, "bands": list(s.bands), "grid": [len(g) for g in s.grids],
            "jitter": s.jitter, "entries": int(ok.sum()), "measured": int((measured & ok).sum()),
            "coverage": float((measured & ok).sum() / max(ok.sum(), 1)),
            "theta_d_seen_deg": [min(seen), max(seen)] if seen else None,
            "photographs_theta_d_deg": [float(np.degrees(min(ptd))), float(np.degrees(max(ptd)))],
            "median_lookups": float(np.median(count[measured])) if measured.any() else 0.0,
            "per_theta_d": per_td, "lights": len(c.lights), "images": len(c.images), "compute_seconds": seconds}


def load_calibration(path, bands=None) -> dict:
    """A calibration file (``python -m pbrdf_mitsuba.calibrate``): any of
    ``intensity`` (band → light intensity, positive), ``offsets_deg`` (the
    four optics angle offsets, in the order of ``capture.OPTICS``),
    ``sphere_center`` (3 numbers); checked, with the intensity of every band
    of ``bands`` required."""
    path = pathlib.Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise cap.CaptureError(f"{path}: not a readable calibration file ({e})") from None
    if not isinstance(d, dict) or d.get("format") != "pbrdf-calibration":
        raise cap.CaptureError(f"{path}: not a calibration file (expected \"format\": \"pbrdf-calibration\")")
    finite = lambda v, n: isinstance(v, list) and len(v) == n and all(
        isinstance(x, (int, float)) and np.isfinite(x) for x in v)
    if "offsets_deg" in d and not finite(d["offsets_deg"], 4):
        raise cap.CaptureError(f"{path}: offsets_deg must be 4 finite angles ({', '.join(cap.OPTICS)})")
    if "sphere_center" in d and not finite(d["sphere_center"], 3):
        raise cap.CaptureError(f"{path}: sphere_center must be 3 finite numbers")
    if "intensity" in d:
        it = d["intensity"]
        if not isinstance(it, dict):
            raise cap.CaptureError(f"{path}: intensity must map bands (\"550\") to the light's intensity")
        for b in bands or ():
            v = it.get(format(b, "g"))
            if v is None:
                raise cap.CaptureError(f"{path}: no light intensity for {b:g} nm")
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise cap.CaptureError(f"{path}: the light intensity at {b:g} nm must be positive, got {v!r}")
    return d
