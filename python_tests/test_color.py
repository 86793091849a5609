"""Unpolarized and RGB variants: intensity is M00; RGB integrates the band
spectrum against the CIE 1931 colour matching functions under D65 and maps
to linear sRGB, checked against colour-science."""

import numpy as np
import pytest

import mitsuba as mi
from conftest import SPECTRALON, require_variant
from reference import Table as Reference


def eval_scalar(variant, filename, wi, wo, wavelengths=None, **kw):
    require_variant(variant)
    bsdf = mi.load_dict({"type": "pbrdf", "filename": str(filename), **kw})
    si = mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(wi)
    if wavelengths is not None:
        si.wavelengths = mi.UnpolarizedSpectrum(wavelengths)
    return np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(wo)))


WI = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
WO = np.array([-0.5, 0.1, 0.86]) / np.linalg.norm([-0.5, 0.1, 0.86])


@pytest.mark.parametrize("table", ["spectralon", "specular"])
def test_unpolarized_spectral_is_m00(table, tables):
    wl = [455.0, 512.0, 598.0, 700.0]
    pol = eval_scalar("scalar_spectral_polarized", tables[table], WI, WO, wl)
    unp = eval_scalar("scalar_spectral", tables[table], WI, WO, wl)
    np.testing.assert_allclose(unp, pol[0, 0], rtol=1e-6)


@pytest.mark.parametrize("table", ["spectralon", "specular"])
def test_rgb_and_mono_against_colour_science(table, tables):
    import colour

    ref = Reference(tables[table])
    lam = np.arange(360.0, 831.0, 5.0)
    m00 = ref.eval(np.repeat(WI[:, None], len(lam), 1), np.repeat(WO[:, None], len(lam), 1),
                   lam[None, :].repeat(4, 0))[:, 0, 0, 0]
    sd = colour.SpectralDistribution(dict(zip(lam, m00)))
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    xyz = colour.sd_to_XYZ(sd, cmfs, colour.SDS_ILLUMINANTS["D65"]) / 100
    rgb = colour.XYZ_to_sRGB(xyz, apply_cctf_encoding=False)
    ours = eval_scalar("scalar_rgb", tables[table], WI, WO)
    np.testing.assert_allclose(ours, rgb, rtol=5e-3, atol=1e-5)
    mono = eval_scalar("scalar_mono", tables[table], WI, WO) if "scalar_mono" in mi.variants() else None
    if mono is not None:
        np.testing.assert_allclose(mono, xyz[1], rtol=5e-3)
    require_variant("llvm_ad_mono_polarized")
    import drjit as dr

    bsdf = mi.load_dict({"type": "pbrdf", "filename": str(tables[table])})
    si = dr.zeros(mi.SurfaceInteraction3f, 1)
    si.wi = mi.Vector3f(WI)
    m = np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(WO)))
    np.testing.assert_allclose(m[0, 0].ravel(), xyz[1], rtol=5e-3)


def test_fixed_wavelength_renders_one_band_everywhere():
    a = eval_scalar("scalar_rgb", SPECTRALON, WI, WO, wavelength=550)
    b = eval_scalar("scalar_spectral_polarized", SPECTRALON, WI, WO, [550.0] * 4)
    np.testing.assert_allclose(a, b[0, 0, 0], rtol=1e-6)
