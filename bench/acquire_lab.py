"""The acquisition at a lab's distances: coverage of the default grid's 1°
θd cells, and what the photographs see, with the camera at 10, 20, 50 and
400 sphere radii (the light's arm at 0.8 of that, a light every 1° of arm
angle from 80° to 100°), and the time of the acquisition of those captures
and of the paper's 147-angle rig (jitter 10, the default) on 2 cores.

    .venv/bin/python bench/acquire_lab.py

writes bench/acquire_lab.json and section 10c of bench/results.md (about
5 min). Flat photographs: coverage and time depend on the geometry alone."""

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
# Measured on this machine (2 cores) on 2026-12-22 with the code before the
# candidates were chosen by the θd their lit part covers (a cell asked only
# the photographs whose θd at the sphere's centre lay in it): the same
# captures and settings, by this script's first version.
BEFORE = {"lab40_jitter10_s": 15.5, "lab40_jitter10_coverage": 0.0232, "paper400_jitter10_s": 110.5,
          "paper400_jitter10_coverage": 0.7574}


def main():

    import pbrdf_mitsuba.acquire as A
    from pbrdf_mitsuba import rig as R
    from synthetic import flat_capture, lab_capture

    out = {"radii": {}, "timing": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for radii in RADII:
            p = lab_capture(tmp / f"lab{radii}", radii)
            t0 = time.perf_counter()
            r = A.acquire(p, tmp / f"lab{radii}.pbsdf", jitter=1, figures=False, progress=False, fill=False)
            rows = [x for x in r["per_theta_d"] if (x["seen"] or 0) >= 0.03]
            out["radii"][radii] = {"s": time.perf_counter() - t0, "rejected": r["rejected_lookups"],
                                   "nodes": [{k: x[k] for k in ("theta_d", "coverage", "seen", "seen_unmeasured")}
                                             for x in rows]}
            print(radii, f"{out['radii'][radii]['s']:.1f} s", file=sys.stderr)
        for name, mk in (("lab40", lambda: lab_capture(tmp / "t40", 40)),
                         ("paper400", lambda: flat_capture(tmp / "paper", R.PAPER_ANGLES, res=64))):
            p = mk()
            t0 = time.perf_counter()
            r = A.acquire(p, tmp / f"{name}.pbsdf", jitter=10, figures=False, progress=False, fill=False)
            out["timing"][name] = {"s": time.perf_counter() - t0, "coverage": r["coverage"], "measured": r["measured"]}
            print(name, f"{out['timing'][name]['s']:.1f} s", file=sys.stderr)
    (ROOT / "bench" / "acquire_lab.json").write_text(json.dumps(out, indent=1))
    from run import replace_section

    replace_section("## 10c. Acquisition at lab distances", section(out), before="## 10b. Acquisition")


def section(d) -> str:
    lines = ["## 10c. Acquisition at lab distances", "",
             "`bench/acquire_lab.py`: flat captures of a lab's geometry (the camera at N sphere radii, the light's "
             "arm at 0.8 N, a light every 1° of arm angle from 80° to 100°, 64² px), acquired onto the default "
             "361 × 91 × 91 grid (1° θd cells) with one lookup per entry. Per θd node the photographs see (`seen` ≥ 3 % "
             "of its feasible entries, found forward from the usable pixels): the fraction of its feasible entries "
             "measured, and of the entries the pixels see, the fraction not measured (the fill would make them up). "
             "Before the change, a cell asked only the photographs whose θd at the sphere's centre lay in it: at 40 "
             "radii the nodes 41°–49° came out 0–1 % measured, at 400 radii 89–92 %.", "",
             "| radii | nodes seen | measured (min–max over them) | seen, not measured (max) | rejected lookups | s |",
             "|---|---|---|---|---|---|"]
    for radii, r in d["radii"].items():
        cov = [x["coverage"] for x in r["nodes"]]
        un = [x["seen_unmeasured"] for x in r["nodes"]]
        inner = [c for c in cov if c > 0.85]
        lines.append(f"| {radii} | {len(cov)} ({len(inner)} above 85 %) | {min(cov):.1%}–{max(cov):.1%} | "
                     f"{max(un):.1%} | {r['rejected']} | {r['s']:.1f} |")
    t = d["timing"]
    lines += ["", "Time of the whole acquisition (jitter 10, the default; chunks serial, no fill), each lookup solved "
              "against every candidate photograph and the candidates' pixels binned forward, against the code "
              "before (measured by hand on this machine, same captures):", "",
              "| capture | before s | now s | ratio | coverage before | coverage now |", "|---|---|---|---|---|---|"]
    for name in ("lab40", "paper400"):
        b_s, b_c = BEFORE[f"{name}_jitter10_s"], BEFORE[f"{name}_jitter10_coverage"]
        lines.append(f"| {name} | {b_s:.1f} | {t[name]['s']:.1f} | {t[name]['s'] / b_s:.2f} | {b_c:.2%} | "
                     f"{t[name]['coverage']:.2%} |")
    lines += ["", "lab40: 21 lights covering θd ≈ 40°–51° of the 91 nodes (at most ~12 % of the grid); paper400: the "
              "paper's 147 angles at 400 radii, where the photographs' θd hardly varies over the sphere and the "
              "coverage is unchanged. The time grows with the candidates per cell (a lab's dense light angles give "
              "several), each solved for every lookup."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
