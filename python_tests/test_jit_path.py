"""The JIT variants' symbolic path (cpp_plugin/jit_lookup.h, Dr.Jit
operations fused into Mitsuba's kernels) is held to the Rust core (the batch
path, which calls it on the host) to 1e-6 of each matrix's scale (max of 1
and |M00|) on the same queries: random,
degenerate and adversarial ones, every layout and colour mode. Parameters are
kernel inputs: changing them does not recompile."""

import os

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi
from adversarial import queries
from conftest import jit_interaction, require_variant
from reference import random_queries

CONFIGS = {
    "spectralon": ("spectralon", {"alpha_sample": 0.3}),
    "specular auto": ("specular", {"alpha_sample": "auto"}),
    "specular half 532nm": ("specular", {"alpha_sample": 0.05, "precision": "half", "wavelength": 532.0}),
    "sharp tabulated": ("sharp", {"sampling": "tabulated"}),
}


def _all_queries(n):
    wi, wo, wl, s1, s2 = random_queries(n, seed=31)
    q = queries(n, seed=32)
    # Exactly degenerate pairs: h = n, wi = wo, the normal itself.
    d = np.array([[0.3, -0.2, 0.93], [-0.3, 0.2, 0.93], [0, 0, 1.0]]).T
    wi = np.concatenate([wi, q["wi"], d, d[:, [2, 0]]], axis=1)
    wo = np.concatenate([wo, q["wo"], d[:, [1, 0, 2]], d[:, [2, 0]]], axis=1)
    m = wi.shape[1]
    rng = np.random.default_rng(33)
    wl = np.concatenate([wl, q["wavelengths"], rng.uniform(400, 700, (4, m - 2 * n))], axis=1)
    s1 = np.concatenate([s1, q["sample1"], rng.uniform(size=m - 2 * n)])
    s2 = np.concatenate([s2, q["sample2"], rng.uniform(size=(2, m - 2 * n))], axis=1)
    # float32, as Mitsuba computes them (a float64 input would be rounded in a
    # kernel, which the symbolic path may fuse away).
    return [np.ascontiguousarray(x, np.float32) for x in (wi, wo, wl, s1, s2)]


def _evaluate(bsdf, wi, wo, wl, s1, s2, symbolic):
    si = jit_interaction(wi, wl)
    ctx = mi.BSDFContext()
    with dr.scoped_set_flag(dr.JitFlag.SymbolicLoops, symbolic), dr.scoped_set_flag(dr.JitFlag.SymbolicCalls, symbolic):
        value = bsdf.eval(ctx, si, mi.Vector3f(wo))
        pdf = bsdf.pdf(ctx, si, mi.Vector3f(wo))
        bs, weight = bsdf.sample(ctx, si, mi.Float(s1), mi.Point2f(s2))
        importance = bsdf.eval(mi.BSDFContext(mi.TransportMode.Importance), si, mi.Vector3f(wo))
        both = bsdf.eval_pdf(ctx, si, mi.Vector3f(wo))
        out = [np.array(x) for x in (value, pdf, bs.wo, bs.pdf, weight, importance)]
        # eval_pdf is eval and pdf in one call, exactly.
        assert np.array_equal(np.array(both[0]), out[0]) and np.array_equal(np.array(both[1]), out[1])
        return out


# PBRDF_JIT_VARIANTS overrides the list (scripts/device_check.sh runs the CUDA variants on a GPU).
JIT_VARIANTS = os.environ.get("PBRDF_JIT_VARIANTS", "llvm_ad_spectral_polarized,llvm_ad_rgb,llvm_ad_mono_polarized,"
                              "llvm_ad_spectral").split(",")


