"""The tabulated sampling distributions of one table (prints JSON): build
time (first and again) and memory in a fresh process (polarized and M00-only
layouts, through the core), the core's batch pdf and sample throughput
against the proxy's (2^20 random queries, best of 3, all threads), and Mitsuba's chi-square test at three incident directions.
    python tabulated.py TABLE
"""

import json, sys, time
import numpy as np
import mitsuba as mi
mi.set_variant('llvm_ad_spectral')
import pbrdf_mitsuba
from pbrdf_mitsuba.core import Bsdf
from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

table = sys.argv[1]
out = {}
for name, kw in (("polarized", {}), ("m00", {"polarized": False})):
    # Twice: the first build may read the file from disk, the second (a new
    # BSDF, the first freed) finds it in the page cache.
    for key in ("first", "again"):
        b = Bsdf(table, sampling="tabulated", **kw)
        b.tabulated()
        out.setdefault(name, {})[key] = b.info["tabulated_seconds"]
        out[name]["bytes"] = b.info["tabulated_bytes"]
        del b
rng = np.random.default_rng(0)
n = 1 << 20


def upper_hemisphere():
    v = rng.normal(size=(3, n))
    v[2] = np.abs(v[2])
    return (v / np.linalg.norm(v, axis=0)).astype(np.float32)


wi, wo = upper_hemisphere(), upper_hemisphere()
s1, s2 = rng.random(n).astype(np.float32), rng.random((2, n)).astype(np.float32)
wl = np.full((4, n), 550.0, np.float32)
out["throughput"] = {}
for name, kw in (("proxy", {"alpha_sample": 0.1}), ("tabulated", {"sampling": "tabulated"})):
    b = Bsdf(table, **kw)
    b.sample(wi[:, :16], s1[:16], s2[:, :16], wl[:, :16])  # builds what is built on first use
    best = {}
    for op, f, args in (("pdf", b.pdf, (wi, wo)), ("sample", b.sample, (wi, s1, s2, wl))):
        times = []
        for _ in range(3):
            t = time.perf_counter()
            f(*args)
            times.append(time.perf_counter() - t)
        best[op] = n / min(times)
    out["throughput"][name] = best
out["chi2"] = []
for wi in ([0.17365, 0, 0.98481], [0.0, -0.86603, 0.5], [0.8, 0.3, 0.2]):
    sample, pdf = BSDFAdapter("pbrdf", {"type": "pbrdf", "filename": table, "sampling": "tabulated"}, wi=wi)
    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3, res=101, ires=64)
    ok = bool(chi2.run(quiet=True))
    out["chi2"].append({"wi": wi, "passed": ok, "p_value": float(np.array(chi2.p_value).ravel()[0])})
print(json.dumps(out))
