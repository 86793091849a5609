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


def mueller_image(c: cap.Capture, light: str, band: float, offsets=(0.0, 0.0, 0.0, 0.0), intensity=None):
    """Per pixel, the Mueller matrix (height, width, 4, 4) from the light's
    optics frame to the camera's, per unit light intensity (the capture's, or
    ``intensity``), and the design (rank, condition)."""
    ims = c.groups()[(light, band)]
    d = design(ims, c.retardance[band], offsets, f"{c.path}: light {light!r}, {band:g} nm")
    f = np.stack([c.image(im) for im in ims], axis=-1)
    m = d.solve(f).astype(np.float64)
    return m / (intensity or c.intensity[band]), d


# ---------------------------------------------------------------- geometry

def _sphere_hit(o, d, center, radius):
    """First intersection of rays (origin o (3,), directions (3, n)) with the sphere; NaN where they miss."""
    oc = o[:, None] - center[:, None]
    t_c = -(oc * d).sum(0)
    p = oc + t_c * d
    h2 = radius ** 2 - (p * p).sum(0)
    t = t_c - np.sqrt(np.where(h2 > 0, h2, np.nan))
    return o[:, None] + t * d


def interior(c: cap.Capture, light_pos, center, supersample: int = 3) -> np.ndarray:
    """Pixels (height, width) whose every sub-pixel sample sees the sphere lit
    (away from silhouette and terminator): those a lookup may interpolate."""
    cam = c.camera
    x = _sphere_hit(cam.position, cam.pixel_rays(supersample), center, c.sphere_radius)
    n = (x - center[:, None]) / c.sphere_radius
    ok = np.isfinite(x[0])
    to_l = geo.normalize(np.asarray(light_pos)[:, None] - x)
    to_c = geo.normalize(cam.position[:, None] - x)
    ok &= (geo.dot(n, to_l) > 0) & (geo.dot(n, to_c) > 0)
    return ok.reshape(cam.height, cam.width, supersample ** 2).all(-1)


def check_in_view(c: cap.Capture, center) -> None:
    """Refuses a sphere whose silhouette leaves the image (or lies behind the camera)."""
    cam = c.camera
    v = center - cam.position
    dist = np.linalg.norm(v)
    if dist <= c.sphere_radius:
        raise cap.CaptureError(f"{c.path}: the camera is inside the sphere")
    v = v / dist
    e1 = geo.normalize(np.cross(v, [0.0, 1.0, 0.0] if abs(v[1]) < 0.9 else [1.0, 0, 0]))
    e2 = np.cross(v, e1)
    beta = np.arcsin(c.sphere_radius / dist)
    phi = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    rays = np.cos(beta) * v[:, None] + np.sin(beta) * (np.cos(phi) * e1[:, None] + np.sin(phi) * e2[:, None])
    u, w, z = cam.project(cam.position[:, None] + rays)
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

    @property
    def key(self) -> str:
        return f"theta_d{self.theta_d[0]:03d}-{self.theta_d[-1]:03d}"

    @property
    def path(self) -> pathlib.Path:
        return pathlib.Path(self.parts) / f"{self.key}.npz"


