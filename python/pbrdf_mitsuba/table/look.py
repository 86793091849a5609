"""A table seen on a sphere under a distant unpolarized point light, as in
the paper's Figs. 8–12, computed from the table with the core's lookup (no
light transport, no Mitsuba): an orthographic camera on +z, the light at
longitude α in the horizontal plane (0° = at the camera), Stokes frames as
in the rig (y up, x = y × z)."""

from __future__ import annotations

import numpy as np

from ..core import Bsdf
from ..rig import Rig


def sphere_geometry(res: int, light_deg: float) -> dict:
    """Per pixel centre: the sphere's normal, the directions to the camera
    and to the light, and which pixels are lit and seen."""
    c = (np.arange(res) + 0.5) / res * 2 - 1
    x, y = np.meshgrid(c, -c)  # image rows top to bottom: y from +1 to −1
    r2 = x * x + y * y
    hit = r2 < 1
    n = np.stack([x, y, np.sqrt(np.maximum(1 - r2, 0))]).reshape(3, -1)
    a = np.radians(light_deg)
    to_light = np.repeat(np.array([[np.sin(a)], [0.0], [np.cos(a)]]), n.shape[1], 1)
    to_camera = np.repeat(np.array([[0.0], [0.0], [1.0]]), n.shape[1], 1)
    lit = hit.ravel() & ((n * to_light).sum(0) > 0) & (n[2] > 0)
    n = np.where(hit.ravel(), n, np.array([[0.0], [0.0], [1.0]]))
    return {"res": res, "hit": hit, "lit": lit.reshape(res, res), "n": n, "to_camera": to_camera,
            "to_light": to_light, "dist2": np.ones(n.shape[1])}


def sphere_mueller(path, res: int, light_deg: float, band: float) -> tuple[np.ndarray, dict]:
    """The sphere's Mueller image (res, res, 4, 4) from the light's Stokes
    frame to the camera's (BSDF·cosθ, unit irradiance), and its geometry
    (with the core's warnings, e.g. a band outside the table's)."""
    g = sphere_geometry(res, light_deg)
    rig = Rig(material=str(path), light_intensity=1.0)
    geom = {**g, "lit": g["lit"].ravel()}
    bsdf = Bsdf(path, wavelength=band)
    m = rig.camera_mueller(geom, bsdf)
    return m.reshape(res, res, 4, 4), {**g, "warnings": bsdf.warnings}


# First rows of the filters of Fig. 8 (the rig's frames: s1 > 0 horizontal,
# s3 > 0 right-handed as in Mitsuba).
FILTERS = {"horizontal": np.array([0.5, 0.5, 0, 0]), "vertical": np.array([0.5, -0.5, 0, 0]),
           "right circular": np.array([0.5, 0, 0, 0.5])}


def filter_differences(s, mask) -> dict:
    """Per filter: the image seen through it, minus a neutral-density filter
    of the same mean transmission over the sphere, in absolute value (Fig. 8)."""
    out = {}
    s0 = s[..., 0]
    for name, row in FILTERS.items():
        seen = s @ row
        t = float(seen[mask].sum() / max(s0[mask].sum(), 1e-30))
        out[name] = (np.abs(seen - t * s0) * mask, t)
    return out


def look(path, out_png, light_deg: float = 118.0, band: float = 550.0, res: int = 128, filters: bool = False) -> dict:
    """Writes the figure and returns its statistics."""
    from .figures import look_figure

    m, g = sphere_mueller(path, res, light_deg, band)
    s = m[..., :, 0]  # unpolarized light: the first column
    mask = g["lit"]
    diffs = filter_differences(s, mask) if filters else None
    scale = look_figure(out_png, s, mask, light_deg, band, diffs)
    s0 = s[..., 0][mask]
    dop = np.sqrt((s[..., 1:] ** 2).sum(-1))[mask] / np.maximum(s0, 1e-30)
    stats = {"file": str(path), "png": str(out_png), "light": light_deg, "band": band, "res": res,
             "lit_pixels": int(mask.sum()), "s0_max": float(s0.max()) if s0.size else 0.0, "intensity_scale": scale,
             "dop_mean": float(dop.mean()) if dop.size else 0.0, "dop_max": float(dop.max()) if dop.size else 0.0,
             "warnings": g["warnings"]}
    if diffs:
        stats["filters"] = {k: {"transmission": t, "mean_abs_difference": float(d[mask].mean())} for k, (d, t) in diffs.items()}
    return stats
