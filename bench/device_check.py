"""The checks that need a GPU, for `scripts/device_check.sh`: in
cuda_ad_spectral_polarized and cuda_ad_rgb (``--backend llvm``: the same on
the LLVM variants, a dry run on any machine),

1. the float32 kernels: against the Rust core (`test_jit_path.py`: within
   the float32 bound, 10⁵ random, adversarial and degenerate queries, eval /
   pdf / sample, every layout) and against the float64 reference
   (`test_stress.py`'s lookup error); gradients against finite differences
   (`test_gradients.py`: directions and table entries, forward and reverse,
   and the inverse-rendering recovery), all on this backend's variants;
2. render parity: scenes/sphere.xml against its stored reference (rendered on
   the CPU), by the package's render check (per-pixel and block tests,
   Šidák-corrected, α = 0.01);
3. LLVM-harness figures on this backend: eval throughput (2^20 pairs, warm,
   best of 5; the built-in's too in the polarized variant) and whole-render
   time against a diffuse sphere and Mitsuba's `pplastic`.

    python bench/device_check.py --backend cuda --out OUT

writes OUT/device_check.md and OUT/device_check.json."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from run import probe  # noqa: E402

TABLE = ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf"


def pytest_check(backend: str, variants, *selection) -> dict:
    t0 = time.time()
    env = {**os.environ, "PBRDF_JIT_VARIANTS": ",".join(variants), "PBRDF_JIT_BACKEND": backend}
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *selection],
                       capture_output=True, text=True, env=env, cwd=ROOT / "python_tests")
    tail = (r.stdout + r.stderr).strip().splitlines()[-15:]
    return {"ok": r.returncode == 0, "seconds": round(time.time() - t0, 1), "summary": tail[-1] if tail else "",
            "tail": tail}


def render_parity(variant: str, out: pathlib.Path) -> dict:
    from pbrdf_mitsuba import set_variant, testing

    set_variant(variant)
    t0 = time.time()
    try:
        c = testing.check_render(ROOT / "scenes" / "sphere.xml", ROOT / "scenes" / "references" / "sphere.npz", variant,
                                 passes=8, spp=32, output_dir=out / "failures")
        return {"ok": True, "seconds": round(time.time() - t0, 1), "summary": str(c)}
    except AssertionError as e:
        return {"ok": False, "seconds": round(time.time() - t0, 1), "summary": " ".join(str(e).split())[:600]}


def figures(variant: str, pairs: int, res: int, spp: int) -> dict:
    out = {"eval": probe("throughput", "pbrdf", TABLE, pairs, "{}", variant)["eval"]}
    if "polarized" in variant and "spectral" in variant:
        out["eval_builtin"] = probe("throughput", "measured_polarized", TABLE, pairs, "{}", variant)["eval"]
    renders = {}
    for label, b in (("diffuse", {"type": "diffuse"}), ("pplastic", {"type": "pplastic"}),
                     ("pbrdf", {"type": "pbrdf", "filename": str(TABLE)})):
        renders[label] = probe("render", variant, json.dumps(b), res, spp)
    out["render"] = renders
    return out


def report(backend: str, results: dict) -> str:
    lines = [f"# Device check ({backend})", "", f"Machine: {results['machine']}", ""]
    j = results["jit_parity"]
    g = results["gradients"]
    lines += [f"- Float32 kernels against the core and the float64 reference ({', '.join(results['variants'])}): "
              f"{'pass' if j['ok'] else 'FAIL'} ({j['summary']}, {j['seconds']} s)",
              f"- Gradients against finite differences: {'pass' if g['ok'] else 'FAIL'} ({g['summary']}, {g['seconds']} s)"]
    for v in results["variants"]:
        r = results[v]
        lines.append(f"- Render parity, {v}: {'pass' if r['render_parity']['ok'] else 'FAIL'} "
                     f"({r['render_parity']['summary']})")
    lines += ["", "| variant | pbrdf eval M/s | built-in eval M/s | ratio | render s: diffuse / pplastic / pbrdf | "
              "pbrdf vs diffuse | pplastic vs diffuse |", "|---|---|---|---|---|---|---|"]
    for v in results["variants"]:
        f = results[v]["figures"]
        e = f["eval"]["per_second"] / 1e6
        b = f.get("eval_builtin", {}).get("per_second")
        rd = {k: f["render"][k]["warm"] for k in ("diffuse", "pplastic", "pbrdf")}
        lines.append(f"| {v} | {e:.2f} | {b / 1e6 if b else float('nan'):.2f} | "
                     f"{(e * 1e6 / b) if b else float('nan'):.2f}× | {rd['diffuse']:.3f} / {rd['pplastic']:.3f} / "
                     f"{rd['pbrdf']:.3f} | {rd['pbrdf'] / rd['diffuse']:.2f}× | {rd['pplastic'] / rd['diffuse']:.2f}× |")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backend", choices=("cuda", "llvm"), default="cuda")
    ap.add_argument("--out", default=str(ROOT / "out" / "device_check"))
    ap.add_argument("--pairs", type=int, default=1 << 20)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=64)
    a = ap.parse_args()
    variants = [f"{a.backend}_ad_spectral_polarized", f"{a.backend}_ad_rgb"]
    machine = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version", "--format=csv,noheader"],
                             capture_output=True, text=True).stdout.strip() if a.backend == "cuda" else ""
    results = {"variants": variants, "machine": machine or f"{os.cpu_count()} CPU cores"}
    print("float32 kernels against the core and the float64 reference ...", flush=True)
    results["jit_parity"] = pytest_check(a.backend, variants,
                                         "test_jit_path.py::test_symbolic_path_within_the_f32_bound_of_the_core",
                                         "test_stress.py::test_f32_lookup_error", "-k", "_ad_")
    print(results["jit_parity"]["summary"], flush=True)
    print("gradients against finite differences ...", flush=True)
    results["gradients"] = pytest_check(a.backend, variants, "test_gradients.py")
    print(results["gradients"]["summary"], flush=True)
    for v in variants:
        print(f"{v}: render parity ...", flush=True)
        results[v] = {"render_parity": render_parity(v, pathlib.Path(a.out))}
        print(results[v]["render_parity"]["summary"], flush=True)
        print(f"{v}: throughput and render time ...", flush=True)
        results[v]["figures"] = figures(v, a.pairs, a.res, a.spp)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "device_check.json").write_text(json.dumps(results, indent=1))
    md = report(a.backend, results)
    (out / "device_check.md").write_text(md)
    print(md)
    ok = results["jit_parity"]["ok"] and results["gradients"]["ok"] and all(results[v]["render_parity"]["ok"] for v in variants)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
