"""Loads one BSDF in a fresh process: wall time of mi.load_dict and resident memory after it.
    python load.py VARIANT PLUGIN TABLE PARAMS_JSON
"""

import json, sys, time
def rss():
    f = dict(l.split(':', 1) for l in open('/proc/self/status'))
    return int(f['VmRSS'].split()[0]) * 1024, int(f['VmHWM'].split()[0]) * 1024
import mitsuba as mi
mi.set_variant(sys.argv[1])
import pbrdf_mitsuba
params = json.loads(sys.argv[4])
r0, _ = rss()
t = time.perf_counter()
b = mi.load_dict({'type': sys.argv[2], 'filename': sys.argv[3], **params})
dt = time.perf_counter() - t
r1, peak = rss()
print(json.dumps({'seconds': dt, 'rss_after': r1 - r0, 'peak': peak - r0}))
