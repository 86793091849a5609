"""The job engine under the ways jobs really end: a supervisor killed
(SIGKILL: the OOM killer) or ended (SIGTERM: ``timeout``, a batch
scheduler) takes its workers with it, and a killed acquisition resumes from
the parts its chunks wrote."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pbrdf_mitsuba import tensor_file

HERE = pathlib.Path(__file__).resolve().parent


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc's parent links)."""
    parent = {}
    for d in pathlib.Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out.update(kids)
        todo += kids
    return out


def alive(pid: int) -> bool:
    """Running (not gone, not a zombie waiting to be reaped)."""
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_for(cond, timeout: float, what: str):
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.05)


def kill_and_check(proc: subprocess.Popen, sig: int, workers: set[int]) -> None:
    """Sends ``sig`` to the supervisor; every worker must be gone within 10 s."""
    assert workers and all(alive(w) for w in workers)
    proc.send_signal(sig)
    proc.wait(30)
    t0 = time.time()
    while any(alive(w) for w in workers) and time.time() - t0 < 10:
        time.sleep(0.1)
    left = sorted(w for w in workers if alive(w))
    for w in left:  # no stray processes after a failure
        os.kill(w, signal.SIGKILL)
    assert not left, f"processes {left} outlived their supervisor ({signal.Signals(sig).name})"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_workers_end_with_their_supervisor(tmp_path, sig):
    """Two workers each in a two-minute call: the supervisor killed or
    terminated, both are gone within seconds (they used to go on computing,
    then block forever on their pipe)."""
    proc = subprocess.Popen([sys.executable, str(HERE / "job_worker.py"), str(tmp_path)],
                            env={**os.environ, "PYTHONPATH": str(HERE)})
    try:
        wait_for(lambda: len(list(tmp_path.iterdir())) >= 2, 120, "both workers to start a call")
        workers = {int(f.suffix[1:]) for f in tmp_path.iterdir()}
        kill_and_check(proc, sig, workers | descendants(proc.pid))
    finally:
        proc.kill()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_acquisition_leaves_no_workers_and_resumes(tmp_path):
    """``pbrdf-acquire --workers 2`` killed (SIGKILL) once some chunks are
    written: no worker outlives it, and the same command run again resumes
    (reuses the written parts) and gives the table an uninterrupted run
    gives."""
    from synthetic import flat_capture

    capture = flat_capture(tmp_path / "cap", np.linspace(20.0, 160.0, 15), res=32)
    args = [sys.executable, "-m", "pbrdf_mitsuba.acquire", str(capture), "--grid", "91,91,46", "--jitter", "4",
            "--no-figures", "--json", "--no-fill"]
    out = tmp_path / "t.pbsdf"
    parts = out.with_name(out.name + ".parts")
    proc = subprocess.Popen(args + ["--out", str(out), "--workers", "2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    try:
        wait_for(lambda: len(list(parts.glob("theta_d*.npz"))) >= 2 or proc.poll() is not None, 300,
                 "two chunks written")
        assert proc.poll() is None, "the acquisition ended before it could be killed: give it more work"
        kill_and_check(proc, signal.SIGKILL, descendants(proc.pid))
    finally:
        proc.kill()
    done = len(list(parts.glob("theta_d*.npz")))  # not a temporary .tmp-… part a kill interrupted
    assert 2 <= done < 91
    again = subprocess.run(args + ["--out", str(out)], capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    report = json.loads(again.stdout)
    assert report["chunks"]["resumed"] >= done and report["chunks"]["total"] == 91
    fresh = subprocess.run(args + ["--out", str(tmp_path / "fresh.pbsdf")], capture_output=True, text=True, timeout=600)
    assert fresh.returncode == 0, fresh.stderr
    np.testing.assert_array_equal(tensor_file.read(tmp_path / "t_raw.pbsdf")["M"],
                                  tensor_file.read(tmp_path / "fresh_raw.pbsdf")["M"])
