"""The hole fill on the default 361 × 91 × 91 grid (one band, 16 entries):
its time, iterations and residual on the published θd < 5° hole and on a
lab capture's holes (only θd 40°–51° measured, below the horizon zero, as
the acquisition hands it over), by this version and, with ``--baseline
DIR`` (another version's ``pbrdf_mitsuba`` package), by that one in a child
process of the same run, with the largest difference between the two
answers where both converged.

    .venv/bin/python bench/fill.py [--baseline DIR] [--baseline-sweeps N]

writes bench/fill.json and section 10e of bench/results.md (a few minutes
with a baseline whose Gauss–Seidel is given N sweeps, default 3000)."""

from __future__ import annotations

import json
import pathlib
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

SHAPE = (361, 91, 91)


def problem(kind: str) -> np.ndarray:
    """A smooth table (φd, θd, θh, 1, 4, 4) with its holes NaN."""
    from pbrdf_mitsuba.geometry import above_horizon
    from pbrdf_mitsuba.tensor_file import kaist_grids

    g = [x.astype(np.float64) for x in kaist_grids(*SHAPE)]
    P, D, H = np.meshgrid(*g, indexing="ij")
    m = np.empty(SHAPE + (1, 4, 4), np.float32)
    for k in range(16):
        m[..., 0, k // 4, k % 4] = (0.5 + 0.3 * np.cos(P + k) * np.sin(D) + np.exp(-(H / (0.1 + 0.02 * k)) ** 2))
    if kind == "retro":
        m[:, g[1] <= np.radians(5.0) + 1e-9] = np.nan
    else:
        keep = (D >= np.radians(40.0)) & (D <= np.radians(51.0)) & (H < np.radians(60.0))
        m[~keep] = np.nan
        m[~above_horizon(tuple(g))] = 0.0
    return np.ascontiguousarray(m)


def run(kind: str, max_sweeps: int) -> dict:
    from pbrdf_mitsuba import table as tb

    m = problem(kind)
    holes = np.isnan(m).any((-1, -2))
    t = time.perf_counter()
    r = tb.poisson_fill(m, True, 1e-7, max_sweeps)
    out = {"seconds": time.perf_counter() - t, "holes": int(holes.sum()), **{k: (v if isinstance(v, bool) else float(v))
                                                                              for k, v in r.items()}}
    return out, m


def main():
    import argparse
    import os
    import subprocess

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="a folder holding another version's pbrdf_mitsuba package")
    ap.add_argument("--baseline-sweeps", type=int, default=3000)
    ap.add_argument("--child", nargs=3, metavar=("KIND", "SWEEPS", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        r, m = run(a.child[0], int(a.child[1]))
        np.save(a.child[2], m)
        print(json.dumps(r))
        return
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("retro", "lab"):
            now, m = run(kind, 20000)
            out[kind] = {"now": now}
            if a.baseline:
                env = {**os.environ, "PYTHONPATH": os.pathsep.join([a.baseline, os.environ.get("PYTHONPATH", "")])}
                f = pathlib.Path(tmp) / f"{kind}.npy"
                r = subprocess.run([sys.executable, __file__, "--child", kind, str(a.baseline_sweeps), str(f)],
                                   capture_output=True, text=True, env=env)
                if r.returncode:
                    sys.exit(f"the baseline's run failed:\n{r.stderr}")
                before = json.loads(r.stdout.strip().splitlines()[-1])
                scale = np.nanmax(np.abs(problem(kind)[..., 0, 0]))
                before["max_difference"] = float(np.abs(np.load(f) - m).max() / scale)
                out[kind]["before"] = before
    (ROOT / "bench" / "fill.json").write_text(json.dumps(out, indent=1))
    from run import replace_section

    replace_section("## 10e. The hole fill", section(out, a.baseline_sweeps), before="## 10d. Acquisition")


def section(d, sweeps) -> str:
    names = {"retro": "θd ≤ 5° missing (the published hole)", "lab": "only θd 40°–51° measured (a lab capture's holes)"}
    rows = []
    for kind, v in d.items():
        n, b = v["now"], v.get("before")
        row = f"| {names[kind]} | {n['holes']:.0f} | {n['seconds']:.1f} | {n['iterations']:.0f} | {n['residual']:.1e} |"
        if b:
            conv = "" if b["converged"] else f" (not converged in {sweeps})"
            row += (f" {b['seconds']:.1f} | {b['iterations']:.0f}{conv} | {b['last_update']:.1e} | "
                    f"{b['max_difference']:.1e} |")
        rows.append(row)
    return ("## 10e. The hole fill\n\n"
            "`bench/fill.py --baseline DIR`: the fill of one band (16 entries) of the default 361 × 91 × 91 grid, "
            "a smooth table with its holes, tolerance 1e-7 (relative to the largest |M00|), by this version "
            "(BiCGSTAB with an aggregation multigrid preconditioner) and, in a child process of the same run, by the "
            "version before (Gauss–Seidel sweeps; its last update is what it stops on). Residual: the largest "
            "distance of a hole from its neighbours' mean, relative to the largest |M00|; difference: the largest "
            "between the two answers, relative to the same.\n\n"
            "| holes | bins | s | iterations | residual | before s | before sweeps | before last update | difference |\n"
            "|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
