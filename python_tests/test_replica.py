"""The rig replica as a job (pbrdf_mitsuba.replica) on a reduced rig: resume,
sharding and engines give a serial run's results, faults (a worker killed
mid-task, a full disk, Ctrl-C) leave no corrupt output and are picked up by
the next run, and a task folder is reused only by the same task. The jobs
here write no figures (``--no-figures``: the job's machinery does not
depend on them; test_figures.py checks them)."""

import errno
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import mitsuba as mi
from conftest import SPECTRALON, require_variant
import synthetic
from pbrdf_mitsuba import replica
from pbrdf_mitsuba import rig as R
from pbrdf_mitsuba.rig.__main__ import main as rig_command

ANGLES = [30.0, 75.0, 120.0]


def settings(out, **kw):
    return replica.Settings(out=str(out), res=kw.pop("res", 16), spp=kw.pop("spp", 8), figures=False, **kw)


def job(out, materials=(SPECTRALON,), angles=ANGLES, mode="direct", **kw):
    return replica.run_job(replica.tasks([str(m) for m in materials], lambda m: [550.0], angles, mode),
                           settings(out, **{k: kw.pop(k) for k in ("res", "spp", "k") if k in kw}),
                           progress=False, **kw)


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
    (pathlib.Path(keys[1]) / "alpha_mueller.exr").write_bytes(b"garbage")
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


def test_a_dask_cluster_equals_a_serial_run_with_paths_relative_to_the_client(serial, tmp_path, monkeypatch):
    """Relative table and output paths are the caller's: the workers, started
    in another working directory, find the table and write where asked."""
    require_variant("llvm_ad_mono_polarized")
    from distributed import Client, LocalCluster

    (tmp_path / "tables").mkdir()
    shutil.copy(SPECTRALON, tmp_path / "tables")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster:
        monkeypatch.chdir(tmp_path)  # the workers keep the working directory they started in
        with Client(cluster.scheduler_address) as client:
            assert str(tmp_path) not in client.run(os.getcwd).values()
        job("dask", materials=[f"tables/{SPECTRALON.name}"], scheduler=cluster.scheduler_address)
    assert_same(tmp_path / "dask", serial)


def test_a_full_disk_leaves_no_output_and_the_next_run_completes(serial, tmp_path, monkeypatch):
    require_variant("llvm_ad_mono_polarized")
    real = R._write_exr

    def full(path, *_):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(R, "_write_exr", full)
    with pytest.raises(RuntimeError, match=r"3 of 3 tasks failed.*No space left on device"):
        job(tmp_path / "full")
    assert not list((tmp_path / "full").glob("**/.tmp-*")) and not list((tmp_path / "full").glob("**/manifest.json"))
    monkeypatch.setattr(R, "_write_exr", real)
    job(tmp_path / "full")
    assert_same(tmp_path / "full", serial)


def _command(out, *extra, spp=256):
    return [sys.executable, "-m", "pbrdf_mitsuba.rig", "run", "--material", str(SPECTRALON), "--angles",
            ",".join(f"{a:g}" for a in ANGLES), "--band", "550", "--res", "48", "--spp", str(spp), "--out", str(out),
            "--no-figures", *extra]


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


def _descendants(pid) -> dict[int, str]:
    """Every process below ``pid`` with its command line (from /proc: the
    children of each of its threads, recursively)."""
    found, todo = {}, [pid]
    while todo:
        for f in pathlib.Path(f"/proc/{todo.pop()}/task").glob("*/children"):
            try:
                kids = [int(c) for c in f.read_text().split()]
                found.update({k: pathlib.Path(f"/proc/{k}/cmdline").read_text() for k in kids})
            except OSError:  # gone meanwhile
                continue
            todo += kids
    return found


