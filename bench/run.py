"""Benchmarks against Mitsuba's built-in measured_polarized, measured in the
same run (this machine is shared and noisy: ratios are what count).

    .venv/bin/python bench/run.py [--quick]

writes bench/results.md. Measured so far (issue 4 will extend this):
load time and resident memory in fresh processes, and LLVM batch
eval/sample throughput on 2^20 direction pairs. The full-resolution table
(361 × 91 × 91 × 5 × 4 × 4 float32, 912 MiB) is the Spectralon data
resampled onto the full KAIST grid, generated into bench/data/ (not
committed)."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
DATA = ROOT / "bench" / "data"
LOWRES = ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf"


def full_resolution_table(path: pathlib.Path) -> pathlib.Path:
    """Spectralon resampled (multilinear, clamped) onto the full KAIST grid."""
    if path.exists():
        return path
    sys.path.insert(0, str(ROOT / "python"))
    from pbrdf_mitsuba import tensor_file

    src = tensor_file.read(LOWRES)
    m = src["M"].astype(np.float32)
    g_src = tensor_file.kaist_grids(*m.shape[:3])
    g_dst = tensor_file.kaist_grids(361, 91, 91)

    def weights(grid, x):
        i = np.clip(np.searchsorted(grid, x) - 1, 0, len(grid) - 2)
        t = np.clip((x - grid[i]) / (grid[i + 1] - grid[i]), 0, 1)
        return i, t.astype(np.float32)

    (ip, tp), (id_, td), (ih, th) = (weights(a, b) for a, b in zip(g_src, g_dst))
    # Separable interpolation: θh, then θd, then φd (NaN propagates like a lookup).
    a = m[:, :, ih] * (1 - th)[None, None, :, None, None, None] + m[:, :, ih + 1] * th[None, None, :, None, None, None]
    a = a[:, id_] * (1 - td)[None, :, None, None, None, None] + a[:, id_ + 1] * td[None, :, None, None, None, None]
    out = np.empty((361,) + a.shape[1:], np.float32)
    for k in range(361):
        out[k] = a[ip[k]] * (1 - tp[k]) + a[ip[k] + 1] * tp[k]
    path.parent.mkdir(parents=True, exist_ok=True)
    tensor_file.write(path, {"phi_d": g_dst[0][None], "theta_d": g_dst[1][None], "theta_h": g_dst[2][None],
                             "wvls": src["wvls"].astype(np.uint16), "M": out})
    return path


def explicit_copy(path: pathlib.Path) -> pathlib.Path:
    """The low-res table with its grids written in (the built-in needs them)."""
    dst = DATA / "spectralon_lowres_grids.pbsdf"
    if not dst.exists():
        sys.path.insert(0, str(ROOT / "python"))
        from pbrdf_mitsuba import tensor_file

        DATA.mkdir(parents=True, exist_ok=True)
        tensor_file.with_explicit_grids(path, dst)
    return dst


LOAD_PROBE = r"""
import json, sys, time
def rss():
    f = dict(l.split(':', 1) for l in open('/proc/self/status'))
    return int(f['VmRSS'].split()[0]) * 1024, int(f['VmHWM'].split()[0]) * 1024
import mitsuba as mi
mi.set_variant(sys.argv[1])
import pbrdf_mitsuba
r0, _ = rss()
t = time.perf_counter()
b = mi.load_dict({'type': sys.argv[2], 'filename': sys.argv[3]})
dt = time.perf_counter() - t
r1, peak = rss()
print(json.dumps({'seconds': dt, 'rss_after': r1 - r0, 'peak': peak - r0}))
"""


def load(variant, plugin, table):
    out = subprocess.run([sys.executable, "-c", LOAD_PROBE, variant, plugin, str(table)], capture_output=True,
                         text=True, timeout=600)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


THROUGHPUT_PROBE = r"""
import json, sys, time
import numpy as np
import mitsuba as mi, drjit as dr
mi.set_variant('llvm_ad_spectral_polarized')
import pbrdf_mitsuba
plugin, table, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
b = mi.load_dict({'type': plugin, 'filename': table})
rng = np.random.default_rng(0)
def hemi():
    v = rng.normal(size=(3, n)); v[2] = np.abs(v[2]); return v / np.linalg.norm(v, axis=0)