@pytest.mark.parametrize("variant", JIT_VARIANTS)
@pytest.mark.parametrize("config", list(CONFIGS))
def test_symbolic_path_equals_the_core(variant, config, tables):
    """eval and pdf agree to 1e-6 everywhere (seams, degenerate and invalid
    input included). Sampling maps the random numbers through sin/cos, whose
    last-ulp differences between Dr.Jit and libm are amplified where the map
    is ill-conditioned (the disk's rim at grazing wi): there the two paths may
    pick different, equally valid directions. So: the same direction, pdf and
    weight for all but a few adversarial queries, and for every query the
    symbolic sample's pdf and weight equal the core's at the direction it chose."""
    require_variant(variant)
    table, params = CONFIGS[config]
    wi, wo, wl, s1, s2 = _all_queries(50_000)
    bsdfs = {p: mi.load_dict({"type": "pbrdf", "filename": str(tables[table]), "jit_path": p, **params})
             for p in ("symbolic", "batch")}
    assert "jit_path = symbolic" in str(bsdfs["symbolic"]) and "jit_path = batch" in str(bsdfs["batch"])
    sym = _evaluate(bsdfs["symbolic"], wi, wo, wl, s1, s2, True)
    core = _evaluate(bsdfs["batch"], wi, wo, wl, s1, s2, False)

    def close(a, b, name, where=None, tol=1e-6):
        assert a.shape == b.shape and np.isfinite(a).all(), name
        # Relative to the matrix's scale (its M00, per channel and query):
        # RGB and mono tables integrate the bands at load, in f32, and round
        # once where the core rounds per band.
        scale = np.abs(b[0, 0]) if b.ndim == 4 else np.abs(b)
        err = np.abs(a - b) / np.maximum(1.0, np.maximum(np.abs(b), scale))
        if where is not None:
            err = np.where(where, err, 0.0)
        assert err.max() <= tol, (name, float(err.max()), np.unravel_index(err.argmax(), err.shape))

    for k, name in [(0, "eval"), (1, "pdf"), (5, "eval (importance)")]:
        close(sym[k], core[k], name)
    assert np.abs(core[0]).max() > 0
    same = (np.abs(sym[2] - core[2]) <= 1e-6).all(axis=0) & (np.abs(sym[3] - core[3]) <= 1e-6 * np.abs(core[3]))
    # Only where the map is ill-conditioned: sample2 on the square's edge (the
    # disk's rim) or a grazing wi; never for the random queries.
    edge = ((s2 <= 0) | (s2 >= np.float32(1) - 2 ** -23)).any(axis=0)
    grazing = np.abs(wi[2]) < 1e-3 * np.abs(wi).max(axis=0)
    assert same[:50_000].all() and (same | edge | grazing).all(), np.flatnonzero(~(same | edge | grazing))[:10]
    close(sym[2], core[2], "sampled wo", same)
    close(sym[3], core[3], "sampled pdf", same)
    close(sym[4], core[4], "sample weight", same)
    # Where they differ, the symbolic sample is consistent with the core at its
    # own direction, rounded to float32: that moves the pdf by up to ~1e-5 at
    # near-grazing wi (hence 1e-4), and arbitrarily at grazing wi (left out).
    at = _evaluate(bsdfs["batch"], wi, sym[2], wl, s1, s2, False)
    ok = (sym[3] > 0) & ~grazing & ~same
    close(sym[3], at[1], "sampled pdf at the symbolic direction", ok, 1e-4)
    close(sym[4], at[0] / np.where(ok, at[1], 1.0), "sample weight at the symbolic direction", ok, 1e-4)


def test_parameters_are_kernel_inputs(tables):
    """A new alpha_sample (mi.traverse) reaches the symbolic kernels without
    recompiling a render, and the core (scalar and batch paths) alike."""
    require_variant("llvm_ad_spectral_polarized")
    from conftest import ROOT

    mi.file_resolver().append(str(ROOT / "scenes"))
    scene = mi.load_file(str(ROOT / "scenes" / "sphere.xml"), res=16, spp=4)
    first = np.array(mi.render(scene, seed=1))
    params = mi.traverse(scene)
    (key,) = [k for k in params.keys() if k.endswith("alpha_sample")]
    params[key] = 0.2
    params.update()
    dr.kernel_history()  # clear
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        second = np.array(mi.render(scene, seed=1))
        launches = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert launches and all(k["cache_hit"] for k in launches), [k["cache_hit"] for k in launches]
    assert not np.array_equal(first, second)  # same seed, other sampling: the change took effect

    wi, wo, wl, s1, s2 = (np.ascontiguousarray(x, np.float32) for x in random_queries(4096, seed=41))
    bsdfs = {p: mi.load_dict({"type": "pbrdf", "filename": str(tables["specular"]), "jit_path": p,
                              "alpha_sample": 0.1}) for p in ("symbolic", "batch")}
    before = _evaluate(bsdfs["batch"], wi, wo, wl, s1, s2, False)
    for b in bsdfs.values():
        p = mi.traverse(b)
        p["alpha_sample"] = 0.4
        p.update()
    sym, after = (_evaluate(bsdfs[p], wi, wo, wl, s1, s2, p == "symbolic") for p in ("symbolic", "batch"))
    assert not np.allclose(before[1], after[1])  # the pdf changed with alpha
    for a, b in zip(sym, after):
        assert np.abs(a - b).max() <= 1e-6 * max(1.0, np.abs(b).max())
    assert "alpha_sample = 0.4" in str(bsdfs["symbolic"])
