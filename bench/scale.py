"""The acquisition and the radiometric calibration at the paper's image
size: per image size (two lights, one band, the paper's 36 settings, the
sphere 82 % of the frame's height across), each step's peak memory (the
process's largest resident set) and wall time, and its time reading
photographs against computing, by this version and, with ``--baseline
DIR`` (another version's ``pbrdf_mitsuba`` package), by that one in a child
process of the same run. Memory per worker does not depend on the number
of lights (a worker holds a few lights' photographs at a time). The times
fit a line in the pixels, which projects the paper's capture (147 lights,
5 bands, 36 settings) on 1, 16 and 64 workers.

    .venv/bin/python bench/scale.py [--baseline DIR] [--sizes 612x512,1224x1024,2448x2048] [--report]

writes bench/scale.json and section 10f of bench/results.md (about half
an hour at the three sizes with a baseline, on 2 cores)."""

from __future__ import annotations

import json
import pathlib
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "python_tests"))
sys.path.insert(0, str(ROOT / "bench"))

ANGLES = (86.0, 90.0)  # θd 43° and 45°: the chunk at θd 44° asks both lights (±1.6° at 40 radii)
PAPER = {"lights": 147, "bands": 5, "settings": 36, "theta_d_chunks": 91}
#: The calibration steps measured: ``optics`` on a gold sphere photographed through optics turned by OFFSETS,
#: ``lights`` on a chrome one.
CALIBRATION = ("sphere", "radiometric", "optics", "lights")
OFFSETS = (1.5, -1.0, 1.5, 0.5)
PAPER_BANDS = (450.0, 500.0, 550.0, 600.0, 650.0)
EXPOSURES = (1.0, 0.25, 1 / 16, 1 / 64)


def peak_memory() -> int:
    """This process's largest resident set (Linux's VmHWM, which starts
    afresh at exec; ``ru_maxrss`` would carry the bench's own peak over)."""
    with open("/proc/self/status") as f:
        return next(1024 * int(line.split()[1]) for line in f if line.startswith("VmHWM:"))


def child(step: str, capture: str, out: str) -> dict:
    """One step in this process: its wall time, the time inside the image
    reader and inside the per-pixel least squares, and the peak memory."""
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba.acquire import job, photos

    spent = {"read": 0.0, "solve": 0.0, "solves": 0, "light": 0.0, "tabulate": 0.0, "jobs": 0.0, "geometry": 0.0}

    def timed(f, key):
        def g(*a, **k):
            spent["solves"] += key == "solve"
            t = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                spent[key] += time.perf_counter() - t
        return g

    cap.read_image = timed(cap.read_image, "read")
    photos.mueller_solve = timed(photos.mueller_solve, "solve")
    if hasattr(photos.Photos, "_solve"):  # a light's whole solve: its usable pixels, then each band's least squares
        photos.Photos._solve = timed(photos.Photos._solve, "light")
    job.tabulate_nodes = timed(job.tabulate_nodes, "tabulate")
    from pbrdf_mitsuba.calibrate import lights, optics, radiometric

    for module, name in ((radiometric, "light_estimates"), (optics, "light_data"), (lights, "light_highlight")):
        if hasattr(module, name):  # a calibration's job per light
            setattr(module, name, timed(getattr(module, name), "jobs"))
        for name in ("pixel_geometry", "interior"):  # a job's geometry: once per light, for all its bands
            if hasattr(module, name):
                setattr(module, name, timed(getattr(module, name), "geometry"))
    t = time.perf_counter()
    if step in CALIBRATION:
        from pbrdf_mitsuba.calibrate.__main__ import calibrate

        r = calibrate(step, capture, out, **({"albedo": 0.9} if step == "radiometric" else {}))
        if step == "optics" and max(abs(a - b) for a, b in zip(r["offsets_deg"], OFFSETS)) > 0.2:
            raise SystemExit(f"calibrate optics recovered {r['offsets_deg']}, not {OFFSETS}")
        if step == "lights" and not r["rms_px"] < 0.2:
            raise SystemExit(f"calibrate lights: the highlights reproject within {r['rms_px']:.3g} px rms, not 0.2")
    else:  # one θd chunk of the default grid (θd 44°, which both lights' photographs see), as a worker runs it
        import pbrdf_mitsuba.acquire as A

        A.acquire(capture, out, shard=(44, 91), figures=False, progress=False)
    return {"seconds": time.perf_counter() - t, "read_seconds": spent["read"], "solve_seconds": spent["solve"],
            "solves": spent["solves"], "light_seconds": spent["light"], "tabulate_seconds": spent["tabulate"],
            "jobs_seconds": spent["jobs"], "geometry_seconds": spent["geometry"],
            "peak_bytes": peak_memory()}