def _alive(pid) -> bool:
    """Running, not a zombie left for its new parent to reap."""
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("workers", [1, 2])
def test_one_ctrl_c_stops_the_job_at_once_leaving_no_partial_task_and_no_process(tmp_path, workers):
    """One SIGINT once the first task runs (each takes over 10 s): the job exits
    within 10 s with status 130, only complete tasks remain, and none of its
    processes (workers, resource tracker) outlives it."""
    require_variant("llvm_ad_mono_polarized")
    out = tmp_path / "interrupted"
    proc = subprocess.Popen(_command(out, "--workers", str(workers), spp=2048), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        _when_a_task_is_running(out, proc)
        time.sleep(1)  # into its renders
        below = _descendants(proc.pid)
        proc.send_signal(signal.SIGINT)
        t0 = time.time()
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 130 and time.time() - t0 < 10, (proc.returncode, time.time() - t0, err[-3000:])
    finally:
        proc.kill()
    assert sum("spawn_main" in c for c in below.values()) == workers, below
    assert "interrupted" in err.strip().splitlines()[-1]
    assert not list(out.glob("**/.tmp-*"))
    assert all(replica.complete(p.parent) for p in out.glob("**/manifest.json"))
    deadline = time.time() + 10
    while any(_alive(p) for p in below) and time.time() < deadline:
        time.sleep(0.1)
    assert not [c for p, c in below.items() if _alive(p)]


def test_a_task_folder_is_reused_only_by_the_same_table_and_settings(tmp_path, capsys):
    """A rerun into a task's folder with another --res, --spp, --retardance or
    another table of the same file name exits 2 with one line naming the
    folder and what differs, and leaves the folder as it was; so does a
    folder of files the job did not write. A setting the outputs do not
    depend on (--k in direct mode) reuses it; --redo-mismatched redoes it."""
    require_variant("llvm_ad_mono_polarized")
    table, other = tmp_path / "a" / SPECTRALON.name, tmp_path / "b" / SPECTRALON.name
    table.parent.mkdir()
    shutil.copy(SPECTRALON, table)
    other.parent.mkdir()
    synthetic.specular_table(other)
    out = tmp_path / "out"
    job(out, materials=[table], angles=[60.0], res=8, spp=2)
    folder = out / "spectralon_lowres" / "550nm" / "direct" / "alpha060.0"
    first = (folder / replica.MANIFEST).read_text()

    def rig(*args, material=table, angle="60"):
        code = rig_command(["run", "--material", str(material), "--angles", angle, "--band", "550", "--res", "8",
                            "--spp", "2", "--out", str(out), "--no-figures", *args])
        return code, capsys.readouterr().err.strip().splitlines()

    for args, material, differs in [(["--res", "12"], table, "res 8 (asked 12)"),
                                    (["--spp", "4"], table, "spp 2 (asked 4)"),
                                    (["--retardance", "80"], table, "retardance 90.0 (asked 80.0)"),
                                    ([], other, "table_sha256 ")]:
        code, err = rig(*args, material=material)
        assert code == 2 and len(err) == 1, (args, err)
        assert str(folder) in err[0] and differs in err[0] and "--redo-mismatched" in err[0], err
        assert (folder / replica.MANIFEST).read_text() == first
    mine = out / "spectralon_lowres" / "550nm" / "direct" / "alpha075.0"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    code, err = rig(angle="75")
    assert code == 2 and str(mine) in err[0] and "did not write" in err[0], err
    assert (mine / "notes.txt").read_text() == "mine"
    assert rig("--k", "20")[0] == 0 and (folder / replica.MANIFEST).read_text() == first
    assert rig("--res", "12", "--redo-mismatched")[0] == 0
    man = replica.complete(folder)
    assert man["identity"]["res"] == 12 and man["pid"] != os.getpid()


def test_angles_that_round_alike_are_two_tasks_and_tables_sharing_a_name_are_refused(tmp_path):
    """90.02° and 90.04° (one folder at 0.1° precision) are two tasks, each
    with its exact angle; two tables with one file name and different
    contents are refused before anything runs; one table given twice (a
    copy) is one task."""
    require_variant("llvm_ad_mono_polarized")
    mans = job(tmp_path / "a", angles=[90.02, 90.04], res=8, spp=2)
    assert [m["task"]["angle"] for m in mans] == [90.02, 90.04] and len({m["key"] for m in mans}) == 2
    copy, other = tmp_path / "copy" / SPECTRALON.name, tmp_path / "other" / SPECTRALON.name
    copy.parent.mkdir()
    shutil.copy(SPECTRALON, copy)
    other.parent.mkdir()
    synthetic.specular_table(other)
    assert len(job(tmp_path / "a", materials=[SPECTRALON, copy], angles=[90.02], res=8, spp=2)) == 1
    with pytest.raises(ValueError, match=f"{other}.*one file name and different contents.*spectralon_lowres"):
        job(tmp_path / "c", materials=[SPECTRALON, other], angles=[90.02])
    assert not (tmp_path / "c").exists()


def test_physical_mode_at_the_minimum_k_is_full_rank_and_reports_its_design(tmp_path):
    """K = 16, the least the command line accepts (rank 14 with uniform
    settings): the design determines all 16 entries, and the manifest and
    the report state its rank and condition number."""
    require_variant("llvm_ad_mono_polarized")
    (man,) = job(tmp_path, angles=[60.0], mode="physical", res=8, spp=2, k=16)
    assert man["design"]["k"] == 16 and man["design"]["rank"] == 16 and man["design"]["condition"] < 70
    # The stack's channels name the settings (EXR stores them sorted), its header the angles.
    stack = mi.Bitmap(str(tmp_path / man["key"] / "alpha_stack.exr"))
    thetas = man["identity"]["retarder_angles_deg"]
    assert [f.name for f in stack.struct_()] == sorted(R.stack_channels("physical", thetas))
    assert json.loads(stack.metadata()["settings"])["retarder_angles_deg"] == thetas
    assert f"| physical (K = 16, rank 16, condition {man['design']['condition']:.1f}) |" in \
        replica.report(tmp_path).read_text()


def test_the_report_is_rebuilt_from_manifests_and_ignores_partial_tasks(serial, tmp_path):
    require_variant("llvm_ad_mono_polarized")
    import shutil

    out = tmp_path / "rep"
    shutil.copytree(serial, out)
    first = replica.report(out).read_text()
    (out / "report.md").unlink()
    r = subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.rig", "report", str(out), "--log"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    assert (out / "report.md").read_text() == first and f"{len(ANGLES)} complete tasks" in first
    assert "noise floor" in first and "Worst tasks" in first
    svg = (out / "errors.svg").read_text()
    assert svg.startswith("<svg") and "(log scale)" in svg
    # A task whose output no longer matches its manifest does not count.
    next(out.glob("**/alpha_stack.exr")).write_bytes(b"truncated")
    assert f"{len(ANGLES) - 1} complete tasks" in replica.report(out).read_text()
