"""The photographs of a capture as the acquisition and the calibration
steps use them: per light position and band, the per-pixel Mueller matrices
(least squares over the images' optics settings, paper Eq. 4, in the core),
cropped to the sphere; the pixels a lookup may interpolate; the geometry of
each pixel's view of the sphere; and the checks that the sphere and the
lights are where a photograph can see them.
"""

from __future__ import annotations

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


def design(c: cap.Capture, light: str, band: float, offsets=(0.0, 0.0, 0.0, 0.0), sets=None) -> pm.Design:
    """The least-squares solver of the settings of ``light`` at ``band``
    (``sets``, if given: ``settings``'), refused where rank-deficient."""
    sets = settings(c, light, band) if sets is None else sets
    return pm.optics_design([o for o, _ in sets], c.retardance[band], offsets,
                            f"{c.path}: light {light!r}, {band:g} nm", cap.CaptureError)


def setting_stack(c: cap.Capture, sets, window=None):
    """Per pixel (of ``window``), each setting's radiance (height, width, K)
    merged from its unsaturated exposures, and where it has one (same
    shape). The merge is the photon counts' maximum-likelihood rate: Σ
    (value − black level) / Σ exposure over the unsaturated exposures,
    exposure = 1 / scale; a pixel every exposure of a setting saturates has
    no value for it."""
    window = window or (slice(None), slice(None))
    f, valid = [], []
    for _, ims in sets:
        num = den = 0.0
        for im in ims:
            rad, ok = c.exposure(im)
            rad, ok = rad[window], ok[window]
            num = num + np.where(ok, rad / im.scale, 0.0)
            den = den + np.where(ok, 1.0 / im.scale, 0.0)
        has = den > 0
        f.append(np.where(has, num / np.where(has, den, 1.0), 0.0))
        valid.append(has)
    return np.stack(f, -1).astype(np.float32), np.stack(valid, -1)


#: The largest condition number of the settings a pixel that lacks some
#: (saturated) is solved from; beyond it the pixel is not measured (the
#: paper's uniform K = 36 design has 13).
MAX_CONDITION = 50.0


def mueller_image(c: cap.Capture, light: str, band: float, offsets=(0.0, 0.0, 0.0, 0.0), intensity=None,
                  window=None):
    """Per pixel (of the rows and columns ``window``), the Mueller matrix
    (height, width, 4, 4) from the light's optics frame to the camera's, per
    unit light intensity (the capture's, or ``intensity``); the design; and
    how many pixels lack a setting (every exposure saturated). Such a pixel
    is solved from the settings it has where they determine all 16 entries
    with a condition number up to ``MAX_CONDITION`` (NaN where they do
    not: the noise would be amplified too much)."""
    sets = settings(c, light, band)
    d = design(c, light, band, offsets, sets)
    f, valid = setting_stack(c, sets, window)
    m = d.solve(f)
    short = ~valid.all(-1)
    if short.any():
        rows = np.array([pm.optics_row(o, c.retardance[band], offsets) for o, _ in sets])
        patterns, which = np.unique(valid[short], axis=0, return_inverse=True)
        got = np.full((short.sum(), 4, 4), np.nan, np.float32)
        for k, keep in enumerate(patterns):
            a = rows[keep]
            sv = np.linalg.svd(a, compute_uv=False)
            if len(sv) < 16 or not sv[15] > sv[0] / MAX_CONDITION:  # too few, or too ill-conditioned, to solve
                continue
            sel = which.ravel() == k
            got[sel] = (f[short][sel][:, keep].astype(np.float64) @ np.linalg.pinv(a).T).reshape(-1, 4, 4)
        m[short] = got
    return m / np.float32(c.intensity[band] if intensity is None else intensity), d, int(short.sum())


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
    x, ok = geo.sphere_hit(cam.position, cam.rays((i + a).ravel(), (j + b).ravel()), center, c.sphere_radius)
    n = (x - center[:, None]) / c.sphere_radius
    to_l = geo.normalize(np.asarray(light_pos)[:, None] - x)
    to_c = geo.normalize(cam.position[:, None] - x)
    ok &= (geo.dot(n, to_l) > 0) & (geo.dot(n, to_c) > 0)
    return ok.reshape(j.shape[0], j.shape[1], s * s).all(-1)


def usable(c: cap.Capture, light: str, center, bands=None, window=None) -> np.ndarray:
    """The pixels (height, width; or of ``window``) a lookup or a
    calibration may use for ``light``: ``interior`` and not excluded by any
    exclusion mask of the capture, the light or its images (at ``bands``;
    default all)."""
    ims = [im for im in c.images if im.light == light and (bands is None or im.band in bands)]
    ok = interior(c, c.lights[light], center, window=window)
    return ok & ~c.excluded(light, ims)[window or (slice(None), slice(None))]


def pixel_geometry(c: cap.Capture, light_pos, center):
    """Per pixel centre (3, height·width): the surface point seen, its
    normal, the directions to the light and the camera, and whether the
    pixel's ray hits the sphere (where it misses, the closest approach)."""
    cam = c.camera
    x, hit = geo.sphere_hit(cam.position, cam.pixel_rays(1), center, c.sphere_radius)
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
    """The Mueller images (float32, cropped to the sphere) and interior masks
    of the photographs a chunk needs, each made once, the last few kept."""

    KEEP = 4

    def __init__(self, c: cap.Capture, s, center):  # s: the acquisition's job.Settings
        self.c, self.s, self.center, self.cache = c, s, center, {}
        self.saturated = {}  # "light band" → pixels lacking a setting (every exposure saturated)
        self.intensity = dict(zip(s.bands, s.intensity)) if s.intensity else {}
        self.window = sphere_window(c, center)

    def get(self, light: str):
        if light not in self.cache:
            if len(self.cache) >= self.KEEP:
                self.cache.pop(next(iter(self.cache)))
            rows, cols = self.window
            ms = np.empty((rows.stop - rows.start, cols.stop - cols.start, 16 * len(self.s.bands)), np.float32)
            for k, b in enumerate(self.s.bands):
                m, _, short = mueller_image(self.c, light, b, self.s.offsets, self.intensity.get(b), self.window)
                ms[..., 16 * k:16 * (k + 1)] = m.reshape(m.shape[:2] + (16,))
                self.saturated[f"{light} {b:g}"] = short
            mask = usable(self.c, light, self.center, self.s.bands, self.window) & np.isfinite(ms).all(-1)
            self.cache[light] = (ms, mask)
        return self.cache[light]
