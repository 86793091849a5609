"""The calibration file: what ``pbrdf-calibrate``'s steps estimate and
``pbrdf-acquire --calibration`` uses (docs/CAPTURE.md, "Calibration").

A JSON object with ``"format": "pbrdf-calibration"`` and any of
``sphere_center`` (3 numbers, the capture's world frame), ``offsets_deg``
(the four optics' rotational offsets, in the order of ``capture.OPTICS``),
``intensity`` (band, as ``"550"``, → the light's intensity, positive),
``light_positions`` (light id → its calibrated position, 3 numbers),
``registration`` (image file, as in capture.json, → its homography,
``registration``; replacing the capture's) and
``polarimeter`` (band → the eigenvalue-calibrated generator and analyzer,
``polarimetry.Polarimeter``; where present, the acquisition uses them
instead of the ideal elements and ``offsets_deg``);
``steps`` records each step's result and the capture it came from.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from . import geometry as geo
from . import registration
from .capture import OPTICS, CaptureError
from .polarimetry import Polarimeter

FORMAT = "pbrdf-calibration"


def _finite(v, n: int) -> bool:
    return (isinstance(v, list) and len(v) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v))


def _entries(path, d, key, what, check, name) -> None:
    """Refuses ``d[key]`` unless it maps names to values ``check`` accepts."""
    if key not in d:
        return
    if not isinstance(d[key], dict):
        raise CaptureError(f"{path}: {key} must map {what}")
    for k, v in d[key].items():
        try:
            check(v)
        except (KeyError, TypeError, ValueError) as e:
            raise CaptureError(f"{path}: {key} at {name.format(k)}: {e}") from None


def load(path, bands=None) -> dict:
    """Reads and checks a calibration file; with ``bands``, the intensity
    of each of them is required (when the file has intensities at all)."""
    path = pathlib.Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"{path}: not a readable calibration file ({e})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise CaptureError(f"{path}: not a calibration file (expected \"format\": \"{FORMAT}\")")
    if "offsets_deg" in d and not _finite(d["offsets_deg"], 4):
        raise CaptureError(f"{path}: offsets_deg must be 4 finite angles ({', '.join(OPTICS)})")
    if "sphere_center" in d and not _finite(d["sphere_center"], 3):
        raise CaptureError(f"{path}: sphere_center must be 3 finite numbers")
    if "light_positions" in d:
        lp = d["light_positions"]
        if not (isinstance(lp, dict) and all(_finite(v, 3) for v in lp.values())):
            raise CaptureError(f"{path}: light_positions must map light ids to 3 finite numbers")
    _entries(path, d, "registration", "image files to 3 × 3 homographies", registration.parse, "{}")
    _entries(path, d, "polarimeter", 'bands ("550") to a generator and an analyzer', Polarimeter.from_dict, "{} nm")
    if "polarimeter" in d:
        pol = d["polarimeter"]
        for b in bands or ():
            if format(b, "g") not in pol:
                raise CaptureError(f"{path}: no polarimeter calibration at {b:g} nm")
    if "intensity" in d:
        it = d["intensity"]
        if not isinstance(it, dict):
            raise CaptureError(f"{path}: intensity must map bands (\"550\") to the light's intensity")
        for key, v in it.items():
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0):
                raise CaptureError(f"{path}: the light intensity at {key} nm must be positive, got {v!r}")
        for b in bands or ():
            if format(b, "g") not in it:
                raise CaptureError(f"{path}: no light intensity for {b:g} nm")
    return d


def load_or_new(path) -> dict:
    """The calibration file at ``path`` to add a step's result to (checked), or a new one."""
    path = pathlib.Path(path)
    return load(path) if path.exists() else {"format": FORMAT}


def write(path, d: dict) -> None:
    """Writes ``d`` atomically (a reader never sees half a file)."""
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(d, indent=1, default=lambda v: np.asarray(v).tolist()))
    tmp.replace(path)


def apply_lights(c, cal: dict, where) -> None:
    """Replaces the capture ``c``'s light positions by the calibration's
    (``light_positions``), refusing one that names a light the capture lacks."""
    lp = cal.get("light_positions") or {}
    unknown = sorted(set(lp) - set(c.lights))
    if unknown:
        raise CaptureError(f"{where}: light_positions names lights the capture {c.path} lacks: {', '.join(unknown)}")
    c.lights.update({k: np.asarray(v, np.float64) for k, v in lp.items()})


def optics_model(c, cal: dict, bands):
    """What the design rows of ``c``'s images are made from: a band →
    ``Polarimeter`` map (the analyzer turned into the camera's Stokes frames:
    the calibration's frame is the light optics' on the line from the light
    to the camera, which a rolled camera's differs from), or the ideal
    elements' four offsets (degrees)."""
    if "polarimeter" not in cal:
        return tuple(cal.get("offsets_deg", (0.0,) * 4))
    d = -c.camera.rotation[2][:, None]  # straight through: the light's beam along the camera's axis
    turn = geo.rotator(d, geo.horizontal_frame_x(d), c.camera.stokes_x(d))[0]
    out = {}
    for b in bands:
        p = Polarimeter.from_dict(cal["polarimeter"][format(b, "g")])
        out[b] = Polarimeter(p.generator, turn @ p.analyzer, p.light_polarizer_deg, p.camera_polarizer_deg)
    return out


def registered(cal: dict, c, where) -> tuple:
    """The calibration's homographies as (image file, 9 floats) pairs,
    refusing one that names an image the capture lacks."""
    reg = cal.get("registration") or {}
    unknown = sorted(set(reg) - {im.file for im in c.images})
    if unknown:
        raise CaptureError(f"{where}: registration names images the capture {c.path} lacks: {', '.join(unknown)}")
    return tuple(sorted((f, registration.parse(h)) for f, h in reg.items()))


def apply_registration(c, pairs) -> None:
    """Gives the capture ``c``'s images the homographies of ``pairs`` (``registered``)."""
    h = dict(pairs)
    c.images[:] = [dataclasses.replace(im, homography=h[im.file]) if im.file in h else im for im in c.images]
