"""The JIT variants' symbolic path in one run: its kernels against another
build of the plugin (a baseline: an earlier commit's), the built-in `measured_polarized` and
Mitsuba's analytic `pplastic`. LLVM eval throughput (2^20 pairs, warm
kernels, evaluated inputs, best of 5; `bench/probes/throughput.py`) and
whole-render time against a diffuse sphere (256², 64 spp, stokes(path) or
path, warm, and the first render, which compiles every kernel: each
configuration starts with an empty Dr.Jit kernel cache; `bench/probes/render.py`).
Beside them the gather limit of the table layout (`bench/probes/gathers.py`:
a kernel doing only the lookup's packet gathers on the same directions) and,
to show where a render's time goes, the same table cut to one band (8
gathers per query instead of 40). The built-in's eval is measured on the
low-res table only (it takes minutes per call at full resolution).

    .venv/bin/python bench/jit.py [--baseline DIR [--baseline-name NAME --baseline-note TEXT]] [--pairs N]

DIR holds plugins/pbrdf.so built from an earlier commit (check out its
cpp_plugin/, build, copy the plugin there); without it that column is left
out. Writes section 3d of bench/results.md (replacing it if present)."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from run import full_resolution_table, probe, replace_section  # noqa: E402

LOWRES = ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf"
VARIANTS = ("llvm_ad_spectral_polarized", "llvm_ad_rgb", "llvm_ad_mono_polarized")


def with_plugin(directory, name, *args, timeout=3600):
    """A probe run with another build of the plugin first on Mitsuba's path (None: the installed one)."""
    env = os.environ.pop("PBRDF_PLUGIN_DIR", None)
    if directory:
        os.environ["PBRDF_PLUGIN_DIR"] = str(directory)
    try:
        return probe(name, *args, timeout=timeout)
    finally:
        os.environ.pop("PBRDF_PLUGIN_DIR", None)
        if env:
            os.environ["PBRDF_PLUGIN_DIR"] = env


def single_band(path, out):
    """The table cut to its band nearest 550 nm: 8 packet gathers per lookup instead of 8 per band."""
    from pbrdf_mitsuba import tensor_file

    fields = tensor_file.read(path)
    k = int(abs(fields["wvls"].astype(float) - 550).argmin())
    fields["wvls"] = fields["wvls"][k:k + 1]
    fields["M"] = np.ascontiguousarray(fields["M"][:, :, :, k:k + 1])
    tensor_file.write(out, fields)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default=str(ROOT / "bench" / "data" / "baseline"), help="DIR/plugins/pbrdf.so: another build")
    ap.add_argument("--baseline-name", default="baseline", help="its column's name")
    ap.add_argument("--baseline-note", default="the plugin built from an earlier commit.", help="what it is, for the text")
    ap.add_argument("--pairs", type=int, default=1 << 20)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--render-timeout", type=int, default=300, help="seconds for one configuration's three renders")
    ap.add_argument("--skip-builtin", action="store_true", help="leave out the built-in's renders (minutes each)")
    a = ap.parse_args()
    baseline = pathlib.Path(a.baseline) if (pathlib.Path(a.baseline) / "plugins" / "pbrdf.so").exists() else None
    base = a.baseline_name
    full = full_resolution_table(ROOT / "bench" / "data" / "spectralon_full.pbsdf")
    one_band = single_band(LOWRES, ROOT / "bench" / "data" / "spectralon_lowres_550nm.pbsdf")
    lines = ["## 3d. JIT kernels against the gather limit, the built-in and a baseline build", "",
             f"One run: eval {a.pairs} pairs, warm, best of 5 (M/s); renders {a.res}², {a.spp} spp, stokes(path) or "
             "path, the Spectralon low-res table, warm (first: the render that compiles, from an empty kernel "
             "cache). " + (f"{base}: {a.baseline_note} " if baseline else "") +
             "Gather limit: `bench/gathers.cpp`, a kernel doing only the "
             "lookup's packet gathers (every band at the cell's 8 corners, 16 floats each) on the same directions, "
             "with as many threads. One band: the table cut to its 550 nm band (8 gathers per query instead of 40).",
             "",
             f"| variant | table | pbrdf | pbrdf {base} | built-in | gather limit | pbrdf / {base} "
             "| pbrdf / built-in | pbrdf / gather limit |",
             "|---|---|---|---|---|---|---|---|---|"]
    for variant in VARIANTS:
        for name, table in (("low-res", LOWRES), ("full", full), ("low-res, one band (550 nm)", one_band)):
            if name != "low-res" and variant != VARIANTS[0]:
                continue
            r = {"pbrdf": with_plugin(None, "throughput", "pbrdf", table, a.pairs, "{}", variant)["eval"]["per_second"]}
            if baseline and name != "low-res, one band (550 nm)":
                r["baseline"] = with_plugin(baseline, "throughput", "pbrdf", table, a.pairs, "{}", variant)["eval"]["per_second"]
            if "spectral_polarized" in variant:
                r["limit"] = probe("gathers", table, a.pairs)["per_second"]
                if name == "low-res":
                    r["builtin"] = probe("throughput", "measured_polarized", table, a.pairs, "{}", variant)["eval"]["per_second"]
            f = {k: f"{v / 1e6:.2f}" for k, v in r.items()}
            ratio = {k: f"{r['pbrdf'] / v:.2f}×" for k, v in r.items()}
            lines.append(f"| {variant} | {name} | {f['pbrdf']} | {f.get('baseline', '–')} | {f.get('builtin', '–')} | "
                         f"{f.get('limit', '–')} | {ratio.get('baseline', '–')} | {ratio.get('builtin', '–')} | "
                         f"{ratio.get('limit', '–')} |")
            print(lines[-1], flush=True)
    lines += ["", "| variant | BSDF | first s | warm s | vs diffuse |", "|---|---|---|---|---|"]
    table = str(LOWRES)
    for variant in VARIANTS:
        bsdfs = [("diffuse", None, {"type": "diffuse"}), ("pplastic", None, {"type": "pplastic"})]
        if "spectral_polarized" in variant and not a.skip_builtin:
            bsdfs.append(("measured_polarized (built-in)", None, {"type": "measured_polarized", "filename": table}))
        bsdfs.append(("pbrdf", None, {"type": "pbrdf", "filename": table}))
        if "spectral_polarized" in variant:
            bsdfs.append(("pbrdf, one band (550 nm)", None, {"type": "pbrdf", "filename": str(one_band)}))
        if baseline:
            bsdfs.append((f"pbrdf {base}", baseline, {"type": "pbrdf", "filename": table}))
        diffuse = None
        for label, plugin, b in bsdfs:
            try:
                # An empty kernel cache: the first render compiles every kernel it runs.
                with tempfile.TemporaryDirectory() as cache:
                    os.environ["DRJIT_CACHE_DIR"] = cache
                    r = with_plugin(plugin, "render", variant, json.dumps(b), a.res, a.spp, timeout=a.render_timeout)
            except subprocess.TimeoutExpired:
                lines.append(f"| {variant} | {label} | > {a.render_timeout} (three renders did not finish) | – | – |")
                print(lines[-1], flush=True)
                continue
            finally:
                os.environ.pop("DRJIT_CACHE_DIR", None)
            diffuse = diffuse or r["warm"]
            lines.append(f"| {variant} | {label} | {r['first']:.2f} | {r['warm']:.2f} | {r['warm'] / diffuse:.2f}× |")
            print(lines[-1], flush=True)
    replace_section("## 3d.", "\n".join(lines) + "\n", before="## 4.")


if __name__ == "__main__":
    main()
