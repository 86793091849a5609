"""A lab camera's noise through the acquisition: how well the raw table's
standard errors describe its errors, and what the noise model costs.

Gold photographed by the rig (camera at 20 sphere radii, light at 16,
three lights 4° of arm apart, 36 settings), made noise-free and consistent
(``synthetic.consistent_capture``), then recorded as a 16-bit camera does
(``synthetic.camera_capture``: 0.5 counts per photoelectron, read noise 3
counts, black level 64, exposures 1, 1/4, 1/16; the peak 10⁵ electrons, or
saturating the longest exposure), acquired onto the default
361 × 91 × 91 grid (jitter 10): per variant the standard scores (error
against the noise-free acquisition over the stated standard error), the
median relative error and standard error of M00, and the time; and the
noise-free float capture's time by this version and, with ``--baseline
DIR`` (another version's ``pbrdf_mitsuba`` package), by that one, in a
child process of the same run.

    .venv/bin/python bench/acquire_noise.py [--baseline DIR]

writes bench/acquire_noise.json and section 10d of bench/results.md (about
3 min on 2 cores)."""

from __future__ import annotations

import json
import pathlib
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "python_tests"))
sys.path.insert(0, str(ROOT / "bench"))

PEAK = 1e5  # electrons at the brightest pixel of the longest exposure
VARIANTS = {"16-bit, unsaturated": dict(seed=1),
            "16-bit, peak saturating the longest exposure": dict(seed=2, saturation=64 + 0.33 * 0.5 * PEAK),
            "float, noise model not stated": dict(seed=3, stated=False, integer=False)}


def timed_acquire(capture, out) -> float:
    import pbrdf_mitsuba.acquire as A

    t = time.perf_counter()
    A.acquire(capture, out, figures=False, progress=False, fill=False, force=True)
    return time.perf_counter() - t


def scores(ref, got):
    both = (ref["count"] > 0) & (got["count"] > 0)
    z = ((got["M"] - ref["M"]) / got["stderr"])[both].ravel()
    m00 = ref["M"][both][..., 0, 0].ravel()
    err = np.abs(got["M"][both][..., 0, 0].ravel() - m00) / m00
    se = got["stderr"][both][..., 0, 0].ravel() / m00
    return {"entries": int(both.sum()), "z_mean": float(z.mean()), "z_std": float(z.std()),
            "within_2sigma": float((np.abs(z) < 2).mean()), "m00_error": float(np.median(err)),
            "m00_stderr": float(np.median(se))}


def main():
    import argparse
    import os
    import subprocess

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="a folder holding another version's pbrdf_mitsuba package")
    ap.add_argument("--child", metavar="CAPTURE", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps({"seconds": timed_acquire(a.child, pathlib.Path(a.child).parent / "before.pbsdf")}))
        return
    from pbrdf_mitsuba import rig as R
    from pbrdf_mitsuba import polarimetry as pm
    from pbrdf_mitsuba import tensor_file
    from synthetic import camera_capture, consistent_capture, rough_gold

    out = {"variants": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        gold = tmp / "gold.pbsdf"
        rough_gold(gold)
        rig = R.Rig(str(gold), res=64, camera_distance=20.0, light_distance=16.0)
        R.write_capture(rig, tmp / "src", [86.0, 90.0, 94.0], "physical", np.degrees(pm.retarder_angles(36)), spp=4,
                        seed=11)
        (tmp / "clean").mkdir()
        consistent_capture(tmp / "src", tmp / "clean")
        out["clean_seconds"] = timed_acquire(tmp / "clean", tmp / "clean.pbsdf")
        ref = tensor_file.read(tmp / "clean_raw.pbsdf")
        for k, (name, opts) in enumerate(VARIANTS.items()):
            info = camera_capture(tmp / "src", tmp / f"v{k}", peak_electrons=PEAK, **opts)
            s = timed_acquire(tmp / f"v{k}", tmp / f"v{k}.pbsdf")
            out["variants"][name] = {**scores(ref, tensor_file.read(tmp / f"v{k}_raw.pbsdf")), "seconds": s,
                                     "clipped_values": info["clipped"]}
        if a.baseline:
            env = {**os.environ, "PYTHONPATH": os.pathsep.join([a.baseline, os.environ.get("PYTHONPATH", "")])}
            r = subprocess.run([sys.executable, __file__, "--child", str(tmp / "clean")], capture_output=True,
                               text=True, env=env)
            if r.returncode:
                sys.exit(f"the baseline's run failed:\n{r.stderr}")
            out["clean_seconds_before"] = json.loads(r.stdout.strip().splitlines()[-1])["seconds"]
    (ROOT / "bench" / "acquire_noise.json").write_text(json.dumps(out, indent=1))
    from run import replace_section

    replace_section("## 10d. Acquisition: noise and standard errors", section(out), before="## 10c. Acquisition")


def section(d) -> str:
    rows = "\n".join(f"| {k} | {v['entries']} | {v['z_mean']:+.3f} | {v['z_std']:.3f} | {v['within_2sigma']:.1%} | "
                     f"{v['m00_error']:.2%} | {v['m00_stderr']:.2%} | {v['clipped_values']} | {v['seconds']:.1f} |"
                     for k, v in d["variants"].items())
    before = d.get("clean_seconds_before")
    timing = (f"The noise-free float capture (no noise model: the shot noise's scale from the residuals) took "
              f"{d['clean_seconds']:.1f} s" + (f", {before:.1f} s by the version before (unweighted least squares, no "
                                               f"standard errors): {d['clean_seconds'] / before:.2f}×" if before else "")
              + ", in the same run.")
    return ("## 10d. Acquisition: noise and standard errors\n\n"
            "`bench/acquire_noise.py --baseline DIR`: gold photographed by the rig at a lab's distances (camera 20 "
            "sphere radii, light 16, three lights, 36 settings), made noise-free, then recorded by a 16-bit camera "
            "(0.5 counts per photoelectron, read noise 3 counts, black level 64, each setting at exposures 1, 1/4, "
            "1/16, 10⁵ electrons at the peak), acquired onto the default 361 × 91 × 91 grid with ten lookups per "
            "entry. z: the error of each of the 16 entries against the noise-free acquisition over its stated "
            "standard error, over the measured entries; M00 error and standard error: medians, relative to M00.\n\n"
            "| photographs | entries | z mean | z spread | within ±2σ | M00 error | M00 standard error | clipped "
            "values | s |\n|---|---|---|---|---|---|---|---|---|\n" + rows + "\n\n" + timing + "\n")


if __name__ == "__main__":
    main()