def measure(step, capture, tmp, package=None) -> dict:
    import os
    import subprocess

    env = dict(os.environ)
    if package:
        env["PYTHONPATH"] = os.pathsep.join([package, env.get("PYTHONPATH", "")])
    out = pathlib.Path(tmp) / f"{step}-{time.monotonic_ns()}{'.json' if step in CALIBRATION else '.pbsdf'}"
    r = subprocess.run([sys.executable, __file__, "--child", step, str(capture), str(out)], capture_output=True,
                       text=True, env=env)
    if r.returncode:
        sys.exit(f"{step} failed ({package or 'this version'}):\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main():
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="a folder holding another version's pbrdf_mitsuba package")
    ap.add_argument("--sizes", default="612x512,1224x1024,2448x2048")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--report", action="store_true", help="rewrite section 10f from bench/scale.json, measuring nothing")
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(*a.child)))
        return
    if a.report:
        from run import replace_section

        out = json.loads((ROOT / "bench" / "scale.json").read_text())
        out["model"] = model(out["sizes"])
        baseline = any("before" in v["chunk"] for v in out["sizes"].values())
        (ROOT / "bench" / "scale.json").write_text(json.dumps(out, indent=1))
        replace_section("## 10f. The paper's capture: memory and time", section(out, baseline),
                        before="## 10e. The hole fill")
        return
    from synthetic import paper_capture

    out = {"sizes": {}}
    for size in a.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            path, _ = paper_capture(pathlib.Path(tmp) / "capture", (w, h), 0.82 * h, ANGLES, silhouette=True)
            gold, _ = paper_capture(pathlib.Path(tmp) / "gold", (w, h), 0.82 * h, ANGLES, material="gold",
                                    offsets=OFFSETS)
            chrome, _ = paper_capture(pathlib.Path(tmp) / "chrome", (w, h), 0.82 * h, ANGLES, material="chrome")
            row = {"pixels": w * h, "write_seconds": time.perf_counter() - t}
            for step in STEPS:
                which = {"optics": gold, "lights": chrome}.get(step, path)
                row[step] = {"now": measure(step, which, tmp)}
                if a.baseline:
                    row[step]["before"] = measure(step, which, tmp, a.baseline)
            out["sizes"][size] = row
            print(size, json.dumps(row), flush=True)
    # The paper's configuration of one light at the largest size: 5 bands, 36 settings, each photographed at
    # 4 exposures (brackets merged), acquired as a worker runs a chunk that asks for it: the memory per worker.
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        path, _ = paper_capture(pathlib.Path(tmp) / "capture", (w, h), 0.82 * h, ANGLES[:1],
                                bands=PAPER_BANDS, exposures=EXPOSURES)
        out["paper_light"] = {"size": size, "bands": len(PAPER_BANDS), "exposures": len(EXPOSURES),
                              "photographs": len(PAPER_BANDS) * 36 * len(EXPOSURES),
                              "write_seconds": time.perf_counter() - t, "chunk": measure("chunk", path, tmp)}
        print("paper light", json.dumps(out["paper_light"]), flush=True)
    out["model"] = model(out["sizes"])
    (ROOT / "bench" / "scale.json").write_text(json.dumps(out, indent=1))
    from run import replace_section

    replace_section("## 10f. The paper's capture: memory and time", section(out, a.baseline),
                    before="## 10e. The hole fill")


