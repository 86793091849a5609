"""The shipped Spectralon file has empty grid fields: pbrdf warns,
uses the implicit KAIST grid, and then agrees with an independent numpy
lookup on that grid, while the built-in interpolates on garbage."""

import subprocess
import sys

import numpy as np

import mitsuba as mi
from conftest import SPECTRALON, jit_interaction, require_variant
from reference import Table as Reference
from reference import random_queries


def sph(theta_deg, phi_deg=0.0):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def test_loads_with_one_warning_line_per_file_and_process():
    """One line names every axis without a grid field, once per process
    however often the file is loaded (a fresh process: the log is per process)."""
    code = f"""
import mitsuba as mi
mi.set_variant('scalar_spectral_polarized')
import pbrdf_mitsuba
for _ in range(3):
    mi.load_dict({{'type': 'pbrdf', 'filename': {str(SPECTRALON)!r}}})
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    err = r.stdout + r.stderr
    assert r.returncode == 0, err
    lines = [line for line in err.splitlines() if "implicit KAIST grid" in line]
    assert len(lines) == 1 and "spectralon_lowres.pbsdf" in lines[0], err
    assert all(name in lines[0] for name in ("phi_d", "theta_d", "theta_h")), err


def test_matches_numpy_lookup_on_the_implicit_grid():
    require_variant("llvm_ad_spectral_polarized")
    bsdf = mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON)})
    ref = Reference(SPECTRALON)
    wi, wo, wl, _, _ = random_queries(50_000, 7)
    for importance in (False, True):
        mode = mi.TransportMode.Importance if importance else mi.TransportMode.Radiance
        ours = np.array(bsdf.eval(mi.BSDFContext(mode), jit_interaction(wi, wl), mi.Vector3f(wo)))
        truth = np.transpose(ref.eval(wi, wo, wl, importance), (2, 3, 1, 0))
        err = np.abs(ours - truth) / np.maximum(1.0, np.abs(truth[0, 0]))[None, None]
        # float32 table arithmetic and inputs against float64: a few ulps of
        # M00 except near θh = 0 where the reference's acos loses precision.
        assert np.quantile(err, 0.9999) < 1e-5 and err.max() < 1e-4, err.max()


def test_known_reference_defects_are_absent():
    require_variant("scalar_spectral_polarized")
    ours = mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON)})
    builtin = mi.load_dict({"type": "measured_polarized", "filename": str(SPECTRALON)})
    ref = Reference(SPECTRALON)
    si = mi.SurfaceInteraction3f()
    si.wavelengths = [550] * 4
    ctx = mi.BSDFContext()
    for (ti, pi), (to, po) in [((10, 0), (3, 0)), ((40, 0), (40, 170)), ((25, 30), (60, 250))]:
        wi, wo = sph(ti, pi), sph(to, po)
        si.wi = mi.Vector3f(wi)
        m = np.array(ours.eval(ctx, si, mi.Vector3f(wo)))[0, 0, 0] / wo[2]
        truth = ref.eval(wi[:, None], wo[:, None], np.full((4, 1), 550.0))[0, 0, 0, 0] / wo[2]
        bad = np.array(builtin.eval(ctx, si, mi.Vector3f(wo)))[0, 0, 0] / wo[2]
        assert truth > 0.1 and abs(m - truth) < 1e-5 * truth, (ti, to, m, truth)
        # The built-in reads the empty grid fields as data.
        assert abs(bad - truth) > 0.01, (ti, to, bad, truth)
