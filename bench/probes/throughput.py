"""LLVM eval throughput of one BSDF on evaluated inputs (prints JSON):
warm kernels, inputs evaluated before timing, best of 5 calls.
    python throughput.py PLUGIN TABLE N PARAMS_JSON [VARIANT]
"""

import json, sys, time
import numpy as np
import mitsuba as mi, drjit as dr
mi.set_variant(sys.argv[5] if len(sys.argv) > 5 else 'llvm_ad_spectral_polarized')
import os
if os.environ.get('PBRDF_PLUGIN_DIR'):  # another build of the plugin first (bench/jit.py)
    mi.file_resolver().prepend(os.environ['PBRDF_PLUGIN_DIR'])
import pbrdf_mitsuba
plugin, table, n, params = sys.argv[1], sys.argv[2], int(sys.argv[3]), json.loads(sys.argv[4])
b = mi.load_dict({'type': plugin, 'filename': table, **params})
symbolic = params.get('jit_path') != 'batch'
rng = np.random.default_rng(0)
def hemi():
    v = rng.normal(size=(3, n)); v[2] = np.abs(v[2]); return v / np.linalg.norm(v, axis=0)
si = dr.zeros(mi.SurfaceInteraction3f, n)
si.wi = mi.Vector3f(hemi())
if mi.is_spectral:
    si.wavelengths = mi.UnpolarizedSpectrum(*[mi.Float(rng.uniform(400, 700, n)) for _ in range(4)])
wo = mi.Vector3f(hemi()); s1 = mi.Float(rng.uniform(size=n)); s2 = mi.Point2f(rng.uniform(size=(2, n)))
dr.eval(si, wo, s1, s2)
ctx = mi.BSDFContext()
res = {}
with dr.scoped_set_flag(dr.JitFlag.SymbolicCalls, symbolic), dr.scoped_set_flag(dr.JitFlag.SymbolicLoops, symbolic):
    for name, f in [('eval', lambda: b.eval(ctx, si, wo)), ('sample', lambda: b.sample(ctx, si, s1, s2))]:
        t = time.perf_counter(); dr.eval(f()); dr.sync_thread(); first = time.perf_counter() - t
        best = 1e9
        for _ in range(5):
            t = time.perf_counter(); dr.eval(f()); dr.sync_thread(); best = min(best, time.perf_counter() - t)
        res[name] = {'first_call_s': first, 'per_second': n / best}
print(json.dumps(res))
