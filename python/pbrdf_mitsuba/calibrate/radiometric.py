"""Radiometric calibration from a capture (paper §6): the light's intensity
per band from a capture of a diffuse reference sphere of known albedo (the
paper: 99 % Spectralon). Per lit pixel, M₀₀ = (ρ/π)·cos θi·I/d², so I is
the median over pixels of M₀₀·π·d²/(ρ·cos θi), with M₀₀ reconstructed at
unit intensity: the first row of the settings' pseudo-inverse applied to
their radiances, accumulated photograph by photograph (the other 15
entries are never needed). A pixel that lacks a setting (every exposure
of it saturated) is left out: the median needs none of them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import capture as cap
from .. import geometry as geo
from ..acquire.photos import (design, interior, optics_rows, pixel_geometry, require_center, setting_planes, settings,
                              sphere_window, usable)


#: The largest spread (interquartile range over the median) of a diffuse
#: reference's intensity estimates over its pixels: real Spectralon through
#: the rig measures 31 % (it is not Lambertian at 60°), a gold sphere 250 %.
DIFFUSE_IQR = 0.75


@dataclasses.dataclass(frozen=True)
class LightEstimates:
    """One light position's per-pixel estimates of the intensity, every
    band's: a job of the engine (``jobs.map_calls``)."""

    c: cap.Capture
    light: str
    center: tuple
    albedo: float
    max_angle_deg: float
    optics: object

    @property
    def key(self) -> str:
        return f"light {self.light}"


def light_estimates(job: LightEstimates) -> tuple:
    """Per band of the light, M₀₀·π·d²/(ρ·cos θi) at its usable pixels with
    θi and θo below the largest angle; and this process's peak memory."""
    from ..jobs import peak_memory

    c, center, pos = job.c, np.asarray(job.center), job.c.lights[job.light]
    groups = c.groups()
    cmax = np.cos(np.radians(job.max_angle_deg))
    window = sphere_window(c, center)  # the geometry and the photographs cropped to the sphere
    x, n, a, v, _ = pixel_geometry(c, pos, center, window)  # once per light, for every band
    lit = (geo.dot(n, a) > cmax) & (geo.dot(n, v) > cmax)
    inside = interior(c, pos, center, window=window)
    est = {}
    for b in (b for b in c.bands if (job.light, b) in groups):
        sets = settings(c, job.light, b, groups[(job.light, b)])
        design(c, job.light, b, job.optics, sets)  # refused where the settings do not determine M
        row = np.linalg.pinv(optics_rows(c, job.light, b, sets, job.optics))[0]
        m00, every = 0.0, True
        for k, (f, has) in enumerate(setting_planes(c, sets, window)):
            m00, every = m00 + row[k] * f, every & has
        ok = usable(c, job.light, center, [b], window, inside).ravel() & lit & np.ravel(every)
        d2 = ((pos[:, None] - x[:, ok]) ** 2).sum(0)
        est[b] = np.ravel(m00)[ok] * np.pi * d2 / (job.albedo * geo.dot(n[:, ok], a[:, ok]))
    return est, peak_memory()


def radiometric(c: cap.Capture, albedo: float = 0.99, center=None, max_angle_deg: float = 60.0,
                optics=(0.0, 0.0, 0.0, 0.0), workers: int = 0, scheduler: str | None = None, scratch=None) -> dict:
    """The light's intensity per band from a capture of a diffuse sphere of
    albedo ``albedo``, over interior pixels with θi and θo below
    ``max_angle_deg`` (a real reference is least Lambertian at grazing
    angles), with the optics as calibrated (``photos.optics_rows``). Each
    light's photographs are a job of the engine: in this process, in
    ``workers`` processes or on the Dask ``scheduler`` (``scratch``: where
    their results go, ``jobs.map_calls``); the result's
    ``peak_memory_bytes`` is the largest of theirs."""
    from .. import jobs

    if not 0 < albedo <= 1:
        raise ValueError(f"albedo must be in (0, 1], got {albedo:g}")
    center = tuple(float(x) for x in require_center(c, center))
    out, spread, used = {}, {}, {}
    groups = c.groups()
    todo = [LightEstimates(c, lid, center, albedo, max_angle_deg, optics) for lid in c.lights
            if any((lid, b) in groups for b in c.bands)]
    results = jobs.map_calls(light_estimates, todo, workers, scheduler, scratch)
    est = {b: [r[b] for r, _ in results if b in r] for b in c.bands}
    peak = max((p for _, p in results), default=0)
    for b in c.bands:
        e = np.concatenate(est[b]) if est[b] else np.zeros(0)
        if e.size < 10:
            raise cap.CaptureError(f"{c.path}: {e.size} usable pixels at {b:g} nm: too few for a radiometric scale")
        q1, med, q3 = np.quantile(e, [0.25, 0.5, 0.75])
        if not (med > 0 and (q3 - q1) / med <= DIFFUSE_IQR):
            raise cap.CaptureError(f"{c.path}: at {b:g} nm the reference's M00·π·d²/(albedo·cos θi) spreads over "
                                   f"{(q3 - q1) / abs(med):.0%} of its median (interquartile range; a diffuse reference "
                                   f"at most {DIFFUSE_IQR:.0%}): not a diffuse reference — photograph one (e.g. "
                                   "Spectralon) for the radiometric calibration")
        out[format(b, "g")], spread[format(b, "g")], used[format(b, "g")] = float(med), float((q3 - q1) / med), int(e.size)
    return {"intensity": out, "relative_iqr": spread, "pixels": used, "albedo": albedo, "peak_memory_bytes": peak}
