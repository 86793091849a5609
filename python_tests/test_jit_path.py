"""The JIT variants' symbolic path (cpp_plugin/jit_lookup.h, Dr.Jit
operations in the variant's float32, fused into Mitsuba's kernels) against
the Rust core (the batch path, which calls it on the host) on the same
queries: random, degenerate and adversarial ones, every layout and colour
mode. The two are independent float32 implementations, each held to the
float64 reference (test_stress.py), so here they are held to each other
within twice that error bound, not bit for bit. Parameters are kernel
inputs: changing them does not recompile."""

import os

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi
from adversarial import queries
from pbrdf_mitsuba import core as pbrdf_core
from conftest import jit_interaction, require_variant
from reference import conditioning, random_queries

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
                              "llvm_ad_spectral,llvm_ad_mono").split(",")


F32_BOUND = 1e-5  # the float32 lookup's error, relative to the largest node of its cell (test_stress.py)


def _bin_edge_distance(wi, wo, n_theta_h: int, n_phi: int) -> np.ndarray:
    """Per query, how far (in bins, float64) its half vector lies from the
    nearest edge of the tabulated sampling's θh and φh bins (tabulated.rs
    `bin`: θh's coordinate (1 − cos θh)^¼·N, φh's measured from wi's
    azimuth)."""
    with np.errstate(invalid="ignore"):  # zero directions (adversarial queries): NaN, never at an edge
        wi, wo = (v.astype(np.float64) / np.linalg.norm(v.astype(np.float64), axis=0) for v in (wi, wo))
        h = wi + wo
        h /= np.linalg.norm(h, axis=0)
    g = ((h[0] ** 2 + h[1] ** 2) / (1 + h[2])) ** 0.25 * n_theta_h
    r = np.hypot(wi[0], wi[1])
    c, s = np.where(r > 0, wi[0] / np.where(r > 0, r, 1), 1.0), np.where(r > 0, wi[1] / np.where(r > 0, r, 1), 0.0)
    gj = (np.arctan2(h[1] * c - h[0] * s, h[0] * c + h[1] * s) + np.pi) * n_phi / (2 * np.pi)
    return np.minimum(np.abs(g - np.round(g)), np.abs(gj - np.round(gj)))


