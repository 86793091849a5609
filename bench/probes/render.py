"""Whole-render times of one configuration (prints JSON); stokes(path) in
polarized variants, path otherwise.
    python render.py VARIANT BSDF_JSON RES SPP
"""

import json, sys, time
import numpy as np
import mitsuba as mi, drjit as dr
mi.set_variant(sys.argv[1])
import os
if os.environ.get('PBRDF_PLUGIN_DIR'):  # another build of the plugin first (bench/jit.py)
    mi.file_resolver().prepend(os.environ['PBRDF_PLUGIN_DIR'])
import pbrdf_mitsuba
bsdf, res, spp = json.loads(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
def scene(b):
    return mi.load_dict({
        'type': 'scene',
        'integrator': ({'type': 'stokes', 'nested': {'type': 'path', 'max_depth': 4}} if mi.is_polarized
                       else {'type': 'path', 'max_depth': 4}),
        'sensor': {'type': 'perspective', 'fov': 30,
                   'to_world': mi.ScalarTransform4f().look_at(origin=[0, 1.2, 4.5], target=[0, 0.1, 0], up=[0, 1, 0]),
                   'sampler': {'type': 'independent', 'sample_count': spp},
                   'film': {'type': 'hdrfilm', 'width': res, 'height': res, 'rfilter': {'type': 'box'}}},
        'sphere': {'type': 'sphere', 'center': [0, 0.5, 0], 'radius': 0.5, 'bsdf': b},
        'ground': {'type': 'rectangle', 'to_world': mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale(3),
                   'bsdf': {'type': 'diffuse', 'reflectance': {'type': 'rgb', 'value': 0.4}}},
        'light': {'type': 'point', 'position': [2, 3, 2], 'intensity': {'type': 'spectrum', 'value': 30}},
        'env': {'type': 'constant', 'radiance': {'type': 'spectrum', 'value': 0.3}}})
s = scene(bsdf)
# The batch path evaluates on the host: loops and calls are evaluated, not traced.
evaluated = bsdf.get('jit_path') == 'batch'
def timed(seed):
    with dr.scoped_set_flag(dr.JitFlag.SymbolicLoops, not evaluated), dr.scoped_set_flag(dr.JitFlag.SymbolicCalls, not evaluated):
        t = time.perf_counter(); img = mi.render(s, seed=seed); dr.eval(img); dr.sync_thread()
        return time.perf_counter() - t
times = [timed(k) for k in range(3)]
out = {'first': times[0], 'warm': min(times[1:])}
if 'alpha_sample' in bsdf and sys.argv[1].startswith('llvm'):
    p = mi.traverse(s)
    key = [k for k in p.keys() if k.endswith('alpha_sample')]
    if key:
        p[key[0]] = 0.35; p.update()
        out['after_alpha_change'] = timed(9)
print(json.dumps(out))
