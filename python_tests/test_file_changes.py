"""A table file that changes on disk while BSDFs hold it never crashes the
process and never mixes contents, on every storage route. Each route runs in
its own process, so that a SIGBUS fails the test instead of killing pytest.

Routes that read the file on demand (scalar, LLVM batch, the ctypes core)
keep serving the rows they read before the change; a row first needed after
an in-place rewrite or truncation is an error naming the file ("changed on
disk since it was loaded"); a file replaced by renaming keeps being read as
loaded (the open handle holds the old file). Routes that hold the table in
memory (half, M00 only, a band subset, the JIT upload) are unaffected. A
BSDF loaded after the change sees the new contents."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

from conftest import require_variant
from file_change_worker import ROUTES

WORKER = pathlib.Path(__file__).with_name("file_change_worker.py")


@pytest.mark.parametrize("route", list(ROUTES))
def test_a_table_changed_on_disk(route, tables, tmp_path):
    variant, _, on_demand = ROUTES[route]
    if variant:
        require_variant(variant)
    p = subprocess.run([sys.executable, str(WORKER), route, str(tables["spectralon"]), str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, f"worker died with status {p.returncode}:\n{p.stderr[-3000:]}"
    res = json.loads(p.stdout[p.stdout.index('{"truncate"'):])  # Mitsuba's log may share stdout
    for how, r in res.items():
        assert r["before_equal"] and r["after_equal"], (how, r)
        if how != "truncate":
            assert r["fresh_doubled"], (how, r)
        if on_demand and how in ("truncate", "rewrite"):
            assert r["error"] and "changed on disk since it was loaded" in r["error"] and f"{how}.pbsdf" in r["error"], (how, r)
        else:
            assert r["error"] is None and r["grazing_equal"], (how, r)