@pytest.mark.parametrize("variant", JIT_VARIANTS)
@pytest.mark.parametrize("config", list(CONFIGS))
def test_symbolic_path_within_the_f32_bound_of_the_core(variant, config, tables):
    """eval within 2·1e-5 of its cell's largest node (× cosθo; × 3, the
    colour matching weights' largest sum of magnitudes, in RGB and mono),
    plus the core's own change when the directions move by 4 ulp, on every
    well-conditioned query, and within the table's range elsewhere; pdf
    within 1e-4 relative. Sampling: the symbolic sample's pdf and weight are
    the core's at the direction it chose (its distribution is chi-square
    tested in test_chi2.py); the proxy draws with Mitsuba's own GGX
    visible-normal routine, so the directions are not the core's."""
    require_variant(variant)
    table, params = CONFIGS[config]
    wi, wo, wl, s1, s2 = _all_queries(50_000)
    bsdfs = {p: mi.load_dict({"type": "pbrdf", "filename": str(tables[table]), "jit_path": p, **params})
             for p in ("symbolic", "batch")}
    assert "jit_path = symbolic" in str(bsdfs["symbolic"]) and "jit_path = batch" in str(bsdfs["batch"])
    sym = _evaluate(bsdfs["symbolic"], wi, wo, wl, s1, s2, True)
    core = _evaluate(bsdfs["batch"], wi, wo, wl, s1, s2, False)
    cell, good, table_max = conditioning(tables[table], wi, wo)
    colour = 1.0 if mi.is_spectral or "wavelength" in params else 3.0
    with np.errstate(all="ignore"):
        cos_o = np.nan_to_num(np.clip(wo[2] / np.linalg.norm(wo.astype(np.float64), axis=0), 0, 1))

    # The kernels normalize the directions and compute the angles in float32:
    # the exact answer for directions a few ulp off (a backward error the size
    # of the directions' own rounding). The core's change under such a
    # perturbation measures what that costs where a lookup is steep.
    sensitivity = {k: np.zeros(wi.shape[1]) for k in (0, 5)}
    rng = np.random.default_rng(34)
    def nudge(v, on):
        return np.ascontiguousarray(v * (1 + on * rng.choice([-4, 4], v.shape) * 2.0 ** -24), np.float32)

    for on_i, on_o in [(1, 0), (0, 1), (1, 1)]:
        moved = _evaluate(bsdfs["batch"], nudge(wi, on_i), nudge(wo, on_o), wl, s1, s2, False)
        for k in (0, 5):
            change = np.abs(moved[k] - core[k]).reshape(-1, wi.shape[1]).max(axis=0)
            sensitivity[k] = np.maximum(sensitivity[k], np.nan_to_num(change))

    def check_eval(a, b, mode):
        assert a.shape == b.shape and np.isfinite(a).all() and np.isfinite(b).all(), mode
        err = np.abs(a - b).reshape(-1, a.shape[-1]).max(axis=0)
        bound = np.where(good[mode], 2 * F32_BOUND * cell[mode], 2 * table_max) * cos_o * colour + 1e-7
        # The exactly degenerate pairs (the last five): both average the same approach directions.
        bound[-5:] = 1e-4 * table_max * colour
        bound += sensitivity[0 if mode == "radiance" else 5]
        worst = np.argmax(err / bound)
        assert (err <= bound).all(), (mode, float((err / bound).max()), int(worst), int(good[mode][worst]))
        print(f"{variant} {config} {mode}: |symbolic − core| at most {float((err / bound)[good[mode]].max()):.3g} "
              f"of the bound on {good[mode].mean():.1%} well-conditioned queries")

    check_eval(sym[0], core[0], "radiance")
    check_eval(sym[5], core[5], "importance")
    assert np.abs(core[0]).max() > 0

    def rel(a, b):
        return np.abs(a - b) / np.maximum(np.abs(b), 1e-30)

    pdf_ok = good["radiance"] & (core[1] > 1e-6)
    tabulated = params.get("sampling") == "tabulated"
    # A tabulated pdf is piecewise constant: an ulp moves a query on a bin edge to the neighbour bin. Where the two
    # differ, the query lies at an edge (within 1e-4 of a bin, in float64): a set of measure zero widened by rounding.
    off = pdf_ok & (rel(sym[1], core[1]) > 1e-4)
    print(f"pdf: {off.mean():.2%} beyond 1e-4, worst {rel(sym[1], core[1])[pdf_ok].max():.3g}")
    assert np.isfinite(sym[1]).all() and (sym[1] >= 0).all()
    assert off.mean() <= (1e-3 if tabulated else 0), off.mean()
    if tabulated:
        bins = pbrdf_core.Bsdf(tables[table], sampling="tabulated").tabulated()["density"].shape[1:]
        edge = _bin_edge_distance(wi, wo, *bins)
        assert (edge[off] < 1e-4).all(), np.sort(edge[off])[-5:]

    # Sampling: consistent with the core at the symbolic direction.
    assert np.isfinite(sym[2]).all() and np.isfinite(sym[3]).all() and np.isfinite(sym[4]).all()
    drawn = sym[3] > 0
    assert drawn[:50_000].mean() > 0.5
    norm = np.linalg.norm(sym[2].astype(np.float64), axis=0)
    assert np.all(np.abs(norm[drawn] - 1) < 1e-5) and (sym[2][2][drawn] > 0).all()
    at = _evaluate(bsdfs["batch"], wi, sym[2], wl, s1, s2, False)
    cell_at, good_at, _ = conditioning(tables[table], wi, sym[2])
    ok = drawn & good_at["radiance"] & (at[1] > 1e-6)
    pdf_rel = rel(sym[3], at[1])[ok]
    assert np.mean(pdf_rel > 1e-4) <= (1e-3 if tabulated else 0), np.sort(pdf_rel)[-5:]
    if tabulated:  # a sample kept inside its cell by the margin, but rounded: at an edge too
        assert (_bin_edge_distance(wi, sym[2], *bins)[ok][pdf_rel > 1e-4] < 1e-4).all()
    weight = sym[4] * sym[3]  # the sample's eval: its weight times its pdf
    err = np.abs(weight - at[0]).reshape(-1, weight.shape[-1]).max(axis=0)
    bound = 2 * F32_BOUND * cell_at["radiance"] * np.clip(sym[2][2], 0, 1) * colour + 1e-7 + 1e-4 * np.abs(at[0]).reshape(
        -1, weight.shape[-1]).max(axis=0)
    assert (err[ok] <= bound[ok]).all(), float((err[ok] / bound[ok]).max())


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
    # Both paths use the new roughness: their pdfs agree (θd < 84°, where the
    # half vector is well-conditioned), and so do the symbolic samples' pdfs
    # with the core's at the symbolic directions.
    ok = (np.linalg.norm(wi + wo, axis=0) > 0.2) & (after[1] > 1e-6)
    assert np.abs(sym[1] / np.where(ok, after[1], 1) - 1)[ok].max() < 1e-4
    at = _evaluate(bsdfs["batch"], wi, sym[2], wl, s1, s2, False)
    drawn = (sym[3] > 1e-6) & (np.linalg.norm(wi + sym[2], axis=0) > 0.2)
    assert drawn.mean() > 0.5 and np.abs(sym[3] / np.where(drawn, at[1], 1) - 1)[drawn].max() < 1e-4
    assert "alpha_sample = 0.4" in str(bsdfs["symbolic"])


def test_the_kernels_use_no_unrefined_approximation():
    """CUDA lowers `dr::rcp` and `dr::rsqrt` to approximate instructions
    (rcp.approx: 1 ulp, rsqrt.approx: 2 ulp, both flushing subnormals to
    zero), which LLVM's tests would not see; Dr.Jit's trigonometric
    functions are its own polynomials on every backend. So the symbolic
    path divides instead of calling `dr::rcp`, and refines each `dr::rsqrt`
    by a Newton step (to ~1 ulp): what the LLVM variants are held to holds
    on CUDA."""
    from conftest import ROOT

    lines = (ROOT / "cpp_plugin" / "jit_lookup.h").read_text().splitlines()
    code = [line.split("//")[0] for line in lines]
    assert not any("dr::rcp(" in line for line in code)
    for i, line in enumerate(code):
        if "dr::rsqrt(" in line:
            assert any("fnmadd(0.5f" in later for later in code[i:i + 4]), lines[i]
