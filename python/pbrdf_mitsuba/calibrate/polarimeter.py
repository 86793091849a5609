"""The polarimeter calibrated as polarimetry labs do: the eigenvalue
calibration method (ECM) from straight-through photographs of the light —
sphere removed, the light's arm opposite the camera — with air and
reference samples (polarizers, a retarder) between the arms
(``polarimetry.eigenvalue_calibration``). It recovers, per band, the light
optics' Stokes vectors and the camera optics' first rows as functions of
the retarders' angles without modelling the elements: their retardance,
diattenuation and offsets are all in them. The acquisition then uses them
instead of the ideal elements.

The same photographs of air also fit the ideal elements' model — each QWP's
retardance per band, and the QWPs' and the camera polarizer's angles
relative to the light polarizer — which a capture of the sample alone cannot
(``optics``: a retardance error is a linear map of the settings' Stokes
vectors that every pixel's Mueller matrix absorbs, with no residual): the
step reports them against the capture's recorded values.

The reference file (docs/CAPTURE.md, "Calibrating the polarimeter"):
``{"format": "pbrdf-polarimeter-reference", "version": 1, "camera":
{"saturation", "black_level"}, "region": {"x", "y", "width", "height"},
"samples": [{"id", "kind", "angle_deg"}], "images": [{"file", "sample",
"band", the four optics angles, "scale"}]}``.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from .. import capture as cap
from .. import polarimetry as pm
from ._fit import least_squares

FORMAT = "pbrdf-polarimeter-reference"
KINDS = ("air", "polarizer", "retarder")
#: A fitted QWP retardance this far from the capture's recorded one is a warning.
RETARDANCE_WARN_DEG = 1.0


def _reference(path) -> dict:
    """Reads and checks a reference file; per band, per sample, the
    settings' (optics, radiance averaged over the region) in file order."""
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / "reference.json"
    path = path.resolve()
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise cap.CaptureError(f"{path}: not a readable polarimeter reference ({e})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT or d.get("version") != 1:
        raise cap.CaptureError(f"{path}: not a polarimeter reference (expected \"format\": \"{FORMAT}\", "
                               "\"version\": 1)")
    try:
        with cap._Section("camera"):
            cam = d.get("camera") or {}
            black = float(cam.get("black_level", 0.0))
            sat = cap._levels(cam.get("saturation"), black)
        with cap._Section("region"):
            r = d.get("region")
            region = (slice(None), slice(None)) if r is None else (
                slice(int(r["y"]), int(r["y"]) + int(r["height"])), slice(int(r["x"]), int(r["x"]) + int(r["width"])))
            if r is not None and not (int(r["x"]) >= 0 and int(r["y"]) >= 0 and int(r["width"]) > 0
                                      and int(r["height"]) > 0):
                raise ValueError("x and y must be non-negative, width and height positive")
        samples = {}
        for k, s in enumerate(d["samples"]):
            with cap._Section(f"samples[{k}]"):
                if s["kind"] not in KINDS:
                    raise ValueError(f"kind {s['kind']!r} is not one of {', '.join(KINDS)}")
                if str(s["id"]) in samples:
                    raise ValueError(f"id {s['id']!r} appears twice")
                ang = None if s["kind"] == "air" else float(s["angle_deg"])
                samples[str(s["id"])] = (s["kind"], ang)
        groups = {}
        for k, im in enumerate(d["images"]):
            with cap._Section(f"images[{k}] ({im.get('file') if isinstance(im, dict) else repr(im)})"):
                if str(im["sample"]) not in samples:
                    raise ValueError(f"unknown sample {im['sample']!r}")
                optics = tuple(None if im[n] is None else float(im[n]) for n in cap.OPTICS)
                scale = float(im.get("scale", 1.0))
                if not (scale > 0 and np.isfinite(scale)):
                    raise ValueError("scale must be positive")
                key = (float(im["band"]), str(im["sample"]))
                groups.setdefault(key, {}).setdefault(optics, []).append((path.parent / str(im["file"]), scale))
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, cap.CaptureError):
            raise
        what = f"missing field {e}" if isinstance(e, KeyError) else str(e)
        raise cap.CaptureError(f"{path}: {what}") from None
    out = {}
    for (band, sid), sets in groups.items():
        vals = []
        for optics, files in sets.items():
            got = []
            for f, scale in files:
                raw = cap.read_image(f, None, path)
                v = raw.values[region]
                if v.size == 0:
                    raise cap.CaptureError(f"{path}: the region lies outside {f} ({raw.values.shape[1]} × "
                                           f"{raw.values.shape[0]} pixels)")
                level = raw.full_scale if sat is None else (sat if raw.full_scale is None else min(sat, raw.full_scale))
                if level is None or (v < np.float32(level)).all():
                    got.append((v.mean() - black) * scale)
            if not got:
                raise cap.CaptureError(f"{path}: sample {sid!r} at {band:g} nm, optics {optics}: every exposure "
                                       f"saturates in the region ({', '.join(str(f) for f, _ in files)})")
            vals.append((optics, float(np.mean(got))))
        out.setdefault(band, {})[sid] = vals
    return {"path": path, "samples": samples, "bands": out}