si = dr.zeros(mi.SurfaceInteraction3f, n)
si.wi = mi.Vector3f(hemi())
si.wavelengths = mi.UnpolarizedSpectrum(*[mi.Float(rng.uniform(400, 700, n)) for _ in range(4)])
wo = mi.Vector3f(hemi()); s1 = mi.Float(rng.uniform(size=n)); s2 = mi.Point2f(rng.uniform(size=(2, n)))
ctx = mi.BSDFContext()
res = {}
for name, f in [('eval', lambda: b.eval(ctx, si, wo)), ('sample', lambda: b.sample(ctx, si, s1, s2))]:
    t = time.perf_counter(); dr.eval(f()); first = time.perf_counter() - t
    best = 1e9
    for _ in range(3):
        t = time.perf_counter(); dr.eval(f()); dr.sync_thread(); best = min(best, time.perf_counter() - t)
    res[name] = {'first_call_s': first, 'per_second': n / best}
print(json.dumps(res))
"""


def throughput(plugin, table, n):
    out = subprocess.run([sys.executable, "-c", THROUGHPUT_PROBE, plugin, str(table), str(n)], capture_output=True,
                         text=True, timeout=3600)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="skip the full-resolution table")
    ap.add_argument("--pairs", type=int, default=1 << 20)
    a = ap.parse_args(argv)
    tables = {"low-res (22×9×9×5)": explicit_copy(LOWRES)}
    if not a.quick:
        t = time.time()
        tables["full (361×91×91×5)"] = full_resolution_table(DATA / "spectralon_full.pbsdf")
        print(f"full-resolution table ready ({time.time() - t:.0f} s)", flush=True)
    lines = ["# Benchmarks", "", f"Command: `.venv/bin/python bench/run.py{' --quick' if a.quick else ''}` "
             f"({time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores). Ratios are pbrdf / built-in, from the same run.", ""]
    lines += ["## Load (fresh process each)", "",
              "| table | variant | pbrdf s | built-in s | speed-up | pbrdf RSS after load | built-in RSS after load | file |",
              "|---|---|---|---|---|---|---|---|"]
    for name, table in tables.items():
        size = table.stat().st_size
        for variant in ("scalar_spectral_polarized", "llvm_ad_spectral_polarized"):
            ours, ref = load(variant, "pbrdf", table), load(variant, "measured_polarized", table)
            lines.append(f"| {name} | {variant} | {ours['seconds']:.3f} | {ref['seconds']:.3f} | "
                         f"{ref['seconds'] / ours['seconds']:.1f}× | {ours['rss_after'] / 2**20:.0f} MiB "
                         f"({ours['rss_after'] / size:.0%}) | {ref['rss_after'] / 2**20:.0f} MiB "
                         f"({ref['rss_after'] / size:.0%}) | {size / 2**20:.0f} MiB |")
            print(lines[-1], flush=True)
    lines += ["", f"## LLVM batch throughput ({a.pairs} pairs, llvm_ad_spectral_polarized)", "",
              "pbrdf runs evaluated (host batch API); the built-in's first call includes its kernel compile.", "",
              "| table | op | pbrdf M/s | built-in M/s | ratio | pbrdf first call s | built-in first call s |",
              "|---|---|---|---|---|---|---|"]
    for name, table in tables.items():
        ours, ref = throughput("pbrdf", table, a.pairs), throughput("measured_polarized", table, a.pairs)
        for op in ("eval", "sample"):
            lines.append(f"| {name} | {op} | {ours[op]['per_second'] / 1e6:.2f} | {ref[op]['per_second'] / 1e6:.2f} | "
                         f"{ours[op]['per_second'] / ref[op]['per_second']:.2f}× | {ours[op]['first_call_s']:.2f} | "
                         f"{ref[op]['first_call_s']:.2f} |")
            print(lines[-1], flush=True)
    (ROOT / "bench" / "results.md").write_text("\n".join(lines) + "\n")
    print("wrote bench/results.md")


if __name__ == "__main__":
    main()