def model(sizes) -> dict:
    """Per step, seconds = a + b·pixels fitted to the sizes (the largest's
    misfit said), and the paper's capture projected from it: the solve per
    light and band (each solved once per chunk that asks for the light),
    the rest per chunk."""
    px = np.array([v["pixels"] for v in sizes.values()], float)
    out = {}
    for step in [s for s in STEPS if all(s in v for v in sizes.values())]:
        for part in ("seconds", "solve_seconds", "read_seconds"):
            y = np.array([v[step]["now"][part] for v in sizes.values()])
            coef = np.polyfit(px, y, 1) if len(px) > 1 else np.array([y[0] / px[0], 0.0])
            misfit = float((np.polyval(coef, px[-1]) - y[-1]) / y[-1]) if y[-1] else None
            out.setdefault(step, {})[part] = {"per_pixel": float(coef[0]), "fixed": float(coef[1]),
                                              "misfit_at_largest": misfit}
    full = max(sizes.values(), key=lambda v: v["pixels"])
    out["paper"] = projection({step: m["now"] for step, m in full.items() if isinstance(m, dict) and "now" in m})
    if "before" in full["chunk"]:
        out["paper_before"] = projection({step: m["before"] for step, m in full.items()
                                          if isinstance(m, dict) and "before" in m})
    return out


def projection(full: dict) -> dict:
    """The paper's capture projected from one version's steps at full size."""
    now = full["chunk"]
    solve = now["light_seconds"] / now["solves"]  # a light and band at full size (one band here), its mask included
    lookups = now["tabulate_seconds"] - now["light_seconds"]  # the chunk's own work besides the solves
    setup = now["seconds"] - now["tabulate_seconds"]  # the run's checks before its chunks (once per run)
    # Each light's photographs are solved once (stored for the chunks that ask for it) and looked up by the
    # chunks whose θd cell its θd range reaches: about 4 at 40 radii.
    asks = 4
    candidates = PAPER["lights"] * asks / PAPER["theta_d_chunks"]
    total = (PAPER["lights"] * PAPER["bands"] * solve * PAPER["settings"] / 36
             + PAPER["theta_d_chunks"] * lookups * candidates / now["solves"])
    # A calibration step's photographs are one job per light: its time beyond the fixed part (the optics' search, the
    # sphere's one silhouette) scales with the light positions (their geometry, shared by the bands) and with the
    # lights and bands (the photographs), divided among the workers.
    calib = {}
    for step in [s for s in CALIBRATION if s in full]:
        m = full[step]
        jobs = m["jobs_seconds"] or (m["seconds"] if step == "lights" else 0.0)  # lights before its jobs: all of it
        geometry = m.get("geometry_seconds", 0.0)
        per_light, per_band = geometry / len(ANGLES), (jobs - geometry) / len(ANGLES)
        bands = 1 if step == "lights" else PAPER["bands"]  # the highlights are found in one band
        calib[step] = {str(n): m["seconds"] - jobs + PAPER["lights"] * (per_light + bands * per_band) / n
                       for n in WORKERS}
    return {"solve_per_light_band_seconds": solve, "read_per_light_band_seconds": now["read_seconds"] / now["solves"],
            "lookups_per_light_seconds": lookups / now["solves"],
            "setup_seconds": setup, "asks_per_light": asks, "acquisition_cpu_seconds": total,
            "acquisition_seconds": {str(n): setup + total / n for n in WORKERS},
            "calibration_seconds": calib}


WORKERS = (1, 16, 64)
STEPS = CALIBRATION + ("chunk",)


