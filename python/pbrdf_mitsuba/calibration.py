"""The calibration file: what ``pbrdf-calibrate``'s steps estimate and
``pbrdf-acquire --calibration`` uses (docs/CAPTURE.md, "Calibration").

A JSON object with ``"format": "pbrdf-calibration"`` and any of
``sphere_center`` (3 numbers, the capture's world frame), ``offsets_deg``
(the four optics' rotational offsets, in the order of ``capture.OPTICS``),
``intensity`` (band, as ``"550"``, → the light's intensity, positive) and
``light_positions`` (light id → its calibrated position, 3 numbers);
``steps`` records each step's result and the capture it came from.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from .capture import OPTICS, CaptureError

FORMAT = "pbrdf-calibration"


def _finite(v, n: int) -> bool:
    return (isinstance(v, list) and len(v) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v))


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
