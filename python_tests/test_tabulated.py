"""Tabulated sampling (sampling="tabulated") on the measured Spectralon and
the synthetic tables: the distributions are normalized, shared between the
BSDFs of one table, unbiased, and follow the table better than the proxy
(the chi-square tests are in test_chi2.py, the JIT mirror in
test_jit_path.py)."""

import numpy as np
import pytest

from pbrdf_mitsuba.core import Bsdf, CoreError

WL = np.array([[450.0], [520.0], [580.0], [640.0]])


def _weights(b, theta, n=200_000, seed=0):
    rng = np.random.default_rng(seed)
    wi = np.repeat(np.array([[np.sin(theta)], [0.0], [np.cos(theta)]]), n, axis=1)
    wo, pdf, w = b.sample(wi, rng.random(n), rng.random((2, n)), np.broadcast_to(WL, (4, n)))
    return wo, pdf, w


def test_distributions_are_normalized(tables):
    b = Bsdf(tables["spectralon_gridless"], sampling="tabulated")
    assert b.info["tabulated_bytes"] == 0  # built on first use
    d = b.tabulated()
    assert b.info["tabulated_bytes"] > 0 and b.info["tabulated_seconds"] >= 0
    for cdf in (d["marginal"], d["conditional"]):
        assert (cdf[..., 0] == 0).all() and (cdf[..., -1] == 1).all() and (np.diff(cdf, axis=-1) >= 0).all()
    v = d["vers_edges"]
    assert v[0] == 0 and np.isclose(v[-1], 1.0) and (np.diff(v) > 0).all()
    # Each slice's density integrates to 1 over the half vector's hemisphere.
    solid_angle = np.diff(v)[:, None] * (2 * np.pi / d["density"].shape[2])
    assert np.allclose((d["density"] * solid_angle).sum(axis=(1, 2)), 1.0, atol=1e-5)


def test_shared_between_the_bsdfs_of_a_table(tables):
    a, b = (Bsdf(tables["sharp"], sampling="tabulated") for _ in range(2))
    da, db = a.tabulated(), b.tabulated()
    assert a.info["tabulated_seconds"] == b.info["tabulated_seconds"]  # one build
    assert np.array_equal(da["density"], db["density"])


def test_proxy_handles_have_no_tables(tables):
    with pytest.raises(CoreError, match="samples with the proxy"):
        Bsdf(tables["sharp"]).tabulated()
    with pytest.raises(ValueError, match="sampling must be"):
        Bsdf(tables["sharp"], sampling="data")


@pytest.mark.parametrize("table", ["spectralon_gridless", "layered"])
def test_unbiased_and_closer_to_the_table_than_the_proxy(table, tables):
    """Mean sample weight (M00 per wavelength: the directional albedo) agrees
    with the proxy's, and the weights vary less: the samples follow the
    table's own lobes (measured Spectralon's grazing peak; the layered
    table's two lobes and retro-reflection)."""
    tab = Bsdf(tables[table], sampling="tabulated")
    proxy = Bsdf(tables[table])
    for theta in (0.3, 0.9, 1.3):
        wt = _weights(tab, theta)[2][:, 0, 0, :].astype(float)
        wp = _weights(proxy, theta, seed=1)[2][:, 0, 0, :].astype(float)
        n = len(wt)
        err = 4 * np.sqrt(wt.var(0) / n + wp.var(0) / n)
        assert (np.abs(wt.mean(0) - wp.mean(0)) < err).all(), (theta, wt.mean(0), wp.mean(0), err)
        cv_t, cv_p = wt.std(0) / wt.mean(0), wp.std(0) / wp.mean(0)
        assert (cv_t < 0.7 * cv_p).all(), (table, theta, cv_t, cv_p)


def test_polarization_gets_its_share_of_the_samples(tables):
    """On the measured Spectralon (weakly polarizing: its polarization is a
    grazing specular peak), the polarized target gives the weights of s1..s3
    (first column of M, what unpolarized light becomes) less variance than a
    distribution built from M00 alone (the unpolarized variants' layout)."""
    pol = Bsdf(tables["spectralon_gridless"], sampling="tabulated")
    m00 = Bsdf(tables["spectralon_gridless"], sampling="tabulated", polarized=False)
    for theta in (0.9, 1.3):
        _, _, wp = _weights(pol, theta)
        wo, pdf, _ = _weights(m00, theta, seed=1)
        # The polarized value at the M00-only handle's samples, over its pdf.
        n = wo.shape[1]
        wi = np.repeat(np.array([[np.sin(theta)], [0.0], [np.cos(theta)]]), n, axis=1)
        ok = pdf > 0
        value = pol.eval(wi[:, ok], wo[:, ok], np.broadcast_to(WL, (4, n))[:, ok])
        wm = np.zeros_like(wp)
        wm[ok] = value / pdf[ok, None, None, None]
        second_moment = lambda w: (w[:, 1:, 0, :].astype(float) ** 2).mean()  # noqa: E731
        assert second_moment(wp) < 0.8 * second_moment(wm), (theta, second_moment(wp), second_moment(wm))
