"""``python -m pbrdf_mitsuba.acquire CAPTURE --out TABLE`` (``pbrdf-acquire``):
a pBRDF table from a capture's photographs (docs/CAPTURE.md).

Writes TABLE's ``_raw`` sibling (NaN where no photograph sees an entry,
with the per-entry lookup counts), then TABLE (holes filled: the one to
render; not with ``--no-fill``), ``_acquisition.json`` (coverage,
conditioning, the fill, timings) and ``_coverage.png``. Answers a bad capture with one line naming the file and
exit status 2."""

from __future__ import annotations

import json
import sys

from .._cli import Parser, Shard, command_name, grid_shape, positive_int, run, shard


def _seed(s: str) -> int:
    import argparse

    try:
        v = int(s)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {s!r}")
    return v


def parser() -> Parser:
    ap = Parser(prog=command_name("pbrdf_mitsuba.acquire"), description=__doc__.split("\n\n")[0])
    ap.add_argument("capture", help="the capture's folder or its capture.json")
    ap.add_argument("--out", required=True, help="the table to write (.pbsdf); its _raw sibling, report and figure "
                    "go next to it")
    ap.add_argument("--grid", type=grid_shape, default=(361, 91, 91), metavar="NPHI,NTHETAD,NTHETAH",
                    help="nodes of the KAIST grid to tabulate onto (φd on [-180°, 180°], θd on [0°, 90°], θh "
                         "quadratic on [0°, 90°])")
    ap.add_argument("--bands", default=None, help="bands to acquire, nm, comma-separated (default: all of the capture's)")
    ap.add_argument("--jitter", type=positive_int, default=10,
                    help="jittered lookups per entry, combined by their median (1: the node itself)")
    ap.add_argument("--seed", type=_seed, default=0, help="seed of the jitter (a non-negative integer)")
    ap.add_argument("--calibration", default=None,
                    help="a calibration file (python -m pbrdf_mitsuba.calibrate): light intensity per band, optics "
                         "offsets, sphere centre")
    ap.add_argument("--chunk", type=positive_int, default=1, help="θd nodes per chunk of work")
    ap.add_argument("--workers", type=int, default=0, help="local worker processes (0: in this process)")
    ap.add_argument("--scheduler", default=None, help="a Dask scheduler's address: run the chunks there")
    ap.add_argument("--shard", type=shard, default=Shard((0, 1)), metavar="I/N",
                    help="run only chunks I, I+N, … (a job array's element I of N); run once more without --shard "
                         "to assemble the table")
    ap.add_argument("--no-fill", dest="fill", action="store_false",
                    help="write the raw table (NaN holes) and the report only, without filling the holes (python -m "
                         "pbrdf_mitsuba.table fill fills it later)")
    ap.add_argument("--no-figures", dest="figures", action="store_false",
                    help="leave out the coverage figure (the only output that needs matplotlib)")
    ap.add_argument("--force", action="store_true", help="replace existing outputs")
    ap.add_argument("--json", action="store_true", help="print the report as one JSON object")
    return ap


def _print(r) -> None:
    if "shard" in r:
        print(f"shard {r['shard'][0]}/{r['shard'][1]}: {r['chunks']} chunks done in {r['parts']}; run without --shard "
              "once every shard is done to assemble the table")
        return
    print(f"{r['material']}: {r['lights']} light positions, {r['images']} images, bands "
          f"{', '.join(f'{b:g}' for b in r['bands'])} nm")
    seen = r["theta_d_seen_deg"]
    print(f"grid {' × '.join(map(str, r['grid']))}: {r['measured']} of {r['entries']} feasible entries measured "
          f"({r['coverage']:.1%}), θd {seen[0]:.1f}°–{seen[1]:.1f}°" if seen else "nothing measured")
    d = r["design"]
    print(f"settings per light and band: {', '.join(map(str, d['settings_per_light_and_band']))}, design condition "
          f"≤ {d['condition_max']:.1f}; physically valid (Givens–Kostinski): "
          + ", ".join(f"{b} nm {v:.1%}" for b, v in r["valid_measured"].items() if v is not None)
          + " of the measured entries")
    for w in r["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    if r["out"]:
        f = r["fill"]
        print(f"fill: {f['filled']:.0f} holes in {f['iterations']:.0f} iterations, residual {f['residual']:.2g}")
        print(f"wrote {r['out']} (filled), {r['raw']} (raw, NaN holes) in {r['seconds']:.1f} s")
    else:
        print(f"wrote {r['raw']} (raw, NaN holes; not filled) in {r['seconds']:.1f} s")


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    prog = ap.prog

    def body():
        from . import acquire

        bands = None if a.bands is None else [float(b) for b in a.bands.split(",")]
        r = acquire(a.capture, a.out, a.grid, bands, a.jitter, a.seed, a.calibration, a.workers, a.scheduler,
                    a.shard, a.chunk, a.figures, a.force, fill=a.fill)
        print(json.dumps(r)) if a.json else _print(r)
        return 0

    try:
        return run(prog, body)
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted: finished chunks are kept; run again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
