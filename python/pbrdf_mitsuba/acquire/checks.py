"""The acquisition's consistency checks: the mistakes a lab makes in a
capture that would otherwise pass silently, caught from the capture and
its photographs themselves. Before the work: the lights' geometry (arm
angles in radians, a light that lights nothing the camera sees), values
that look like 8-bit codes, and a glossy sample's highlight against where
the lights put it (an arm's flipped sign). After it: the least squares'
residuals against the photographs' own pixel noise (nonlinear values,
wrong optics), values below zero beyond that noise (an over-subtracted
dark frame), the residuals against a stated noise model, and the measured
entries' passivity (a wrong scale or intensity).
"""

from __future__ import annotations

import numpy as np

from .. import capture as cap
from .backward import solve_points
from .photos import photo_theta_d, sphere_window, theta_d_ranges, usable

#: The least squares' residual variance, over the photographs' own pixel
#: noise, above which the report warns: a correct model leaves about 1
#: (measured 0.8–1.4 on the rig's renders), sRGB-encoded photographs 20–24.
RESIDUAL = 4.0
#: The fraction of a light's and band's values below zero by more than 3σ
#: of the pixel noise above which the report warns (a correct black level:
#: about 0.1 % of the dark settings' values).
NEGATIVE = 0.01
#: How far the χ² per degree of freedom against a stated noise model may
#: stray from 1 before the report warns.
NOISE_FIT = 2.0
#: The measured entries' directional albedo (θi up to 60°) above which
#: they reflect more than they receive: the report warns.
PASSIVE = 1.05
#: A glossy sample's brightest pixels, over the lit sphere's median, from
#: which its highlight locates the light; and how far (in sphere radii) the
#: highlight may lie from where the light's position puts it.
GLOSSY, HIGHLIGHT_OFF = 8.0, 0.25


def geometry(c: cap.Capture, center) -> None:
    """Refuses lights whose photographs cannot measure anything: every light
    within 1° of θd of the camera (arm angles in radians look so), or a
    light that lights no part of the sphere the camera sees."""
    ranges = theta_d_ranges(c, center)
    dark = [k for k, (lo, _) in ranges.items() if not np.isfinite(lo)]
    if dark:
        raise cap.CaptureError(f"{c.path}: light {dark[0]!r} lights no part of the sphere the camera sees (behind the "
                               "sphere, or inside its shadow): check its position or arm angle")
    td = np.degrees(max(photo_theta_d(c, center).values()))
    if td < 1.0:
        arms = [lt["arm_deg"] for lt in c.meta["lights"] if isinstance(lt, dict) and "arm_deg" in lt]
        hint = (" — the arm angles look like radians (all within ±2π): arm_deg is in degrees"
                if arms and max(abs(float(a)) for a in arms) <= 2 * np.pi else "")
        raise cap.CaptureError(f"{c.path}: every light is within {2 * td:.2g}° of the camera seen from the sphere (θd up "
                               f"to {td:.2g}°): the photographs measure retro-reflection only{hint}")


def levels(c: cap.Capture, images) -> list:
    """Warnings for float photographs (of ``images``, one per group) whose
    values are whole numbers from 0 to 255: 8-bit codes (gamma-encoded as a
    rule), not linear radiance."""
    out = []
    for im in images:
        raw = cap.read_image(c.folder / im.file, (c.camera.height, c.camera.width), c.path)
        v = raw.values
        if raw.full_scale is None and v.max() > 1 and v.max() <= 255 and (v == np.round(v)).all():
            out.append(f"{c.folder / im.file}: every value is a whole number from 0 to 255: 8-bit codes? (a capture's "
                       "photographs are linear radiance, or a camera's 16-bit counts; 8-bit images are gamma-encoded as "
                       "a rule)")
            break  # one is enough to say it
    return out


def highlights(c: cap.Capture, center, band: float, count: int = 5) -> dict:
    """For up to ``count`` lights (spread over θd), where the photographs'
    highlight lies against where the light's position puts it (the sphere
    point whose normal bisects the light and the camera), in pixels; for a
    glossy sample (its brightest pixels ``GLOSSY`` times the lit sphere's
    median) a highlight more than ``HIGHLIGHT_OFF`` sphere radii off is
    refused: the arm's sign or zero, or a light's position, is wrong."""
    cam = c.camera
    rows, cols = sphere_window(c, center)
    r_px = c.sphere_radius * cam.fx / np.linalg.norm(cam.position - center)
    td = photo_theta_d(c, center)
    order = sorted(td, key=td.get)
    picks = [order[int(k)] for k in np.unique(np.linspace(0, len(order) - 1, min(count, len(order))).round())]
    out = {}
    for lid in picks:
        ims = c.groups().get((lid, band), [])
        ok = usable(c, lid, center, [band], (rows, cols))
        if not ims or ok.sum() < 20:
            continue
        img = sum(c.exposure(im, (rows, cols)).radiance for im in ims) / len(ims)
        lit = img[ok]
        med = np.median(lit)
        if not (med > 0 and lit.max() > GLOSSY * med):
            continue  # not glossy enough for its highlight to locate the light
        x, *_ = solve_points(np.zeros(1), np.zeros(1), c.lights[lid], cam.position, center, c.sphere_radius)
        u, v, _ = cam.project(x)
        top = ok & (img >= 0.5 * lit.max())
        j, i = np.nonzero(top)
        w = img[top]
        seen = (float((w * (i + cols.start)).sum() / w.sum()), float((w * (j + rows.start)).sum() / w.sum()))
        off = float(np.hypot(seen[0] - u[0], seen[1] - v[0]))
        out[lid] = {"predicted": [float(u[0]), float(v[0])], "seen": list(seen), "pixels_off": off}
        if off > max(HIGHLIGHT_OFF * r_px, 3.0):
            raise cap.CaptureError(
                f"{c.path}: light {lid!r}: the sample's highlight is at pixel ({seen[0]:.0f}, {seen[1]:.0f}), {off:.0f} px "
                f"from where the light's position puts it ({u[0]:.0f}, {v[0]:.0f}; the sphere's radius is {r_px:.0f} px): "
                "is the arm's sign or zero flipped, or the light's position wrong? (a glossy sample's highlight lies "
                "where the sphere's normal bisects the light and the camera)")
    return out


