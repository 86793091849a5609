"""The cost of a gradient render with `pbrdf` against Mitsuba's analytic
`pplastic`, in one run: a sphere under a point light at 64² px, 16 spp,
stokes(path) in spectral polarized, path in RGB, and the package's
polarized_prb, reverse mode with respect to the light's position (and, for
`pbrdf`, its table `data`). Each configuration in a fresh process with an
empty Dr.Jit kernel cache: its first step (compiling every kernel it runs)
and its warm step (best of three; `bench/probes/gradient.py`); and where
the first step's kernels' size comes from.

    .venv/bin/python bench/inverse.py

Writes section 3e of bench/results.md (replacing it if present)."""

from __future__ import annotations

import json
import os
import pathlib
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from run import probe, replace_section  # noqa: E402

LOWRES = ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf"
SP = "llvm_ad_spectral_polarized"
# (variant, gradient of, integrator): "path" is stokes(path) in polarized variants.
CONFIGS = [(SP, "light", "path"), (SP, "data", "path"), ("llvm_ad_rgb", "light", "path"),
           ("llvm_ad_rgb", "data", "path"), (SP, "light", "polarized_prb"), (SP, "data", "polarized_prb")]
BSDFS = {"pbrdf": {"type": "pbrdf", "filename": str(LOWRES)}, "pplastic": {"type": "pplastic"}}
# Where the kernels' size comes from: pbrdf's light gradient in spectral
# polarized, stokes(path), one part changed at a time.
PARTS = {"pbrdf, 5 bands (as above)": BSDFS["pbrdf"],
         "pbrdf, one band (`wavelength` 550)": {**BSDFS["pbrdf"], "wavelength": 550.0},
         "pbrdf, tabulated sampling": {**BSDFS["pbrdf"], "sampling": "tabulated"},
         "pplastic": BSDFS["pplastic"]}


def measure(variant, bsdf, wrt, integrator):
    with tempfile.TemporaryDirectory() as cache:
        os.environ["DRJIT_CACHE_DIR"] = cache  # an empty kernel cache: the first step compiles
        try:
            return probe("gradient", variant, json.dumps(bsdf), 64, 16, wrt, integrator)
        finally:
            os.environ.pop("DRJIT_CACHE_DIR", None)


def main():
    rows, out = [], {}
    for variant, wrt, integrator in CONFIGS:
        got = {}
        for name, bsdf in BSDFS.items():
            if wrt == "data" and name == "pplastic":
                continue
            got[name] = measure(variant, bsdf, wrt, integrator)
            print(variant, wrt, integrator, name, got[name], flush=True)
        out[f"{variant} {wrt} {integrator}"] = got
        base = got.get("pplastic") or out[f"{variant} light {integrator}"]["pplastic"]
        p = got["pbrdf"]
        rows.append(f"| {variant} | {integrator} | {wrt} | {p['first']:.1f} | {p['warm']:.3f} | {base['first']:.1f} | "
                    f"{base['warm']:.3f} | {p['first'] / base['first']:.2f} | {p['warm'] / base['warm']:.2f} |")
    parts, known = [], out[f"{SP} light path"]
    for label, bsdf in PARTS.items():
        name = next((n for n, b in BSDFS.items() if b is bsdf), None)  # measured above
        got = known[name] if name else measure(SP, bsdf, "light", "path")
        out[f"parts: {label}"] = got
        print(label, got, flush=True)
        parts.append(f"| {label} | {got['first']:.1f} | {got['compile_s']:.1f} | {got['kernels']} | "
                     f"{got['ir_lines']} | {got['ir_lines_in_loops'] / got['ir_lines']:.0%} | {got['gathers']} |")
    (ROOT / "bench" / "inverse.json").write_text(json.dumps(out, indent=1))
    replace_section("## 3e.", "\n".join([
        "## 3e. Gradient renders against `pplastic`", "",
        "`bench/inverse.py`: a sphere under a point light, 64² px, 16 spp, depth 3, reverse mode (`mi.render` + "
        "`dr.backward`) with respect to the light's position or to `pbrdf`'s table (`data`, the shipped "
        "Spectralon); `path` is stokes(path) in spectral polarized and path in RGB, `polarized_prb` the package's "
        "path replay integrator (intensity). Each configuration in a fresh process with an empty kernel cache. "
        "First: the first step, which compiles every kernel; warm: the best of the next three. `pplastic`'s "
        "columns are its light gradient in the same variant and integrator, the same run.", "",
        "| variant | integrator | gradient of | pbrdf first s | pbrdf warm s | pplastic first s | pplastic warm s | "
        "first ratio | warm ratio |",
        "|---|---|---|---|---|---|---|---|---|", *rows, "",
        "Where the first step's time goes (spectral polarized, stokes(path), the light's gradient; the first "
        "step's kernels as Dr.Jit's kernel history reports them). In Mitsuba's C++ integrators the gradient "
        "pass evaluates its loops, so the lines in symbolic loop bodies are the BSDF's own: `pbrdf`'s lookup, "
        "one loop that runs it once (k times where the frame is degenerate) around a loop over the bands.", "",
        "| BSDF | first s | compiling s | kernels | LLVM IR lines | in loop bodies | gathers |",
        "|---|---|---|---|---|---|---|", *parts]) + "\n", before="## 4.")


if __name__ == "__main__":
    main()
