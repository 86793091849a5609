"""Sampling and pdf are consistent: Mitsuba's chi-square test (run in an
unpolarized variant; sampling does not depend on polarization), for the
proxy and for the tabulated distributions.

The pdf is integrated with 16×16 points per cell (the default 4×4
overestimates narrow lobes: the built-in fails the same way), and wi stays
10° off the normal: at exactly normal incidence an alpha = 0.02 lobe sits on
the spherical domain's pole, where its cells degenerate (both plugins fail
there identically)."""

import pytest

from conftest import require_variant


@pytest.mark.parametrize("alpha", [0.02, 0.1, 0.5, "auto"])
@pytest.mark.parametrize("table", ["spectralon", "specular"])
@pytest.mark.parametrize("wi", [[0.17365, 0, 0.98481], [0.5, 0.0, 0.86603], [0.0, -0.86603, 0.5]])
def test_chi2(alpha, table, wi, tables):
    require_variant("llvm_ad_spectral")
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

    sample, pdf = BSDFAdapter("pbrdf", {"type": "pbrdf", "filename": str(tables[table]), "alpha_sample": alpha}, wi=wi)
    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3, res=101, ires=16)
    assert chi2.run(), chi2.messages


@pytest.mark.parametrize("table", ["spectralon", "specular", "sharp", "layered"])
@pytest.mark.parametrize("wi", [[0.17365, 0, 0.98481], [0.0, -0.86603, 0.5], [0.8, 0.3, 0.2]])
def test_chi2_tabulated(table, wi, tables):
    """The tabulated distributions, on every kind of bench table. Their pdf
    is piecewise constant over the half vector's cells, whose edges cut
    through a sharp lobe: 64×64 points per cell integrate it (16×16 leave
    0.7 % of a α = 0.02 lobe's mass unaccounted, and so reject it; the
    density integrates to what sampling keeps to 1e-5 on a finer grid)."""
    require_variant("llvm_ad_spectral")
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

    sample, pdf = BSDFAdapter("pbrdf", {"type": "pbrdf", "filename": str(tables[table]), "sampling": "tabulated"}, wi=wi)
    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3, res=101, ires=64)
    assert chi2.run(), chi2.messages


def test_auto_fits_the_measured_lobe(tables, tmp_path):
    """alpha_sample="auto" recovers the roughness of synthetic GGX lobes and
    gives the near-Lambertian Spectralon a mostly cosine proxy."""
    import synthetic
    from pbrdf_mitsuba.core import Bsdf

    for alpha in (0.02, 0.15, 0.4):
        path = tmp_path / f"lobe_{alpha}.pbsdf"
        synthetic.specular_table(path, alpha=alpha, shape=(24, 16, 48))
        info = Bsdf(path, alpha_sample="auto").info
        assert abs(info["alpha_sample"] / alpha - 1) < 0.1, (alpha, info["alpha_sample"])
        assert info["cosine_weight"] < 0.3, (alpha, info["cosine_weight"])
    info = Bsdf(tables["spectralon"], alpha_sample="auto").info
    assert info["cosine_weight"] >= 0.5, info
