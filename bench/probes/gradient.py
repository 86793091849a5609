"""A gradient render's cost for one configuration (prints JSON): a sphere
under a point light, stokes(path) in polarized variants, path otherwise;
reverse mode with respect to the light's position ("light") or the table
("data"); with INTEGRATOR "polarized_prb", the package's path replay
integrator instead (intensity only, no stokes). The first step compiles
every kernel (run with an empty DRJIT_CACHE_DIR); the next steps are warm.
Also the first step's kernels: their compile time (code generation and
LLVM), LLVM IR lines, the lines inside symbolic loop bodies (in the C++
integrators' gradient passes, whose loops are evaluated, those are the
BSDF's own loops) and the gathers.
    python gradient.py VARIANT BSDF_JSON RES SPP WRT [INTEGRATOR]
"""

import json, re, sys, time
import mitsuba as mi, drjit as dr
mi.set_variant(sys.argv[1])
import pbrdf_mitsuba  # noqa: F401 (registers the plugin)
bsdf, res, spp, wrt = json.loads(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
path = {'type': 'path', 'max_depth': 3}
integrator = {'type': 'stokes', 'nested': path} if mi.is_polarized else path
if len(sys.argv) > 6 and sys.argv[6] != 'path':
    integrator = {'type': sys.argv[6], 'max_depth': 3}
scene = mi.load_dict({
    'type': 'scene', 'integrator': integrator,
    'sensor': {'type': 'perspective', 'fov': 30,
               'to_world': mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
               'sampler': {'type': 'independent', 'sample_count': spp},
               'film': {'type': 'hdrfilm', 'width': res, 'height': res, 'rfilter': {'type': 'box'}}},
    'ball': {'type': 'sphere', 'bsdf': bsdf},
    'light': {'type': 'point', 'position': [1.5, 1.0, 3.0], 'intensity': {'type': 'spectrum', 'value': 20}}})
params = mi.traverse(scene)
p0 = mi.Point3f(params['light.position'])
key = next((k for k in params.keys() if k.endswith('bsdf.data')), None)


def step(seed):
    t = time.perf_counter()
    if wrt == 'light':
        x = mi.Float(0.0)
        dr.enable_grad(x)
        params['light.position'] = p0 + mi.Vector3f(x, 0, 0)
    else:
        x = mi.TensorXf(params[key])
        dr.enable_grad(x)
        params[key] = x
    params.update()
    img = mi.render(scene, params, seed=seed, spp=spp)
    dr.backward(dr.sum(img.array))
    g = dr.grad(x)
    dr.eval(g)
    dr.sync_thread()
    return time.perf_counter() - t


def kernel_stats():
    kernels = [k for k in dr.kernel_history() if k['type'] == dr.KernelType.JIT]
    irs = [k['ir'].getvalue() for k in kernels]
    in_loops = sum(len(re.findall(r'\n', b)) for ir in irs for b in re.findall(r'\nl_\d+_body:(.*?)\nl_\d+_end:', ir, re.S))
    return {'kernels': len(kernels), 'compile_s': sum(k['codegen_time'] + k['backend_time'] for k in kernels) / 1e3,
            'ir_lines': sum(ir.count('\n') for ir in irs), 'ir_lines_in_loops': in_loops,
            'gathers': sum(ir.count('gather') for ir in irs)}


dr.set_flag(dr.JitFlag.KernelHistory, True)
times = [step(0)]
stats = kernel_stats()
dr.set_flag(dr.JitFlag.KernelHistory, False)
times += [step(k) for k in range(1, 4)]
print(json.dumps({'first': times[0], 'warm': min(times[1:]), **stats}))
