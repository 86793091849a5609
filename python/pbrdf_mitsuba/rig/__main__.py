"""``python -m pbrdf_mitsuba.rig`` (``pbrdf-rig``): the capture rig replica
as a resumable job of one task per (material, band, light angle, mode).

    run --material TABLE... [--angles ...] [--band ...] [--mode ...]   render, reconstruct, compare, report
    capture --material TABLE --out FOLDER [--angles ...] [--mode ...]  photograph a table: a capture to acquire
    report OUT [--log]                                                  rebuild report.md and errors.svg

Every subcommand answers a bad argument with one line and exit status 2."""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from .. import polarimetry as pm
from ..capture import RETARDANCE_RANGE
from .. import replica
from .._cli import Parser, Shard, command_name, float_list, positive_int, run, shard, subcommands
from . import FRAME, PAPER_ANGLES, Rig, physical_design


def parser() -> Parser:
    ap = Parser(prog=command_name("pbrdf_mitsuba.rig"), description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("run", help="run the job: render, reconstruct, compare with the recording, report",
                       description="Renders the rig for each (material, band, light angle), reconstructs the "
                       "Mueller images, compares them with the recording and writes the report; complete tasks "
                       "are skipped.")
    r.add_argument("--material", required=True, nargs="+", help="one or more .pbsdf tables")
    r.add_argument("--angles", default="paper",
                   help="light arm longitudes in degrees, comma-separated, each strictly between 0 (the camera) "
                        "and 180; 'paper': the paper's 147 positions, 9 to 173")
    r.add_argument("--band", "--bands", dest="band", default="550",
                   help="band centre(s) in nm, comma-separated, each one of the table's bands; or 'all'")
    r.add_argument("--mode", choices=["direct", "physical"], default="direct",
                   help="direct: 4 illumination states and the stokes integrator; physical: K retarder "
                        "settings and least squares (paper Eq. 4)")
    r.add_argument("--out", default="out/rig", help="output folder: <material>/<band>nm/<mode>/alpha<angle>/ per "
                   "task, report.md and errors.svg")
    r.add_argument("--res", type=positive_int, default=64, help="image width and height in pixels")
    r.add_argument("--spp", type=positive_int, default=256, help="samples per pixel")
    r.add_argument("--k", type=positive_int, default=36,
                   help="retarder settings in physical mode (at least 16: M has 16 entries)")
    r.add_argument("--plugin", choices=["pbrdf", "measured_polarized"], default="pbrdf",
                   help="the BSDF plugin rendering the material")
    r.add_argument("--retardance", type=float_list(0, 180, "--retardance"), default=[90.0],
                   help="QWP retardance in degrees, one value or one per band (achromatic plates deviate)")
    r.add_argument("--workers", type=positive_int, default=1,
                   help="local worker processes (this process only supervises them, so that one Ctrl-C stops "
                        "the job at once)")
    r.add_argument("--scheduler", default=None, help="a Dask scheduler's address (e.g. tcp://host:8786): run there")
    r.add_argument("--shard", type=shard, default=Shard((0, 1)), metavar="I/N",
                   help="run only tasks I, I+N, I+2N, … (a job array's element I of N; no engine needed; "
                        "default: 0/1, every task)")
    r.add_argument("--redo-mismatched", action="store_true",
                   help="replace task folders that hold other settings, another table or files the job did not "
                        "write (refused otherwise)")
    r.add_argument("--no-figures", dest="figures", action="store_false",
                   help="write each task's EXR images (named channels, settings in the header) and the report, "
                        "but no PNG figures (which need matplotlib)")
    c = sub.add_parser("capture", help="photograph a table with the rig and write a capture (docs/CAPTURE.md)",
                       description="Renders the rig for one table and writes its photographs as a capture "
                       "(docs/CAPTURE.md) that python -m pbrdf_mitsuba.acquire turns back into a table.")
    c.add_argument("--material", required=True, help="the .pbsdf table photographed")
    c.add_argument("--angles", default="paper", help="light arm longitudes in degrees, comma-separated; 'paper': the "
                   "paper's 147 positions")
    c.add_argument("--band", "--bands", dest="band", default="550", help="band centre(s) in nm, or 'all'")
    c.add_argument("--mode", choices=["direct", "physical"], default="physical",
                   help="physical: K retarder settings through both arms; direct: 4 light states × 4 analyzers")
    c.add_argument("--k", type=positive_int, default=36, help="retarder settings in physical mode (at least 16)")
    c.add_argument("--res", type=positive_int, default=64, help="image width and height in pixels")
    c.add_argument("--spp", type=positive_int, default=64, help="samples per pixel")
    c.add_argument("--retardance", type=float_list(0, 180, "--retardance"), default=[90.0],
                   help="QWP retardance in degrees, one value or one per band, each 10–170 (as a capture states it)")
    c.add_argument("--offsets", type=float_list(-180, 180, "--offsets"), default=[0.0, 0.0, 0.0, 0.0],
                   help="a misaligned rig: degrees added to the light polarizer, light QWP, camera QWP and camera "
                        "polarizer while the capture records the nominal angles")
    c.add_argument("--intensity", type=float_list(0, float("inf"), "--intensity"), default=None,
                   help=f"the light's radiant intensity the rig renders with (default: the rig's, {Rig.light_intensity:g})")
    c.add_argument("--recorded-intensity", type=float_list(0, float("inf"), "--recorded-intensity"), default=None,
                   help="the intensity the capture records (default: the rendered one; another value is a capture "
                        "for calibrate radiometric to correct)")
    c.add_argument("--sphere-center", type=float_list(-float("inf"), float("inf"), "--sphere-center"),
                   default=[0.0, 0.0, 0.0], metavar="X,Y,Z",
                   help="where the sphere really is (the camera aims at and the arm turns about 0,0,0)")
    c.add_argument("--recorded-center", default=None, metavar="X,Y,Z|none",
                   help="the centre the capture records: none for none (calibrate sphere estimates it from the "
                        "silhouette; needs --silhouette); default: the real one")
    c.add_argument("--frame", type=float_list(0, float("inf"), "--frame"), default=[FRAME],
                   help="the image's half width at the sphere's distance, in sphere radii (an off-axis sphere needs "
                        "more than 1 + its offset)")
    c.add_argument("--silhouette", action="store_true",
                   help="also write the sphere's silhouette image (for calibrate sphere)")
    c.add_argument("--out", required=True, help="the capture's folder")
    rp = sub.add_parser("report", help="rebuild report.md and errors.svg from the manifests",
                        description="Rebuilds report.md and errors.svg of a replica's output folder from its "
                        "manifests.")
    rp.add_argument("out", help="the replica's output folder")
    rp.add_argument("--log", action="store_true", help="plot the errors in errors.svg on a logarithmic axis")
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    prog = f"{ap.prog} {a.command}"
    sub = subcommands(ap)
    if a.command == "report":
        if not os.path.isdir(a.out):
            sub["report"].error(f"{a.out}: no such folder")
        return run(prog, lambda: print(replica.report(a.out, a.log)) or 0)
    if a.command == "capture":
        return run(prog, lambda: _capture(a, sub["capture"]))
    try:
        return run(prog, lambda: _run(a, sub["run"]))
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted: complete tasks are kept, no partial one; run again to resume", file=sys.stderr)
        return 130


def _run(a, r) -> int:
    """The ``run`` subcommand: arguments checked against the tables before anything renders."""
    from ..core import Bsdf

    for mat in a.material:
        if not os.path.isfile(mat):
            r.error(f"{mat}: no such file")
    if a.mode == "physical" and a.k < 16:
        r.error(f"--k {a.k}: physical mode needs at least 16 retarder settings to determine the 16 Mueller entries")
    if a.angles.strip() == "paper":
        angles = [float(x) for x in PAPER_ANGLES]
    else:
        try:
            angles = float_list(0, 180, "--angles")(a.angles)
        except argparse.ArgumentTypeError as e:
            r.error(str(e))
    bands = {}
    for mat in a.material:
        have = Bsdf(mat).band_centres  # reads the header and grids only
        if a.band.strip() == "all":
            bands[mat] = have
            continue
        try:
            want = [float(b) for b in a.band.split(",")]
        except ValueError:
            r.error(f"--band {a.band}: expected numbers in nm or 'all'")
        missing = [b for b in want if not any(abs(b - h) < 1e-3 for h in have)]
        if missing:
            r.error(f"--band {missing[0]:g}: not one of the table's bands ({', '.join(f'{h:g}' for h in have)} nm); "
                    "the rig renders the table's bands, it does not extrapolate")
        bands[mat] = want
    all_bands = sorted({b for bs in bands.values() for b in bs})
    ret = a.retardance
    if len(ret) not in (1, len(all_bands)):
        r.error("--retardance needs one value or one per band")
    retardance = dict(zip(all_bands, ret * len(all_bands) if len(ret) == 1 else ret))
    if a.mode == "physical":
        for d in sorted(set(retardance.values())):
            try:
                physical_design(np.degrees(pm.retarder_angles(a.k)), (d, d))
            except ValueError as e:
                r.error(f"--k {a.k}, --retardance {d:g}: {e}")
    settings = replica.Settings(out=a.out, res=a.res, spp=a.spp, k=a.k, plugin=a.plugin, retardance=retardance,
                                figures=a.figures)
    todo = replica.tasks(a.material, bands.get, angles, a.mode)
    replica.run_job(todo, settings, workers=a.workers, scheduler=a.scheduler, shard=a.shard,
                    redo_mismatched=a.redo_mismatched)
    print(f"{replica.report(a.out)}: {len(todo)} tasks"
          + (f" (shard {a.shard[0]}/{a.shard[1]})" if a.shard != (0, 1) else ""), flush=True)
    return 0


def _capture(a, c) -> int:
    from ..core import Bsdf
    from . import use_rig_variant, write_capture

    if not os.path.isfile(a.material):
        c.error(f"{a.material}: no such table")
    table_bands = [float(b) for b in Bsdf(a.material).band_centres]
    try:
        bands = table_bands if a.band == "all" else float_list(360, 830, "--band")(a.band)
        angles = PAPER_ANGLES if a.angles == "paper" else float_list(0, 180, "--angles")(a.angles)
    except argparse.ArgumentTypeError as e:
        c.error(str(e))
    lacking = [b for b in bands if b not in table_bands]
    if lacking:
        c.error(f"{a.material}: no band {', '.join(f'{b:g}' for b in lacking)} nm (its bands: "
                f"{', '.join(f'{b:g}' for b in table_bands)})")
    if len(a.retardance) not in (1, len(bands)) or len(a.offsets) != 4:
        c.error("--retardance needs one value or one per band, --offsets four values")
    lo, hi = RETARDANCE_RANGE
    if not all(lo <= r <= hi for r in a.retardance):
        c.error(f"--retardance: a capture states retardances within {lo:g}°–{hi:g}° (a retarder outside barely "
                "converts linear to circular polarization)")
    one = lambda v, name: None if v is None else v[0] if len(v) == 1 else c.error(f"{name}: expected one value")  # noqa: E731
    intensity, recorded_intensity = one(a.intensity, "--intensity"), one(a.recorded_intensity, "--recorded-intensity")
    if len(a.sphere_center) != 3:
        c.error("--sphere-center: expected three numbers X,Y,Z")
    recorded = a.sphere_center
    if a.recorded_center is not None:
        if a.recorded_center.strip() == "none":
            recorded = None
            if not a.silhouette:
                c.error("--recorded-center none: a capture without a centre needs --silhouette to estimate it from")
        else:
            try:
                recorded = float_list(-float("inf"), float("inf"), "--recorded-center")(a.recorded_center)
            except argparse.ArgumentTypeError as e:
                c.error(str(e))
            if len(recorded) != 3:
                c.error("--recorded-center: expected three numbers X,Y,Z, or none")
    thetas = np.degrees(pm.retarder_angles(a.k)) if a.mode == "physical" else None
    if a.mode == "physical":
        if a.k < 16:
            c.error(f"--k {a.k}: physical mode needs at least 16 settings")
        for r in a.retardance:
            physical_design(thetas, (r, r))
    ret = dict(zip(bands, a.retardance * len(bands) if len(a.retardance) == 1 else a.retardance))
    use_rig_variant()
    rig = Rig(a.material, res=a.res, center=tuple(a.sphere_center), frame=one(a.frame, "--frame"))
    if intensity is not None:
        rig.light_intensity = intensity
    path = write_capture(rig, a.out, list(angles), a.mode, thetas, bands, a.spp, offsets=tuple(a.offsets),
                         retardance=ret, progress=True, silhouette=a.silhouette, recorded_center=recorded,
                         recorded_intensity=recorded_intensity)
    print(f"wrote {path}: {len(angles)} light angles × {len(bands)} bands, {a.mode} mode")
    return 0


if __name__ == "__main__":
    sys.exit(main())