def _angles(path, band, sid, vals):
    """The light's and camera's QWP angles and the polarizers' (fixed) of a sample's settings."""
    o = np.array([[np.nan if x is None else x for x in opt] for opt, _ in vals])
    if np.isnan(o).any() or np.ptp(o[:, 0]) > 1e-6 or np.ptp(o[:, 3]) > 1e-6:
        raise cap.CaptureError(f"{path}: sample {sid!r} at {band:g} nm: the eigenvalue calibration is of a "
                               "rotating-retarder polarimeter (both polarizers fixed, both QWPs in the beam): every "
                               "image needs the four optics angles, with the polarizers' the same throughout")
    return o[:, 1], o[:, 2], float(o[0, 0]), float(o[0, 3])


def _elements(air, retardance):
    """The ideal elements fitted to air's intensities, one band per entry of
    ``air`` (band → (optics, f)): the light QWP's, camera QWP's and camera
    polarizer's angles relative to the light polarizer (degrees) and each
    band's retardances (light, camera), with the fit's rms misfit relative
    to the mean intensity."""
    bands = list(air)
    rows = {b: [o for o, _ in air[b]] for b in bands}
    f = {b: np.array([v for _, v in air[b]]) for b in bands}

    def res(p):
        out = []
        for k, b in enumerate(bands):
            d = np.array([pm.optics_row(o, p[3 + 3 * k:5 + 3 * k], (0.0, p[0], p[1], p[2])) for o in rows[b]])
            pred = np.exp(p[5 + 3 * k]) * d.reshape(-1, 4, 4).trace(axis1=1, axis2=2)  # air: a·p
            out.append((pred - f[b]) / f[b].mean())
        return np.concatenate(out)

    p0 = [0.0, 0.0, 0.0]
    for b in bands:
        d = np.array([pm.optics_row(o, retardance[b], (0.0,) * 4) for o in rows[b]])
        p0 += [*retardance[b], float(np.log(f[b].mean() / d.reshape(-1, 4, 4).trace(axis1=1, axis2=2).mean()))]
    p, r = least_squares(res, p0, iterations=100)
    return {"qwp_offsets_deg": {"light_qwp_deg": float(p[0]), "camera_qwp_deg": float(p[1])},
            "camera_polarizer_offset_deg": float(p[2]),
            "retardance_deg": {format(b, "g"): [float(p[3 + 3 * k]), float(p[4 + 3 * k])] for k, b in enumerate(bands)},
            "misfit": float(np.sqrt(np.mean(r ** 2)))}


def polarimeter(reference, capture=None) -> dict:
    """The calibration's ``polarimeter`` (band → ``pm.Polarimeter.to_dict``)
    from a reference file, with each band's fitted reference samples and
    misfit, and the ideal elements fitted to air (``_elements``). With
    ``capture`` (loaded), the bands it needs must all be calibrated, with
    its polarizer angles, and its recorded retardances are compared."""
    ref = _reference(reference)
    path = ref["path"]
    order = list(ref["samples"])
    air_ids = [s for s in order if ref["samples"][s][0] == "air"]
    out, per_band, air = {}, {}, {}
    for band, got in sorted(ref["bands"].items()):
        missing = [s for s in order if s not in got]
        if missing:
            raise cap.CaptureError(f"{path}: no images of {', '.join(missing)} at {band:g} nm")
        samples, pols = [], set()
        for sid in sorted(order, key=lambda s: ref["samples"][s][0] != "air"):  # air first, then the file's order
            kind, ang = ref["samples"][sid]
            ql, qc, pl, pc = _angles(path, band, sid, got[sid])
            pols.add((pl, pc))
            samples.append((kind, ang, ql, qc, np.array([v for _, v in got[sid]])))
        if len(pols) > 1:
            raise cap.CaptureError(f"{path}: at {band:g} nm the samples were photographed with different polarizer "
                                   f"angles {sorted(pols)}: the polarizers must stay fixed")
        try:
            r = pm.eigenvalue_calibration(samples, f"{path}: {band:g} nm")
        except ValueError as e:
            raise cap.CaptureError(str(e)) from None
        # One factor for the unknown brightness of the light seen straight through:
        # air's mean intensity as the ideal elements would give it.
        (pl, pc), = pols
        ideal = np.mean([pm.optics_row((pl, a, b, pc), (90.0, 90.0)).reshape(4, 4).trace()
                         for a, b in zip(samples[0][2], samples[0][3])])
        g = r["generator"] * ideal / samples[0][4].mean()
        out[format(band, "g")] = pm.Polarimeter(g, r["analyzer"], pl, pc).to_dict()
        per_band[format(band, "g")] = {"samples": r["samples"], "misfit": r["misfit"], "separation": r["separation"]}
        air[band] = [(opt, v) for opt, v in got[air_ids[0]]]
    recorded = {b: (90.0, 90.0) for b in air}
    if capture is not None:
        lacking = [b for b in capture.bands if format(b, "g") not in out]
        if lacking:
            raise cap.CaptureError(f"{path}: no reference photographs at {', '.join(f'{b:g}' for b in lacking)} nm, "
                                   f"which the capture {capture.path} has")
        recorded.update({b: capture.retardance[b] for b in air if b in capture.retardance})
    elements = _elements(air, recorded)
    warnings = []
    for b, (rl, rc) in elements["retardance_deg"].items():
        for arm, got_, rec in (("light", rl, recorded[float(b)][0]), ("camera", rc, recorded[float(b)][1])):
            if abs(got_ - rec) > RETARDANCE_WARN_DEG:
                warnings.append(f"the {arm} QWP's retardance at {b} nm is {got_:.2f}°, recorded {rec:g}°")
    return {"polarimeter": out, "bands": per_band, "elements": elements, "warnings": warnings,
            "reference": str(path)}
