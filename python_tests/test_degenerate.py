"""Degenerate and invalid directions give finite values equal to the limit of
their neighbourhood (scalar and LLVM), unlike the built-in."""

import numpy as np
import pytest

import mitsuba as mi
from conftest import jit_interaction, require_variant

WL = np.array([450.0, 520.0, 580.0, 640.0])


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


class Evaluator:
    """eval of one plugin on a list of (wi, wo) pairs in the current variant."""

    def __init__(self, plugin_type, filename):
        self.bsdf = mi.load_dict({"type": plugin_type, "filename": str(filename)})
        self.jit = mi.variant().startswith("llvm")

    def __call__(self, wi, wo):
        wi, wo = np.atleast_2d(wi).T, np.atleast_2d(wo).T
        ctx = mi.BSDFContext()
        if self.jit:
            si = jit_interaction(wi, np.repeat(WL[:, None], wi.shape[1], 1))
            return np.moveaxis(np.array(self.bsdf.eval(ctx, si, mi.Vector3f(wo))), -1, 0)
        si = mi.SurfaceInteraction3f()
        si.wavelengths = mi.UnpolarizedSpectrum(WL)
        out = []
        for i in range(wi.shape[1]):
            si.wi = mi.Vector3f(wi[:, i])
            out.append(np.array(self.bsdf.eval(ctx, si, mi.Vector3f(wo[:, i]))))
        return np.array(out)


def neighbourhood(wi, wo, eps=1e-6):
    """Pairs within ~eps of (wi, wo), both perturbed, with unequal step sizes
    so that all φd occur near the degenerate node."""
    rng = np.random.default_rng(3)
    pairs = []
    for _ in range(64):
        d1, d2 = rng.normal(size=3), rng.normal(size=3)
        pairs.append((unit(wi + eps * d1), unit(wo + 0.37 * eps * d2)))
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


VARIANTS = ["scalar_spectral_polarized", "llvm_ad_spectral_polarized"]
CASES = {
    "wi=wo=n": ([0, 0, 1], [0, 0, 1]),
    "wi=wo off-normal": (unit([0.3, 0.5, 0.8]), unit([0.3, 0.5, 0.8])),
    "mirror h=n": (unit([0.5, 0.2, 0.7]), unit([-0.5, -0.2, 0.7])),
}


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("table", ["spectralon", "specular"])
@pytest.mark.parametrize("case", list(CASES))
def test_degenerate_configurations_are_the_neighbourhood_limit(variant, table, case, tables):
    require_variant(variant)
    ev = Evaluator("pbrdf", tables[table])
    wi, wo = CASES[case]
    at = ev(np.array(wi), np.array(wo))[0]
    assert np.isfinite(at).all() and at[0, 0].min() > 0
    ni, no = neighbourhood(np.array(wi, float), np.array(wo, float))
    around = ev(ni, no)
    lo, hi = around.min(0), around.max(0)
    scale = 1e-4 * max(1.0, np.abs(at[0, 0]).max())
    # Among the limits from all approach directions (they differ only where
    # the measured table itself is inconsistent at the degenerate node)...
    assert ((at >= lo - scale) & (at <= hi + scale)).all()
    # ...and close to their mean.
    assert (np.abs(at - around.mean(0)) <= scale + 0.5 * (hi - lo)).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_reference_fails_where_we_do_not(variant, tables):
    """The built-in gives NaN at θd = 0, and in scalar variants zero
    at h = n (its LLVM kernels happen to pick some φd there instead)."""
    require_variant(variant)
    builtin = Evaluator("measured_polarized", tables["spectralon"])
    assert np.isnan(builtin(np.array([0, 0, 1.0]), np.array([0, 0, 1.0]))).any()
    if variant.startswith("scalar"):
        wi, wo = CASES["mirror h=n"]
        assert (builtin(np.array(wi), np.array(wo)) == 0).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_grazing_horizon_scale_and_invalid_inputs(variant, tables):
    require_variant(variant)
    ev = Evaluator("pbrdf", tables["specular"])
    base_i, base_o = unit([0.4, -0.3, 0.6]), unit([-0.2, 0.5, 0.7])
    graze = lambda v, c: np.array([*(unit(v[:2]) * np.sqrt(1 - c * c)), c])
    wis = [graze(base_i, 1e-7), graze(base_i, 1e-6), base_i, base_i, base_i * 7.5, base_i,
           [0.3, 0.2, -0.5], base_i, [np.nan, 0, 1], base_i, [np.inf, 0, 1], [1e-30, 0, 1e-30]]
    wos = [base_o, base_o, graze(base_o, 1e-7), graze(base_o, 1e-6), base_o * 0.01, [0.1, 0.1, -1e-3],
           base_o, [0, np.nan, 1], base_o, [0, 0, np.inf], base_o, base_o]
    out = ev(np.array(wis, float), np.array(wos, float))
    assert np.isfinite(out).all()
    tol = 1e-4 * max(1.0, np.abs(out[1, 0, 0]).max())
    assert np.abs(out[0] - out[1]).max() < tol  # grazing wi: the limit
    assert np.abs(out[2]).max() < 1e-5 and np.abs(out[3]).max() < 1e-4  # grazing wo: → 0 with cosθo
    normal = ev(base_i[None], base_o[None])[0]
    assert np.abs(out[4] - normal).max() <= 1e-5 * max(1.0, np.abs(normal).max())  # non-normalized
    assert (out[5:11] == 0).all()  # below the horizon, NaN, Inf
    np.testing.assert_allclose(out[11], ev(np.array([[1.0, 0, 1]]) / np.sqrt(2), base_o[None])[0], rtol=1e-5, atol=1e-7)
