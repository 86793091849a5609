"""``python -m pbrdf_mitsuba.calibrate STEP CAPTURE --out CALIBRATION``
(``pbrdf-calibrate``): calibration of a capture (paper §6), each step adding
its result to the calibration file that ``pbrdf-acquire --calibration`` reads.

    sphere CAPTURE --out CAL            the sphere's centre from the capture's silhouette image
    radiometric CAPTURE --out CAL       the light's intensity per band from a diffuse reference sphere
    optics CAPTURE --out CAL            the rotational offsets of the polarizers and QWPs
    lights CAPTURE --out CAL            the lights' positions from a mirror sphere's highlights
    polarimeter REFERENCE --out CAL     the light's and camera's optics from straight-through photographs of
                                        reference samples (eigenvalue calibration), and the QWPs' retardances
    registration CAPTURE --board 7x5 --out CAL
                                        each photograph's homography from a checkerboard in view

A step keeps what the file already holds from other steps (and uses its
sphere centre); bad input gets one line naming the file and exit status 2."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from .._cli import Parser, command_name, run


def _board(s: str) -> tuple:
    try:
        cols, rows = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected columns x rows of inner corners, such as 7x5, got {s!r}") from None
    if cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError("a board has at least 2 x 2 inner corners")
    return cols, rows


def _region(s: str) -> tuple:
    try:
        x, y, w, h = (int(v) for v in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,width,height in pixels, got {s!r}") from None
    if x < 0 or y < 0 or w < 8 or h < 8:
        raise argparse.ArgumentTypeError("x and y non-negative, width and height at least 8 pixels")
    return x, y, w, h


def parser() -> Parser:
    ap = Parser(prog=command_name("pbrdf_mitsuba.calibrate"), description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="step", required=True, parser_class=Parser)
    for name, text in (("sphere", "the sphere's centre from the capture's silhouette image and radius"),
                       ("radiometric", "the light's intensity per band from a capture of a diffuse sphere of known "
                                       "albedo"),
                       ("optics", "the rotational offsets of the light and camera polarizers and QWPs, from a capture "
                                  "of a polarizing sphere with more than 16 settings per light and band"),
                       ("lights", "the lights' effective positions from a capture of a mirror (chrome) sphere: its "
                                  "highlights fitted to the arm's model, or each light turned"),
                       ("polarimeter", "the light's and the camera's optics per band, by the eigenvalue calibration "
                                       "method, from straight-through photographs of the light through air and "
                                       "reference samples (a polarizer, a retarder); with the QWPs' retardances "
                                       "fitted"),
                       ("registration", "each photograph's registration to the camera model's pixels (the retarders' "
                                        "refraction shifts the image with their angles), from a checkerboard in "
                                        "view")):
        p = sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".")
        if name == "polarimeter":
            p.add_argument("capture", metavar="reference",
                           help="the reference photographs' folder or its reference.json")
            p.add_argument("--for-capture", default=None,
                           help="the capture the calibration is for: its bands must all be calibrated, and its "
                                "recorded retardances are compared with the fitted ones")
        else:
            p.add_argument("capture", help="the capture's folder or its capture.json")
        p.add_argument("--out", required=True, help="the calibration file to write (its other steps' results are kept)")
        if name == "registration":
            p.add_argument("--board", required=True, type=_board,
                           help="the checkerboard's inner corners, columns x rows, as OpenCV counts them (7x5)")
            p.add_argument("--region", type=_region, default=None,
                           help="x,y,width,height: where the board is in the photographs (default: anywhere)")
            p.add_argument("--reference", default=None,
                           help="the photograph whose pixels the camera model describes (default: the first)")
            p.add_argument("--model", choices=("translation", "affine", "homography"), default="translation",
                           help="what is fitted to the corners (default translation: a plate before the lens "
                                "shifts the image as a whole; a small board determines the others' further "
                                "terms poorly away from it)")
        if name == "radiometric":
            p.add_argument("--albedo", type=float, default=0.99, help="the reference's albedo (99 %% Spectralon: 0.99)")
            p.add_argument("--max-angle", type=float, default=60.0,
                           help="use pixels with incidence and exitance below this angle (degrees)")
        if name == "optics":
            p.add_argument("--search", type=float, default=5.0, help="largest offset searched (degrees)")
        if name in ("radiometric", "optics", "lights"):
            p.add_argument("--workers", type=int, default=0, help="local worker processes, a light each (0: in this process)")
            p.add_argument("--scheduler", default=None, help="a Dask scheduler's address: run the lights there")
        if name == "lights":
            p.add_argument("--band", type=float, help="the band whose photographs to use (default: the first)")
        p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    return ap


def calibrate(step: str, capture, out, **kw) -> dict:
    """Runs one step and writes its result into ``out``; returns the result."""
    from .. import calibration
    from .. import capture as cap

    cal = calibration.load_or_new(out)
    if step == "polarimeter":
        from .polarimeter import polarimeter

        target = kw.get("for_capture")
        result = polarimeter(capture, cap.load(target) if target else None)
        cal["polarimeter"] = result["polarimeter"]
        cal.setdefault("steps", {})[step] = {k: v for k, v in result.items() if k != "polarimeter"}
        calibration.write(out, cal)
        return result
    c = cap.load(capture)
    center = cal.get("sphere_center")
    if step in ("radiometric", "optics"):  # their geometry with the lights' calibrated positions
        calibration.apply_lights(c, cal, out)
        if cal.get("steps", {}).get("registration", {}).get("capture") == str(c.path):  # registered for this capture
            calibration.apply_registration(c, calibration.registered(cal, c, out))
    if step == "sphere":
        from .sphere import center_from_silhouette

        if c.silhouette is None:
            raise cap.CaptureError(f"{c.path}: sphere.silhouette names no image")
        r = center_from_silhouette(cap.read_exr(c.silhouette, (c.camera.height, c.camera.width), c.path), c.camera,
                                   c.sphere_radius, str(c.silhouette))
        result = {"sphere_center": [float(x) for x in r["center"]], "rms_px": float(r["rms_px"]),
                  "edge_points": int(r["edge_points"])}
        cal["sphere_center"] = result["sphere_center"]
    elif step == "radiometric":
        from .radiometric import radiometric

        result = radiometric(c, kw.get("albedo", 0.99), center, kw.get("max_angle", 60.0),
                             calibration.optics_model(c, cal, c.bands), kw.get("workers", 0), kw.get("scheduler"),
                             pathlib.Path(out).resolve().parent)
        cal["intensity"] = result["intensity"]
    elif step == "registration":
        from .registration import registration

        result = registration(c, kw["board"], kw.get("region"), kw.get("reference"), kw.get("model", "translation"))
        cal["registration"] = result["registration"]
    elif step == "lights":
        from .lights import lights

        result = lights(c, center, kw.get("band"), kw.get("workers", 0), kw.get("scheduler"),
                        pathlib.Path(out).resolve().parent)
        cal["light_positions"] = result["light_positions"]
    else:
        from .optics import optics_offsets

        result = optics_offsets(c, center, kw.get("search", 5.0), None, kw.get("workers", 0), kw.get("scheduler"),
                                pathlib.Path(out).resolve().parent)
        cal["offsets_deg"] = result["offsets_deg"]
    from ..jobs import peak_memory

    result["peak_memory_bytes"] = max(peak_memory(), result.get("peak_memory_bytes", 0))  # this process's, a worker's
    cal.setdefault("steps", {})[step] = {"capture": str(c.path), **result}
    calibration.write(out, cal)
    return result


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)

    def body():
        kw = {k: getattr(a, k) for k in ("albedo", "max_angle", "search", "band", "for_capture", "board", "region",
                                         "reference", "model", "workers", "scheduler") if hasattr(a, k)}
        r = calibrate(a.step, a.capture, a.out, **kw)
        if a.json:
            print(json.dumps(r))
        elif a.step == "sphere":
            print(f"sphere centre {r['sphere_center']} (edge RMS {r['rms_px']:.2f} px over {r['edge_points']} points)")
        elif a.step == "lights":
            m = r["model"]
            how = (f"arm: zero offset {m['zero_offset_deg']:+.3f}°, distance {m['distance']:.6g}, axis tilt "
                   f"{m['tilt_deg'][0]:+.3f}°, {m['tilt_deg'][1]:+.3f}°" if m["kind"] == "arm" else "each light turned")
            print(f"{r['lights_seen']} highlights; {how}; reprojection {r['rms_px']:.3g} px rms (as recorded: "
                  f"{max(r['recorded_px'].values()):.3g} px at most)")
        elif a.step == "polarimeter":
            for b, d in r["bands"].items():
                ret = r["elements"]["retardance_deg"][b]
                print(f"{b} nm: " + ", ".join(f"{s['kind']} at {s['angle_deg']:.2f}°" for s in d["samples"])
                      + f"; QWP retardance {ret[0]:.2f}° (light), {ret[1]:.2f}° (camera); misfit "
                      f"{max(d['misfit']):.2g}")
            for w in r["warnings"]:
                print(f"warning: {w}")
        elif a.step == "registration":
            worst = max(r["misfit_px"], key=r["misfit_px"].get)
            print(f"{len(r['registration'])} photographs registered to {r['reference']} ({r['model']}): shifts up to "
                  f"{r['max_shift_px']:.2f} px, corners' misfit up to {r['misfit_px'][worst]:.3f} px rms ({worst})")
            for w in r["warnings"]:
                print(f"warning: {w}")
        elif a.step == "radiometric":
            for b, v in r["intensity"].items():
                print(f"{b} nm: light intensity {v:.6g} (relative IQR {r['relative_iqr'][b]:.1%}, "
                      f"{r['pixels'][b]} pixels)")
        else:
            print("optics offsets (degrees): " + ", ".join(
                f"{n.removesuffix('_deg').replace('_', ' ')} {v:+.3f}" for n, v in zip(
                    ("light_polarizer_deg", "light_qwp_deg", "camera_qwp_deg", "camera_polarizer_deg"), r["offsets_deg"])))
        print(f"wrote {a.out}")
        return 0

    return run(f"{ap.prog} {a.step}", body)


if __name__ == "__main__":
    sys.exit(main())
