"""The false-positive rate and the power of pbrdf_mitsuba.testing's render
check, measured over repeated runs at default settings (8 passes at the
reference's spp, α = 0.01) on scenes/sphere.xml in
scalar_spectral_polarized:

- re-renders with other seeds (must pass: the false-positive rate);
- the point light 1 % and 2 % brighter, the ground's albedo 1 % and 2 %
  higher (must fail: the power);
- sampling-only changes (must pass): a sharp gold sphere (Mitsuba's
  roughconductor, α 0.02, tabulated by the workbench) against references
  rendered with the scene's default alpha_sample (0.6), checked with
  alpha_sample 0.02 and "auto"; a rough one (α 0.3) with 0.02. Two
  references per row (other seeds), each against half of the runs, as one
  reference's luck is shared by every run against it.

    .venv/bin/python bench/render_checks.py [--runs N] [--changed-runs N] [--sampling-runs N]

writes bench/render_checks.md. From each run's smallest p-value it also
gives the false-positive rate at other nominal levels α."""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCENE = ROOT / "scenes" / "sphere.xml"
REF = ROOT / "scenes" / "references" / "sphere.npz"
VARIANT = "scalar_spectral_polarized"
LEVELS = (0.01, 0.05, 0.2, 0.5)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=80, help="re-renders with other seeds")
    ap.add_argument("--changed-runs", type=int, default=20, help="runs per changed scene")
    ap.add_argument("--sampling-runs", type=int, default=40, help="runs per sampling-only change (sharp gold)")
    a = ap.parse_args()
    from pbrdf_mitsuba import testing

    t0 = time.time()
    tmp = pathlib.Path(tempfile.mkdtemp())
    auto_scene = tmp / "sphere_auto.xml"
    auto_scene.write_text(SCENE.read_text().replace('<float name="alpha_sample" value="$alpha"/>',
                                                    '<string name="alpha_sample" value="auto"/>'))
    tables = {}
    for name, alpha, shape in (("sharp", 0.02, "24,16,48"), ("rough", 0.3, "24,16,32")):
        tables[name] = str(tmp / f"{name}.pbsdf")
        subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.table", "tabulate", "roughconductor", tables[name],
                        "--param", f"alpha={alpha}", "--param", "material=Au", "--shape", shape],
                       check=True, capture_output=True)

    def runs(ref, n, seed0, scene=SCENE, **params):
        out = []
        for r in range(n):
            imgs, ch = testing.render_passes(scene, VARIANT, 8, ref.spp, ref.res, seed=seed0 + 8 * r, **params)
            out.append(testing.compare(imgs, ref.spp, ref, channels=ch))
        return out

    references = {}

    def against_two_references(n, table, scene=SCENE, **params):
        """n runs, half against each of two references rendered with the scene's defaults."""
        if table not in references:
            references[table] = []
            for i in (1, 2):
                imgs, ch = testing.render_passes(SCENE, VARIANT, 64, 64, 32, seed=i * 1_000_000, table=table)
                references[table].append(testing.Reference.from_passes(imgs, ch, 64, VARIANT))
        return [c for i, ref in enumerate(references[table])
                for c in runs(ref, (n + i) // 2, 10_000 * (i + 1), scene, table=table, **params)]

    ref = testing.Reference.load(REF)
    null = [("sphere, re-rendered with other seeds", runs(ref, a.runs, 10_000))]
    changed = [(f"sphere, {name}", runs(ref, a.changed_runs, 500_000, **params))
               for name, params in [("light +1 %", {"light": "12.12"}), ("light +2 %", {"light": "12.24"}),
                                    ("albedo +1 %", {"albedo": "0.404"}), ("albedo +2 %", {"albedo": "0.408"})]]
    sampling = [
        ("sharp gold, alpha_sample 0.02", against_two_references(a.sampling_runs, tables["sharp"], alpha="0.02")),
        ("sharp gold, alpha_sample auto", against_two_references(a.sampling_runs, tables["sharp"], auto_scene)),
        ("rough gold, alpha_sample 0.02",
         against_two_references(a.sampling_runs // 2, tables["rough"], alpha="0.02"))]

    fails = lambda cs, kind=None: sum(any(kind in f[0] for f in c.failures) if kind else not c.ok  # noqa: E731
                                      for c in cs)
    n_tests = null[0][1][0].n_tests
    lines = ["# Render check: false-positive rate and power", "",
             f"Measured by `bench/render_checks.py` on `scenes/sphere.xml` in {VARIANT}: reference "
             f"{ref.passes} passes × {ref.spp} spp at {ref.res}²; each check 8 passes × {ref.spp} spp with seeds "
             f"not used by the reference; {n_tests} tests per check (pixel channels and block means of the whole "
             f"image, 8 × 8 and 4 × 4 px), Šidák-corrected to α = 0.01. Sampling-only changes: a gold sphere "
             "(`roughconductor`, Au, tabulated by `python -m pbrdf_mitsuba.table tabulate`; sharp α 0.02, rough "
             "α 0.3), two references of 64 × 64 spp with the scene's default alpha_sample (0.6), half of the runs "
             f"against each. Runs: {a.runs} re-renders, {a.changed_runs} per change, {a.sampling_runs} per sharp "
             "sampling change (fewer than the 200 and 50 measured before the sampling rows existed, to fit about 15 "
             f"minutes on 2 cores: {time.time() - t0:.0f} s).", "",
             "| renders | runs | check fails | on a pixel test | on a block mean |", "|---|---|---|---|---|"]
    for name, cs in null + changed + sampling:
        lines.append(f"| {name} | {len(cs)} | {fails(cs)} ({fails(cs) / len(cs):.0%}) | {fails(cs, 'pixel')} | "
                     f"{fails(cs, 'mean of')} |")
    lines += ["", "False-positive rate at other nominal levels (runs that must pass; from their smallest p-values):",
              "", "| renders | " + " | ".join(f"α = {x:g}" for x in LEVELS) + " |",
              "|---|" + "---|" * len(LEVELS)]
    for name, cs in null + sampling:
        thr = [1 - (1 - x) ** (1 / cs[0].n_tests) for x in LEVELS]
        lines.append(f"| {name} | " + " | ".join(f"{sum(c.p_min < t for c in cs) / len(cs):.3f}" for t in thr) + " |")
    out = ROOT / "bench" / "render_checks.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
