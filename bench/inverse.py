"""The cost of a gradient render with `pbrdf` against Mitsuba's analytic
`pplastic`, in one run: a sphere under a point light at 64² px, 16 spp,
stokes(path) in spectral polarized, path in RGB, reverse mode with respect
to the light's position (and, for `pbrdf`, its table `data`). Each
configuration in a fresh process with an empty Dr.Jit kernel cache: its
first step (compiling every kernel it runs) and its warm step (best of
three; `bench/probes/gradient.py`).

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
CONFIGS = [("llvm_ad_spectral_polarized", "light"), ("llvm_ad_spectral_polarized", "data"),
           ("llvm_ad_rgb", "light"), ("llvm_ad_rgb", "data")]
BSDFS = {"pbrdf": {"type": "pbrdf", "filename": str(LOWRES)}, "pplastic": {"type": "pplastic"}}


def main():
    rows, out = [], {}
    for variant, wrt in CONFIGS:
        got = {}
        for name, bsdf in BSDFS.items():
            if wrt == "data" and name == "pplastic":
                continue
            with tempfile.TemporaryDirectory() as cache:
                os.environ["DRJIT_CACHE_DIR"] = cache  # an empty kernel cache: the first step compiles
                try:
                    got[name] = probe("gradient", variant, json.dumps(bsdf), 64, 16, wrt)
                finally:
                    os.environ.pop("DRJIT_CACHE_DIR", None)
            print(variant, wrt, name, got[name], flush=True)
        out[f"{variant} {wrt}"] = got
        base = got.get("pplastic") or out[f"{variant} light"]["pplastic"]
        p = got["pbrdf"]
        rows.append(f"| {variant} | {wrt} | {p['first']:.1f} | {p['warm']:.3f} | {base['first']:.1f} | "
                    f"{base['warm']:.3f} | {p['first'] / base['first']:.2f} | {p['warm'] / base['warm']:.2f} |")
    (ROOT / "bench" / "inverse.json").write_text(json.dumps(out, indent=1))
    replace_section("## 3e.", "\n".join([
        "## 3e. Gradient renders against `pplastic`", "",
        "`bench/inverse.py`: a sphere under a point light, 64² px, 16 spp, stokes(path, depth 3) in spectral "
        "polarized, path in RGB, reverse mode (`mi.render` + `dr.backward`) with respect to the light's position "
        "or to `pbrdf`'s table (`data`, the shipped Spectralon); each configuration in a fresh process with an "
        "empty kernel cache. First: the first step, which compiles every kernel; warm: the best of the next "
        "three. `pplastic`'s columns are its light gradient in the same variant, the same run.", "",
        "| variant | gradient of | pbrdf first s | pbrdf warm s | pplastic first s | pplastic warm s | "
        "first ratio | warm ratio |",
        "|---|---|---|---|---|---|---|---|", *rows]) + "\n", before="## 4.")


if __name__ == "__main__":
    main()