def capture_digest(c: cap.Capture) -> str:
    """The capture's identity: its file's bytes and every image's size and modification time."""
    h = hashlib.sha256(c.path.read_bytes())
    for im in c.images:
        st = os.stat(c.folder / im.file)
        h.update(f"{im.file}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()


def _part_ident(chunk: Chunk, digest: str) -> str:
    return json.dumps({"version": PARTS_VERSION, "capture": digest, "settings": chunk.settings.ident(),
                       "theta_d": list(chunk.theta_d)}, sort_keys=True)


def _part_done(chunk: Chunk, ident: str) -> bool:
    try:
        with np.load(chunk.path) as z:
            return str(z["ident"]) == ident
    except (OSError, KeyError, ValueError):
        return False


def run_chunk(chunk: Chunk) -> str:
    """Tabulates one chunk of θd nodes and writes its part (raw medians and
    counts) atomically; skips a part already written with the same identity."""
    c = cap.load(chunk.capture)
    ident = _part_ident(chunk, capture_digest(c))
    if _part_done(chunk, ident):
        return str(chunk.path)
    s = chunk.settings
    m, count = tabulate_nodes(c, s, chunk.theta_d)
    tmp = chunk.path.with_name(f".tmp-{chunk.path.stem}-{os.getpid()}.npz")
    np.savez(tmp, m=m, count=count, ident=np.array(ident))
    os.replace(tmp, chunk.path)
    return str(chunk.path)


class _Photos:
    """The Mueller images and interior masks of the photographs a chunk needs, made once each."""

    def __init__(self, c: cap.Capture, s: Settings, center):
        self.c, self.s, self.center, self.cache = c, s, center, {}
        self.intensity = dict(zip(s.bands, s.intensity)) if s.intensity else {}
        self.designs = {}

    def get(self, light: str):
        if light not in self.cache:
            ms = []
            for b in self.s.bands:
                m, d = mueller_image(self.c, light, b, self.s.offsets, self.intensity.get(b))
                ms.append(m.reshape(m.shape[:2] + (16,)))
                self.designs[(light, b)] = (d.rank, d.condition)
            self.cache[light] = (np.concatenate(ms, -1), interior(self.c, self.c.lights[light], self.center))
        return self.cache[light]


def tabulate_nodes(c: cap.Capture, s: Settings, theta_d_nodes):
    """The raw table's slab (Nφ, len(theta_d_nodes), Nθh, bands, 4, 4) and
    the valid lookups per entry (Nφ, len, Nθh)."""
    phi_g, td_g, th_g = (np.asarray(g) for g in s.grids)
    center = np.asarray(s.center) if s.center else c.sphere_center
    photos = _Photos(c, s, center)
    ptd = photo_theta_d(c, center)
    ids = sorted(ptd, key=ptd.get)
    ptd_sorted = np.array([ptd[k] for k in ids])
    # A lookup is measured by the photograph whose θd is nearest, where the
    # point it finds there lies in the entry's θd cell: an entry no
    # photograph's θd falls into stays a hole.
    mid = 0.5 * (td_g[1:] + td_g[:-1])
    cell_lo, cell_hi = np.r_[td_g[0], mid] - 1e-9, np.r_[mid, td_g[-1]] + 1e-9
    nb, J = len(s.bands), s.jitter
    out = np.full((len(phi_g), len(theta_d_nodes), len(th_g), nb, 4, 4), np.nan)
    count = np.zeros((len(phi_g), len(theta_d_nodes), len(th_g)), np.uint16)
    ok_nodes = feasible(s.grids)
    for col, jd in enumerate(theta_d_nodes):
        rng = np.random.default_rng([s.seed, jd])
        # Jittered points of every (φd, θh) cell at this θd: (Nφ, Nθh, J).
        P, H = np.meshgrid(np.arange(len(phi_g)), np.arange(len(th_g)), indexing="ij")
        pts_phi = jittered(phi_g, P.ravel(), rng, J)
        pts_th = jittered(th_g, H.ravel(), rng, J)
        pts_td = jittered(td_g, np.full(P.size, jd), rng, J)
        vals = np.full((P.size, J, nb * 16), np.nan, np.float32)
        nearest = np.clip(np.searchsorted(ptd_sorted, pts_td), 1, max(len(ids) - 1, 1))
        if len(ids) > 1:
            nearest = np.where(np.abs(ptd_sorted[nearest - 1] - pts_td) <= np.abs(ptd_sorted[nearest] - pts_td),
                               nearest - 1, nearest)
        else:
            nearest = np.zeros_like(pts_td, dtype=np.int64)
        for k in np.unique(nearest):
            sel = np.nonzero(nearest == k)
            if not cell_lo[jd] - 0.01 <= ptd_sorted[k] <= cell_hi[jd] + 0.01:  # far outside (θd varies over a sphere)
                continue
            light = ids[k]
            img, mask = photos.get(light)
            L = c.lights[light]
            x, n, a, b, td_pt = solve_points(pts_phi[sel], pts_th[sel], L, c.camera.position, center, c.sphere_radius)
            u, v, _ = c.camera.project(x)
            m, good = bilinear(img, u, v, mask)
            good &= (geo.dot(n, a) > 1e-3) & (geo.dot(n, b) > 1e-3) & (td_pt >= cell_lo[jd]) & (td_pt <= cell_hi[jd])
            if not good.any():
                continue
            g = np.nonzero(good)[0]
            mt = to_table(m[g].reshape(len(g), nb, 4, 4), x[:, g], a[:, g], b[:, g], n[:, g], L, c.camera)
            vals[sel[0][g], sel[1][g]] = mt.reshape(len(g), nb * 16)
        valid = np.isfinite(vals[..., 0])
        cnt = valid.sum(1)
        med = np.full((P.size, nb * 16), np.nan)
        some = cnt > 0
        if some.any():
            med[some] = np.nanmedian(vals[some], axis=1)
        med = med.reshape(len(phi_g), len(th_g), nb, 4, 4)
        cnt = cnt.reshape(len(phi_g), len(th_g))
        below = ~ok_nodes[:, jd, :]
        med[below], cnt[below] = 0.0, 0
        out[:, col], count[:, col] = med, cnt
    return out.astype(np.float32), count


def chunks(capture_path, settings: Settings, parts, per_chunk: int = 1) -> list[Chunk]:
    """The tabulation's independent chunks: ``per_chunk`` θd nodes each."""
    n = len(settings.grids[1])
    return [Chunk(str(pathlib.Path(capture_path).resolve()), settings, tuple(range(i, min(i + per_chunk, n))),
                  str(pathlib.Path(parts).resolve())) for i in range(0, n, per_chunk)]


def assemble(all_chunks, settings: Settings):
    """The raw table (Nφ, Nθd, Nθh, bands, 4, 4) and counts from the chunks' parts."""
    shape = tuple(len(g) for g in settings.grids)
    m = np.full(shape + (len(settings.bands), 4, 4), np.nan, np.float32)
    count = np.zeros(shape, np.uint16)
    for ch in all_chunks:
        with np.load(ch.path) as z:
            m[:, list(ch.theta_d)] = z["m"]
            count[:, list(ch.theta_d)] = z["count"]
    return m, count


def acquire(capture_path, out, grid_shape=(361, 91, 91), bands=None, jitter: int = 10, seed: int = 0,
            calibration=None, workers: int = 0, scheduler: str | None = None, shard=(0, 1), per_chunk: int = 1,
            figures: bool = True, force: bool = False, progress: bool = True) -> dict:
    """Acquires a table from a capture: writes ``out`` (filled), ``out``'s
    ``_raw`` sibling (NaN holes, with the per-entry lookup counts as a
    ``count`` field), ``_acquisition.json`` (the report) and, with
    ``figures``, ``_coverage.png``. With ``shard`` other than (0, 1), runs
    that shard's chunks only and returns (run every shard, then once more
    without ``shard`` to assemble)."""
    from .. import replica, tensor_file
    from .. import table as tb
    from .._cli import Progress

    t0 = time.time()
    c = cap.load(capture_path)
    out = pathlib.Path(out)
    raw_path = out.with_name(out.stem + "_raw" + out.suffix)
    if not force:
        for p in (out, raw_path):
            if p.exists():
                raise FileExistsError(f"{p}: exists (--force replaces it)")
    cal = load_calibration(calibration, c) if calibration else {}
    bands = tuple(float(b) for b in (bands or c.bands))
    missing = [b for b in bands if b not in c.bands]
    if missing:
        raise cap.CaptureError(f"{c.path}: no images at {', '.join(f'{b:g}' for b in missing)} nm (bands: "
                               f"{', '.join(f'{b:g}' for b in c.bands)})")
    center = np.asarray(cal.get("sphere_center", c.sphere_center if c.sphere_center is not None else ()), np.float64)
    if center.shape != (3,):
        raise cap.CaptureError(f"{c.path}: the sphere has no centre: estimate it from the silhouette "
                               "(python -m pbrdf_mitsuba.calibrate sphere) and pass --calibration")
    check_in_view(c, center)
    groups = c.groups()
    for lid in c.lights:
        for b in bands:
            if (lid, b) not in groups:
                raise cap.CaptureError(f"{c.path}: light {lid!r} has no images at {b:g} nm")
    conditions = []
    for (lid, b), ims in groups.items():  # refuse a rank-deficient group, or a first image of the wrong size, before any work
        if b in bands:
            d = design(ims, c.retardance[b], cal.get("offsets_deg", (0.0,) * 4), f"{c.path}: light {lid!r}, {b:g} nm")
            conditions.append(d.condition)
            c.image(ims[0])
    grids = kaist_grids(grid_shape)
    intensity = tuple(float(cal["intensity"][str(format(b, "g"))]) for b in bands) if "intensity" in cal else ()
    s = Settings(grids, bands, int(jitter), int(seed), tuple(cal.get("offsets_deg", (0.0,) * 4)), intensity,
                 tuple(float(x) for x in center))
    parts = out.with_name(out.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    all_chunks = chunks(c.path, s, parts, per_chunk)
    i, nsh = shard
    mine = all_chunks[i::nsh]
    digest = capture_digest(c)
    todo = [ch for ch in mine if not _part_done(ch, _part_ident(ch, digest))]
    bar = Progress(len(mine), "θd chunks", done=len(mine) - len(todo), label="acquire") if progress else None
    failed = replica.run_calls(run_chunk, todo, workers, scheduler, bar=bar)
    bad = [e for e in failed.values() if isinstance(e, cap.CaptureError)]
    if bad:  # the capture's fault (an image read during the work): running again will not help
        raise bad[0]
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(mine)} chunks failed (run again to retry them): "
                           + "; ".join(f"{k}: {e}" for k, e in list(failed.items())[:3]))
    if nsh > 1 and any(not _part_done(ch, _part_ident(ch, digest)) for ch in all_chunks):
        return {"shard": list(shard), "chunks": len(mine), "parts": str(parts)}
    raw, count = assemble(all_chunks, s)
    filled = np.ascontiguousarray(raw).copy()
    fill = tb.fill_missing(filled, bands, True, c.path) if np.isnan(filled).any() else {}
    report = summary(c, s, raw, count, time.time() - t0)
    report["design"] = {"settings_per_light_and_band": sorted({len(v) for v in groups.values()}),
                        "condition_max": float(max(conditions)), "condition_median": float(np.median(conditions))}
    measured = (count > 0)[..., None] & np.isfinite(raw[..., 0, 0])
    verdict, _ = tb.givens_kostinski(raw)
    report["valid_measured"] = {format(b, "g"): float((verdict[..., k] == 0)[measured[..., k]].mean())
                                if measured[..., k].any() else None for k, b in enumerate(bands)}
    report["fill"] = {k: (v if isinstance(v, (bool, str)) else float(v)) for k, v in fill.items()}
    params = {"capture": str(c.path), "capture_sha256": digest, **s.ident(), "grids": list(grid_shape),
              "calibration": str(pathlib.Path(calibration).resolve()) if calibration else None}
    params.pop("center")
    entry = tb.history_entry("acquire", c.path, params, {k: report[k] for k in ("coverage", "entries", "measured")})
    fields = {name: np.asarray(g, np.float32)[None] for name, g in zip(tb.GRID_FIELDS, grids)}
    fields["wvls"] = np.asarray(bands).astype(np.uint16)
    tensor_file.write(raw_path, tensor_file.with_history({**fields, "M": raw, "count": count}, entry))
    entry_f = tb.history_entry("fill", raw_path, {"method": "poisson-gauss-seidel"}, report["fill"])
    tensor_file.write(out, tensor_file.with_history(tensor_file.with_history({**fields, "M": filled}, entry), entry_f))
    report.update(out=str(out), raw=str(raw_path), seconds=time.time() - t0)
    if figures:
        from .figures import coverage_map

        png = out.with_name(out.stem + "_coverage.png")
        coverage_map(png, s, count, feasible(s.grids), c.material)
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
    return {"capture": str(c.path), "material": c.material, "bands": list(s.bands), "grid": [len(g) for g in s.grids],
            "jitter": s.jitter, "entries": int(ok.sum()), "measured": int((measured & ok).sum()),
            "coverage": float((measured & ok).sum() / max(ok.sum(), 1)),
            "theta_d_seen_deg": [min(seen), max(seen)] if seen else None,
            "median_lookups": float(np.median(count[measured])) if measured.any() else 0.0,
            "per_theta_d": per_td, "lights": len(c.lights), "images": len(c.images), "compute_seconds": seconds}


def load_calibration(path, c: cap.Capture | None = None) -> dict:
    """A calibration file (``python -m pbrdf_mitsuba.calibrate``): any of
    ``intensity`` (band → light intensity), ``offsets_deg`` (the four optics
    angle offsets), ``sphere_center``."""
    path = pathlib.Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise cap.CaptureError(f"{path}: not a readable calibration file ({e})") from None
    if d.get("format") != "pbrdf-calibration":
        raise cap.CaptureError(f"{path}: not a calibration file (expected \"format\": \"pbrdf-calibration\")")
    if "offsets_deg" in d and len(d["offsets_deg"]) != 4:
        raise cap.CaptureError(f"{path}: offsets_deg must hold 4 angles ({', '.join(cap.OPTICS)})")
    if c is not None and "intensity" in d:
        lacking = [format(b, "g") for b in c.bands if format(b, "g") not in d["intensity"]]
        if lacking:
            raise cap.CaptureError(f"{path}: no light intensity for {', '.join(lacking)} nm")
    return d
