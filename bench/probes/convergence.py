"""Renders a scene at several spp, several times each, for time-vs-error curves (prints JSON).
    python convergence.py SCENE PLUGIN TABLE SAMPLING RES SPPS REPEATS OUT [SCENE_PARAMS_JSON]
SAMPLING: a proxy roughness (alpha_sample), "auto", or "tabulated". One
1-spp render before the timed ones builds what a BSDF builds on first use
(the tabulated distributions; its time is reported as "warmup"). The
sample count is passed to every render: a render with spp=N keeps N."""

import json, sys, time
import numpy as np
import mitsuba as mi
mi.set_variant('scalar_spectral_polarized')
import pbrdf_mitsuba
scene_file, bsdf, table, sampling, res, spps, repeats, out = sys.argv[1:9]
extra = {k: str(v) for k, v in json.loads(sys.argv[9]).items()} if len(sys.argv) > 9 else {}
mi.file_resolver().append(str(__import__('pathlib').Path(scene_file).parent))
xml = open(scene_file).read()
line = '<float name="alpha_sample" value="$alpha"/>'
if sampling == 'auto':
    xml = xml.replace(line, '<string name="alpha_sample" value="auto"/>')
elif sampling == 'tabulated':
    xml = xml.replace(line, '<string name="sampling" value="tabulated"/>')
times, imgs, warmup = [], [], []
for spp in map(int, spps.split(',')):
    kw = {**extra, **({'alpha': sampling} if sampling not in ('auto', 'tabulated') else {})}
    scene = mi.load_string(xml, bsdf=bsdf, table=table, res=int(res), spp=spp, **kw)
    t = time.perf_counter()
    mi.render(scene, spp=1, seed=999_999)
    warmup.append(time.perf_counter() - t)
    for r in range(int(repeats)):
        t = time.perf_counter()
        img = np.array(mi.render(scene, spp=spp, seed=1000 * r + spp))
        times.append(time.perf_counter() - t)
        imgs.append(img[..., 3:15])
np.save(out, np.stack(imgs))
print(json.dumps({'times': times, 'warmup': warmup}))
