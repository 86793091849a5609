"""Sampling and pdf are consistent: Mitsuba's chi-square test (run in an
unpolarized variant, SPEC §5; sampling does not depend on polarization)."""

import pytest

import mitsuba as mi
from conftest import require_variant


@pytest.mark.parametrize("alpha", [0.02, 0.1, 0.5])
@pytest.mark.parametrize("table", ["spectralon", "specular"])
@pytest.mark.parametrize("wi", [[0, 0, 1], [0.6, 0.0, 0.8], [0.0, -0.95, 0.31225]])
def test_chi2(alpha, table, wi, tables):
    require_variant("llvm_ad_spectral")
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

    sample, pdf = BSDFAdapter("pbrdf", {"type": "pbrdf", "filename": str(tables[table]), "alpha_sample": alpha}, wi=wi)
    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3)
    assert chi2.run(), chi2.messages
