"""Runs in its own process: N cycles of load scene / render / free in one
interpreter (scalar_spectral_polarized, sphere.xml at 8² px, 2 spp) plus a
ctypes core BSDF per cycle, printing resident memory (MiB) every 100 cycles
as JSON."""

import gc
import json
import pathlib
import sys

import numpy as np

import mitsuba as mi

mi.set_variant("scalar_spectral_polarized")
import pbrdf_mitsuba  # noqa: E402
from pbrdf_mitsuba.core import Bsdf  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCENE = str(ROOT / "scenes" / "sphere.xml")


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


cycles = int(sys.argv[1])
rss = []
wi = np.array([[0.3], [0.1], [0.9]], np.float32)
for i in range(1, cycles + 1):
    scene = mi.load_file(SCENE, res=8, spp=2)
    img = np.array(pbrdf_mitsuba.render(scene, seed=i))
    assert np.isfinite(img).all()
    core = Bsdf(ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf")
    assert np.isfinite(core.eval(wi, wi, [[500.0]] * 4)).all()
    del scene, img, core
    if i % 100 == 0:
        gc.collect()
        rss.append(rss_mib())
print(json.dumps({"rss_mib": rss}))
