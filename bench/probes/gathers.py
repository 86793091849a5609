"""The gather limit of the spectral polarized lookup (prints JSON): the
cells and trilinear weights of the same random directions as
throughput.py, handed to bin/pbrdf_gathers (bench/gathers.cpp), which
times a Dr.Jit LLVM kernel doing only the lookup's packet gathers (every
band at the 8 corners, 16 floats each) on them.
    python gathers.py TABLE N
with as many threads as Dr.Jit gives a Mitsuba process here.
"""

import json, os, pathlib, subprocess, sys, tempfile
import numpy as np
import drjit as dr
import pbrdf_mitsuba
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "python_tests"))
from reference import Table  # noqa: E402  (the tests' float64 lookup: its cells)
table, n = sys.argv[1], int(sys.argv[2])
ref = Table(table)
m = ref.m.astype(np.float32)  # [φd, θd, θh, bands, 4, 4]
shape = m.shape[:4]
rng = np.random.default_rng(0)  # the same directions as throughput.py
def hemi():
    v = rng.normal(size=(3, n)); v[2] = np.abs(v[2]); return v / np.linalg.norm(v, axis=0)
wi = hemi()
rng.uniform(400, 700, (4, n))
wo = hemi()
cells, fracs = ref.cell(wi, wo)
nodes, weights = [], []
for corner in range(8):
    bits = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1]
    nodes.append(((cells[0] + bits[0]) * shape[1] + cells[1] + bits[1]) * shape[2] + cells[2] + bits[2])
    weights.append(np.prod([f if b else 1 - f for f, b in zip(fracs, bits)], axis=0))
with tempfile.NamedTemporaryFile(suffix='.bin') as f:
    f.write(np.array([n, shape[3], m.size], np.uint64).tobytes() + m.tobytes()
            + np.array(nodes, np.uint32).tobytes() + np.array(weights, np.float32).tobytes())
    f.flush()
    exe = os.path.join(os.path.dirname(pbrdf_mitsuba.harness_path()), 'pbrdf_gathers')
    print(subprocess.run([exe, f.name, str(dr.thread_count())], check=True, capture_output=True, text=True).stdout.strip())
