"""Benchmarks against Mitsuba's built-in measured_polarized, measured in the
same run (this machine is shared and noisy: ratios are what count).

    .venv/bin/pip install -r bench/requirements.txt   # matplotlib, for the plots
    .venv/bin/python bench/run.py [--quick] [--only SECTION ...]

writes bench/results.md and bench/*.png. Sections: load, scalar, llvm,
storage, accuracy, convergence, tabulated, render. Tables: the real
Spectralon data (22×9×9×5), a full-resolution table (361×91×91×5×4×4
float32, 912 MiB: the Spectralon data resampled onto the full KAIST grid,
generated into bench/data/, not committed), synthetic gold-like specular
tables (rough α = 0.15, sharp α = 0.02) and a layered one that no GGX lobe
fits (two lobes and retro-reflection)."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
DATA = ROOT / "bench" / "data"
LOWRES = ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf"
# The tests' float64 oracle and synthetic tables (python_tests/reference.py,
# synthetic.py): kept out of the package, shared with the benchmarks.
sys.path.insert(0, str(ROOT / "python_tests"))


def run_json(args, timeout=3600):
    out = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
    if out.returncode != 0:
        raise RuntimeError(f"{args[:3]}: {out.stderr[-3000:]}")
    last = out.stdout.strip().splitlines()[-1]
    return json.loads(last[last.index("{"):])  # Mitsuba's log may leave colour codes before it


def replace_section(heading: str, section: str, before: str | None = None) -> None:
    """Puts ``section`` (markdown starting with ``heading``) into
    bench/results.md: in place of the section with that heading, or before
    the heading ``before``, or at the end."""
    path = ROOT / "bench" / "results.md"
    res = path.read_text()
    if heading in res:
        res = re.sub(re.escape(heading) + r".*?(?=\n## |\Z)", lambda _: section.rstrip() + "\n", res, flags=re.S)
    elif before and before in res:
        res = res.replace(before, section.rstrip() + "\n\n" + before, 1)
    else:
        res = res.rstrip() + "\n\n" + section
    path.write_text(res)


def probe(name, *args, timeout=3600):
    """Runs bench/probes/NAME.py in a fresh process and returns its JSON."""
    return run_json([sys.executable, str(ROOT / "bench" / "probes" / f"{name}.py"), *map(str, args)], timeout)


# --- Tables -------------------------------------------------------------------

def full_resolution_table(path: pathlib.Path) -> pathlib.Path:
    """Spectralon resampled (multilinear, clamped) onto the full KAIST grid."""
    if path.exists():
        return path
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


def tables(quick: bool) -> dict[str, pathlib.Path]:
    import synthetic
    from pbrdf_mitsuba.table import explicit_grids

    DATA.mkdir(parents=True, exist_ok=True)
    t = {"low-res": DATA / "spectralon_lowres_grids.pbsdf", "rough": DATA / "specular_rough.pbsdf",
         "sharp": DATA / "specular_sharp.pbsdf", "layered": DATA / "layered.pbsdf"}
    if not t["low-res"].exists():
        explicit_grids(LOWRES, t["low-res"])
    if not t["rough"].exists():
        synthetic.specular_table(t["rough"], alpha=0.15)
    if not t["sharp"].exists():
        synthetic.specular_table(t["sharp"], alpha=0.02, shape=(24, 16, 48))
    if not t["layered"].exists():
        synthetic.layered_table(t["layered"])
    if not quick:
        t["full"] = full_resolution_table(DATA / "spectralon_full.pbsdf")
    return t


NAMES = {"low-res": "Spectralon low-res (22×9×9×5)", "full": "Spectralon full (361×91×91×5)",
         "rough": "rough specular α=0.15 (24×16×32×5)", "sharp": "sharp specular α=0.02 (24×16×48×5)",
         "layered": "layered: α 0.03 + α 0.3 + retro (24×32×48×5)"}

# --- 1. Load -------------------------------------------------------------------



def load_section(t, lines):
    lines += ["## 1. Load (fresh process each)", "",
              "Wall time of `mi.load_dict` and resident memory right after it, above the process's before. "
              "The LLVM symbolic path uploads the whole table into Dr.Jit memory at load.", "",
              "| table | variant | pbrdf mode | pbrdf s | built-in s | speed-up | pbrdf RSS after load | "
              "built-in RSS after load | built-in peak | file |", "|---|---|---|---|---|---|---|---|---|---|"]
    modes = [("scalar_spectral_polarized", "default (read on demand)", {}),
             ("scalar_spectral_polarized", "precision=half", {"precision": "half"}),
             ("scalar_rgb", "RGB (M00 only)", {}),
             ("llvm_ad_spectral_polarized", "symbolic (upload)", {}),
             ("llvm_ad_spectral_polarized", "batch (read on demand)", {"jit_path": "batch"})]
    for name in ("low-res", "full"):
        if name not in t:
            continue
        size = t[name].stat().st_size
        refs = {}
        for variant, mode, params in modes:
            ours = probe("load", variant, "pbrdf", t[name], json.dumps(params))
            if variant not in refs:
                # The built-in needs a fixed wavelength outside spectral variants.
                ref_params = {} if "spectral" in variant else {"wavelength": 550.0}
                refs[variant] = probe("load", variant, "measured_polarized", t[name], json.dumps(ref_params))
            ref = refs[variant]
            lines.append(f"| {NAMES[name]} | {variant} | {mode} | {ours['seconds']:.3f} | {ref['seconds']:.3f} | "
                         f"{ref['seconds'] / ours['seconds']:.1f}× | {ours['rss_after'] / 2**20:.1f} MiB "
                         f"({ours['rss_after'] / size:.1%}) | {ref['rss_after'] / 2**20:.0f} MiB "
                         f"({ref['rss_after'] / size:.0%}) | {ref['peak'] / 2**20:.0f} MiB | {size / 2**20:.0f} MiB |")
            print(lines[-1], flush=True)
    lines.append("")


# --- 2. Scalar throughput (C++ harness) -------------------------------------------

def harness(cmd, variant, plugin, table, *args):
    import mitsuba
    import pbrdf_mitsuba

    dirs = f"{pbrdf_mitsuba.plugin_dir()}:{os.path.dirname(mitsuba.__file__)}"
    return run_json([pbrdf_mitsuba.harness_path(), cmd, variant, dirs, plugin, str(table), *map(str, args)])


def scalar_section(t, lines, n):
    lines += ["## 2. Scalar throughput (single thread, Mitsuba's C++ interface)", "",
              f"`bench/harness.cpp` creates each plugin through the PluginManager in scalar_spectral_polarized "
              f"and calls it in a loop on {n} random pairs (M calls/s).", "",
              "| table | op | pbrdf | built-in | ratio | pplastic |", "|---|---|---|---|---|---|"]
    plastic = harness("bench", "scalar_spectral_polarized", "pplastic", "-", n)
    for name in ("low-res", "full", "sharp"):
        if name not in t:
            continue
        ours = harness("bench", "scalar_spectral_polarized", "pbrdf", t[name], n)
        ref = harness("bench", "scalar_spectral_polarized", "measured_polarized", t[name], n)
        for op in ("eval", "pdf", "sample"):
            k = f"{op}_per_s"
            lines.append(f"| {NAMES[name]} | {op} | {ours[k] / 1e6:.2f} | {ref[k] / 1e6:.2f} | "
                         f"{ours[k] / ref[k]:.2f}× | {plastic[k] / 1e6:.2f} |")
            print(lines[-1], flush=True)
    lines.append("")


# --- 3. LLVM throughput --------------------------------------------------------------



def llvm_section(t, lines, n):
    lines += [f"## 3. LLVM throughput ({n} pairs, llvm_ad_spectral_polarized, 2 threads)", "",
              "Best of 3 repeated calls (M/s); the first call includes kernel compilation.", "",
              "| table | op | pbrdf symbolic | pbrdf batch | built-in | symbolic / built-in | batch / built-in | "
              "first call s: symbolic / batch / built-in |", "|---|---|---|---|---|---|---|---|"]
    for name in ("low-res", "full"):
        if name not in t:
            continue
        sym = probe("throughput", "pbrdf", t[name], n, "{}")
        bat = probe("throughput", "pbrdf", t[name], n, json.dumps({"jit_path": "batch"}))
        ref = probe("throughput", "measured_polarized", t[name], n, "{}")
        for op in ("eval", "sample"):
            s, b, r = (x[op]["per_second"] for x in (sym, bat, ref))
            lines.append(f"| {NAMES[name]} | {op} | {s / 1e6:.2f} | {b / 1e6:.2f} | {r / 1e6:.2f} | {s / r:.2f}× | "
                         f"{b / r:.2f}× | {sym[op]['first_call_s']:.1f} / {bat[op]['first_call_s']:.1f} / "
                         f"{ref[op]['first_call_s']:.1f} |")
            print(lines[-1], flush=True)
    lines.append("")


# --- 4. Storage modes: error against the full f32 table vs memory ---------------------

def storage_section(t, lines, n=1 << 20):
    from reference import random_queries

    from pbrdf_mitsuba.core import Bsdf, CoreError

    lines += ["## 4. Storage modes: accuracy against the f32 table vs memory", "",
              f"Rust core (C ABI), {n} random pairs and wavelengths. Error: max and RMS over all queries and "
              "entries of |M − M_f32|, relative to max(|M_f32| over the matrix).", "",
              "| table | mode | memory held | of the file | max rel. error | RMS rel. error |",
              "|---|---|---|---|---|---|"]
    wi, wo, wl, _, _ = random_queries(n, seed=3)
    for name in ("low-res", "sharp", "full"):
        if name not in t:
            continue
        size = t[name].stat().st_size
        ref = Bsdf(t[name]).eval(wi, wo, wl)
        ref_m00 = ref[:, 0, 0, :]
        scale = np.abs(ref).max(axis=(1, 2), keepdims=True) + 1e-30
        for mode, kw in [("single (read on demand)", {}), ("half", {"precision": "half"}),
                         ("M00 only (unpolarized variants)", {"polarized": False}),
                         ("M00 only, half", {"polarized": False, "precision": "half"}),
                         ("bands around 550 nm (fixed wavelength)", {"wavelength": 550.0})]:
            try:
                b = Bsdf(t[name], **kw)
            except CoreError as e:  # e.g. half precision cannot hold a sharp peak
                lines.append(f"| {NAMES[name]} | {mode} | – | – | refused: {str(e).split(': ', 1)[1].split(' (in ')[0]} | |")
                print(lines[-1], flush=True)
                continue
            held = b.info["table_bytes"] if not b.info["read_on_demand"] else size
            if kw.get("polarized") is False:
                got = b.eval(wi, wo, wl)
                err = np.abs(got - ref_m00) / scale[:, 0, 0, :]
            elif "wavelength" in kw:
                full = Bsdf(t[name]).eval(wi, wo, np.full_like(wl, 550.0))
                err = np.abs(b.eval(wi, wo) - full) / (np.abs(full).max(axis=(1, 2), keepdims=True) + 1e-30)
            else:
                got = b.eval(wi, wo, wl)
                err = np.abs(got - ref) / scale
            lines.append(f"| {NAMES[name]} | {mode} | {held / 2**20:.1f} MiB | {held / size:.1%} | {err.max():.2e} | "
                         f"{np.sqrt(np.mean(err ** 2)):.2e} |")
            print(lines[-1], flush=True)
            del b
    lines.append("")


# --- 5. f32 lookup against the float64 reference ------------------------------------

def accuracy_section(t, lines, n=200_000):
    from reference import Table, normalize, random_queries

    from pbrdf_mitsuba.core import Bsdf

    lines += ["## 5. f32 lookup vs a float64 reference lookup", "",
              f"{n} random pairs (python_tests/reference.py, float64 numpy); relative to the matrix's largest "
              "entry. The stress suite (python_tests/test_stress.py) asserts ≤ 1e-5 of the largest node of the cells "
              "reached; relative to the matrix's own largest entry the error is larger where a sharp lobe's value lies "
              "far below its cell's peak node.", "",
              "| table | 50 % | 99 % | 99.99 % | max |", "|---|---|---|---|---|"]
    wi, wo, _, _, _ = random_queries(n, seed=5)
    wi32, wo32 = (normalize(w.astype(np.float32).astype(float)) for w in (wi, wo))
    wl = np.tile(np.array([[450.0], [520.0], [580.0], [640.0]]), n)
    for name in ("low-res", "rough", "sharp"):
        ours = np.moveaxis(Bsdf(t[name]).eval(wi32, wo32, wl), -1, 1)
        ref = Table(t[name]).eval(wi32, wo32, wl)
        rel = np.abs(ours - ref) / (np.abs(ref).max(axis=(2, 3), keepdims=True) + 1e-30)
        q = np.quantile(rel, [0.5, 0.99, 0.9999, 1.0])
        lines.append(f"| {NAMES[name]} | {q[0]:.1e} | {q[1]:.1e} | {q[2]:.1e} | {q[3]:.1e} |")
        print(lines[-1], flush=True)
    lines.append("")


# --- 6. Run time against error ---------------------------------------------------------

#: The built-in's alpha_sample sweep ("tuned": the best of it per material and metric); 0.1 is its default.
SWEEP = (0.02, 0.05, 0.1, 0.2, 0.4)
#: Scenes: the bench sphere, and the same without its point light, where the
#: environment and the ground reach the sphere through BSDF sampling only
#: (dimmed to 1e-6: Mitsuba refuses a point light of intensity 0).
CONV_SCENES = {"sphere": {}, "environment only": {"light": 1e-6}}


def at_equal_time(c, ref_c, key):
    """RMSE ratio c / ref_c at the times both curves cover (log–log interpolation)."""
    lt, lr = np.log(c["time"]), np.log(c[key])
    rt, rr = np.log(ref_c["time"]), np.log(ref_c[key])
    grid = np.linspace(max(lt.min(), rt.min()), min(lt.max(), rt.max()), 5)
    return np.exp(np.interp(grid, lt, lr) - np.interp(grid, rt, rr))


def reference_render(scene, table, params, res, spp, out):
    """A pbrdf render of ``scene`` with ``table`` at ``spp`` (tabulated sampling), cached in ``out``."""
    if not out.exists():
        probe("convergence", scene, "pbrdf", table, "tabulated", res, spp, 1, out, json.dumps(params))
    return np.load(out)[0]


def convergence_curve(scene, bsdf, table, sampling, params, res, spps, repeats, ref):
    """Mean render time and RMSE of s0 and s1..s3 against ``ref`` at each of
    ``spps`` (the squared error averaged over ``repeats`` renders)."""
    tmp = DATA / "conv.npy"
    r = probe("convergence", scene, bsdf, table, sampling, res, ",".join(map(str, spps)), repeats, tmp,
              json.dumps(params))
    imgs = np.load(tmp).reshape((len(spps), repeats) + ref.shape)
    times = np.array(r["times"]).reshape(len(spps), repeats).mean(1)
    mse = ((imgs - ref) ** 2).mean(axis=1)  # over the renders, per pixel
    return {"time": times.tolist(), "s0": np.sqrt(mse[..., :3].mean(axis=(1, 2, 3))).tolist(),
            "s123": np.sqrt(mse[..., 3:].mean(axis=(1, 2, 3))).tolist(), "warmup": float(np.mean(r["warmup"]))}


def convergence_section(t, lines, quick, plots):
    res, repeats = (48, 2) if quick else (64, 4)
    spps = [1, 4, 16, 64, 256]
    ref_spp = 1024 if quick else 8192
    lines += ["## 6. Run time against error (scalar_spectral_polarized, scenes/sphere.xml)", "",
              f"Each material on the sphere ({res}², path depth 4), rendered at {spps} spp, {repeats} independent "
              f"renders each, after one 1-spp render that builds what the BSDF builds on first use: RMSE over the "
              f"image of s0 and of s1..s3 (all RGB channels, mean squared error averaged over the renders) against a "
              f"{ref_spp} spp pbrdf render (tabulated sampling), against the mean wall time. Ratios at equal time are "
              "interpolated in log–log over the time range both curves cover (median, and range over 5 points). "
              f"Built-in: Mitsuba's measured_polarized with its default alpha_sample 0.1, and tuned: the best of "
              f"alpha_sample in {list(SWEEP)} for that material and metric (the value in brackets). Two scenes: "
              "the bench sphere (point light and environment) and the same with the point light dimmed to 1e-6 "
              "(environment only).", ""]
    scene = ROOT / "scenes" / "sphere.xml"
    curves = {}
    for scene_name, params in CONV_SCENES.items():
        for name in ("low-res", "rough", "sharp", "layered"):
            stamp = int(t[name].stat().st_mtime)
            tag = scene_name.replace(" ", "_")
            ref = reference_render(scene, t[name], params, res, ref_spp,
                                   DATA / f"ref_{name}_{tag}_{res}_{ref_spp}_{stamp}.npy")
            c = curves.setdefault(scene_name, {}).setdefault(name, {})
            runs = [(f"built-in, alpha_sample {a}", "measured_polarized", str(a)) for a in SWEEP]
            runs += [("pbrdf, alpha_sample 0.1", "pbrdf", "0.1"), ("pbrdf, alpha_sample auto", "pbrdf", "auto"),
                     ("pbrdf, tabulated", "pbrdf", "tabulated")]
            for label, bsdf, sampling in runs:
                c[label] = convergence_curve(scene, bsdf, t[name], sampling, params, res, spps, repeats, ref)
                print(scene_name, name, label, [f"{a:.2f}s:{b:.4f}" for a, b in zip(c[label]["time"], c[label]["s0"])],
                      flush=True)

    lines += ["| scene | material | sampling | vs built-in default: s0 | s1..s3 | vs built-in tuned: s0 | s1..s3 |",
              "|---|---|---|---|---|---|---|"]
    fmt = lambda r: f"{np.median(r):.2f}× ({r.min():.2f}–{r.max():.2f})"  # noqa: E731
    summary = {}
    for scene_name, per in curves.items():
        for name, c in per.items():
            base = c["built-in, alpha_sample 0.1"]
            tuned = {}
            for key in ("s0", "s123"):
                best = min(SWEEP, key=lambda a: np.median(at_equal_time(c[f"built-in, alpha_sample {a}"], base, key)))
                tuned[key] = (best, c[f"built-in, alpha_sample {best}"])
            for label in ("pbrdf, alpha_sample 0.1", "pbrdf, alpha_sample auto", "pbrdf, tabulated"):
                r = {key: at_equal_time(c[label], base, key) for key in ("s0", "s123")}
                q = {key: at_equal_time(c[label], tuned[key][1], key) for key in ("s0", "s123")}
                summary[(scene_name, name, label)] = {k: float(np.median(v)) for k, v in
                                                      (("s0", r["s0"]), ("s123", r["s123"]), ("tuned s0", q["s0"]),
                                                       ("tuned s123", q["s123"]))}
                lines.append(f"| {scene_name} | {NAMES[name]} | {label.removeprefix('pbrdf, ')} | {fmt(r['s0'])} | "
                             f"{fmt(r['s123'])} | {fmt(q['s0'])} [{tuned['s0'][0]}] | "
                             f"{fmt(q['s123'])} [{tuned['s123'][0]}] |")
    lines.append("")
    (ROOT / "bench" / "convergence.json").write_text(json.dumps(curves, indent=1))
    if plots:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        for scene_name, per in curves.items():
            fig, axes = plt.subplots(2, len(per), figsize=(4.2 * len(per), 7.5), squeeze=False)
            for col, (name, c) in enumerate(per.items()):
                for row, key in enumerate(("s0", "s123")):
                    ax = axes[row, col]
                    for label, d in c.items():
                        builtin = label.startswith("built-in")
                        if builtin and label != "built-in, alpha_sample 0.1":
                            ax.loglog(d["time"], d[key], ":", color="grey", linewidth=0.8,
                                      label="built-in, other alpha_sample" if label.endswith(str(SWEEP[0])) else None)
                        else:
                            ax.loglog(d["time"], d[key], "o-", label=label, markersize=3)
                    ax.set_title(f"{NAMES[name]}: {'s0' if key == 's0' else 's1..s3'}", fontsize=9)
                    ax.set_xlabel("render time (s)")
                    ax.set_ylabel("RMSE")
                    ax.grid(True, which="both", alpha=0.3)
            axes[0, 0].legend(fontsize=7)
            fig.suptitle(f"scenes/sphere.xml, {scene_name}", fontsize=10)
            fig.tight_layout()
            png = f"convergence{'' if scene_name == 'sphere' else '_' + scene_name.split()[0]}.png"
            fig.savefig(ROOT / "bench" / png, dpi=100)
            lines += [f"![run time against error, {scene_name}]({png})", ""]
    return summary


def tabulated_section(t, lines):
    lines += ["## 6b. Tabulated sampling: build, memory, chi-square", "",
              "`bench/probes/tabulated.py`, a fresh process per table: the distributions' build time on first use "
              "(one parallel pass over the table, then 32 slices in parallel) in the polarized layout (M00 and "
              "polarized energy) and the M00-only one (unpolarized variants), their memory, and Mitsuba's chi-square "
              "test (llvm_ad_spectral, 101² cells, 64² points each) at three incident directions. "
              "`typical render`: the bench render of section 7 (256², 64 spp) with that table and tabulated sampling, "
              "scalar_spectral_polarized, warm.", "",
              "Build times: the first build in the process / a second one (a new BSDF after the first was freed): "
              "the first may read the file from disk, the second finds it in the page cache.", "",
              "| table | build s (polarized) | build s (M00 only) | memory | typical render s | build / render | "
              "chi-square p-values (θi 10°, 60°, 78°) |", "|---|---|---|---|---|---|---|"]
    speed = {}
    for name in ("low-res", "rough", "sharp", "layered", "full"):
        if name not in t:
            continue
        r = probe("tabulated", t[name])
        render = probe("render", "scalar_spectral_polarized",
                       json.dumps({"type": "pbrdf", "filename": str(t[name]), "sampling": "tabulated"}), 256, 64)
        p = ", ".join(f"{c['p_value']:.3f}" + ("" if c["passed"] else " (fails)") for c in r["chi2"])
        pol, m00 = r["polarized"], r["m00"]
        lines.append(f"| {NAMES[name]} | {pol['first']:.3f} / {pol['again']:.3f} | {m00['first']:.3f} / "
                     f"{m00['again']:.3f} | {pol['bytes'] / 2**20:.2f} MiB | {render['warm']:.2f} | "
                     f"{pol['first'] / render['warm']:.1%} / {pol['again'] / render['warm']:.1%} | {p} |")
        print(lines[-1], flush=True)
        speed[name] = r["throughput"]
    lines += ["", "The core's batch throughput (`Bsdf.pdf`, `Bsdf.sample` through the C ABI, 2^20 random queries, "
              "best of 3, 2 threads; M queries/s; a sample includes its pdf and the table's value):", "",
              "| table | pdf: proxy | pdf: tabulated | ratio | sample: proxy | sample: tabulated | ratio |",
              "|---|---|---|---|---|---|---|"]
    for name, r in speed.items():
        p, q = r["proxy"], r["tabulated"]
        lines.append(f"| {NAMES[name]} | {p['pdf'] / 1e6:.1f} | {q['pdf'] / 1e6:.1f} | {q['pdf'] / p['pdf']:.2f}× | "
                     f"{p['sample'] / 1e6:.2f} | {q['sample'] / 1e6:.2f} | {q['sample'] / p['sample']:.2f}× |")
    lines.append("")


# --- 7. Whole render time against a diffuse sphere ---------------------------------------



def render_section(t, lines, quick):
    res, spp = (128, 16) if quick else (256, 64)
    lines += [f"## 7. Whole render time against a diffuse sphere ({res}², {spp} spp, stokes(path), 2 threads)", "",
              "Same scene with the sphere's BSDF swapped; LLVM times are warm (best of two renders after the first, "
              "which compiles). `after alpha change`: a render after `mi.traverse` changed alpha_sample.", "",
              "| variant | BSDF | first s | warm s | vs diffuse | after alpha change s |", "|---|---|---|---|---|---|"]
    table = str(t["low-res"])
    bsdfs = [("diffuse", {"type": "diffuse"}), ("pplastic", {"type": "pplastic"}),
             ("measured_polarized (built-in)", {"type": "measured_polarized", "filename": table, "alpha_sample": 0.6}),
             ("pbrdf", {"type": "pbrdf", "filename": table, "alpha_sample": 0.6}),
             ("pbrdf, tabulated sampling", {"type": "pbrdf", "filename": table, "sampling": "tabulated"})]
    for variant in ("scalar_spectral_polarized", "llvm_ad_spectral_polarized"):
        diffuse = None
        for label, b in bsdfs:
            r = probe("render", variant, json.dumps(b), res, spp)
            diffuse = diffuse or r["warm"]
            after = f"{r['after_alpha_change']:.2f}" if "after_alpha_change" in r else "–"
            lines.append(f"| {variant} | {label} | {r['first']:.2f} | {r['warm']:.2f} | {r['warm'] / diffuse:.2f}× | "
                         f"{after} |")
            print(lines[-1], flush=True)
    lines.append("")


SECTIONS = ("load", "scalar", "llvm", "storage", "accuracy", "convergence", "tabulated", "render")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="skip the full-resolution table, smaller renders")
    ap.add_argument("--only", nargs="*", choices=SECTIONS, default=list(SECTIONS))
    ap.add_argument("--pairs", type=int, default=1 << 20)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results.md"))
    a = ap.parse_args(argv)
    try:
        import matplotlib  # noqa: F401
        plots = True
    except ImportError:
        plots = False
        print("matplotlib missing (pip install -r bench/requirements.txt): no plots", flush=True)
    t = tables(a.quick)
    cmd = "python bench/run.py" + (" --quick" if a.quick else "") + (
        f" --only {' '.join(a.only)}" if a.only != list(SECTIONS) else "")
    lines = ["# Benchmarks", "", f"Command: `.venv/bin/{cmd}` ({time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores, "
             "no GPU). Ratios are pbrdf / built-in from the same run.", ""]
    for name, f in [("load", lambda: load_section(t, lines)), ("scalar", lambda: scalar_section(t, lines, 200_000)),
                    ("llvm", lambda: llvm_section(t, lines, a.pairs)), ("storage", lambda: storage_section(t, lines)),
                    ("accuracy", lambda: accuracy_section(t, lines)),
                    ("convergence", lambda: convergence_section(t, lines, a.quick, plots)),
                    ("tabulated", lambda: tabulated_section(t, lines)),
                    ("render", lambda: render_section(t, lines, a.quick))]:
        if name in a.only:
            f()
            pathlib.Path(a.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
