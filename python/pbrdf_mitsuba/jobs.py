"""The job engine the rig replica and the acquisition run on: independent,
picklable calls, each keyed, run in this process, in supervised local
worker processes, or on a Dask cluster (``run_calls``). The jobs make their
calls resumable themselves (each writes its result atomically and skips one
already written), so a job stopped anywhere is run again to resume.

- Local workers run in their own process group, so that Ctrl-C reaches the
  supervising process alone, which kills them at once (in a worker that
  renders, Mitsuba's SIGINT handler would cancel the render and the task
  would go on).
- Workers end with the supervising process however it ends: killed by
  SIGKILL (the OOM killer), ended by SIGTERM (``timeout``, a batch
  scheduler) or by an error. On Linux the kernel kills each worker when its
  parent dies (``PR_SET_PDEATHSIG``); elsewhere a thread in each worker
  watches its parent and exits when it is gone.
- A worker that dies (a crash, a kill) breaks the pool; its unfinished calls
  go into a fresh pool, each up to ``retries`` times.

Dask distributed is the engine for many machines: it is pure Python (pip
installs it wherever Mitsuba runs), its scheduler needs no daemon beyond
``dask scheduler``/``dask worker`` on each host, and dask-jobqueue starts
those workers as Slurm/PBS/SGE/LSF jobs (``SLURMCluster(...).scale(64)``,
then pass its ``scheduler_address``). Ray would serve too, but brings a
cluster runtime (object store, raylet) that these embarrassingly parallel,
file-in/file-out jobs do not need.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import shutil
import signal
import sys
import tempfile
import threading
import time
import uuid

PR_SET_PDEATHSIG = 1


def _end_with_parent(parent: int) -> None:
    """Makes this process end when ``parent`` does."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl.argtypes = [ctypes.c_int] + [ctypes.c_ulong] * 4
        if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0:
            if os.getppid() != parent:  # the parent died before the request: no signal will come
                os._exit(1)
            return

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="pbrdf-parent-watch").start()


def _worker_init(parent: int) -> None:
    os.setpgrp()  # out of the terminal's process group: Ctrl-C reaches the supervisor alone
    _end_with_parent(parent)


def peak_memory() -> int:
    """This process's largest resident set so far (bytes): Linux's VmHWM,
    which starts afresh at exec (``ru_maxrss`` does not: a process started
    from a big one reports the big one's peak); elsewhere ``ru_maxrss``."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return 1024 * int(line.split()[1])
    except OSError:
        pass
    import resource

    scale = 1 if sys.platform == "darwin" else 1024  # bytes on macOS, KiB elsewhere
    return scale * resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def run_calls(call, todo, workers: int = 0, scheduler: str | None = None, retries: int = 2, bar=None,
              failed: dict | None = None, cleanup=None) -> dict:
    """``call(t)`` for every item of ``todo`` (each with a ``key``), in this
    process (``workers`` 0), in that many supervised worker processes (a
    worker that dies is retried ``retries`` times; Ctrl-C kills them and runs
    ``cleanup``) or on the Dask scheduler at ``scheduler``. ``call`` and the
    items must pickle. Returns (and fills) ``failed``: key → exception."""
    failed = {} if failed is None else failed
    if scheduler:
        _run_dask(call, todo, scheduler, retries, bar, failed)
    elif workers < 1:
        for t in todo:
            try:
                call(t)
            except (RuntimeError, ValueError, OSError) as e:
                failed[t.key] = e
            if bar:
                bar.step()
    else:
        _run_pool(call, todo, workers, retries, bar, failed, cleanup)
    return failed


@dataclasses.dataclass(frozen=True)
class _Mapped:
    """One call of ``map_calls``: its result goes to ``path``."""

    call: object
    item: object
    path: str

    @property
    def key(self) -> str:
        return self.item.key


def _run_mapped(m: _Mapped) -> None:
    result = m.call(m.item)
    tmp = f"{m.path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        pickle.dump(result, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, m.path)


def map_calls(call, items, workers: int = 0, scheduler: str | None = None, scratch=None, bar=None) -> list:
    """``call(t)``'s results for the ``items`` (each with a ``key``), in
    their order, run as ``run_calls`` runs them: in worker processes or on
    Dask each result is written (pickled) to a folder made in ``scratch``
    (on a cluster, one every worker can write), read back and removed. The
    first failure is raised: in this process as it is; from workers, a
    ``ValueError`` (a bad input: a capture's error) as it is, any other as a
    ``RuntimeError`` naming the calls."""
    if workers < 1 and not scheduler:
        out = []
        for t in items:
            out.append(call(t))
            if bar:
                bar.step()
        return out
    folder = tempfile.mkdtemp(prefix=".pbrdf-results-", dir=scratch)
    try:
        todo = [_Mapped(call, t, os.path.join(folder, f"{k:06d}.pkl")) for k, t in enumerate(items)]
        failed = run_calls(_run_mapped, todo, workers, scheduler, bar=bar)
        bad = [e for e in failed.values() if isinstance(e, ValueError)]
        if bad:
            raise bad[0]
        if failed:
            raise RuntimeError(f"{len(failed)} of {len(todo)} calls failed: "
                               + "; ".join(f"{k}: {e}" for k, e in list(failed.items())[:3]))
        out = []
        for m in todo:
            with open(m.path, "rb") as f:
                out.append(pickle.load(f))
        return out
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _run_pool(call, todo, workers, retries, bar, failed, cleanup):
    import concurrent.futures as cf
    import multiprocessing as mp

    attempts = {t.key: 0 for t in todo}
    pending = list(todo)
    while pending:
        # A fresh pool per round: a worker killed mid-call breaks the pool;
        # its unfinished calls go into the next round (up to `retries` times).
        pool = cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                                      initargs=(os.getpid(),))
        try:
            futures = {pool.submit(call, t): t for t in pending}
            pending = []
            for fut in cf.as_completed(futures):
                t = futures[fut]
                try:
                    fut.result()
                except cf.process.BrokenProcessPool as e:
                    attempts[t.key] += 1
                    if attempts[t.key] <= retries:
                        pending.append(t)
                        continue
                    failed[t.key] = RuntimeError(f"its worker died {attempts[t.key]} times ({e})")
                except Exception as e:  # noqa: BLE001 (reported with the call)
                    failed[t.key] = e
                if bar:
                    bar.step()
        except BaseException:
            # Ctrl-C: shutdown() would wait for the running calls. The pool
            # has no public way to end its workers before Python 3.14.
            for p in list(pool._processes.values()):
                p.kill()
                p.join()
            if cleanup:
                cleanup()
            raise
        finally:
            pool.shutdown(cancel_futures=True)


def _run_dask(call, todo, scheduler, retries, bar, failed):
    from distributed import Client, as_completed

    with Client(scheduler) as client:
        futures = {client.submit(call, t, key=f"pbrdf-{t.key}-{uuid.uuid4().hex[:6]}",
                                 retries=retries, pure=False): t for t in todo}
        for fut in as_completed(futures):
            t = futures[fut]
            try:
                fut.result()
            except Exception as e:  # noqa: BLE001 (reported with the call)
                failed[t.key] = e
            if bar:
                bar.step()
