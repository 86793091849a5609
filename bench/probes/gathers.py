"""The gather limit of the spectral polarized lookup (prints JSON): the
cells and trilinear weights of the same random directions as
throughput.py, handed to bin/pbrdf_gathers (bench/gathers.cpp), which
times a Dr.Jit LLVM kernel doing only the lookup's packet gathers (every
band at the 8 corners, 16 floats each) on them.
    python gathers.py TABLE N
with as many threads as Dr.Jit gives a Mitsuba process here.
"""

import json, os, subprocess, sys, tempfile
import numpy as np
import drjit as dr
import pbrdf_mitsuba
from pbrdf_mitsuba import tensor_file
table, n = sys.argv[1], int(sys.argv[2])
m = tensor_file.read(table)['M'].astype(np.float32)  # [φd, θd, θh, bands, 4, 4]
shape = m.shape[:4]
grids = tensor_file.kaist_grids(*shape[:3])  # the bench's tables are on KAIST grids
rng = np.random.default_rng(0)  # the same directions as throughput.py
def hemi():
    v = rng.normal(size=(3, n)); v[2] = np.abs(v[2]); return v / np.linalg.norm(v, axis=0)
wi = hemi()
rng.uniform(400, 700, (4, n))
wo = hemi()
# Rusinkiewicz angles (float64; the cell is what matters here)
h = wi + wo; h /= np.linalg.norm(h, axis=0)
theta_h = np.arccos(np.clip(h[2], -1, 1)); phi_h = np.arctan2(h[1], h[0])
c, s = np.cos(-phi_h), np.sin(-phi_h)
d = np.stack([c * wi[0] - s * wi[1], s * wi[0] + c * wi[1], wi[2]])
c, s = np.cos(-theta_h), np.sin(-theta_h)
d = np.stack([c * d[0] + s * d[2], d[1], -s * d[0] + c * d[2]])
theta_d = np.arccos(np.clip(d[2], -1, 1)); phi_d = np.arctan2(d[1], d[0])
cells, fracs = [], []
for g, x in zip(grids, (phi_d, theta_d, theta_h)):
    i = np.clip(np.searchsorted(g, x) - 1, 0, len(g) - 2)
    cells.append(i); fracs.append(np.clip((x - g[i]) / (g[i + 1] - g[i]), 0, 1))
nodes, weights = [], []
for corner in range(8):
    bits = [(corner >> k) & 1 for k in range(3)]
    nodes.append(((cells[0] + bits[0]) * shape[1] + cells[1] + bits[1]) * shape[2] + cells[2] + bits[2])
    weights.append(np.prod([f if b else 1 - f for f, b in zip(fracs, bits)], axis=0))
with tempfile.NamedTemporaryFile(suffix='.bin') as f:
    f.write(np.array([n, shape[3], m.size], np.uint64).tobytes() + m.tobytes()
            + np.array(nodes, np.uint32).tobytes() + np.array(weights, np.float32).tobytes())
    f.flush()
    exe = os.path.join(os.path.dirname(pbrdf_mitsuba.harness_path()), 'pbrdf_gathers')
    print(subprocess.run([exe, f.name, str(dr.thread_count())], check=True, capture_output=True, text=True).stdout.strip())
