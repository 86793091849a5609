"""pbrdf agrees with Mitsuba's built-in measured_polarized (the reference for
conventions) on tables with explicit grids: every Mueller entry in both
transport modes, pdf, and sample (same direction and weight for the same
random numbers), at 100 000 random configurations per table and variant.

Where the two differ by more than the tolerance, an independent float64
lookup (reference.py) decides: the built-in computes θh = acos(n·h) in
float32, which loses ~1e-4 rad near θh = 0 where Matusik's θh grid is
finest, so near-mirror configurations are the only expected disagreement,
and there pbrdf must be the one that is right.

The pdf is compared the same way. pbrdf normalizes its input directions;
the built-in uses the float32 vectors as given (|v| = 1 ± 6e-8), which
matters only in ill-conditioned grazing configurations (wi ≈ −wo
mirrored, θd → 90°): there pbrdf must match the float64 pdf of the
normalized directions and the built-in that of the raw ones (the JIT
variants' float32 kernels within 1e-3 there)."""

import numpy as np
import pytest

import mitsuba as mi
from conftest import jit_interaction, require_variant
from reference import Table as Reference
from reference import proxy_pdf, random_queries

N = 100_000


def entry_tolerance(ref):
    """1e-4·max(1, |M00|) per configuration and wavelength, for all 16 entries."""
    m00 = np.abs(ref[0, 0])
    return 1e-4 * np.maximum(1.0, m00)[None, None]


def eval_jit(bsdf, wi, wo, wl, u1, u2, mode):
    ctx = mi.BSDFContext(mode)
    si = jit_interaction(wi, wl)
    v = np.array(bsdf.eval(ctx, si, mi.Vector3f(wo)))
    p = np.array(bsdf.pdf(ctx, si, mi.Vector3f(wo)))
    bs, w = bsdf.sample(ctx, si, mi.Float(u1), mi.Point2f(u2))
    return v, p, np.array(bs.wo), np.array(bs.pdf), np.array(w)


def eval_scalar(bsdf, wi, wo, wl, u1, u2, mode):
    ctx = mi.BSDFContext(mode)
    si = mi.SurfaceInteraction3f()
    n = wi.shape[1]
    v, p, swo, spdf, sw = (np.zeros((4, 4, 4, n)), np.zeros(n), np.zeros((3, n)), np.zeros(n),
                           np.zeros((4, 4, 4, n)))
    for i in range(n):
        si.wi = mi.Vector3f(wi[:, i])
        si.wavelengths = mi.UnpolarizedSpectrum(wl[:, i])
        d = mi.Vector3f(wo[:, i])
        v[..., i] = np.array(bsdf.eval(ctx, si, d))
        p[i] = bsdf.pdf(ctx, si, d)
        bs, w = bsdf.sample(ctx, si, u1[i], mi.Point2f(u2[:, i]))
        swo[:, i], spdf[i], sw[..., i] = np.array(bs.wo), bs.pdf, np.array(w)
    return v, p, swo, spdf, sw


@pytest.mark.parametrize("variant", ["scalar_spectral_polarized", "llvm_ad_spectral_polarized"])
@pytest.mark.parametrize("table", ["spectralon", "specular"])
def test_parity_with_builtin(variant, table, tables, record_property):
    require_variant(variant)
    ours = mi.load_dict({"type": "pbrdf", "filename": str(tables[table]), "alpha_sample": 0.2})
    ref = mi.load_dict({"type": "measured_polarized", "filename": str(tables[table]), "alpha_sample": 0.2})
    n = N
    run = eval_jit if variant.startswith("llvm") else eval_scalar
    worst = 0.0
    for mode, seed in [(mi.TransportMode.Radiance, 1), (mi.TransportMode.Importance, 2)]:
        q = random_queries(n, seed)
        a, b = run(ours, *q, mode), run(ref, *q, mode)
        v, vr = a[0], b[0]
        assert np.isfinite(vr).all(), "the reference returned NaN away from its known defects"
        scale = np.maximum(1.0, np.abs(vr[0, 0]))[None, None]
        err = (np.abs(v - vr) / scale).max(axis=(0, 1, 2))
        worst = max(worst, float(err.max()))
        bad = np.flatnonzero(err > 1e-4)
        if len(bad):
            wi, wo, wl = (x[:, bad] for x in q[:3])
            truth = np.transpose(Reference(tables[table]).eval(wi, wo, wl, mode == mi.TransportMode.Importance),
                                 (2, 3, 1, 0))
            s = scale[..., bad]
            ours_err = (np.abs(v[..., bad] - truth) / s).max(axis=(0, 1, 2))
            ref_err = (np.abs(vr[..., bad] - truth) / s).max(axis=(0, 1, 2))
            h = wi + wo
            theta_h = np.arccos(h[2] / np.linalg.norm(h, axis=0))
            print(f"{mode}: {len(bad)} of {n} configurations differ from the built-in by up to "
                  f"{err.max():.3g}; against float64: pbrdf {ours_err.max():.3g}, built-in {ref_err.max():.3g}; "
                  f"max θh {theta_h.max():.3g}")
            assert len(bad) < 1e-3 * n
            assert (ours_err <= 1e-4).all() and (ours_err < ref_err).all()
            assert (theta_h < 0.03).all()
        # pdf, relative
        wi, wo = (x.astype(np.float32).astype(np.float64) for x in q[:2])
        rel = np.abs(a[1] - b[1]) / np.maximum(np.abs(b[1]), 1e-30)
        bad = np.flatnonzero(rel > 1e-5)
        if len(bad):
            exact = proxy_pdf(wi[:, bad], wo[:, bad], 0.2)
            raw = proxy_pdf(wi[:, bad], wo[:, bad], 0.2, normalize_inputs=False)
            print(f"{mode}: pdf differs at {len(bad)} configurations by up to {rel.max():.3g} (relative)")
            assert len(bad) < 1e-2 * n
            # The JIT kernels compute in float32: at these ill-conditioned
            # configurations their pdf is within 1e-3 of the float64 one (measured 6.6e-4).
            np.testing.assert_allclose(a[1][bad], exact, rtol=1e-5 if variant.startswith("scalar") else 1e-3)
            np.testing.assert_allclose(b[1][bad], raw, rtol=1e-5)
        # sample: the same direction for the same random numbers (up to the
        # float32 rounding of the reference's visible-normal warp, which grows
        # at grazing wi), and the same value (weight·pdf) and pdf up to the
        # differences above
        dwo = np.abs(a[2] - b[2]).max(axis=0)
        assert dwo.max() < 1e-3 and np.mean(dwo > 1e-5) < 1e-3, f"sampled directions differ by {dwo.max():.3g}"
        rel = np.abs(a[3] - b[3]) / np.maximum(np.abs(b[3]), 1e-6)
        off = np.flatnonzero(rel > 1e-4)
        assert len(off) < 1e-3 * n, f"sampled pdf differs at {len(off)} samples"
        np.testing.assert_allclose(a[3][off], proxy_pdf(wi[:, off], a[2][:, off].astype(np.float64), 0.2), rtol=1e-5)
        va, vb = a[4] * a[3], b[4] * b[3]
        tol = 1e-4 * np.maximum(1.0, np.abs(vb[0, 0]))[None, None] + 1e-4 * np.abs(vb)
        frac = np.mean((np.abs(va - vb) > tol).any(axis=(0, 1, 2)))
        assert frac < 1e-3, f"sampled values differ at {frac:.2%} of the samples"
    record_property("max_entry_error", worst)
    print(f"{variant} {table}: max entry error {worst:.3g} over {2 * n} configurations x 4 wavelengths")
