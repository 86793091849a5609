"""The default sampling re-decided: the proxy (alpha_sample 0.1, the
default) against tabulated sampling at equal time, on the bench's four
tables and on tables the workbench tabulates from Mitsuba's own BSDFs (a
gold `roughconductor` of roughness 0.05, the sharp conductor a proxy fits
well, and `pplastic`), in section 6's scenes (scenes/sphere.xml with and
without its point light; scalar_spectral_polarized, 64², path depth 4).
RMSE of s0 and of s1..s3 against a 4096 spp render, from 3 renders at each
of 4, 16, 64 and 256 spp, compared at equal time as in section 6; beside it
the share of a render's time spent in the sampler (the time per sample
against the proxy's).

    .venv/bin/python bench/sampling.py

Writes section 6c of bench/results.md (replacing it if present)."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from run import (CONV_SCENES, DATA, NAMES, at_equal_time, convergence_curve, reference_render,  # noqa: E402
                 replace_section, tables)

SPPS, REPEATS, RES, REF_SPP = [4, 16, 64, 256], 3, 64, 4096
WORKBENCH = {"gold": ("roughconductor", {"material": "Au", "alpha": 0.05},
                      "gold roughconductor α=0.05 (workbench, 91×46×46×5)"),
             "plastic": ("pplastic", {"alpha": 0.1}, "pplastic α=0.1 (workbench, 91×46×46×5)")}
SAMPLERS = {"proxy": "0.1", "tabulated": "tabulated"}


def workbench_table(name):
    model, params, _ = WORKBENCH[name]
    out = DATA / f"workbench_{name}.pbsdf"
    if not out.exists():
        args = [sys.executable, "-m", "pbrdf_mitsuba.table", "tabulate", model, str(out)]
        for k, v in params.items():
            args += ["--param", f"{k}={v}"]
        subprocess.run(args, check=True, capture_output=True)
    return out


def main():
    t = tables(quick=True)
    t.update({name: workbench_table(name) for name in WORKBENCH})
    names = {**NAMES, **{k: v[2] for k, v in WORKBENCH.items()}}
    scene = ROOT / "scenes" / "sphere.xml"
    lines = ["## 6c. Default sampling: the proxy against tabulated sampling on more tables", "",
             f"`bench/sampling.py`: scalar_spectral_polarized, scenes/sphere.xml ({RES}², path depth 4) with and "
             f"without its point light, {REPEATS} renders at each of {SPPS} spp per sampler: RMSE of s0 and s1..s3 "
             f"against a {REF_SPP} spp render (tabulated sampling), compared at equal time as in section 6 "
             "(median and range over 5 points; below 1: tabulated sampling wins). `time per spp`: the mean render "
             "time per sample per pixel of tabulated sampling over the proxy's (the proxy: `alpha_sample` 0.1, the "
             "default). The bench's four tables and two the workbench tabulates from Mitsuba's own BSDFs.", "",
             "| scene | material | tabulated / proxy at equal time: s0 | s1..s3 | time per spp |", "|---|---|---|---|---|"]
    fmt = lambda r: f"{np.median(r):.2f}× ({r.min():.2f}–{r.max():.2f})"  # noqa: E731
    results = {}
    for scene_name, params in CONV_SCENES.items():
        for name in ("low-res", "rough", "sharp", "layered", "gold", "plastic"):
            tag = scene_name.replace(" ", "_")
            stamp = int(t[name].stat().st_mtime)
            ref = reference_render(scene, t[name], params, RES, REF_SPP, DATA / f"ref6c_{name}_{tag}_{RES}_{REF_SPP}_{stamp}.npy")
            c = {label: convergence_curve(scene, "pbrdf", t[name], sampling, params, RES, SPPS, REPEATS, ref)
                 for label, sampling in SAMPLERS.items()}
            ratio = {k: at_equal_time(c["tabulated"], c["proxy"], k) for k in ("s0", "s123")}
            per_spp = np.sum(c["tabulated"]["time"]) / np.sum(c["proxy"]["time"])
            results[(scene_name, name)] = {k: float(np.median(v)) for k, v in ratio.items()}
            lines.append(f"| {scene_name} | {names[name]} | {fmt(ratio['s0'])} | {fmt(ratio['s123'])} | {per_spp:.2f}× |")
            print(lines[-1], flush=True)
    (DATA / "sampling.json").write_text(json.dumps({f"{a}|{b}": v for (a, b), v in results.items()}, indent=1))
    replace_section("## 6c.", "\n".join(lines) + "\n", before="## 7.")


if __name__ == "__main__":
    main()
