"""The tabulated sampling distributions of one table (prints JSON): build
time (first and again) and memory in a fresh process (polarized and M00-only
layouts, through the core), and Mitsuba's chi-square test at three incident directions.
    python tabulated.py TABLE
"""

import json, sys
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
out["chi2"] = []
for wi in ([0.17365, 0, 0.98481], [0.0, -0.86603, 0.5], [0.8, 0.3, 0.2]):
    sample, pdf = BSDFAdapter("pbrdf", {"type": "pbrdf", "filename": table, "sampling": "tabulated"}, wi=wi)
    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3, res=101, ires=64)
    ok = bool(chi2.run(quiet=True))
    out["chi2"].append({"wi": wi, "passed": ok, "p_value": float(np.array(chi2.p_value).ravel()[0])})
print(json.dumps(out))
