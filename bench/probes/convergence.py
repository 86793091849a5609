"""Renders a scene at several spp, several times each, for time-vs-error curves (prints JSON).
    python convergence.py SCENE PLUGIN TABLE ALPHA RES SPPS REPEATS OUT
"""

import json, sys, time
import numpy as np
import mitsuba as mi
mi.set_variant('scalar_spectral_polarized')
import pbrdf_mitsuba
scene_file, bsdf, table, alpha, res, spps, repeats, out = sys.argv[1:9]
mi.file_resolver().append(str(__import__('pathlib').Path(scene_file).parent))
xml = open(scene_file).read()
if alpha == 'auto':
    xml = xml.replace('<float name="alpha_sample" value="$alpha"/>', '<string name="alpha_sample" value="auto"/>')
times, imgs = [], []
for spp in map(int, spps.split(',')):
    kw = {} if alpha == 'auto' else {'alpha': alpha}
    scene = mi.load_string(xml, bsdf=bsdf, table=table, res=int(res), spp=spp, **kw)
    for r in range(int(repeats)):
        t = time.perf_counter()
        img = np.array(mi.render(scene, seed=1000 * r + spp))
        times.append(time.perf_counter() - t)
        imgs.append(img[..., 3:15])
np.save(out, np.stack(imgs))
print(json.dumps({'times': times}))
