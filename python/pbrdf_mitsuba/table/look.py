"""A table seen on a sphere under a distant unpolarized point light, as in
the paper's Figs. 8–12, computed from the table with the core's lookup (no
light transport, no Mitsuba): an orthographic camera on +z, the light at
longitude α in the horizontal plane (0° = at the camera), Stokes frames as
in the rig (y up, x = y × z)."""

from __future__ import annotations

import numpy as np

from .. import geometry as geo
from ..core import Bsdf


def sphere_geometry(res: int, light_deg: float) -> dict:
    """Per pixel centre, what ``geometry.sphere_pixels`` gives (the sphere's
    normal, the directions to the camera and to the light, which pixels are
    hit and lit), with ``hit`` and ``lit`` as (res, res) images."""
    g = geo.sphere_pixels(*geo.orthographic_rays(res), 1.0, geo.arm_direction(light_deg), distant=True)
    return {**g, "res": res, "hit": g["hit"].reshape(res, res), "lit": g["lit"].reshape(res, res)}


def sphere_mueller(path, res: int, light_deg: float, band: float) -> tuple[np.ndarray, dict]:
    """The sphere's Mueller image (res, res, 4, 4) from the light's Stokes
    frame to the camera's (BSDF·cosθ, unit irradiance), and its geometry
    (with the core's warnings, e.g. a band outside the table's)."""
    g = sphere_geometry(res, light_deg)
    bsdf = Bsdf(path, wavelength=band)
    m = geo.camera_mueller({**g, "lit": g["lit"].ravel()}, bsdf)
    return m.reshape(res, res, 4, 4), {**g, "warnings": bsdf.warnings}


# First rows of the filters of Fig. 8 (the rig's frames: s1 > 0 horizontal,
# s3 > 0 right-handed as in Mitsuba).
FILTERS = {"horizontal": np.array([0.5, 0.5, 0, 0]), "vertical": np.array([0.5, -0.5, 0, 0]),
           "right circular": np.array([0.5, 0, 0, 0.5])}


def filter_differences(s, mask) -> dict:
    """Per filter: the image seen through it minus a neutral-density filter
    of the same mean transmission T over the sphere, signed (Fig. 8: the
    horizontal and vertical polarizers' differences are opposite), and T."""
    out = {}
    s0 = s[..., 0]
    for name, row in FILTERS.items():
        seen = s @ row
        t = float(seen[mask].sum() / max(s0[mask].sum(), 1e-30))
        out[name] = ((seen - t * s0) * mask, t)
    return out


def look(path, out_png, light_deg: float = 118.0, band: float = 550.0, res: int = 128, filters: bool = False) -> dict:
    """Writes the figure and returns its statistics."""
    import pathlib

    from .. import visualize
    from .figures import look_figure

    visualize.require_matplotlib()
    m, g = sphere_mueller(path, res, light_deg, band)
    s = m[..., :, 0]  # unpolarized light: the first column
    mask = g["lit"]
    diffs = filter_differences(s, mask) if filters else None
    look_figure(out_png, s, mask, pathlib.Path(path).name, light_deg, band, diffs)
    s0 = s[..., 0][mask]
    dop = np.sqrt((s[..., 1:] ** 2).sum(-1))[mask] / np.maximum(s0, 1e-30)
    stats = {"file": str(path), "png": str(out_png), "light": light_deg, "band": band, "res": res,
             "lit_pixels": int(mask.sum()), "s0_max": float(s0.max()) if s0.size else 0.0,
             "dop_mean": float(dop.mean()) if dop.size else 0.0, "dop_max": float(dop.max()) if dop.size else 0.0,
             "warnings": g["warnings"]}
    if diffs:
        stats["filters"] = {k: {"transmission": t, "mean_abs_difference": float(np.abs(d[mask]).mean())}
                            for k, (d, t) in diffs.items()}
    return stats
