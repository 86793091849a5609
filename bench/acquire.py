"""The acquisition's benchmark and round-trip study (``python -m
pbrdf_mitsuba.acquire``, paper §5.4–5.5): table T → the rig's photographs
(Mitsuba light transport through the optics, Monte Carlo noise; physical
mode, K = 36 dual-rotating-retarder settings) → capture → acquisition → T′.

1. Round-trip error of T′ against T at T's own nodes: the real Spectralon
   (22 × 9 × 9, 450 and 650 nm) and a gold conductor (roughconductor Au,
   α 0.3, 37 × 19 × 19, 550 nm), light angles α = 2·θd of grid nodes,
   ``jitter=1`` (one lookup at the node), as a function of θd, of image
   resolution and of samples per pixel; and the jittered median (jitter 10)
   from dense light angles.
2. Coverage of the full KAIST θd grid (91 nodes) by the paper's 147 arm
   angles (9°–173°).
3. Full-resolution tabulation (361 × 91 × 91) of a 147-angle capture:
   wall time, peak RSS (a child process), time per θd chunk, and a
   projection to the paper's 26 460 images.
4. Validity (Givens–Kostinski) of the raw T′ against T.
5. Renders of a sphere scene with T and with the filled T′.
6. The paper's Fig. 6: a photograph's per-pixel Stokes image under
   unpolarized light against a re-render of the rig with T′.

    .venv/bin/python bench/acquire.py [--quick] [--keep] [--part all|roundtrip|grid]
    .venv/bin/python bench/acquire.py --section bench/acquire.json

writes bench/acquire.json, bench/acquire_*.png and section 10 of
bench/results.md (replacing it if present; the hand-written section 10b
interprets it). About 20 min on this project's 2-core machine, of which
2 min are the limit given to ``acquire``'s full-resolution fill. ``--part``
runs one half (roundtrip: 1, 4, 5, 6; grid: 2, 3) and updates the other
half's JSON in place; ``--section`` only rewrites section 10 from a JSON.
``--quick`` (a smoke run of about 2.5 min: fewer and smaller photographs,
3 of the 91 full-resolution chunks) writes bench/data/acquire_quick/ and
leaves results.md alone. Timed work runs in child processes of this
script (``--child``, ``--assemble``, ``--fill-check``)."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
SPECTRALON = ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf"
FULL_GRID = (361, 91, 91)

FULL = {
    # Spectralon: θd nodes k·11.25°, photographs at the nodes 1…7 (θd 11.25°–78.75°).
    "spectralon": {"angles": [22.5 * k for k in range(1, 8)], "bands": [450.0, 650.0], "res": 48, "spp": 32},
    # Gold: θd nodes k·5°, photographs at the nodes 1…17 (θd 5°–85°, α 10°–170°).
    "gold": {"angles": [10.0 * k for k in range(1, 18)], "bands": [550.0], "res": 48, "spp": 32},
    # Sweeps at one light angle each (the base capture gives res 48 / spp 32).
    "sweep": {"spectralon": (45.0, 650.0), "gold": (60.0, 550.0), "res": [24, 96], "spp": [8, 128]},
    # Dense light angles covering one θd cell, jitter 10.
    "dense": {"spectralon": (2, list(np.arange(35.0, 55.1, 2.0)), 650.0), "gold": (6, list(np.arange(55.0, 65.1, 1.0)), 550.0)},
    "coverage": {"res": [16], "spp": 4, "every": 1, "grid": [37, 91, 19]},
    "fullres": {"res": 128, "spp": 4, "chunks": None, "scaling_res": [256, 1024], "assemble_limit_s": 120},
    "render": {"res": 64, "spp": 1024},
}
QUICK = {
    "spectralon": {"angles": [45.0, 90.0], "bands": [650.0], "res": 24, "spp": 8},
    "gold": {"angles": [60.0, 100.0], "bands": [550.0], "res": 24, "spp": 8},
    "sweep": {"spectralon": (45.0, 650.0), "gold": (60.0, 550.0), "res": [16], "spp": [4]},
    "dense": {"spectralon": (2, [41.0, 43.0, 45.0, 47.0, 49.0], 650.0), "gold": (6, [58.0, 59.0, 60.0, 61.0, 62.0], 550.0)},
    "coverage": {"res": [16], "spp": 1, "every": 3, "grid": [13, 91, 10]},
    # res/spp None: the coverage capture's
    "fullres": {"res": None, "spp": None, "chunks": [20, 45, 70], "scaling_res": [64, 256], "assemble_limit_s": 60},
    "render": {"res": 32, "spp": 32},
}


def code_identity() -> dict:
    """The commit and the sha256 of the acquisition's sources as this run read them (the working tree)."""
    import hashlib

    files = ["python/pbrdf_mitsuba/acquire/__init__.py", "python/pbrdf_mitsuba/capture.py",
             "python/pbrdf_mitsuba/rig/__init__.py", "python/pbrdf_mitsuba/table/__init__.py"]
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", *files], capture_output=True,
                           text=True).stdout.split()[1::2]
    return {"commit": head, "modified": dirty,
            "sha256": {f: hashlib.sha256((ROOT / f).read_bytes()).hexdigest()[:16] for f in files}}


def _rss_mib(key="VmHWM") -> float:
    for line in pathlib.Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


# ---------------------------------------------------------------- helpers

def write_capture(folder, table, angles, bands, res, spp, seed, mode="physical"):
    """A rig capture; returns its capture.json and the seconds it took."""
    from pbrdf_mitsuba import polarimetry as pm
    from pbrdf_mitsuba import rig as R

    k36 = np.degrees(pm.retarder_angles(36))
    t0 = time.perf_counter()
    path = R.write_capture(R.Rig(str(table), res=res), folder, list(angles), mode, k36 if mode == "physical" else None,
                           bands=list(bands), spp=spp, seed=seed)
    return path, time.perf_counter() - t0


def write_noiseless_capture(folder, table, angles, band, res):
    """A capture of the same rig (physical mode, K = 36) whose photographs are
    the "recording" (``rig.record``): per pixel what T predicts, averaged over
    3 × 3 sub-pixel points, without Monte Carlo noise."""
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import polarimetry as pm
    from pbrdf_mitsuba import rig as R

    R.use_rig_variant()
    k36 = np.degrees(pm.retarder_angles(36))
    rig = R.Rig(str(table), res=res, band=band)
    lights, images = {}, []
    for a in angles:
        lid = f"alpha{a:g}"
        lights[lid] = rig.light_position(a)
        f = R.record(rig, a, k36)["intensities"]
        images += [({"file": f"{lid}/{band:g}nm/k{k:02d}.exr", "light": lid, "band": band, "light_polarizer_deg": 0.0,
                     "light_qwp_deg": float(t), "camera_qwp_deg": float(5 * t), "camera_polarizer_deg": 0.0}, f[..., k])
                   for k, t in enumerate(k36)]
    return cap.write(folder, R.capture_camera(rig), {"center": [0.0, 0.0, 0.0], "radius": rig.radius}, [band], lights,
                     images, {band: (90.0, 90.0)}, {band: rig.light_intensity}, material=pathlib.Path(table).stem,
                     units="scene units", extra={"rendered_by": {"rig": "pbrdf_mitsuba.rig.record (noiseless)"}})


def acquire(capture, out, grid, bands, jitter=1, figures=False):
    """``pbrdf_mitsuba.acquire.acquire`` in this process: the report, the raw
    table (…, bands, 4, 4) and counts, and the seconds."""
    from pbrdf_mitsuba import acquire as A
    from pbrdf_mitsuba import tensor_file

    t0 = time.perf_counter()
    r = A.acquire(capture, out, grid_shape=grid, bands=bands, jitter=jitter, figures=figures, progress=False, force=True)
    raw = tensor_file.read(r["raw"])
    return r, raw["M"], raw["count"], time.perf_counter() - t0


def entry_errors(raw, ref, count, floor):
    """Over measured entries whose M00 is at least ``floor`` of the largest
    M00 of the reference at their θd: |ΔM00|/M00, max|ΔM|/M00 and their θd
    node index (python_tests/test_acquire.py's measure)."""
    peak = ref[..., 0, 0].max(axis=(0, 2), keepdims=True)
    ok = (count > 0) & (ref[..., 0, 0] > floor * peak) & np.isfinite(raw[..., 0, 0])
    d = raw[ok] - ref[ok]
    m00 = ref[ok][:, 0, 0]
    return np.abs(d[:, 0, 0]) / m00, np.abs(d).max((1, 2)) / m00, np.nonzero(ok)[1]


def stats(rel00, rel):
    if len(rel00) == 0:
        return {"entries": 0}
    return {"entries": int(len(rel00)), "m00_median": float(np.median(rel00)), "m00_p90": float(np.quantile(rel00, 0.9)),
            "max_median": float(np.median(rel)), "max_p90": float(np.quantile(rel, 0.9))}


