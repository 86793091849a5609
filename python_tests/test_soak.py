"""1 000 load / render / free cycles in one process keep resident memory
flat: a Jupyter kernel that reloads scenes for hours must not grow."""

import json
import pathlib
import subprocess
import sys

from conftest import require_variant

WORKER = pathlib.Path(__file__).with_name("soak_worker.py")


def test_thousand_cycles_keep_memory_flat():
    require_variant("scalar_spectral_polarized")
    p = subprocess.run([sys.executable, str(WORKER), "1000"], capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stderr[-3000:]
    rss = json.loads(p.stdout[p.stdout.index('{"rss_mib"'):])["rss_mib"]  # Mitsuba's log may share stdout
    print("resident MiB every 100 cycles:", [round(r, 1) for r in rss])
    # After warm-up (allocator pools, Mitsuba's caches), 900 cycles add less
    # than 8 MiB (measured: +0.5 MiB, see docs/ARCHITECTURE.md, "Memory").
    assert rss[-1] - rss[0] < 8.0, rss