def _state(arm: str, s) -> str:
    """An arm's state as the capture records it: the light's polarizer and QWP, the camera's QWP and polarizer."""
    names = ("polarizer", "QWP") if arm == "light" else ("QWP", "polarizer")
    return "(" + ", ".join(f"{n} {'out' if v is None else f'{v:g}°'}" for n, v in zip(names, s)) + ")"


def photo_warnings(c: cap.Capture, stats) -> list:
    """Warnings from the least squares of each light and band: residuals far
    above the photographs' own pixel noise, values below zero beyond it,
    settings photographed alike, residuals off a stated noise model."""
    out = []
    res = {k: v for k, v in stats["residual"].items() if v is not None}
    if res and max(res.values()) > RESIDUAL:
        k = max(res, key=res.get)
        n = sum(v > RESIDUAL for v in res.values())
        out.append(f"{n} of {len(res)} lights and bands (worst: {k}) leave least-squares residuals up to "
                   f"{res[k]:.3g}× the photographs' own pixel noise: the model does not describe the photographs — "
                   "values not linear (gamma-encoded, tone-mapped, clipped), or optics recorded wrong (angles, which "
                   "arm, the order of polarizer and retarder) — or the camera's noise is correlated between pixels "
                   "(in-camera denoising)")
    neg = {k: v for k, v in stats["negative"].items() if v is not None}
    if neg and max(neg.values()) > NEGATIVE:
        k = max(neg, key=neg.get)
        out.append(f"{neg[k]:.1%} of the values of {k} at the sphere are below zero by more than 3σ of the pixel noise "
                   "(a correct black level leaves about 0.1 %): is the black level, or the dark frame subtracted, too "
                   "high?")
    alike = {k: v for k, v in stats["alike"].items() if v}
    if alike:
        k = next(iter(alike))
        arm, s, t = alike[k][0]
        out.append(f"{len(alike)} of {len(stats['alike'])} lights and bands (e.g. {k}) photograph the {arm}'s "
                   f"states {_state(arm, s)} and {_state(arm, t)} alike through every state of the other arm, within the "
                   "pixel noise, though its other states photograph differently: the element did not move (a stuck "
                   "rotation stage), or does not act as recorded (the light's QWP before its polarizer leaves the "
                   "light linear whatever the QWP's angle); the least squares fits such photographs as well as "
                   "right ones, and the table is wrong")
    fits = {k: v for k, v in stats["fit"].items() if v is not None}
    if c.noise.stated and fits:
        for k in {min(fits, key=fits.get), max(fits, key=fits.get)}:
            if not 1 / NOISE_FIT <= fits[k] <= NOISE_FIT:
                out.append(f"light and band {k}: the least squares' residuals are {fits[k]:.3g}× what the noise model "
                           "predicts (χ² per degree of freedom): check camera.noise's gain and read noise, the optics' "
                           "angles and retardances, or the calibration; the standard errors assume the model")
    return out


def passivity(raw_path) -> tuple:
    """The measured entries' directional albedo at θi ≤ 60° (per band; the
    holes counted as zero, so a lower bound of the table's, free of what a
    fill makes up) and the warning where it exceeds ``PASSIVE``."""
    import os
    import tempfile

    from .. import table as tb
    from .. import tensor_file

    fields = tensor_file.read(raw_path)
    keep = {k: fields[k] for k in (*tb.GRID_FIELDS, "wvls")}
    fd, tmp = tempfile.mkstemp(suffix=".pbsdf", dir=os.path.dirname(os.path.abspath(raw_path)))
    os.close(fd)
    try:
        tensor_file.write(tmp, {**keep, "M": np.nan_to_num(fields["M"], nan=0.0)})
        a = tb.albedo(tb.load(tmp), thetas_deg=tuple(range(0, 61, 10)))
    finally:
        os.unlink(tmp)
    worst = max(a["per_band"], key=lambda b: b["max"])
    if worst["max"] <= PASSIVE:
        return a, []
    return a, [f"the measured entries alone reflect {worst['max']:.3g}× the light they receive (directional albedo at "
               f"θi = {worst['at_theta_i']:g}°, {worst['band']:g} nm, holes counted as zero; a passive material ≤ 1): "
               "check each image's scale, the light's intensity (calibrate radiometric), the units of lengths, and "
               "whether the photographs hold 8-bit codes or counts instead of radiance"]