def error_report(raw, ref, count, floor, td_grid_deg, nodes=None):
    """Overall and per-θd statistics of ``entry_errors`` (restricted to θd ``nodes`` if given)."""
    rel00, rel, td = entry_errors(raw, ref, count, floor)
    if nodes is not None:
        keep = np.isin(td, nodes)
        rel00, rel, td = rel00[keep], rel[keep], td[keep]
    per = [{"theta_d": float(td_grid_deg[j]), **stats(rel00[td == j], rel[td == j])} for j in np.unique(td)]
    return {"all": stats(rel00, rel), "per_theta_d": per}


# ------------------------------------------------------------- 1. round trips

def round_trips(cfg, work, gold_table, out):
    from pbrdf_mitsuba import geometry as geo
    from pbrdf_mitsuba import table as tb

    mats = {"spectralon": (SPECTRALON, (22, 9, 9), 1e-6), "gold": (gold_table, (37, 19, 19), 0.2)}
    out["round_trip"], out["sweeps"], out["dense"], caps = {}, {}, {}, {}
    for name, (table, grid, floor) in mats.items():
        c = cfg[name]
        T = tb.load(table)
        td_deg = np.degrees(T.grids[1])
        bidx = {b: int(np.argmin(np.abs(T.bands - b))) for b in c["bands"]}
        path, t_cap = write_capture(work / f"{name}_base", table, c["angles"], c["bands"], c["res"], c["spp"], seed=1)
        r, raw, count, t_acq = acquire(path, work / f"{name}_base.pbsdf", grid, c["bands"])
        caps[name] = {"capture": path, "raw": r["raw"], "filled": r["out"], "table": table, "grid": grid}
        per_band = {}
        for k, b in enumerate(c["bands"]):
            per_band[f"{b:g}"] = error_report(raw[..., k, :, :], T.m[..., bidx[b], :, :], count, floor, td_deg)
        # The filled T′ everywhere above the horizon, holes (unmeasured θd nodes, grazing θh) included.
        from pbrdf_mitsuba import acquire as A

        filled, feas = tb.load(r["out"]).m, geo.above_horizon(A.kaist_grids(grid)).astype(np.uint16)
        filled_band = {f"{b:g}": error_report(filled[..., k, :, :], T.m[..., bidx[b], :, :], feas, floor, td_deg)
                       for k, b in enumerate(c["bands"])}
        out["round_trip"][name] = {"angles": c["angles"], "bands": c["bands"], "res": c["res"], "spp": c["spp"],
                                   "grid": list(grid), "floor": floor, "capture_s": t_cap, "acquire_s": t_acq,
                                   "images": r["images"], "coverage": r["coverage"], "per_band": per_band,
                                   "filled_per_band": filled_band}
        print(name, "base", {b: v["all"] for b, v in per_band.items()}, f"capture {t_cap:.0f} s", flush=True)

        # Resolution and samples per pixel at one light angle.
        alpha, band = cfg["sweep"][name]
        node = int(round(alpha / 2 / (90.0 / (grid[1] - 1))))
        k = c["bands"].index(band)
        sw = {"alpha": alpha, "band": band, "theta_d": float(td_deg[node]), "res": {}, "spp": {}}
        base = error_report(raw[..., k, :, :], T.m[..., bidx[band], :, :], count, floor, td_deg, [node])["all"]
        sw["res"][str(c["res"])] = sw["spp"][str(c["spp"])] = {**base, "capture_s": None}
        for what, values in (("res", cfg["sweep"]["res"]), ("spp", cfg["sweep"]["spp"])):
            for v in values:
                res, spp = (v, c["spp"]) if what == "res" else (c["res"], v)
                p, t = write_capture(work / f"{name}_{what}{v}", table, [alpha], [band], res, spp, seed=7 + v)
                _, rw, cn, _ = acquire(p, work / f"{name}_{what}{v}.pbsdf", grid, [band])
                sw[what][str(v)] = {**error_report(rw[..., 0, :, :], T.m[..., bidx[band], :, :], cn, floor, td_deg,
                                                   [node])["all"], "capture_s": t}
                print(name, what, v, sw[what][str(v)], flush=True)
        sw["noiseless"] = {}
        for res in sorted({c["res"], *cfg["sweep"]["res"]}):
            p = write_noiseless_capture(work / f"{name}_noiseless{res}", table, [alpha], band, res)
            _, rw, cn, _ = acquire(p, work / f"{name}_noiseless{res}.pbsdf", grid, [band])
            sw["noiseless"][str(res)] = error_report(rw[..., 0, :, :], T.m[..., bidx[band], :, :], cn, floor, td_deg,
                                                     [node])["all"]
            print(name, "noiseless", res, sw["noiseless"][str(res)], flush=True)
        sw["res"] = dict(sorted(sw["res"].items(), key=lambda kv: int(kv[0])))
        sw["spp"] = dict(sorted(sw["spp"].items(), key=lambda kv: int(kv[0])))
        out["sweeps"][name] = sw

        # Dense light angles over one θd cell, jitter 10 (and jitter 1 on the same photographs).
        node, angles, band = cfg["dense"][name]
        p, t = write_capture(work / f"{name}_dense", table, angles, [band], c["res"], c["spp"], seed=3)
        q = write_noiseless_capture(work / f"{name}_dense_noiseless", table, angles, band, c["res"])
        ref = T.m[..., bidx[band], :, :]
        d = {"theta_d_node": node, "theta_d": float(td_deg[node]), "angles": [float(a) for a in angles], "band": band,
             "capture_s": t}
        for label, cp in (("rendered", p), ("noiseless", q)):
            for jit in (1, 10):
                _, rw, cn, ta = acquire(cp, work / f"{name}_dense_{label}_j{jit}.pbsdf", grid, [band], jitter=jit)
                d[f"{label}_jitter{jit}"] = {**error_report(rw[..., 0, :, :], ref, cn, floor, td_deg, [node])["all"],
                                             "median_lookups": float(np.median(cn[:, node][cn[:, node] > 0])),
                                             "acquire_s": ta}
        out["dense"][name] = d
        print(name, "dense", d, flush=True)
    return caps


# ---------------------------------------------------------------- 2. coverage

def coverage(cfg, work, out):
    from pbrdf_mitsuba import rig as R

    c = cfg["coverage"]
    out["coverage"] = {}
    for res in c["res"]:
        path, t = write_capture(work / f"coverage{res}", SPECTRALON, R.PAPER_ANGLES[::c["every"]], [550.0], res,
                                c["spp"], seed=5, mode="direct")
        r, raw, count, ta = acquire(path, work / f"coverage{res}.pbsdf", tuple(c["grid"]), [550.0], jitter=10,
                                    figures=True)
        out["coverage"][str(res)] = {"res": res, "spp": c["spp"], "grid": list(c["grid"]), "capture_s": t, "acquire_s": ta,
                                     "lights": len(R.PAPER_ANGLES[::c["every"]]),
                                     **coverage_summary(r, count)}
        shutil.copy(r["coverage_png"], BENCH_OUT / f"acquire_coverage_res{res}.png")
        print("coverage", res, {k: v for k, v in out["coverage"][str(res)].items() if k != "per_theta_d"}, flush=True)
    return path


def coverage_summary(report, count):
    """Holes (θd nodes with no measured entry), and per θd the fraction of
    feasible (φd, θh) entries measured and the largest θh measured."""
    from pbrdf_mitsuba import geometry as geo
    from pbrdf_mitsuba import acquire as A

    grids = A.kaist_grids(tuple(count.shape))
    ok = geo.above_horizon(grids)
    td, th = np.degrees(grids[1]), np.degrees(grids[2])
    measured = (count > 0) & ok
    per = []
    for j in range(len(td)):
        cols = measured[:, j].any(0)
        per.append({"theta_d": float(td[j]), "fraction": float(measured[:, j].sum() / max(ok[:, j].sum(), 1)),
                    "max_theta_h": float(th[cols].max()) if cols.any() else None})
    holes = [float(p["theta_d"]) for p in per if p["fraction"] == 0]
    return {"holes_deg": holes, "coverage": report["coverage"], "theta_d_seen_deg": report["theta_d_seen_deg"],
            "median_lookups": report["median_lookups"], "per_theta_d": per}


# ------------------------------------------------- 3. full-resolution timing

