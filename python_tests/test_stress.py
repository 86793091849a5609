"""Numerical stress suite (scalar and LLVM variant families).

- 10^7 queries, random and adversarial (python_tests/adversarial.py): every
  output finite, zero where it must be. Scalar variants run them through the
  C++ harness (Mitsuba's C++ interface), LLVM variants through Mitsuba's JIT
  arrays in chunks.
- Continuity across the seams: the jump of each Mueller entry between
  directions 1e-6 rad apart across θh = 0, θd = 0 and φd = ±π is bounded by
  the table's own variation over the cells on both sides.
- The f32 lookup against a float64 reference lookup (python_tests/reference.py):
  error distribution printed, bound asserted (see test_f32_lookup_error).
"""

from __future__ import annotations

import os
import subprocess

import numpy as np
import pytest

import mitsuba as mi
import pbrdf_mitsuba
from adversarial import failures, queries, write
from conftest import jit_interaction, require_variant
from reference import Table, conditioning, dot, normalize, random_queries

N = int(os.environ.get("PBRDF_STRESS_N", 10_000_000))


def _check(q, outputs):
    bad = failures(q, *outputs)
    report = {k: (len(v), [(int(i), q["wi"][:, i].tolist(), q["wo"][:, i].tolist()) for i in v[:3]])
              for k, v in bad.items()}
    assert not bad, report


@pytest.mark.parametrize("variant,table", [("scalar_spectral_polarized", "specular"), ("scalar_rgb", "spectralon")])
def test_adversarial_queries_scalar(variant, table, tables, tmp_path):
    q = queries(N, seed=11)
    write(tmp_path / "q.bin", q)
    r = subprocess.run([pbrdf_mitsuba.harness_path(), "stress", variant, pbrdf_mitsuba.plugin_dir(), "pbrdf",
                        str(tables[table]), str(tmp_path / "q.bin"), str(tmp_path / "out.bin")],
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr
    out = np.fromfile(tmp_path / "out.bin", np.float32).reshape(5, N)
    _check(q, out)
    # The adversarial kinds are not all rejected: most evaluate to something.
    assert (out[0] > 0).mean() > 0.3


def test_adversarial_queries_llvm(tables):
    require_variant("llvm_ad_spectral_polarized")
    import drjit as dr

    bsdf = mi.load_dict({"type": "pbrdf", "filename": str(tables["specular"]), "alpha_sample": "auto"})
    ctx = mi.BSDFContext()
    chunk = 1 << 20
    q = queries(N, seed=12)
    outs = []

    def abs_sum(m):
        a = np.abs(np.array(m, np.float32))
        return a.reshape(-1, a.shape[-1]).sum(0)

    for s in range(0, N, chunk):
        c = {k: v[..., s:s + chunk] for k, v in q.items()}
        si = jit_interaction(c["wi"], c["wavelengths"])
        value = bsdf.eval(ctx, si, mi.Vector3f(c["wo"]))
        pdf = bsdf.pdf(ctx, si, mi.Vector3f(c["wo"]))
        bs, weight = bsdf.sample(ctx, si, mi.Float(c["sample1"]), mi.Point2f(c["sample2"]))
        outs.append(np.stack([abs_sum(value), np.array(pdf), np.array(bs.pdf), abs_sum(weight),
                              np.array(dr.norm(bs.wo))]))
        dr.flush_malloc_cache()
    _check(q, np.concatenate(outs, axis=1))


def _seam_pairs(kind, n, rng, delta=5e-7):
    """n direction pairs (wi, wo) on both sides of a seam, 2·delta rad apart:
    'theta_h' (h crosses the normal), 'theta_d' (wo crosses wi), 'phi_d' (the
    plane of wi and wo crosses the normal)."""
    def hemi(k, zmin):
        v = rng.normal(size=(3, k))
        v[2] = np.abs(v[2]) + zmin
        return normalize(v)

    def rot(v, axis, a):
        return v * np.cos(a) + np.cross(axis.T, v.T).T * np.sin(a) + axis * dot(axis, v) * (1 - np.cos(a))

    wi = hemi(n, 0.3)
    if kind == "theta_h":  # wo near the mirror direction, moved across it
        base = wi * np.array([[-1], [-1], [1]])
    elif kind == "theta_d":  # wo near wi, moved across it
        base = wi
    else:  # wo in the plane of wi and the normal, moved across that plane
        az = np.arctan2(wi[1], wi[0]) + np.pi * rng.integers(0, 2, n)
        th = rng.uniform(0.2, 1.2, n)
        base = np.stack([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)])
    if kind == "phi_d":
        axis = normalize(np.cross(np.array([[0.0], [0.0], [1.0]]).T.repeat(n, 0), wi.T).T)
        axis = normalize(np.cross(axis.T, base.T).T)  # in the plane, perpendicular to base
    else:
        axis = normalize(np.cross(base.T, rng.normal(size=(n, 3))).T)
    return wi, rot(base, axis, -delta), rot(base, axis, delta)