def section(d, baseline) -> str:
    gb = lambda b: f"{b / 2 ** 30:.2f}"
    rows = []
    for size, v in d["sizes"].items():
        for step in [s for s in STEPS if s in v]:
            n, b = v[step]["now"], v[step].get("before")
            row = (f"| {size} | {step} | {gb(n['peak_bytes'])} | {n['seconds']:.1f} | {n['read_seconds']:.1f} | "
                   f"{n['solve_seconds']:.1f} |")
            if b:
                row += f" {gb(b['peak_bytes'])} | {b['seconds']:.1f} | {b['read_seconds']:.1f} |"
            rows.append(row)
    p = d["model"]["paper"]
    s = d["model"]["chunk"]["seconds"]
    one = d.get("paper_light")
    light = (f"\n\nThe paper's configuration of one light at {one['size']}: {one['bands']} bands × 36 settings × "
             f"{one['exposures']} exposures = {one['photographs']} photographs, acquired as a worker runs the chunk "
             f"that asks for it: peak {gb(one['chunk']['peak_bytes'])} GiB, {one['chunk']['seconds']:.0f} s "
             f"({one['chunk']['light_seconds']:.0f} s solving the light, {one['chunk']['read_seconds']:.0f} s of it "
             "reading).") if one else ""
    return ("## 10f. The paper's capture: memory and time\n\n"
            "`bench/scale.py" + (" --baseline DIR" if baseline else "") + "`: synthetic captures of the paper's "
            "geometry (camera at 40 sphere radii, the light's arm at 32, the sphere 82 % of the frame's height "
            "across, a Lambertian reference of albedo 0.9) with two lights, one band and the paper's 36 settings; "
            "each step in a child process of the same run: its peak memory (largest resident set, VmHWM), wall time, the "
            "time inside the image reader and inside the per-pixel least squares. `chunk`: one θd chunk of the "
            "default 361 × 91 × 91 grid (θd 44°), as a worker runs it, with the run's checks before it; "
            "`sphere`, `radiometric`: those calibration steps on the whole capture (its silhouette image, its "
            "photographs); `optics`: `calibrate optics` on the same geometry's capture of a gold sphere "
            "photographed through optics turned by (1.5°, −1°, 1.5°, 0.5°), which it recovers within 0.2°; "
            "`lights`: `calibrate lights` on a chrome sphere's (its highlights reprojected within 0.2 px)."
            + (" Before: the version before, in the same run." if baseline else "") + "\n\n"
            "| size | step | peak GiB | s | reading s | solving s |" + (" before peak GiB | before s | before reading s |"
                                                                     if baseline else "") + "\n"
            "|---|---|---|---|---|---|" + ("---|---|---|" if baseline else "") + "\n" + "\n".join(rows) + "\n\n"
            f"A chunk's time is {s['fixed']:.2f} s + {s['per_pixel'] * 1e6:.2f} s per megapixel (misfit at the "
            f"largest size {s['misfit_at_largest']:+.0%}). The paper's capture (147 lights, 5 bands, 36 settings), "
            f"each light's photographs solved once ({p['solve_per_light_band_seconds']:.0f} s per light and band "
            f"at full size, {p['read_per_light_band_seconds']:.0f} s of it reading the photographs: the floor) "
            f"and looked up by the {p['asks_per_light']} chunks that ask for it, the "
            f"chunks' lookups ({p['lookups_per_light_seconds']:.0f} s per light asked) scaled to their "
            f"~{147 * p['asks_per_light'] / 91:.1f} candidate lights, and the run's checks once "
            f"({p['setup_seconds']:.0f} s): "
            f"{p['acquisition_cpu_seconds'] / 3600:.1f} CPU hours, so "
            + ", ".join(f"{v / 60:.0f} min on {k} worker{'s' if k != '1' else ''}"
                        for k, v in p['acquisition_seconds'].items())
            + ". The calibration, each light a job (`--workers N`) whose geometry serves all its bands, its fixed "
            "part (the sphere's silhouette, the optics' search) once: "
            + "; ".join(f"`{step}` " + ", ".join(f"{v / 60:.1f} min on {k}" for k, v in t.items())
                        for step, t in p["calibration_seconds"].items())
            + "; the whole calibration " + ", ".join(
                f"{sum(t[k] for t in p['calibration_seconds'].values()) / 60:.1f} min on {k}" for k in map(str, WORKERS))
            + "."
            + (f" The version before, by the same model: {b['acquisition_cpu_seconds'] / 3600:.1f} CPU hours, "
               + ", ".join(f"{v / 60:.0f} min on {k}" for k, v in b["acquisition_seconds"].items())
               + "; its calibration " + ", ".join(
                   f"{sum(t[k] for t in b['calibration_seconds'].values()) / 60:.1f} min on {k}" for k in map(str, WORKERS))
               + "."
               if (b := d["model"].get("paper_before")) else "") + light + "\n")


if __name__ == "__main__":
    main()