def fullres(cfg, work, coverage_capture, out):
    """The full-resolution acquisition of a 147-angle capture (a child
    process), and its scaling with the image's pixels and the bands: one θd
    chunk (node 45) of synthetic photographs (random images, the rig's
    geometry: the same photographs, lookups and masks as real ones) at two
    sizes and two band counts, each in a child process."""
    from pbrdf_mitsuba import rig as R

    c = cfg["fullres"]
    if c["res"] is None:
        path, t, res = coverage_capture, None, cfg["coverage"]["res"][-1]
    else:
        path, t = write_capture(work / "fullres", SPECTRALON, R.PAPER_ANGLES, [550.0], c["res"], c["spp"], seed=6,
                                mode="direct")
        res = c["res"]
    t0 = time.perf_counter()
    r = run_child(path, work / "fullres.pbsdf", c["chunks"])
    r.update(res=res, spp=c["spp"], capture_s=t, child_wall_s=time.perf_counter() - t0)
    if r.get("counts_png"):
        shutil.copy(r.pop("counts_png"), BENCH_OUT / "acquire_coverage_full.png")
    if not c["chunks"]:  # every part is there: acquire itself assembles, fills and writes (time-limited)
        limit = c["assemble_limit_s"]
        t0 = time.perf_counter()
        try:
            q = run_child(path, work / "fullres.pbsdf", assemble=True, timeout=limit)
            r["assembly"] = {**q, "outcome": "failed" if "error" in q else "done"}
        except subprocess.TimeoutExpired:
            r["assembly"] = {"outcome": "timeout", "limit_s": limit}
        r["assembly"]["wall_s"] = time.perf_counter() - t0
        print("assembly", r["assembly"], flush=True)
        if r["assembly"]["outcome"] != "done":
            r["fill_check"] = run_child(path, work / "fullres.pbsdf", fill_check=True)
            print("fill check", r["fill_check"], flush=True)
    scaling = []
    for size in c["scaling_res"]:
        for nb in (1, 2):
            bands = [550.0, 650.0][:nb]
            folder = work / f"synthetic{size}_{nb}"
            t0 = time.perf_counter()
            cp, n_lights = write_synthetic_capture(folder, size, bands, node=45)
            t_write = time.perf_counter() - t0
            q = run_child(cp, work / f"synthetic{size}_{nb}.pbsdf", [45])
            row = {"res": size, "pixels": size * size, "bands": nb, "lights": n_lights, "write_s": t_write,
                   "chunk_s": q["chunks"][0]["s"], "peak_rss_mib": q["peak_rss_chunks_mib"],
                   "rss_start_mib": q["rss_start_mib"], **{k: q["chunks"][0][k] for k in ("mueller", "interior",
                                                                                          "feasible", "photos")}}
            scaling.append(row)
            print("scaling", row, flush=True)
            shutil.rmtree(folder, ignore_errors=True)
    r["scaling"] = scaling
    r["projection"] = projection(r)
    out["fullres"] = r
    print("fullres", {k: v for k, v in r.items() if k not in ("chunks", "per_theta_d")}, flush=True)


def run_child(capture, out, chunk_ids=None, assemble=False, timeout=None, fill_check=False):
    args = [sys.executable, str(pathlib.Path(__file__).resolve()), "--child", str(capture), str(out)]
    if chunk_ids:
        args += ["--chunks", ",".join(map(str, chunk_ids))]
    if assemble:
        args += ["--assemble"]
    if fill_check:
        args += ["--fill-check"]
    p = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
    if p.returncode:
        raise RuntimeError(p.stderr[-3000:])
    return json.loads(p.stdout.strip().splitlines()[-1])


def write_synthetic_capture(folder, res, bands, node=45):
    """The rig's capture geometry with random photographs (K = 36 settings
    per light and band) for the paper's light angles whose θd lies within
    0.01 rad of θd node ``node``'s cell (1° grid): what that chunk reads."""
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import polarimetry as pm
    from pbrdf_mitsuba import rig as R

    R.use_rig_variant()
    k36 = np.degrees(pm.retarder_angles(36))
    rig = R.Rig(str(SPECTRALON), res=res)
    angles = [a for a in R.PAPER_ANGLES if abs(a / 2 - node) <= 0.5 + np.degrees(0.01)]
    rng = np.random.default_rng(res)
    lights, images = {}, []
    for a in angles:
        lid = f"alpha{a:g}"
        lights[lid] = rig.light_position(a)
        for b in bands:
            images += [({"file": f"{lid}/{b:g}nm/k{k:02d}.exr", "light": lid, "band": b, "light_polarizer_deg": 0.0,
                         "light_qwp_deg": float(t), "camera_qwp_deg": float(5 * t), "camera_polarizer_deg": 0.0},
                        rng.random((res, res), np.float32) + 0.5) for k, t in enumerate(k36)]
    return cap.write(folder, R.capture_camera(rig), {"center": [0.0, 0.0, 0.0], "radius": rig.radius}, bands, lights,
                     images, {b: (90.0, 90.0) for b in bands}, {b: rig.light_intensity for b in bands},
                     material="synthetic", units="scene units"), len(angles)


def child_assemble(capture, out):
    """``acquire`` on a capture whose parts are all done (by ``child``): it
    assembles, fills and writes; its time, fill report and peak RSS, or its
    error."""
    import pbrdf_mitsuba.acquire as A
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import rig as R

    R.use_rig_variant()
    rss0 = _rss_mib("VmRSS")
    c = cap.load(capture)
    t0 = time.perf_counter()
    try:
        rep = A.acquire(capture, out, grid_shape=FULL_GRID, bands=list(c.bands), jitter=10, figures=False,
                        progress=False, force=True)
        r = {"s": time.perf_counter() - t0, "fill": rep.get("fill")}
    except (RuntimeError, ValueError) as e:
        r = {"s": time.perf_counter() - t0, "error": str(e)}
    r.update(rss_start_mib=rss0, peak_rss_mib=_rss_mib())
    print(json.dumps(r))


def child_fill_check(capture, out, sweeps=300):
    """The Poisson fill of the assembled raw table (from the parts) two ways:
    below-horizon entries left out of the fill's data (NaN: what ``acquire``
    does since commit 8b3ccc5), for ``sweeps`` sweeps; and as zeros (data:
    before it), to convergence. Time per sweep and how far each got."""
    from pbrdf_mitsuba import geometry as geo
    import pbrdf_mitsuba.acquire as A
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import table as tb

    c = cap.load(capture)
    out = pathlib.Path(out)
    s = A.Settings(A.kaist_grids(FULL_GRID), tuple(float(b) for b in c.bands), 10, 0, (0.0,) * 4, (),
                   tuple(float(x) for x in np.asarray(c.sphere_center, np.float64)))
    extra = [A.capture_digest(c)] if "digest" in __import__("inspect").signature(A.chunks).parameters else []
    raw, *_ = A.assemble(A.chunks(c.path, s, out.with_name(out.name + ".parts"), 1, *extra), s)
    ok = geo.above_horizon(s.grids)
    r = {"tol": 1e-7}
    for key, below, limit in (("below_horizon_nan", np.nan, sweeps), ("below_horizon_zero", 0.0, 20000)):
        m = np.ascontiguousarray(raw, np.float32).copy()
        m[~ok] = below
        t0 = time.perf_counter()
        f = tb.poisson_fill(m, True, 1e-7, limit)
        dt = time.perf_counter() - t0
        r[key] = {"s": dt, "s_per_sweep": dt / max(f["iterations"], 1), "max_sweeps": limit,
                  **{k: float(v) for k, v in f.items()}}
    print(json.dumps(r))