def _local_variation(ref: Table, wi, wo_a, wo_b):
    """Per query, the range (max − min) of each Mueller entry over the nodes of
    the cells on both sides (all bands), in the table's frames."""
    ranges = []
    for wo in (wo_a, wo_b):
        ranges.append(ref.cell_nodes(wi, wo))
    nodes = np.concatenate(ranges, axis=1)  # (n, 2·8·bands, 4, 4)
    return nodes.max(1) - nodes.min(1)


@pytest.mark.parametrize("variant", ["scalar_spectral_polarized", "llvm_ad_spectral_polarized"])
@pytest.mark.parametrize("table", ["spectralon", "specular"])
@pytest.mark.parametrize("seam", ["theta_h", "theta_d", "phi_d"])
def test_seams_are_continuous(variant, table, seam, tables):
    require_variant(variant)
    from test_degenerate import Evaluator

    n = 400 if variant.startswith("scalar") else 4000
    rng = np.random.default_rng(["theta_h", "theta_d", "phi_d"].index(seam))
    wi, wo_a, wo_b = _seam_pairs(seam, n, rng)
    ev = Evaluator("pbrdf", tables[table])
    a, b = ev(wi.T, wo_a.T), ev(wi.T, wo_b.T)  # (n, 4, 4, 4 wavelengths)
    jump = np.abs(a - b)
    var = _local_variation(Table(tables[table]), wi, wo_a, wo_b) * np.maximum(wo_a[2], wo_b[2])[:, None, None]
    # Frame rotations mix entries 1 and 2 of rows and columns: bound the
    # polarization entries by the largest variation among them.
    pol = var.copy()
    pol[:, 0, 0] = 0
    bound = np.where(np.eye(4, dtype=bool)[None] & (np.arange(4) == 0)[None, :, None], var, 2 * pol.max((1, 2), keepdims=True))
    excess = jump - (bound[..., None] + 1e-5)
    assert excess.max() <= 0, (seam, float(excess.max()), np.unravel_index(excess.argmax(), excess.shape))
    # The seams are not trivially smooth here: the table does vary across them.
    assert var.max() > 1e-4


@pytest.mark.parametrize("variant", ["scalar_spectral_polarized",
                                     os.environ.get("PBRDF_JIT_BACKEND", "llvm") + "_ad_spectral_polarized"])
@pytest.mark.parametrize("table", ["spectralon", "specular", "sharp"])
def test_f32_lookup_error(variant, table, tables):
    """The core computes angles and frames in float64 from the float32
    directions and interpolates in float32: the cell weights (3 rounded
    factors, and 1 − t, whose relative error grows as t → 1), the sum over 8
    corners, the band interpolation, the rotation and cosθo: some 40 float32
    operations per entry, each relative to at most the cell's largest node.
    Measured: ≤ 4e-6 of the largest node of the cells reached (times cosθo);
    asserted: 1e-5 (+1e-7 absolute). The JIT kernels compute angles and
    frames in float32 too, with a looser bound (below). An angle computed in float32 (the
    built-in's acos) already errs by 5e-4 near the Matusik grid's first
    cells, so the bound separates the two. Relative to the interpolated
    matrix the error can be larger where a sharp lobe's value is much smaller
    than its cell's peak node (printed)."""
    require_variant(variant)
    from test_degenerate import WL, Evaluator

    n = 5000 if variant.startswith("scalar") else 100_000
    wi, wo, _, _, _ = random_queries(n, seed=21)
    wi32, wo32 = normalize(wi.astype(np.float32).astype(float)), normalize(wo.astype(np.float32).astype(float))
    ours = Evaluator("pbrdf", tables[table])(wi32.T, wo32.T)  # (n, 4, 4, 4 wavelengths)
    ref_table = Table(tables[table])
    wl = np.repeat(WL[:, None], n, axis=1)
    ref = np.moveaxis(ref_table.eval(wi32, wo32, wl), 1, -1)
    err = np.abs(ours - ref)
    rel = err / np.maximum(np.abs(ref).max(axis=(1, 2), keepdims=True), 1e-30)
    q = np.quantile(rel, [0.5, 0.99, 0.9999, 1.0])
    print(f"{variant} {table}: error relative to the matrix's largest entry: 50% {q[0]:.2e}, 99% {q[1]:.2e}, "
          f"99.99% {q[2]:.2e}, max {q[3]:.2e}")
    node = np.abs(ref_table.cell_nodes(wi32, wo32)).max(axis=(1, 2, 3)) * wo32[2]
    if variant.startswith("scalar"):
        bound = 1e-5 * node + 1e-7
    else:
        # The JIT kernels work in float32 throughout: 2e-5 where the query is
        # well-conditioned; elsewhere (θd > 84°, θh or θd < 1e-3 rad, φd at
        # ±π) a float32 normalization's 1-ulp length error is amplified (by
        # tan θd at grazing), measured ≤ 3e-4 of the cell.
        good = conditioning(tables[table], wi32, wo32)[1]["radiance"]
        off = (err.max(axis=(1, 2, 3)) / (node + 1e-30))[~good]
        print(f"  {good.mean():.1%} well-conditioned; elsewhere at most {off.max() if off.size else 0:.2e} of the cell")
        bound = np.where(good, 2e-5, 1e-3) * node + 1e-7
    bound = bound[:, None, None, None]
    assert (err <= bound).all(), float((err / bound).max())
