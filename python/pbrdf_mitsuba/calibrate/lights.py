"""The lights' effective positions from photographs of a mirror (chrome)
sphere (paper §6: the light's position on the arm, validated by the
highlights it predicts on a chrome sphere).

Per light, the highlight's centre (sub-pixel: a Gaussian through the peak
pixel and its neighbours) against where a position puts it: the
sphere point whose normal bisects the directions to the light and to the
camera. Lights on an arm (every light of the capture given by ``arm_deg``)
are fitted to the arm's model — its zero offset, its effective distance
(the virtual source's; near the recorded one unless the highlights'
parallax demands otherwise) and the tilt of its axis — with the arm's recorded
sign and, to tell a flipped sign apart, the opposite one; lights given by
positions are each turned (their distance kept: a single sphere's highlight
does not see it) until their highlight fits. An arm whose model misses the
highlights is refused with what does fit.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import capture as cap
from .. import geometry as geo
from ..acquire.backward import solve_points
from ..acquire.photos import require_center, sphere_window
from ._fit import least_squares

#: A single sphere's highlights see a light's distance only through
#: parallax: the arm's fitted distance costs as much as 1 px of
#: reprojection per this fraction away from the recorded one.
DISTANCE_PRIOR = 0.05
#: A highlight's peak over the sphere's median: below it no highlight is
#: found (a mirror sphere's is thousands of times brighter).
PEAK = 20.0


def highlight(img, on_sphere):
    """The highlight's centre (u, v) in ``img`` over the pixels
    ``on_sphere``, or None where none stands out: sub-pixel, by the
    parabola through the logarithms of the peak pixel and its neighbours in
    each direction (exact for a Gaussian spot; a mirror sphere's highlight
    spans a few pixels)."""
    vals = np.where(on_sphere, img, -np.inf)
    j, i = np.unravel_index(np.argmax(vals), vals.shape)
    peak = vals[j, i]
    med = np.median(img[on_sphere])
    if not (peak > 0 and peak > PEAK * max(med, 0.0)):
        return None
    floor = 1e-6 * peak  # a neighbour at zero: the spot ends within the pixel

    def offset(lo, hi):
        a, b, c = np.log(max(lo, floor)), np.log(peak), np.log(max(hi, floor))
        den = a - 2 * b + c
        return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0
    h, w = img.shape
    du = offset(vals[j, i - 1], vals[j, i + 1]) if 0 < i < w - 1 else 0.0
    dv = offset(vals[j - 1, i], vals[j + 1, i]) if 0 < j < h - 1 else 0.0
    return float(i + du), float(j + dv)


def predicted(c: cap.Capture, center, positions: dict) -> dict:
    """Where each light's highlight lies on the sphere's image: (u, v)."""
    out = {}
    for lid, pos in positions.items():
        x, *_ = solve_points(np.zeros(1), np.zeros(1), np.asarray(pos, np.float64), c.camera.position, center,
                             c.sphere_radius)
        u, v, _ = c.camera.project(x)
        out[lid] = (float(u[0]), float(v[0]))
    return out


def _arm_frame(c: cap.Capture, center):
    to_cam = c.camera.position - center
    base = geo.normalize((to_cam - (to_cam @ geo.UP) * geo.UP)[:, None])[:, 0]
    return base, np.cross(geo.UP, base)


def arm_positions(c: cap.Capture, center, arms: dict, p, sign: float) -> dict:
    """Positions of the lights ``arms`` (id → arm angle, degrees) on the arm
    ``p`` = (zero offset in degrees, distance, tilts of its axis toward the
    camera and sideways in degrees), turning with ``sign``."""
    base, side = _arm_frame(c, center)
    a0, d, t1, t2 = p
    rot = _rotation(side, np.radians(t1)) @ _rotation(base, np.radians(t2))
    out = {}
    for lid, alpha in arms.items():
        a = np.radians(sign * alpha + a0)
        out[lid] = center + d * rot @ (np.cos(a) * base + np.sin(a) * side)
    return out


def _rotation(axis, angle):
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@dataclasses.dataclass(frozen=True)
class Highlight:
    """One light's highlight on the sphere (``light_highlight``): a job of
    the engine (``jobs.map_calls``)."""

    c: cap.Capture
    light: str
    center: tuple
    band: float

    @property
    def key(self) -> str:
        return f"light {self.light}"


def light_highlight(job: Highlight) -> tuple:
    """The light's highlight (u, v) in its photographs at the band (their
    mean: a setting the optics nearly extinguish is helped by the others),
    or None where none stands out; and this process's peak memory."""
    from ..jobs import peak_memory

    c, center, cam = job.c, np.asarray(job.center), job.c.camera
    ims = c.groups().get((job.light, job.band), [])
    if not ims:
        return None, peak_memory()
    rows, cols = window = sphere_window(c, center)  # the photographs cropped to the sphere: the rest is never read
    j, i = np.meshgrid(np.arange(cam.height)[rows], np.arange(cam.width)[cols], indexing="ij")
    _, hit = geo.sphere_hit(cam.position, cam.rays(i.ravel(), j.ravel()), center, c.sphere_radius)
    h = highlight(sum(c.exposure(im, window).radiance for im in ims) / len(ims), hit.reshape(j.shape))
    return (None if h is None else (h[0] + cols.start, h[1] + rows.start)), peak_memory()