def child(capture, out, chunk_ids):
    """An acquisition onto the full grid in this (fresh) process: each θd
    chunk timed (the Mueller images, interior masks and feasibility pass
    timed apart), then, where every chunk ran, ``acquire`` itself, which
    finds the parts done and assembles, fills and writes; peak RSS after the
    chunks and at the end."""
    from pbrdf_mitsuba import geometry as geo
    import inspect

    import pbrdf_mitsuba.acquire as A
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import rig as R
    from pbrdf_mitsuba.acquire import photos

    R.use_rig_variant()
    rss0 = _rss_mib("VmRSS")
    spent = {"mueller": 0.0, "interior": 0.0, "feasible": 0.0, "photos": 0}

    def timed(name, f):
        def g(*a, **k):
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                spent[name] += time.perf_counter() - t0
                spent["photos"] += name == "interior"  # once per photograph a chunk uses
        return g

    # Patched where the chunk's work looks them up.
    photos.mueller_image, photos.interior, geo.above_horizon = (
        timed("mueller", photos.mueller_image), timed("interior", photos.interior), timed("feasible", geo.above_horizon))
    c = cap.load(capture)
    out = pathlib.Path(out)
    bands = tuple(float(b) for b in c.bands)
    # The settings exactly as acquire makes them (so that it finds these parts done).
    s = A.Settings(A.kaist_grids(FULL_GRID), bands, 10, 0, (0.0,) * 4, (),
                   tuple(float(x) for x in np.asarray(c.sphere_center, np.float64)))
    parts = out.with_name(out.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    extra = [A.capture_digest(c)] if "digest" in inspect.signature(A.chunks).parameters else []
    all_chunks = A.chunks(c.path, s, parts, 1, *extra)
    todo = all_chunks if not chunk_ids else [all_chunks[j] for j in chunk_ids]
    rows = []
    t_all = time.perf_counter()
    for ch in todo:
        before = dict(spent)
        t0 = time.perf_counter()
        A.run_chunk(ch)
        rows.append({"theta_d_node": ch.theta_d[0], "s": time.perf_counter() - t0,
                     **{k: spent[k] - before[k] for k in ("mueller", "interior", "feasible", "photos")}})
    chunks_s = time.perf_counter() - t_all
    r = {"grid": list(FULL_GRID), "jitter": 10, "bands": list(bands), "lights": len(c.lights), "images": len(c.images),
         "image_pixels": c.camera.width * c.camera.height, "chunks_run": len(todo), "chunks_total": len(all_chunks),
         "chunks_s": chunks_s, "chunks": rows, "rss_start_mib": rss0, "peak_rss_chunks_mib": _rss_mib()}
    if not chunk_ids:  # the coverage of the whole grid, from the parts
        from pbrdf_mitsuba.acquire.figures import coverage_map

        raw, _, count, seen, stats = A.assemble(all_chunks, s)
        rep = A.summary(c, s, raw, count, 0.0, seen, stats["rejected"])
        r.update(coverage_summary(rep, count))
        png = out.with_name(out.stem + "_coverage_parts.png")
        coverage_map(png, s, count, geo.above_horizon(s.grids), c.material)
        r["counts_png"] = str(png)
    r["peak_rss_mib"] = _rss_mib()
    r["wall_s"] = time.perf_counter() - t_all
    print(json.dumps(r))


# The paper's capture: 147 light angles × 5 bands × 36 settings on a FLIR
# GS3-U3-91S6M (3376 × 2704 pixels). Assumed framed as the rig frames its
# sphere (filling the image's height): 2704 × 2704 pixels around it.
PAPER = {"lights": 147, "bands": 5, "settings": 36, "width": 3376, "height": 2704, "pixels": 2704 * 2704}


def projection(r):
    """Serial and N-worker wall time and per-worker memory of the paper's
    acquisition: a chunk's time and peak RSS fitted, exactly, as
    a + a'·bands + pixels·(b + b'·bands) to the four synthetic runs; the
    chunks that have photographs cost that at the paper's size and bands,
    the others what they cost here; the assembly, fill and write ∝ bands."""
    sc = r.get("scaling") or []
    if len(sc) < 4 or not r["chunks"]:
        return None
    X = np.array([[1.0, x["bands"], x["pixels"], x["pixels"] * x["bands"]] for x in sc])
    coef_t = np.linalg.lstsq(X, np.array([x["chunk_s"] for x in sc]), rcond=None)[0]
    coef_m = np.linalg.lstsq(X, np.array([x["peak_rss_mib"] for x in sc]), rcond=None)[0]
    px, nb = PAPER["pixels"], PAPER["bands"]
    at = lambda coef, p, n: float(coef @ [1.0, n, p, p * n])  # noqa: E731
    chunk = at(coef_t, px, nb)
    rows = r["chunks"]
    with_photos = [x for x in rows if x["photos"] > 0]
    scale = r["chunks_total"] / len(rows)
    serial = (len(with_photos) * chunk + sum(x["s"] for x in rows if x["photos"] == 0)) * scale
    asm = r.get("assembly") or {}
    assemble = asm.get("s") if asm.get("outcome") == "done" else None
    assemble_paper = nb * assemble if assemble is not None else 0.0
    workers = {str(n): (max(serial / min(n, r["chunks_total"]), chunk) + assemble_paper) / 3600
               for n in (1, 16, 64, 91, 256)}
    peak_chunks = r["peak_rss_chunks_mib"]
    return {"paper": PAPER, "images": PAPER["lights"] * nb * PAPER["settings"],
            "fit_time_s": dict(zip(("a", "a_per_band", "b_per_pixel", "b_per_pixel_band"), map(float, coef_t))),
            "fit_rss_mib": dict(zip(("a", "a_per_band", "b_per_pixel", "b_per_pixel_band"), map(float, coef_m))),
            "chunk_s_here_res_1band": at(coef_t, r["image_pixels"], 1),
            "chunk_s_paper": chunk, "chunks_with_photos": len(with_photos) * scale, "serial_h": serial / 3600,
            "assemble_fill_write_s_paper": assemble_paper if assemble is not None else None, "workers_h": workers,
            "worker_peak_gib": at(coef_m, px, nb) / 1024,
            "assembly_peak_gib_bound": (asm["rss_start_mib"] + nb * (asm["peak_rss_mib"] - asm["rss_start_mib"])) / 1024
            if assemble is not None else None, "peak_rss_chunks_here_mib": peak_chunks}


# --------------------------------------------------------------- 4. validity

def validity(caps, out):
    from pbrdf_mitsuba import table as tb

    out["validity"] = {}
    for name, c in caps.items():
        T = tb.load(c["table"])
        raw = tb.load(c["raw"])
        bidx = [int(np.argmin(np.abs(T.bands - b))) for b in raw.bands]
        v_raw = tb.validate(c["raw"], progress=False)
        v_t = tb.validate(c["table"], progress=False)
        # Same bins: T's verdict restricted to the bins T′ measured.
        ver_t, _ = tb.givens_kostinski(np.ascontiguousarray(T.m[..., bidx, :, :]))
        ver_r, _ = tb.givens_kostinski(np.ascontiguousarray(raw.m))
        meas = tb.bin_kinds(raw)["measured"]
        rep_m, changed = tb.cloude_repair(np.ascontiguousarray(raw.m))
        rel = np.linalg.norm((rep_m - raw.m)[changed], axis=(-1, -2)) / np.abs(raw.m[changed][:, 0, 0])
        out["validity"][name] = {
            "raw_valid_measured_bins": v_raw["valid_measured_bins"], "raw_measured_bins": v_raw["measured_bins"],
            "raw_per_band": [{"band": b["band"], "valid_measured_bins": b["valid_measured_bins"],
                              "failures": b["failures"]} for b in v_raw["per_band"]],
            "T_valid_measured_bins": v_t["valid_measured_bins"],
            "T_per_band": [{"band": b["band"], "valid_measured_bins": b["valid_measured_bins"]} for b in v_t["per_band"]],
            "same_bins": {"bins": int(meas.sum()), "T_valid": float((ver_t == 0)[meas].mean()),
                          "T_prime_valid": float((ver_r == 0)[meas].mean()),
                          "T_valid_T_prime_not": float(((ver_t == 0) & (ver_r != 0))[meas].mean())},
            "cloude_repair_change": {"bins": int(changed.sum()), "median": float(np.median(rel)) if rel.size else None,
                                     "p90": float(np.quantile(rel, 0.9)) if rel.size else None}}
        print("validity", name, out["validity"][name]["same_bins"], flush=True)


# ---------------------------------------------------------------- 5. renders

CAMERA = ([0.0, 1.2, 4.5], [0.0, 0.1, 0.0], 30.0)
BALL = (np.array([0.0, 0.5, 0.0]), 0.5)


def sphere_scene(table, band, res, spp):
    """scenes/sphere.xml in llvm_ad_mono_polarized at one wavelength: the
    sphere on a diffuse ground, a point light and a uniform environment,
    stokes(path, depth 4)."""
    import mitsuba as mi

    T4 = mi.ScalarTransform4f
    u = lambda v: {"type": "uniform", "value": v}  # noqa: E731
    return mi.load_dict({
        "type": "scene", "integrator": {"type": "stokes", "integrator": {"type": "path", "max_depth": 4}},
        "sensor": {"type": "perspective", "fov": CAMERA[2],
                   "to_world": T4().look_at(origin=CAMERA[0], target=CAMERA[1], up=[0, 1, 0]),
                   "sampler": {"type": "independent", "sample_count": spp},
                   "film": {"type": "hdrfilm", "width": res, "height": res, "pixel_format": "luminance",
                            "rfilter": {"type": "box"}}},
        "ball": {"type": "sphere", "center": BALL[0].tolist(), "radius": BALL[1],
                 "bsdf": {"type": "pbrdf", "filename": str(table), "wavelength": float(band), "alpha_sample": 0.6}},
        "ground": {"type": "rectangle", "to_world": T4().scale([3.0, 3.0, 3.0]).rotate([1, 0, 0], -90),
                   "bsdf": {"type": "diffuse", "reflectance": u(0.4)}},
        "light": {"type": "point", "position": [2.0, 3.0, 2.5], "intensity": u(12.0)},
        "sky": {"type": "constant", "radiance": u(0.3)}})


def ball_mask(res):
    """Pixels whose 3 × 3 sub-pixel rays all hit the sphere."""
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import geometry as geo

    cam = cap.Camera.look_at(res, res, CAMERA[2], CAMERA[0], CAMERA[1])
    _, hit = geo.sphere_hit(cam.position, cam.pixel_rays(3), BALL[0], BALL[1])
    return hit.reshape(res, res, 9).all(-1)


def render_errors(a, b, mask):
    s0 = a[..., 0][mask].mean()
    d = (b - a)[mask]
    return {"s0": float(np.sqrt((d[:, 0] ** 2).mean()) / s0), "s123": float(np.sqrt((d[:, 1:] ** 2).mean()) / s0)}


def renders(cfg, caps, out):
    from pbrdf_mitsuba import rig as R
    from pbrdf_mitsuba import visualize as vz

    R.use_rig_variant()
    res, spp = cfg["render"]["res"], cfg["render"]["spp"]
    mask = ball_mask(res)
    out["renders"] = {"res": res, "spp": spp, "variant": "llvm_ad_mono_polarized", "pixels": int(mask.sum())}
    for name, c in caps.items():
        bands = cfg[name]["bands"]
        rows = {}
        for b in bands:
            t0 = time.perf_counter()
            ref = R.render_stokes(sphere_scene(c["table"], b, res, spp), seed=0)
            again = R.render_stokes(sphere_scene(c["table"], b, res, spp), seed=1)
            acq = R.render_stokes(sphere_scene(c["filled"], b, res, spp), seed=0)
            rows[f"{b:g}"] = {"T_prime_vs_T": render_errors(ref, acq, mask), "noise_T_vs_T": render_errors(ref, again, mask),
                              "s": time.perf_counter() - t0}
            print("render", name, b, rows[f"{b:g}"], flush=True)
        out["renders"][name] = rows
        b = bands[-1]
        e = rows[f"{b:g}"]
        rr, cc = np.nonzero(mask)  # the sphere's bounding box, one pixel around it
        box = (slice(max(rr.min() - 1, 0), rr.max() + 2), slice(max(cc.min() - 1, 0), cc.max() + 2))
        fig = vz.polarization_rows(
            [ref[box], acq[box]], mask[box], ("T", "T′ (acquired, filled)"),
            f"{name}, {b:g} nm: the sphere scene rendered with T (top) and with the acquired T′ (bottom), "
            f"{res}², {spp} spp, same seed\nrel. RMSE over the sphere: s₀ {e['T_prime_vs_T']['s0']:.2%}, s₁..s₃/s₀ "
            f"{e['T_prime_vs_T']['s123']:.2%} (noise floor, T with another seed: {e['noise_T_vs_T']['s0']:.2%}, "
            f"{e['noise_T_vs_T']['s123']:.2%})", 1.0, "s₀ (the sphere's bounding box; axes ≈ sphere radii)")
        vz.save(fig, BENCH_OUT / f"acquire_renders_{name}.png")


# ----------------------------------------------------------------- 6. Fig. 6

def fig6(cfg, work, caps, out):
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import rig as R
    from pbrdf_mitsuba import visualize as vz
    from pbrdf_mitsuba.acquire import photos

    out["fig6"] = {}
    for name, suffix in (("gold", ""), ("spectralon", "_spectralon")):
        c = caps[name]
        alpha, band = cfg["sweep"][name]
        lid = f"alpha{alpha:g}"
        k = cfg[name]
        path, t = write_capture(work / f"{name}_rerender", c["filled"], [alpha], [band], k["res"], k["spp"], seed=11)
        shots = [cap.load(c["capture"]), cap.load(path)]
        s = [photos.mueller_image(x, lid, band)[0][..., :, 0] for x in shots]
        mask = photos.interior(shots[0], shots[0].lights[lid], shots[0].sphere_center)
        bright = mask & (s[0][..., 0] >= 0.1 * s[0][..., 0][mask].max())
        # Noiseless: what T and T′ predict per pixel (rig.record: the core's lookup over 3 × 3 sub-pixel points).
        rec = [R.record(R.Rig(str(tab), res=k["res"], band=band), alpha)["mueller"][..., :, 0]
               for tab in (c["table"], c["filled"])]
        e = {"alpha": alpha, "band": band, "rerender_s": t, "all_lit": fig6_metrics(s, mask),
             "bright": fig6_metrics(s, bright), "noiseless_all_lit": fig6_metrics(rec, mask),
             "noiseless_bright": fig6_metrics(rec, bright), "photograph_vs_noiseless_T_bright": fig6_metrics(
                 [rec[0] / shots[0].intensity[band], s[0]], bright)}
        out["fig6"][name] = e
        fig = vz.polarization_rows(
            s, mask, ("photograph (T)", "re-render (T′)"),
            f"Fig. 6: {name}, light at {alpha:g}°, {band:g} nm, under unpolarized light: the capture's reconstructed "
            f"Stokes image (top) and the rig re-rendered with the acquired T′ (bottom), {k['res']}², {k['spp']} spp each\n"
            + "; ".join(f"{what}: s₀ rel. RMSE {v['s0_rel_rmse']:.1%}, DoP {v['dop_mean'][0]:.3f} / {v['dop_mean'][1]:.3f}, "
                        f"mean |ΔDoP| {v['dop_mae']:.3f}" for what, v in (("the " + str(e['all_lit']['pixels'])
                                                                            + " fully lit pixels", e["all_lit"]),
                                                                           ("s₀ ≥ 10 % of the peak", e["bright"]))),
            R.FRAME, "s₀ per unit light intensity")
        vz.save(fig, BENCH_OUT / f"acquire_fig6{suffix}.png")
        print("fig6", name, e, flush=True)


def fig6_metrics(s, mask):
    """Photograph s[0] against re-render s[1] (Stokes images) over ``mask``."""
    from pbrdf_mitsuba import visualize as vz

    p = [vz.polarization(x) for x in s]
    return {"pixels": int(mask.sum()),
            "s0_rel_rmse": float(np.sqrt(((s[1][..., 0] - s[0][..., 0])[mask] ** 2).mean()) / s[0][..., 0][mask].mean()),
            "dop_mean": [float(q["dop"][mask].mean()) for q in p],
            "dop_mae": float(np.abs(p[1]["dop"] - p[0]["dop"])[mask].mean()),
            "aolp_mae_deg_where_dop_gt_0.05": _aolp_mae(p, mask)}


def _aolp_mae(p, mask):
    sel = mask & (p[0]["dop"] > 0.05)
    if not sel.any():
        return None
    d = np.abs(p[1]["aolp"] - p[0]["aolp"])[sel]
    return float(np.minimum(d, 180 - d).mean())


# -------------------------------------------------------------- the figure

def error_figure(out):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullFormatter

    fig = Figure(figsize=(13, 7.5))
    axes = fig.subplots(2, 3)
    for row, name in enumerate(("spectralon", "gold")):
        rt = out["round_trip"][name]
        ax = axes[row, 0]
        for b, rep in rt["per_band"].items():
            x = [p["theta_d"] for p in rep["per_theta_d"]]
            for key, style in (("m00_median", "o-"), ("max_median", "s--")):
                ax.plot(x, [p[key] for p in rep["per_theta_d"]], style, label=f"{b} nm, {key.split('_')[0]} median")
            ax.plot(x, [p["max_p90"] for p in rep["per_theta_d"]], ":", label=f"{b} nm, max p90")
        ax.set_yscale("log")
        ax.set_xlabel("θd (°)")
        ax.set_ylabel("relative error")
        ax.set_title(f"{name}: error vs θd (res {rt['res']}, {rt['spp']} spp)", fontsize=9)
        ax.legend(fontsize=6)
        sw = out["sweeps"][name]
        for col, what in ((1, "res"), (2, "spp")):
            ax = axes[row, col]
            x = [int(v) for v in sw[what]]
            for key, style in (("m00_median", "o-"), ("m00_p90", "o:"), ("max_median", "s-"), ("max_p90", "s:")):
                ax.loglog(x, [sw[what][v][key] for v in sw[what]], style, label=key.replace("m00", "|ΔM00|/M00")
                          .replace("max", "max|ΔM|/M00").replace("_", " "))
            if what == "res" and sw.get("noiseless"):
                xs = [int(v) for v in sw["noiseless"]]
                for key, style in (("m00_median", "o--"), ("max_median", "s--")):
                    ax.loglog(xs, [sw["noiseless"][str(v)][key] for v in xs], style, color="grey",
                              label=("|ΔM00|/M00" if key == "m00_median" else "max|ΔM|/M00") + " median, noiseless")
            if what == "spp":
                y0 = sw[what][str(x[0])]["m00_median"]
                ax.loglog(x, [y0 * np.sqrt(x[0] / v) for v in x], "k-", lw=0.6, alpha=0.5, label="∝ 1/√spp")
            ax.set_xticks(x, [str(v) for v in x])
            ax.xaxis.set_minor_formatter(NullFormatter())
            ax.set_xlabel("image resolution (px)" if what == "res" else "samples per pixel")
            ax.set_title(f"{name}: θd {sw['theta_d']:g}°, {sw['band']:g} nm, vs {what}", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=6)
    fig.suptitle("Round trip T → rig photographs (physical, K = 36) → acquire (jitter 1) → T′: per-entry errors at T's "
                 "nodes (gold: its specular lobe, M00 ≥ 20 % of the peak at that θd)", fontsize=10)
    fig.tight_layout()
    fig.savefig(BENCH_OUT / "acquire_errors.png", dpi=100, facecolor="white")


# --------------------------------------------------------------- results.md

def _ranges(values, step=1.0):
    """[4, 5, 6, 9] → '4–6°, 9°'."""
    out, run = [], []
    for v in sorted(round(x) for x in values):
        if run and v - run[-1] > step + 1e-6:
            out.append(run)
            run = []
        run.append(v)
    if run:
        out.append(run)
    return ", ".join(f"{r[0]}°" if len(r) == 1 else f"{r[0]}–{r[-1]}°" for r in out) or "none"


def _pct(v, digits=1):
    return "–" if v is None else f"{100 * v:.{digits}f} %"


def _err_cells(e):
    if not e.get("entries"):
        return "0 | – | – | – | –"
    return (f"{e['entries']} | {_pct(e['m00_median'])} | {_pct(e['m00_p90'])} | {_pct(e['max_median'])} | "
            f"{_pct(e['max_p90'])}")


ERR_HEAD = "entries | \\|ΔM00\\|/M00 median | p90 | max\\|ΔM\\|/M00 median | p90"


def section(out) -> str:
    """Section 10 of bench/results.md from the JSON (tables and figures; the
    interpretation is the hand-written section 10b)."""
    rt, sw, dn = out["round_trip"], out["sweeps"], out["dense"]
    la = lambda v: "/".join(f"{x:.1f}" for x in v)  # noqa: E731
    L = ["## 10. Acquisition: photographs → table", "",
         f"`{out['command']}` ({out['date']}, {out['total_s'] / 60:.0f} min; {out['cores']} cores shared with other "
         f"jobs, load average {la(out['load_average_start'])} at the start and {la(out['load_average_end'])} at the "
         "end: timings are noisy). Round trips T → the rig's photographs (Mitsuba light transport, "
         "llvm_ad_mono_polarized; physical mode, K = 36 dual-rotating-retarder settings "
         "`np.degrees(polarimetry.retarder_angles(36))`; camera and light at 400 sphere radii) → capture → "
         "`acquire` → T′. T: the shipped Spectralon (22 × 9 × 9, θd nodes k·11.25°) and a gold conductor "
         "(`table.tabulate('roughconductor', shape=(37, 19, 19), bands=[550], material Au, alpha 0.3)`, θd nodes "
         "k·5°). Light angles α = 2·θd of grid nodes and `jitter=1`, so that T′ is compared with T node by node. "
         "Errors per entry over the measured entries; gold only in its specular lobe (M00 ≥ 20 % of the largest M00 "
         "at that θd: a pixel averages T over its footprint, so in the lobe's tail, where M00 falls by orders of "
         "magnitude per cell, the photograph overestimates it; python_tests/test_acquire.py measures the same way).",
         ""]
    L += ["### 10.1 Round trip at T's nodes", "",
          f"Spectralon: {len(rt['spectralon']['angles'])} light angles ({rt['spectralon']['angles'][0]:g}°–"
          f"{rt['spectralon']['angles'][-1]:g}°), {rt['spectralon']['res']}² px, {rt['spectralon']['spp']} spp, "
          f"{rt['spectralon']['images']} photographs; gold: {len(rt['gold']['angles'])} light angles "
          f"({rt['gold']['angles'][0]:g}°–{rt['gold']['angles'][-1]:g}°), {rt['gold']['res']}² px, "
          f"{rt['gold']['spp']} spp, {rt['gold']['images']} photographs.", "",
          f"| material | band | θd | {ERR_HEAD} |", "|---|---|---|---|---|---|---|---|"]
    for name in ("spectralon", "gold"):
        for b, rep in rt[name]["per_band"].items():
            for q in rep["per_theta_d"]:
                L.append(f"| {name} | {b} nm | {q['theta_d']:.2f}° | {_err_cells(q)} |")
            L.append(f"| {name} | {b} nm | **all** | {_err_cells(rep['all'])} |")
    L += ["", "The filled T′ (what renders use) against T at every node above the horizon, measured or not (holes "
          "filled by `table.poisson_fill`: the θd nodes no photograph has and the grazing θh no pixel sees), same "
          "floor for gold (gold: a few θd nodes of its 19; `entries measured` counts those of §10.1, the lobe's for gold):", "",
          f"| material | band | θd | photograph at this θd | entries measured (T′ raw) | {ERR_HEAD} |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for name in ("spectralon", "gold"):
        seen = {round(a / 2, 2) for a in rt[name]["angles"]}
        for b, rep in rt[name].get("filled_per_band", {}).items():
            measured = {round(q["theta_d"], 2): q["entries"] for q in rt[name]["per_band"][b]["per_theta_d"]}
            for q in rep["per_theta_d"]:
                if name == "gold" and round(q["theta_d"]) not in (0, 5, 10, 30, 60, 75, 80, 85, 90):
                    continue
                t = round(q["theta_d"], 2)
                L.append(f"| {name} | {b} nm | {q['theta_d']:.2f}° | {'yes' if t in seen else 'no'} | "
                         f"{measured.get(t, 0)} | {_err_cells(q)} |")
    L += ["", "![round-trip errors](acquire_errors.png)", "",
          "### 10.2 Image resolution and samples per pixel", "",
          f"One light angle each, the other setting at the base value of §10.1 ({rt['gold']['res']}², "
          f"{rt['gold']['spp']} spp; `base`: those entries of §10.1, listed under both sweeps). `noiseless`: "
          "photographs that are the rig's recording (`rig.record`: what T predicts per pixel, averaged over 3 × 3 "
          "sub-pixel points) instead of renders: what remains is the pixel footprint, the bilinear interpolation "
          "of the pixels and θd's variation over the sphere.", "",
          f"| material | θd | band | resolution | spp | {ERR_HEAD} | capture s |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in ("spectralon", "gold"):
        s = sw[name]
        for what in ("res", "spp"):
            for v, e in s[what].items():
                res, spp = (v, rt[name]["spp"]) if what == "res" else (rt[name]["res"], v)
                cs = "base" if e.get("capture_s") is None else f"{e['capture_s']:.0f}"
                L.append(f"| {name} | {s['theta_d']:g}° | {s['band']:g} nm | {res} | {spp} | {_err_cells(e)} | {cs} |")
        for res, e in s.get("noiseless", {}).items():
            L.append(f"| {name} | {s['theta_d']:g}° | {s['band']:g} nm | {res} | noiseless | {_err_cells(e)} | – |")
    L += ["", "### 10.3 The jittered median (jitter 10) from dense light angles", "",
          "Light angles spanning one θd cell, acquired with the paper's 10 jittered lookups per entry and, from the "
          "same photographs, with one lookup at the node (jitter 1); each from the rendered photographs and from "
          "noiseless ones (`rig.record`, as in §10.2).", "",
          f"| material | θd node | light angles | photographs | jitter | {ERR_HEAD} | median lookups |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in ("spectralon", "gold"):
        d = dn[name]
        a = d["angles"]
        ang = f"{a[0]:g}°–{a[-1]:g}° every {a[1] - a[0]:g}° ({len(a)})"
        for label in ("rendered", "noiseless"):
            for jit in (1, 10):
                e = d[f"{label}_jitter{jit}"]
                L.append(f"| {name} | {d['theta_d']:g}° | {ang} | {label} | {jit} | {_err_cells(e)} | "
                         f"{e['median_lookups']:.0f} |")
    cov = out["coverage"]
    fr = out["fullres"]
    L += ["", "### 10.4 Coverage of the full θd grid by the paper's 147 light angles", "",
          "The paper's arm angles 9°–173° (`rig.PAPER_ANGLES`, photographs' θd 4.5°–86.5° every 0.56°), direct mode, "
          "acquired with jitter 10; `fraction`: of the feasible (φd, θh) entries at that θd; `largest θh`: the "
          "largest θh node measured there.", "",
          "| capture | grid | holes (θd nodes with no measurement) | θd measured | coverage of feasible entries |",
          "|---|---|---|---|---|"]
    rows = [(f"{c['res']}² px, {c['spp']} spp", c) for c in cov.values()]
    if "per_theta_d" in fr:
        rows.append((f"{fr['res']}² px, {fr['spp']} spp (§10.5)", fr))
    for label, c in rows:
        seen = c["theta_d_seen_deg"]
        L.append(f"| {label} | {' × '.join(map(str, c.get('grid', [])))} | {_ranges(c['holes_deg'])} | "
                 f"{seen[0]:.0f}°–{seen[1]:.0f}° | {_pct(c['coverage'])} |")
    picks = [3, 4, 5, 6, 10, 30, 45, 60, 66, 67, 68, 70, 75, 80, 84, 85, 86, 87, 88]
    L += ["", "| θd | " + " | ".join(f"{lab.split(' (')[0]}: fraction, largest θh" for lab, _ in rows) + " |",
          "|---|" + "---|" * len(rows)]
    for t in picks:
        cells = []
        for _, c in rows:
            q = next((q for q in c["per_theta_d"] if abs(q["theta_d"] - t) < 0.01), None)
            cells.append("–" if q is None else f"{_pct(q['fraction'], 0)}, "
                         + ("–" if q["max_theta_h"] is None else f"{q['max_theta_h']:.0f}°"))
        L.append(f"| {t}° | " + " | ".join(cells) + " |")
    L += ["", " ".join(f"![coverage, {c['res']}²](acquire_coverage_res{c['res']}.png)" for c in cov.values())
          + (" ![coverage, full grid](acquire_coverage_full.png)" if "per_theta_d" in fr else ""), ""]
    ch = fr["chunks"]
    secs = np.array([x["s"] for x in ch])
    comp = {k: np.mean([x[k] for x in ch]) for k in ("mueller", "interior", "feasible")}
    pr = fr["projection"]
    L += ["### 10.5 Full-resolution tabulation (361 × 91 × 91)", "",
          f"{fr['lights']} light angles (the paper's), direct mode, {fr['res']}² px, {fr['spp']} spp, one band "
          f"(550 nm), {fr['images']} photographs (capture {_s(fr['capture_s'])}), acquired onto the full grid with "
          "jitter 10, in a child process, serially (`workers=0`): each θd chunk timed through "
          "`acquire.run_chunk` (the coverage of §10.4 from its parts), then, in another child process limited to "
          f"{fr.get('assembly', {}).get('limit_s', cfg_limit(out))} s, `acquire` itself, which finds every part done "
          "and assembles, Poisson-fills (`table.fill_missing`) and writes."
          + ("" if fr["chunks_run"] == fr["chunks_total"] else
                       f" Only {fr['chunks_run']} of {fr['chunks_total']} chunks were run; totals extrapolate."), "",
          "| | |", "|---|---|",
          f"| chunks run | {fr['chunks_run']} of {fr['chunks_total']} (one θd node each) |",
          f"| time per chunk | mean {secs.mean():.2f} s, min {secs.min():.2f} s, max {secs.max():.2f} s |",
          f"| of which, per chunk (mean) | Mueller images (reads + least squares) {comp['mueller']:.2f} s, interior "
          f"masks {comp['interior']:.2f} s, `feasible` (the horizon mask) {comp['feasible']:.2f} s, lookups and the "
          f"rest {secs.mean() - sum(comp.values()):.2f} s |",
          f"| photographs per chunk | mean {np.mean([x['photos'] for x in ch]):.2f}, max "
          f"{max(x['photos'] for x in ch)}; {sum(x['photos'] > 0 for x in ch)} chunks have any |",
          f"| all chunks | {fr['chunks_s']:.0f} s |"]
    L += [f"| peak RSS of the chunks | {fr['peak_rss_chunks_mib']:.0f} MiB (VmHWM; {fr['rss_start_mib']:.0f} MiB after "
          "start-up) |"]
    asm = fr.get("assembly")
    if asm:
        if asm["outcome"] == "done":
            f = asm.get("fill") or {}
            L += [f"| `acquire`: assemble, fill ({f.get('missing', 0):.0f} bins, {f.get('iterations', 0):.0f} sweeps), "
                  f"write | {asm['s']:.0f} s, peak RSS {asm['peak_rss_mib']:.0f} MiB |",
                  f"| wall: chunks + `acquire` | {(fr['chunks_s'] + asm['s']) / 60:.1f} min |"]
        elif asm["outcome"] == "failed":
            L += [f"| `acquire`: assemble, fill, write | **failed** after {asm['s']:.0f} s (peak RSS "
                  f"{asm['peak_rss_mib']:.0f} MiB): {asm['error']} |"]
        else:
            L += [f"| `acquire`: assemble, fill, write | **not done within the {asm['limit_s']} s limit** (stopped) |"]
    fc = fr.get("fill_check")
    if fc:
        n, z = fc["below_horizon_nan"], fc["below_horizon_zero"]
        L += [f"| the fill as `acquire` runs it (below the horizon left out of the data: NaN) | {n['missing']:.0f} "
              f"bins to fill; {n['s_per_sweep']:.2f} s per sweep; after {n['iterations']:.0f} sweeps the last update "
              f"is {n['last_update']:.1e} (tolerance {fc['tol']:g}): "
              + ("converged" if n["converged"] else "not converged") + f"; at most 20000 sweeps would take "
              f"{20000 * n['s_per_sweep'] / 60:.0f} min per band |",
              f"| the same fill with zeros below the horizon as data (before commit 8b3ccc5) | {z['missing']:.0f} bins; "
              f"{'converged' if z['converged'] else 'not converged'} in {z['iterations']:.0f} sweeps, {z['s']:.0f} s |"]
    L += ["",
          "Scaling: the chunk of θd node 45 alone, each in a fresh process, from synthetic captures (the rig's "
          "geometry and the paper's light angles within 0.01 rad of that cell; random photographs, K = 36 settings "
          "per light and band: the same photographs, pixels and lookups as real ones):", "",
          "| image | bands | photographs | chunk s | Mueller images s | interior s | feasible s | peak RSS MiB |",
          "|---|---|---|---|---|---|---|---|"]
    for x in fr.get("scaling", []):
        L.append(f"| {x['res']}² | {x['bands']} | {x['photos']} | {x['chunk_s']:.2f} | {x['mueller']:.2f} | "
                 f"{x['interior']:.2f} | {x['feasible']:.2f} | {x['peak_rss_mib']:.0f} |")
    if pr:
        ft, fm = pr["fit_time_s"], pr["fit_rss_mib"]
        L += ["", f"**Projection to the paper's acquisition** ({pr['images']} images: 147 light angles × 5 bands × 36 "
              "settings, FLIR GS3-U3-91S6M; assumed framed as the rig frames its sphere, filling the image's height: "
              f"{PAPER['height']} × {PAPER['height']} = {PAPER['pixels'] / 1e6:.1f} MP around it). A chunk's time and "
              "peak RSS are fitted exactly to the four runs above as a + a′·bands + pixels·(b + b′·bands) (time: "
              f"a = {ft['a']:.2f} s, a′ = {ft['a_per_band']:.2f} s, b = {ft['b_per_pixel'] * 1e9:.0f} ns, "
              f"b′ = {ft['b_per_pixel_band'] * 1e9:.0f} ns per pixel; RSS: a = {fm['a']:.0f} MiB, "
              f"b = {fm['b_per_pixel'] * 2**20:.0f} B, b′ = {fm['b_per_pixel_band'] * 2**20:.0f} B per pixel): "
              "linear in the pixels (the least squares, the masks) and in the bands (the lookups' values, the "
              "Mueller images), as the code's loops are. The chunks with photographs cost that at the paper's size "
              "and 5 bands, the others what they cost here; "
              + ("assembly, fill and write ∝ bands (5 × the measured). " if pr["assemble_fill_write_s_paper"] is not None
                 else "**without** the assembly and fill, which did not finish here (above). ") +
              "N workers: the 91 chunks are independent (`--workers`, `--scheduler`, `--shard`), so no more than "
              "91 help and none finishes before one chunk's time.", "",
              "| | |", "|---|---|",
              f"| one chunk, here ({fr['res']}², 1 band; fit) | {pr['chunk_s_here_res_1band']:.1f} s |",
              f"| one chunk, the paper's | {pr['chunk_s_paper'] / 60:.1f} min |"]
        L += [f"| {n} worker{'s' if n != '1' else ''} | {h:.2f} h |" for n, h in pr["workers_h"].items()]
        L += [f"| peak RSS per worker | {pr['worker_peak_gib']:.1f} GiB |"]
        if pr.get("assembly_peak_gib_bound") is not None:
            L += [f"| assembly (raw and filled tables, 5 bands) | ≤ {pr['assembly_peak_gib_bound']:.1f} GiB (the "
                  "measured growth above start-up × 5) |"]
        L.append("")
    va = out["validity"]
    L += ["### 10.6 Validity of T′ (Givens–Kostinski, `table.validate`)", "",
          "On the raw acquired tables of §10.1, against T on the same bins (T's bands nearest T′'s). `Cloude change`: "
          "‖M_repaired − M‖_F / M00 of the invalid T′ bins under `table.repair`'s Cloude filtering, how far from "
          "physical they are. `failures`: of the measured bins (the holes, NaN, are not counted).", "",
          "| material | bins measured | T valid (same bins) | T′ valid (`validate`, measured bins) | failures | "
          "Cloude change: median | p90 | T valid (`validate`, all its bins) |", "|---|---|---|---|---|---|---|---|"]
    for name, v in va.items():
        fails = "; ".join(f"{b['band']:g} nm: " + (", ".join(f"{k} {n}" for k, n in b["failures"].items()
                                                             if n and k != "not finite") or "none")
                          for b in v["raw_per_band"])
        c = v["cloude_repair_change"]
        L.append(f"| {name} | {v['same_bins']['bins']} | {_pct(v['same_bins']['T_valid'])} | "
                 f"{_pct(v['raw_valid_measured_bins'])} | {fails or 'none'} | {_pct(c['median'], 2)} | "
                 f"{_pct(c['p90'], 2)} | {_pct(v['T_valid_measured_bins'])} |")
    rd = out["renders"]
    L += ["", "### 10.7 Renders with T′ against T", "",
          f"The scene of scenes/sphere.xml (the sphere on a diffuse ground, a point light and a uniform environment, "
          f"stokes(path, depth 4)) in {rd['variant']} at one wavelength, {rd['res']}², {rd['spp']} spp, with T and "
          "with the filled T′, the same seed (the BSDF is sampled through its GGX proxy, alpha_sample 0.6, the same "
          "for both tables, so that the paths are the same and the difference is the tables'); relative RMSE over "
          f"the {rd['pixels']} pixels fully on the sphere, of s0 and of s1..s3, relative to the mean s0. Noise floor: "
          "T against T with another seed.", "",
          "| material | band | s0: T′ vs T | s1..s3 / s0: T′ vs T | noise floor s0 | s1..s3 |", "|---|---|---|---|---|---|"]
    for name in ("spectralon", "gold"):
        for b, r in rd[name].items():
            L.append(f"| {name} | {b} nm | {_pct(r['T_prime_vs_T']['s0'], 2)} | {_pct(r['T_prime_vs_T']['s123'], 2)} | "
                     f"{_pct(r['noise_T_vs_T']['s0'], 2)} | {_pct(r['noise_T_vs_T']['s123'], 2)} |")
    L += ["", "![renders, gold](acquire_renders_gold.png)", "", "![renders, Spectralon](acquire_renders_spectralon.png)",
          "", "### 10.8 The paper's Fig. 6: photograph against re-render", "",
          "One light angle: the capture's per-pixel Mueller matrices (`acquire.photos.mueller_image`), first column (the "
          "reflected Stokes vector under unpolarized light), against the same from a second capture of the rig with "
          "the filled T′ at the same angle, resolution and spp (another seed), as s0, DoP, AoLP, CoP and ToP "
          "(`visualize.polarization_rows`).", "",
          "| material | light | band | pixels | s0 rel. RMSE | DoP photograph / re-render | mean \\|ΔDoP\\| | "
          "mean \\|ΔAoLP\\| (DoP > 0.05) |", "|---|---|---|---|---|---|---|---|"]
    for name, e in out["fig6"].items():
        for what, v in (("fully lit", e["all_lit"]), ("s0 ≥ 10 % of peak", e["bright"]),
                        ("fully lit, noiseless: rig.record of T′ vs T", e["noiseless_all_lit"]),
                        ("s0 ≥ 10 % of peak, noiseless", e["noiseless_bright"]),
                        ("s0 ≥ 10 % of peak, photograph vs rig.record of T", e["photograph_vs_noiseless_T_bright"])):
            ao = "–" if v["aolp_mae_deg_where_dop_gt_0.05"] is None else f"{v['aolp_mae_deg_where_dop_gt_0.05']:.1f}°"
            L.append(f"| {name} | {e['alpha']:g}° | {e['band']:g} nm | {v['pixels']} ({what}) | {_pct(v['s0_rel_rmse'])} | "
                     f"{v['dop_mean'][0]:.3f} / {v['dop_mean'][1]:.3f} | {v['dop_mae']:.3f} | {ao} |")
    L += ["", "![Fig. 6, gold](acquire_fig6.png)", "", "![Fig. 6, Spectralon](acquire_fig6_spectralon.png)", ""]
    return "\n".join(L)


def cfg_limit(out):
    return (out.get("config", {}).get("fullres") or {}).get("assemble_limit_s", "–")


def _s(v):
    return "–" if v is None else f"{v:.0f} s"


# ------------------------------------------------------------------ main

BENCH_OUT = ROOT / "bench"


def main():
    global BENCH_OUT
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--keep", action="store_true", help="keep the captures and tables (printed path)")
    ap.add_argument("--child", nargs=2, metavar=("CAPTURE", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--chunks", default="", help=argparse.SUPPRESS)
    ap.add_argument("--assemble", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--fill-check", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--part", choices=("all", "roundtrip", "grid"), default="all",
                    help="roundtrip: §10.1–10.3 and 10.6–10.8; grid: coverage and full resolution (§10.4–10.5); "
                         "a part updates the JSON's other part in place")
    ap.add_argument("--section", metavar="JSON", help="only rewrite section 10 of bench/results.md from JSON")
    a = ap.parse_args()
    if a.child:
        if a.assemble:
            child_assemble(*a.child)
        elif a.fill_check:
            child_fill_check(*a.child)
        else:
            child(*a.child, [int(x) for x in a.chunks.split(",") if x])
        return
    if a.section:
        text = section(json.loads(pathlib.Path(a.section).read_text()))
        if a.quick:
            print(text)
        else:
            from run import replace_section

            replace_section("## 10. Acquisition", text)
        return
    cfg = QUICK if a.quick else FULL
    if a.quick:
        BENCH_OUT = ROOT / "bench" / "data" / "acquire_quick"
        BENCH_OUT.mkdir(parents=True, exist_ok=True)
    work = pathlib.Path(tempfile.mkdtemp(prefix="pbrdf-acquire-bench-"))
    from pbrdf_mitsuba import rig as R
    from pbrdf_mitsuba import table as tb

    t_start = time.perf_counter()
    path = BENCH_OUT / ("acquire_quick.json" if a.quick else "acquire.json")
    out = json.loads(path.read_text()) if a.part != "all" and path.exists() else {}
    stages = out.get("stages_s", {})
    command = ".venv/bin/python bench/acquire.py" + (" --quick" if a.quick else "")
    run = {"command": command + ("" if a.part == "all" else f" --part {a.part}"), "date": time.strftime("%Y-%m-%d"),
           "cores": os.cpu_count(), "load_average_start": os.getloadavg(), "code": code_identity()}
    out.update(command=command, date=run["date"], cores=run["cores"], config=cfg)
    out.setdefault("runs", {})[a.part] = run

    def save():
        out["stages_s"] = stages
        path.write_text(json.dumps(out, indent=1, default=float))

    def stage(name, f):
        t0 = time.perf_counter()
        r = f()
        stages[name] = time.perf_counter() - t0
        save()
        return r

    try:
        if a.part in ("all", "roundtrip"):
            gold = work / "gold.pbsdf"
            stage("tabulate_gold", lambda: tb.tabulate("roughconductor", gold, shape=(37, 19, 19), bands=[550.0],
                                                       params={"material": "Au", "alpha": 0.3}, progress=False))
            R.use_rig_variant()
            caps = stage("round_trips", lambda: round_trips(cfg, work, gold, out))
            stage("validity", lambda: validity(caps, out))
            stage("renders", lambda: renders(cfg, caps, out))
            stage("fig6", lambda: fig6(cfg, work, caps, out))
            error_figure(out)
        if a.part in ("all", "grid"):
            cov = stage("coverage", lambda: coverage(cfg, work, out))
            stage("fullres", lambda: fullres(cfg, work, cov, out))
    finally:
        if a.keep:
            print("kept", work)
        else:
            shutil.rmtree(work, ignore_errors=True)
    run.update(total_s=time.perf_counter() - t_start, load_average_end=os.getloadavg())
    out["total_s"] = sum(stages.values())
    out["load_average_start"] = min((r["load_average_start"] for r in out["runs"].values()), key=lambda v: v[0])
    out["load_average_end"] = max((r.get("load_average_end", (0, 0, 0)) for r in out["runs"].values()),
                                  key=lambda v: v[0])
    save()
    missing = [k for k in ("round_trip", "coverage", "fullres") if k not in out]
    if missing:
        print(f"wrote {path}; section 10 not written (no {', '.join(missing)} yet: run the other --part)")
        return
    text = section(out)
    if a.quick:
        (BENCH_OUT / "section.md").write_text(text)
    else:
        from run import replace_section

        replace_section("## 10. Acquisition", text)
    print(f"{run['total_s']:.0f} s; wrote {path}" + ("" if a.quick else " and section 10 of bench/results.md"))


if __name__ == "__main__":
    main()
