"""The acquisition at a lab's distances: coverage of the default grid's 1°
θd cells, and what the photographs see, with the camera at 10, 20, 50 and
400 sphere radii (the light's arm at 0.8 of that, a light every 1° of arm
angle from 80° to 100°), and the time of the acquisition of those captures
and of the paper's 147-angle rig (jitter 10, the default) on 2 cores.

    .venv/bin/python bench/acquire_lab.py [--baseline DIR]

writes bench/acquire_lab.json and section 10c of bench/results.md (about
5 min; twice that with a baseline). ``--baseline DIR``: a folder holding
another version's ``pbrdf_mitsuba`` package (e.g. a copy of an earlier
install's site-packages/pbrdf_mitsuba), run on the same captures in a child
process of the same run, for the before/after columns. Flat photographs:
coverage and time depend on the geometry alone."""

from __future__ import annotations

import json
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "python_tests"))
sys.path.insert(0, str(ROOT / "bench"))

RADII = (10, 20, 50, 400)


def measure(tmp: pathlib.Path, seen_of=None) -> dict:
    """Coverage per θd node at each distance (jitter 1) and the time of two
    acquisitions (jitter 10), with the package this process imports. A
    version without the per-node ``seen`` fraction reports the nodes
    ``seen_of`` (this version's) names."""
    import pbrdf_mitsuba.acquire as A
    from pbrdf_mitsuba import rig as R
    from pbrdf_mitsuba.capture import CaptureError
    from synthetic import flat_capture, lab_capture

    out = {"radii": {}, "timing": {}}
    for radii in RADII:
        p = lab_capture(tmp / f"lab{radii}", radii)
        t0 = time.perf_counter()
        try:
            r = A.acquire(p, tmp / f"lab{radii}.pbsdf", jitter=1, figures=False, progress=False, fill=False, force=True)
        except CaptureError as e:  # an older version may measure nothing at all
            r = {"per_theta_d": [], "error": str(e)}
        if seen_of is None:
            rows = [x for x in r["per_theta_d"] if (x["seen"] or 0) >= 0.03]
        else:
            names = {x["theta_d"] for x in seen_of["radii"][str(radii)]["nodes"]}
            got = {x["theta_d"]: x for x in r["per_theta_d"]}
            rows = [got.get(t, {"theta_d": t, "coverage": 0.0}) for t in sorted(names)]
        out["radii"][str(radii)] = {"s": time.perf_counter() - t0, "rejected": r.get("rejected_lookups"),
                                    "nodes": [{k: x.get(k) for k in ("theta_d", "coverage", "seen", "seen_unmeasured")}
                                              for x in rows]}
        print(radii, f"{out['radii'][str(radii)]['s']:.1f} s", file=sys.stderr)
    for name, mk in (("lab40", lambda: lab_capture(tmp / "t40", 40)),
                     ("paper400", lambda: flat_capture(tmp / "paper", R.PAPER_ANGLES, res=64))):
        p = mk()
        t0 = time.perf_counter()
        r = A.acquire(p, tmp / f"{name}.pbsdf", jitter=10, figures=False, progress=False, fill=False, force=True)
        out["timing"][name] = {"s": time.perf_counter() - t0, "coverage": r["coverage"], "measured": r["measured"]}
        print(name, f"{out['timing'][name]['s']:.1f} s", file=sys.stderr)
    return out


def main():
    import argparse
    import os
    import subprocess

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="a folder holding another version's pbrdf_mitsuba package")
    ap.add_argument("--child", nargs=2, metavar=("TMP", "SEEN"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(measure(pathlib.Path(a.child[0]), json.loads(pathlib.Path(a.child[1]).read_text()))))
        return
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        out = {"now": measure(tmp / "now")}
        if a.baseline:
            (tmp / "seen.json").write_text(json.dumps(out["now"]))
            (tmp / "before").mkdir()
            env = {**os.environ, "PYTHONPATH": os.pathsep.join([a.baseline, os.environ.get("PYTHONPATH", "")])}
            r = subprocess.run([sys.executable, __file__, "--child", str(tmp / "before"), str(tmp / "seen.json")],
                               capture_output=True, text=True, env=env)
            if r.returncode:
                sys.exit(f"the baseline's run failed:\n{r.stderr}")
            out["before"] = json.loads(r.stdout.strip().splitlines()[-1])
    (ROOT / "bench" / "acquire_lab.json").write_text(json.dumps(out, indent=1))
    from run import replace_section

    replace_section("## 10c. Acquisition at lab distances", section(out), before="## 10b. Acquisition")


def _nodes(r):
    cov = [x["coverage"] or 0.0 for x in r["nodes"]] or [0.0]
    return cov, [c for c in cov if c > 0.85]


def section(d) -> str:
    now, before = d["now"], d.get("before")
    lines = ["## 10c. Acquisition at lab distances", "",
             "`bench/acquire_lab.py --baseline DIR`: flat captures of a lab's geometry (the camera at N sphere radii, "
             "the light's arm at 0.8 N, a light every 1° of arm angle from 80° to 100°, 64² px), acquired onto the "
             "default 361 × 91 × 91 grid (1° θd cells) with one lookup per entry, by this version and, in a child "
             "process of the same run, by the version before (a cell asked only the photographs whose θd at the "
             "sphere's centre lay in it). The nodes: those whose feasible entries the photographs' usable pixels see "
             "(≥ 3 %, found forward, pixel → entry); `seen, not measured`: of the entries the pixels see, the "
             "fraction the lookups missed (the fill would make them up).", "",
             "| radii | nodes | above 85 % measured (before) | measured, min–max (before) | seen, not measured (max) | "
             "rejected lookups | s (before) |", "|---|---|---|---|---|---|---|"]
    for radii, r in now["radii"].items():
        cov, inner = _nodes(r)
        un = max(x["seen_unmeasured"] for x in r["nodes"])
        b = before["radii"][radii] if before else None
        if b:
            bcov, binner = _nodes(b)
            was = (f" ({len(binner)})", f" ({min(bcov):.1%}–{max(bcov):.1%})", f" ({b['s']:.1f})")
        else:
            was = ("", "", "")
        lines.append(f"| {radii} | {len(cov)} | {len(inner)}{was[0]} | {min(cov):.1%}–{max(cov):.1%}{was[1]} | "
                     f"{un:.1%} | {r['rejected']} | {r['s']:.1f}{was[2]} |")
    lines += ["", "The whole acquisition's time (jitter 10, the default; chunks serial, no fill): each lookup is now "
              "solved against every candidate photograph and the candidates' usable pixels are binned forward.", "",
              "| capture | s | before s | ratio | coverage | before |", "|---|---|---|---|---|---|"]
    for name, t in now["timing"].items():
        b = before["timing"][name] if before else None
        was = (f"{b['s']:.1f}", f"{t['s'] / b['s']:.2f}", f"{b['coverage']:.2%}") if b else ("–", "–", "–")
        lines.append(f"| {name} | {t['s']:.1f} | {was[0]} | {was[1]} | {t['coverage']:.2%} | {was[2]} |")
    lines += ["", "lab40: 21 lights covering θd ≈ 40°–51°, about 12 % of the grid at most; paper400: the paper's 147 "
              "angles at 400 radii, where a photograph's θd hardly varies over the sphere and the coverage hardly "
              "changes. The time grows with the candidates per θd cell (a lab's dense light angles give several, "
              "each solved for every lookup)."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