def lights(c: cap.Capture, center=None, band=None, workers: int = 0, scheduler: str | None = None,
           scratch=None) -> dict:
    """The lights' calibrated positions (``light_positions``: id → [x, y,
    z]) from a capture of a mirror sphere, with each light's reprojection
    error in pixels as recorded and as calibrated. Each light's highlight
    is a job of the engine: in this process, in ``workers`` processes or on
    the Dask ``scheduler`` (``scratch``: where their results go); the
    result's ``peak_memory_bytes`` is the largest of theirs."""
    from .. import jobs

    center = require_center(c, center)
    band = c.bands[0] if band is None else band
    cam = c.camera
    r_px = c.sphere_radius * cam.fx / np.linalg.norm(cam.position - center)
    tol = max(2.0, 0.05 * r_px)
    found = jobs.map_calls(light_highlight, [Highlight(c, lid, tuple(float(x) for x in center), band)
                                             for lid in c.lights], workers, scheduler, scratch)
    seen = {lid: h for lid, (h, _) in zip(c.lights, found) if h is not None}
    missing = [lid for lid in c.lights if lid not in seen]
    if len(seen) < 2:
        raise cap.CaptureError(f"{c.path}: a highlight stands out on the sphere for {len(seen)} of {len(c.lights)} lights "
                               f"at {band:g} nm: calibrating the lights needs photographs of a mirror (chrome) sphere")
    obs = np.array([seen[k] for k in seen])
    error = lambda pos: np.hypot(*(np.array([predicted(c, center, pos)[k] for k in seen]) - obs).T)
    recorded = error({k: c.lights[k] for k in seen})
    arms = {str(lt["id"]): float(lt["arm_deg"]) for lt in c.meta["lights"] if "arm_deg" in lt}
    out = {"band": band, "lights_seen": len(seen), "lights_without_highlight": missing,
           "radius_px": float(r_px), "tolerance_px": float(tol), "peak_memory_bytes": max((p for _, p in found), default=0),
           "recorded_px": {k: float(e) for k, e in zip(seen, recorded)}}
    if len(arms) == len(c.lights):
        d0 = float(np.median([lt["distance"] for lt in c.meta["lights"]]))
        fits = {}
        for sign in (1.0, -1.0):
            def res(p, sign=sign):
                pos = arm_positions(c, center, {k: arms[k] for k in seen}, p, sign)
                px = (np.array([predicted(c, center, pos)[k] for k in seen]) - obs).ravel()
                return np.r_[px, (p[1] / d0 - 1) / DISTANCE_PRIOR]  # the distance's prior: 1 px² per DISTANCE_PRIOR
            p, r = least_squares(res, [0.0, d0, 0.0, 0.0])
            fits[sign] = (p, float(np.sqrt((r[:-1] ** 2).reshape(-1, 2).sum(1).mean())))
        p, rms = fits[1.0]
        if rms > tol:
            flipped = fits[-1.0][1]
            why = (f"with the arm's sign flipped they fit within {flipped:.2g} px: the arm turns the other way (negate "
                   "arm_deg)" if flipped <= tol else
                   "nor with the sign flipped" + (" — the arm angles look like radians (all within ±2π): arm_deg is in "
                                                  "degrees" if max(abs(a) for a in arms.values()) <= 2 * np.pi else ""))
            raise cap.CaptureError(f"{c.path}: the arm's model misses the mirror sphere's highlights by {rms:.3g} px "
                                   f"(rms; tolerance {tol:.2g} px); {why}")
        pos = arm_positions(c, center, arms, p, 1.0)
        out["model"] = {"kind": "arm", "zero_offset_deg": float(p[0]), "distance": float(p[1]),
                        "tilt_deg": [float(p[2]), float(p[3])]}
    else:  # free positions: each light turned about the sphere's centre, its distance kept
        pos = dict(c.lights)
        for k in seen:
            q = c.lights[k] - center
            e1 = geo.normalize(np.cross(q, geo.UP)[:, None])[:, 0]
            e2 = geo.normalize(np.cross(e1, q)[:, None])[:, 0]

            def res(t, k=k, q=q, e1=e1, e2=e2):
                turned = _rotation(e2, np.radians(t[0])) @ _rotation(e1, np.radians(t[1])) @ q
                return np.array(predicted(c, center, {k: center + turned})[k]) - np.array(seen[k])
            t, _ = least_squares(res, [0.0, 0.0])
            pos[k] = center + _rotation(e2, np.radians(t[0])) @ _rotation(e1, np.radians(t[1])) @ q
        out["model"] = {"kind": "free"}
    calibrated = error({k: pos[k] for k in seen})
    out["calibrated_px"] = {k: float(e) for k, e in zip(seen, calibrated)}
    out["rms_px"] = float(np.sqrt((calibrated ** 2).mean()))
    out["light_positions"] = {k: [float(x) for x in v] for k, v in pos.items()}
    return out
