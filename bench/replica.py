"""The rig replica job's throughput, against a serial run, on this machine:
the same direct-mode tasks run serially, on a local process pool and on a
local Dask cluster (2 workers each, loopback only); Dask's scheduling
overhead per task (empty tasks); and the projected wall time of the full
replica (147 angles × 5 bands, one material) at 16, 64 and 256 workers from
the measured per-task cost.

    .venv/bin/python bench/replica.py [--tasks N] [--res 64] [--spp 256]

writes section 8 of bench/results.md (replacing it if present)."""

from __future__ import annotations

import argparse
import pathlib
import shutil
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from run import replace_section  # noqa: E402
TABLE = ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", type=int, default=8)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--spp", type=int, default=256)
    a = ap.parse_args()
    from distributed import Client, LocalCluster

    from pbrdf_mitsuba import replica

    angles = [20.0 + 140.0 * i / max(a.tasks - 1, 1) for i in range(a.tasks)]
    todo = replica.tasks([str(TABLE)], lambda m: [550.0], angles, "direct")
    tmp = pathlib.Path(tempfile.mkdtemp())
    # Warm-up (kernels compiled and cached on disk), not timed.
    replica.run_job(todo[:1], replica.Settings(out=str(tmp / "warm"), res=a.res, spp=a.spp), progress=False)
    times = {}

    def timed(name, **kw):
        out = tmp / name
        t0 = time.perf_counter()
        replica.run_job(todo, replica.Settings(out=str(out), res=a.res, spp=a.spp), progress=False, **kw)
        times[name] = time.perf_counter() - t0
        print(f"{name}: {times[name]:.1f} s", flush=True)

    timed("serial")
    timed("pool", workers=2)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster:
        # Workers warm up on a first task of their own, as a long run's would.
        replica.run_job(todo[:2], replica.Settings(out=str(tmp / "dask-warm"), res=a.res, spp=a.spp),
                        scheduler=cluster.scheduler_address, progress=False)
        timed("dask", scheduler=cluster.scheduler_address)
        with Client(cluster.scheduler_address) as client:
            n = 400
            client.gather(client.map(abs, range(-20, 0)))
            t0 = time.perf_counter()
            client.gather(client.map(abs, range(-n, 0), pure=False))
            overhead = (time.perf_counter() - t0) / n
    shutil.rmtree(tmp, ignore_errors=True)
    per_task = times["serial"] / len(todo)
    full = 147 * 5
    lines = ["## 8. Rig replica job (direct mode, 2 cores)", "",
             f"`bench/replica.py`: {len(todo)} direct-mode tasks (Spectralon, 550 nm, {a.res}² px, {a.spp} spp; each "
             "renders two halves of its samples for the noise floor), warm kernels.", "",
             "| backend | wall s | speed-up vs serial |", "|---|---|---|"]
    for name, label in [("serial", "serial (one process, Dr.Jit's 2 threads)"), ("pool", "local process pool, 2 workers"),
                        ("dask", "Dask LocalCluster, 2 worker processes")]:
        lines.append(f"| {label} | {times[name]:.1f} | {times['serial'] / times[name]:.2f}× |")
    lines += ["", f"Dask scheduling overhead: {overhead * 1e3:.2f} ms per task (400 empty tasks on the same cluster), "
              f"against {per_task:.1f} s of work per task.", "",
              f"Projected wall time of the full replica of one material ({full} tasks, direct mode, these settings) "
              "from the measured per-task cost, assuming one core per worker and no shared-storage bottleneck: "
              + ", ".join(f"{w} workers {full * per_task * 2 / w / 60 + full * overhead / w / 60:.1f} min" for w in (16, 64, 256))
              + f" (serial on this machine: {full * per_task / 60:.0f} min). Physical mode costs about 9× more per task "
              "(36 renders instead of 4).", ""]
    section = "\n".join(lines)
    replace_section("## 8. Rig replica job", section)
    print(section)


if __name__ == "__main__":
    main()
