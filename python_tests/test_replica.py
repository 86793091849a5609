"""The rig replica as a job (pbrdf_mitsuba.replica) on a reduced rig: resume,
sharding and engines give a serial run's results, and faults (a worker
killed mid-task, a full disk, Ctrl-C) leave no corrupt output and are
picked up by the next run."""

import errno
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import mitsuba as mi
from conftest import SPECTRALON, require_variant
from pbrdf_mitsuba import replica
from pbrdf_mitsuba import rig as R

ANGLES = [30.0, 75.0, 120.0]


def settings(out, **kw):
    return replica.Settings(out=str(out), res=kw.pop("res", 16), spp=kw.pop("spp", 8), **kw)


def job(out, **kw):
    return replica.run_job(replica.tasks([str(SPECTRALON)], lambda m: [550.0], ANGLES, "direct"),
                           settings(out), progress=False, **kw)


def stacks(out):
    """Every task's image stack, by task."""
    return {str(p.parent.relative_to(out)): np.array(mi.Bitmap(str(p)))
            for p in sorted(pathlib.Path(out).glob("**/alpha_stack.exr"))}


def assert_same(a, b):
    """Equal to a serial run's up to float32 accumulation order (bitwise in practice)."""
    sa, sb = stacks(a), stacks(b)
    assert sa.keys() == sb.keys() and len(sa) == len(ANGLES)
    for k in sa:
        np.testing.assert_allclose(sa[k], sb[k], rtol=1e-4, atol=1e-6 * np.abs(sa[k]).max(), err_msg=k)


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    require_variant("llvm_ad_mono_polarized")
    out = tmp_path_factory.mktemp("serial")
    mans = job(out)
    assert all(m and m["result"]["pixels"] > 0 for m in mans)
    return out


def test_resume_skips_complete_tasks_and_redoes_partial_ones(serial, tmp_path):
    require_variant("llvm_ad_mono_polarized")
    import shutil

    out = tmp_path / "run"
    shutil.copytree(serial, out)
    keys = sorted(str(p.parent) for p in out.glob("**/manifest.json"))
    before = {k: (pathlib.Path(k) / "manifest.json").read_text() for k in keys}
    # A corrupted output, and a temporary folder a killed worker left behind.
    (pathlib.Path(keys[1]) / "alpha_dop.png").write_bytes(b"garbage")
    stale = pathlib.Path(keys[2]).parent / f".tmp-{pathlib.Path(keys[2]).name}-deadbeef"
    stale.mkdir()
    (stale / "alpha_stack.exr").write_bytes(b"partial")
    assert replica.complete(keys[1]) is None
    job(out)
    after = {k: (pathlib.Path(k) / "manifest.json").read_text() for k in keys}
    assert after[keys[0]] == before[keys[0]] and after[keys[2]] == before[keys[2]]  # skipped
    assert after[keys[1]] != before[keys[1]] and replica.complete(keys[1])  # redone
    assert not list(out.glob("**/.tmp-*"))
    assert_same(out, serial)


def test_shards_and_the_local_pool_equal_a_serial_run(serial, tmp_path):
    require_variant("llvm_ad_mono_polarized")
    for i in range(2):
        job(tmp_path / "sharded", shard=(i, 2))
    assert_same(tmp_path / "sharded", serial)
    job(tmp_path / "pool", workers=2)
    assert_same(tmp_path / "pool", serial)
    pids = {json.loads(p.read_text())["pid"] for p in (tmp_path / "pool").glob("**/manifest.json")}
    assert os.getpid() not in pids  # it ran in worker processes


def test_a_dask_cluster_equals_a_serial_run(serial, tmp_path):
    require_variant("llvm_ad_mono_polarized")
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster:
        job(tmp_path / "dask", scheduler=cluster.scheduler_address)
    assert_same(tmp_path / "dask", serial)


def test_a_full_disk_leaves_no_output_and_the_next_run_completes(serial, tmp_path, monkeypatch):
    require_variant("llvm_ad_mono_polarized")
    real = R._write_png

    def full(path, img):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(R, "_write_png", full)
    with pytest.raises(RuntimeError, match=r"3 of 3 tasks failed.*No space left on device"):
        job(tmp_path / "full")
    assert not list((tmp_path / "full").glob("**/.tmp-*")) and not list((tmp_path / "full").glob("**/manifest.json"))
    monkeypatch.setattr(R, "_write_png", real)
    job(tmp_path / "full")
    assert_same(tmp_path / "full", serial)


def _command(out, *extra):
    return [sys.executable, "-m", "pbrdf_mitsuba.rig", "--material", str(SPECTRALON), "--angles",
            ",".join(f"{a:g}" for a in ANGLES), "--band", "550", "--res", "48", "--spp", "256", "--out", str(out), *extra]


def _when_a_task_is_running(out, proc, timeout=120):
    t0 = time.time()
    while not list(pathlib.Path(out).glob("**/.tmp-*")):
        assert proc.poll() is None and time.time() - t0 < timeout, "no task started"
        time.sleep(0.01)


def test_a_worker_killed_mid_task_is_retried(tmp_path):
    """A real SIGKILL of a pool worker while a task is writing: the task is
    retried, the run completes, and no partial output remains."""
    require_variant("llvm_ad_mono_polarized")
    out = tmp_path / "killed"
    proc = subprocess.Popen(_command(out, "--workers", "2"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _when_a_task_is_running(out, proc)
    children = [int(p) for p in pathlib.Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()]
    workers = [c for c in children if "spawn_main" in pathlib.Path(f"/proc/{c}/cmdline").read_text()]
    assert workers, children
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    assert len([replica.complete(p.parent) for p in out.glob("**/manifest.json")]) == len(ANGLES)
    assert not list(out.glob("**/.tmp-*"))
    assert f"{len(ANGLES)} complete tasks" in (out / "report.md").read_text()


def test_ctrl_c_leaves_no_partial_task_and_resume_completes(tmp_path):
    require_variant("llvm_ad_mono_polarized")
    out = tmp_path / "interrupted"
    proc = subprocess.Popen(_command(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _when_a_task_is_running(out, proc)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=300)
    assert proc.returncode != 0
    assert not list(out.glob("**/.tmp-*"))
    assert all(replica.complete(p.parent) for p in out.glob("**/manifest.json"))
    done = len(list(out.glob("**/manifest.json")))
    assert done < len(ANGLES)
    r = subprocess.run(_command(out), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert len(list(out.glob("**/manifest.json"))) == len(ANGLES)


def test_the_report_is_rebuilt_from_manifests_and_ignores_partial_tasks(serial, tmp_path):
    require_variant("llvm_ad_mono_polarized")
    import shutil

    out = tmp_path / "rep"
    shutil.copytree(serial, out)
    first = replica.report(out).read_text()
    (out / "report.md").unlink()
    r = subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.rig", "report", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (out / "report.md").read_text() == first and f"{len(ANGLES)} complete tasks" in first
    assert "noise floor" in first and "Worst tasks" in first and (out / "errors.svg").read_text().startswith("<svg")
    # A task whose output no longer matches its manifest does not count.
    next(out.glob("**/alpha_stack.exr")).write_bytes(b"truncated")
    assert f"{len(ANGLES) - 1} complete tasks" in replica.report(out).read_text()
