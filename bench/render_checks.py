"""The false-positive rate and the power of pbrdf_mitsuba.testing's render
check, measured over repeated runs at default settings (8 passes at the
reference's spp, α = 0.01) on scenes/sphere.xml in
scalar_spectral_polarized:

- re-renders with other seeds (must pass: the false-positive rate);
- the point light 1 % and 2 % brighter, the ground's albedo 1 % and 2 %
  higher (must fail: the power), and the same with per-pixel tests only
  (what the check had before block means).

    .venv/bin/python bench/render_checks.py [--runs N]

writes bench/render_checks.md. From each null run's smallest p-value it
also gives the false-positive rate at other nominal levels α."""

from __future__ import annotations

import argparse
import math
import pathlib
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCENE = ROOT / "scenes" / "sphere.xml"
REF = ROOT / "scenes" / "references" / "sphere.npz"
VARIANT = "scalar_spectral_polarized"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=200, help="re-renders with other seeds")
    ap.add_argument("--changed-runs", type=int, default=50, help="runs per changed scene")
    a = ap.parse_args()
    from pbrdf_mitsuba import testing

    ref = testing.Reference.load(REF)
    t0 = time.time()

    def runs(n, seed0, **params):
        out = []
        for r in range(n):
            imgs, ch = testing._render_passes(SCENE, VARIANT, 8, ref.spp, ref.res, seed=seed0 + 8 * r, **params)
            c = testing.compare(imgs, ref.spp, ref, channels=ch)
            out.append((c.ok, c.p_min, _pixel_only_fails(imgs, ref, testing), c.n_tests))
        return out

    null = runs(a.runs, 10_000)
    rows = []
    for name, params in [("light +1 %", {"light": "12.12"}), ("light +2 %", {"light": "12.24"}),
                         ("albedo +1 %", {"albedo": "0.404"}), ("albedo +2 %", {"albedo": "0.408"})]:
        rows.append((name, runs(a.changed_runs, 500_000, **params)))
    n_tests = null[0][3]
    lines = ["# Render check: false-positive rate and power", "",
             f"Measured by `bench/render_checks.py` on `scenes/sphere.xml` in {VARIANT}: reference "
             f"{ref.passes} passes × {ref.spp} spp at {ref.res}²; each check 8 passes × {ref.spp} spp with seeds "
             f"not used by the reference; {n_tests} tests per check (pixel channels and block means of the whole "
             f"image, 8 × 8 and 4 × 4 px), Šidák-corrected to α = 0.01. ({time.time() - t0:.0f} s)", "",
             "| renders | runs | check fails (pixel + block means) | per-pixel tests only fail |",
             "|---|---|---|---|"]
    fails = lambda rs: sum(not r[0] for r in rs)  # noqa: E731
    px = lambda rs: sum(r[2] for r in rs)  # noqa: E731
    lines.append(f"| re-rendered, other seeds | {len(null)} | {fails(null)} ({fails(null) / len(null):.1%}) | "
                 f"{px(null)} |")
    for name, rs in rows:
        lines.append(f"| {name} | {len(rs)} | {fails(rs)} ({fails(rs) / len(rs):.0%}) | {px(rs)} ({px(rs) / len(rs):.0%}) |")
    lines += ["", "False-positive rate at other nominal levels (from the null runs' smallest p-values):", "",
              "| nominal α | observed |", "|---|---|"]
    for alpha in (0.01, 0.05, 0.2, 0.5):
        thr = 1 - (1 - alpha) ** (1 / n_tests)
        lines.append(f"| {alpha:g} | {sum(r[1] < thr for r in null) / len(null):.3f} |")
    out = ROOT / "bench" / "render_checks.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _pixel_only_fails(imgs, ref, testing) -> bool:
    """The check as it was: per-pixel z-tests only, Šidák over the pixel channels."""
    k = imgs.shape[0]
    mean, var = imgs.mean(0), imgs.var(0, ddof=1)
    se2 = np.maximum(ref.var, var) / k + ref.var / ref.passes
    z = testing._z(mean - ref.mean, se2, ref.mean)
    n = z.size
    thr = 1 - (1 - 0.01) ** (1 / n)
    p = np.frompyfunc(lambda v: math.erfc(v / math.sqrt(2)), 1, 1)(z).astype(float)
    return bool((p < thr).any())


if __name__ == "__main__":
    main()
