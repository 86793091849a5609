"""The material workbench (python -m pbrdf_mitsuba.table) on the real
Spectralon data and on synthetic tables with known answers."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import SPECTRALON, require_variant
from pbrdf_mitsuba import table as T
from pbrdf_mitsuba import geometry, tensor_file
from reference import random_queries
from pbrdf_mitsuba.table import models

G = np.diag([1.0, -1, -1, -1])


def cli(*args, check=True):
    r = subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.table", *map(str, args)], capture_output=True, text=True,
                       timeout=600)
    if check and r.returncode != 0:
        raise AssertionError(r.stderr)
    return r


def numpy_gk(m, tol=1e-6):
    """An independent Givens–Kostinski count with numpy's eig (M scaled to M00 = 1)."""
    m = m.reshape(-1, 4, 4).astype(np.float64)
    s = np.abs(m[:, 0, 0])[:, None, None]
    mn = m / np.where(s > 0, s, 1)
    w, v = np.linalg.eig(G @ np.swapaxes(mn, 1, 2) @ G @ mn)
    size = (mn ** 2).sum((1, 2))
    real = np.abs(w.imag).max(1) <= tol * size
    k = np.argmax(w.real, 1)
    S = np.take_along_axis(v, k[:, None, None], 2)[..., 0].real
    S = S * np.where(S[:, :1] < 0, -1, 1)
    q = S[:, 0] ** 2 - (S[:, 1:] ** 2).sum(1)
    return real & (q >= -tol) & ((mn @ S[..., None])[:, 0, 0] >= -tol)


def small_table(path, m, shape):
    g = tensor_file.kaist_grids(*shape)
    tensor_file.write(path, {"phi_d": g[0][None], "theta_d": g[1][None], "theta_h": g[2][None],
                             "wvls": np.array([450, 550], np.uint16)[: m.shape[3]], "M": m.astype(np.float32)})


# ------------------------------------------------------------------ validate

def test_validity_of_the_shipped_spectralon_matches_an_independent_count():
    """92.91 % of the real table's bins are valid (bands 92.3/91.9/93.2/94.4/92.8 %),
    and the core agrees with numpy's eig bin for bin."""
    r = T.validate(SPECTRALON, progress=False)
    assert abs(r["valid_all_bins"] - 0.9291) < 5e-5
    assert [round(100 * b["valid_all_bins"], 1) for b in r["per_band"]] == [92.3, 91.9, 93.2, 94.4, 92.8]
    t = T.load(SPECTRALON)
    verdict, margin = T.givens_kostinski(t.m)
    assert np.array_equal(verdict == 0, numpy_gk(t.m).reshape(verdict.shape))
    assert np.isfinite(margin).all() and (margin[verdict == 0] >= -1e-6).all() and (margin[verdict != 0] < -1e-6).all()
    assert r["albedo"]["passive"] and 0.4 < r["albedo"]["per_band"][2]["max"] < 0.6
    assert r["worst"][0]["margin"] <= r["worst"][-1]["margin"] < 0


def test_validity_of_random_matrices_matches_numpy():
    rng = np.random.default_rng(7)
    m = rng.normal(size=(20000, 4, 4)) * np.array([1, 0.4, 0.4, 0.4])[None, :, None]
    m[:, 0, 0] = np.abs(m[:, 0, 0]) + 0.5
    verdict, _ = T.givens_kostinski(m.astype(np.float32))
    ours, theirs = verdict == 0, numpy_gk(m.astype(np.float32))
    assert 0.05 < ours.mean() < 0.95
    assert (ours == theirs).mean() > 0.999


def test_validate_counts_failures_names_the_worst_and_maps_them(tmp_path):
    shape = (9, 5, 6)
    m = np.zeros(shape + (2, 4, 4), np.float32)
    m[..., 0, 0] = 0.3
    m[4, 2, 3, 1] = np.diag([0.3, 0.45, 0, 0])  # polarization gain: invalid
    m[1, 1, 1, 0, 0, 0] = -0.2  # negative M00: invalid
    m[2, 2, 2, 0] = np.nan  # missing
    p = tmp_path / "t.pbsdf"
    small_table(p, m, shape)
    r = json.loads(cli("validate", p, "--png", tmp_path / "map.png", "--json").stdout)
    assert r["missing_bins"] == 1 and r["bins"] == 9 * 5 * 6 * 2
    assert r["valid_all_bins"] == pytest.approx(1 - 2 / (r["bins"] - 1))
    worst = {tuple(w["index"]) for w in r["worst"]}
    assert worst == {(4, 2, 3, 1), (1, 1, 1, 0)}
    png = (tmp_path / "map.png").read_bytes()
    assert png.startswith(b"\x89PNG") and int.from_bytes(png[16:20], "big") > 100


def test_a_tabulated_gold_conductor_is_valid_and_repair_leaves_it_bit_identical(tmp_path):
    """Every lit bin of a tabulated roughconductor is a pure Mueller matrix
    (checked here with numpy: rank-1 coherency), so N = G·Mᵀ·G·M = c·I, whose
    four eigenvalues Mitsuba's f32 evaluation and the change of bases leave
    only nearly equal. An eigenvector picked by that rounding is space-like
    as often as not (19 bins at 450 and 500 nm on this grid failed so); the
    most time-like vector of the leading eigenspace passes every bin, and
    repair, which replaces only invalid matrices, changes none."""
    require_variant("llvm_ad_spectral_polarized")
    src, out = tmp_path / "au.pbsdf", tmp_path / "r.pbsdf"
    T.tabulate("roughconductor", src, shape=(31, 24, 24), bands=[450.0, 500.0], params={"material": "Au", "alpha": 0.2},
               progress=False)
    t = T.load(src)
    lit = t.m[..., 0, 0] > 0
    w = np.linalg.eigvalsh(np.array([_coherency_of(m) for m in t.m[lit].astype(np.float64)]))
    assert lit.mean() > 0.5 and (np.abs(w[:, :3]) < 1e-5 * w[:, 3:]).all()
    assert T.validate(src, progress=False)["valid_all_bins"] == 1.0
    assert T.repair(src, out, progress=False)["changed"] == 0
    assert np.array_equal(tensor_file.read(out)["M"], tensor_file.read(src)["M"])


def test_reciprocity_is_exact_for_a_reciprocal_model_on_aligned_nodes(tmp_path):
    """φd + π lands on nodes for an odd φd count: a tabulated model's M00 error is rounding."""
    p = tmp_path / "b.pbsdf"
    T.tabulate("baek2018", p, shape=(25, 12, 16), bands=[550.0], progress=False)
    rec = T.validate(p, progress=False)["reciprocity"]
    assert not rec["interpolated"] and rec["per_band"][0]["relative_l2"] < 1e-6
    # A non-reciprocal table (M00 depending on sin φd) is caught.
    t = T.load(p)
    m = t.m.copy()
    m[..., 0, 0] *= (1 + 0.3 * np.sin(t.grids[0]))[:, None, None, None]
    q = tmp_path / "n.pbsdf"
    T.write_table(q, t, m, {})
    assert T.validate(q, progress=False)["reciprocity"]["per_band"][0]["relative_l2"] > 0.1


# -------------------------------------------------------------------- repair

def test_repaired_spectralon_validates_fully_and_keeps_valid_matrices(tmp_path):
    out = tmp_path / "r.pbsdf"
    r = json.loads(cli("repair", SPECTRALON, out, "--json").stdout)
    t, u = T.load(SPECTRALON), T.load(out)
    verdict, _ = T.givens_kostinski(t.m)
    assert r["changed"] == int((verdict != 0).sum()) == 632
    assert np.array_equal(u.m[verdict == 0], t.m[verdict == 0])  # bit for bit
    assert T.validate(out, progress=False)["valid_all_bins"] == 1.0
    assert u.history[-1]["command"] == "repair" and u.history[-1]["result"]["changed"] == 632
    assert "repair" in cli("info", out).stdout


def test_repair_and_fill_keep_the_kaist_format_that_mitsubas_builtin_reads(tmp_path):
    """The shipped file's grid fields are empty with shape (0, N), the KAIST
    format, which Mitsuba's measured_polarized requires (empty fields of
    shape (0,) are "Invalid file structure" to it): the outputs of repair and
    fill keep every field's shape, add only their history (and fill the
    mask of the bins it filled), and load there."""
    require_variant("scalar_spectral_polarized")
    import mitsuba as mi

    shapes = {f["name"]: f["shape"] for f in tensor_file.header(SPECTRALON)}
    assert shapes["phi_d"] == (0, 22) and shapes["theta_h"] == (0, 9)
    repaired, filled = tmp_path / "r.pbsdf", tmp_path / "f.pbsdf"
    T.repair(SPECTRALON, repaired, progress=False)
    T.fill(SPECTRALON, filled, remove_theta_d=3)
    for out in (repaired, filled):
        got = {f["name"]: f["shape"] for f in tensor_file.header(out)}
        assert {k: got.pop(k) for k in shapes} == shapes
        assert sorted(got) == (["filled", "history"] if out == filled else ["history"])
        mi.load_dict({"type": "measured_polarized", "filename": str(out)})


def _mueller_of(h):
    """Mueller matrices of coherency matrices (numpy, independent of the core)."""
    a = np.array([[1, 0, 0, 1], [1, 0, 0, -1], [0, 1, 1, 0], [0, 1j, -1j, 0]])
    k = h.reshape(-1, 2, 2, 2, 2).transpose(0, 1, 3, 2, 4).reshape(-1, 4, 4)  # K_(pr),(qs) = H_(pq),(rs)
    return (a @ k @ a.conj().T / 2).real


def test_cloude_filtering_is_the_nearest_realizable_matrix():
    """Against a brute-force optimum: no realizable matrix found by gradient
    descent over H = B·Bᴴ from many starts is closer to M than the repair."""
    rng = np.random.default_rng(3)
    m = rng.normal(size=(12, 4, 4)) * 0.4
    m[:, 0, 0] = 1.0
    fixed, changed = T.cloude_repair(m.astype(np.float32))
    assert changed.all()
    ours = np.linalg.norm((fixed - m).reshape(12, -1), axis=1)
    for i in range(12):
        best = np.inf
        for _ in range(6):
            b = 0.3 * (rng.normal(size=(4, 4)) + 1j * rng.normal(size=(4, 4)))
            lr = 0.01
            for _ in range(1500):
                h = b @ b.conj().T
                d = _mueller_of(h[None])[0] - m[i]
                # d‖M(BBᴴ) − M‖²/dB through the linear, isometric map M(H).
                g_h = _coherency_of(d)
                b = b - lr * 2 * (g_h + g_h.conj().T) @ b
            best = min(best, np.linalg.norm(_mueller_of((b @ b.conj().T)[None])[0] - m[i]))
        assert ours[i] <= best + 1e-4, (i, ours[i], best)
        assert best <= ours[i] * 1.001 + 1e-4  # and the search does get there


def _coherency_of(m):
    a = np.array([[1, 0, 0, 1], [1, 0, 0, -1], [0, 1, 1, 0], [0, 1j, -1j, 0]])
    k = a.conj().T @ m @ a / 2
    return k.reshape(2, 2, 2, 2).transpose(0, 2, 1, 3).reshape(4, 4)


# ---------------------------------------------------------------------- fill

def test_fill_recovers_a_deleted_region_of_a_smooth_table(tmp_path):
    """A smooth polarized table (baek2018) with θd ≤ 3 nodes deleted over a
    range of θh: the Poisson fill recovers it to within 2 % of the largest M00
    of the region (the smoothest interpolant is not the model, but close)."""
    src = tmp_path / "smooth.pbsdf"
    T.tabulate("baek2018", src, shape=(37, 24, 24), bands=[550.0], params={"ks": 0.2, "alpha": 0.5, "rho_d": 0.6},
               progress=False)
    t = T.load(src)
    holed = t.m.copy()
    holed[:, 1:4, 6:14] = np.nan
    q = tmp_path / "holed.pbsdf"
    T.write_table(q, t, holed, {})
    out = tmp_path / "filled.pbsdf"
    r = T.fill(q, out)
    assert r["missing"] == r["filled"] == 37 * 3 * 8 and r["unreachable"] == 0 and r["converged"]
    f = T.load(out).m
    region = t.m[:, 1:4, 6:14]
    err = np.abs(f[:, 1:4, 6:14] - region).max() / region[..., 0, 0].max()
    assert err < 0.02, err
    assert np.array_equal(f[~np.isnan(holed)], t.m[~np.isnan(holed)])


def test_fill_of_the_retro_reflection_holes_of_real_data(tmp_path):
    """Spectralon with the θd ≤ 3° bins removed (θd = 0 on its grid), filled:
    compared with what was measured there."""
    out = tmp_path / "f.pbsdf"
    r = json.loads(cli("fill", SPECTRALON, out, "--remove-theta-d", 3, "--json").stdout)
    assert r["missing"] == r["filled"] == 22 * 9 * 5 and r["residual"] < 1e-6
    t, f = T.load(SPECTRALON), T.load(out)
    m00, g00 = t.m[:, 0, ..., 0, 0], f.m[:, 0, ..., 0, 0]
    lit = m00 > 0
    rel = np.abs(g00[lit] - m00[lit]) / m00[lit]
    assert np.median(rel) < 0.1, np.median(rel)
    assert f.history[-1]["parameters"]["remove_theta_d"] == 3.0


def test_outputs_are_never_written_in_place_or_over_a_file(tmp_path):
    out = tmp_path / "r.pbsdf"
    out.write_bytes(b"keep me")
    r = cli("repair", SPECTRALON, out, check=False)
    assert r.returncode == 2 and "exists" in r.stderr and out.read_bytes() == b"keep me"
    r = cli("repair", SPECTRALON, SPECTRALON, "--force", check=False)
    assert r.returncode == 2 and "in place" in r.stderr
    r = cli("fill", tmp_path / "missing.pbsdf", tmp_path / "x.pbsdf", check=False)
    assert r.returncode == 2 and "missing.pbsdf" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    bad = tmp_path / "bad.pbsdf"
    bad.write_bytes(b"tensor_file\0" + bytes(10))
    r = cli("info", bad, check=False)
    assert r.returncode == 2 and "bad.pbsdf" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert cli("tabulate", "hyde2009", tmp_path / "h.pbsdf", "--param", "q=1", check=False).returncode == 2


def test_arguments_out_of_range_are_one_line_errors_that_write_nothing(tmp_path):
    """Removing θd ≤ 95° removes every bin (fill wrote an all-NaN table and
    said it converged), alpha = −1 was tabulated, a band with nothing
    measured cannot be filled, and a fixed n below a dielectric's 1 is
    outside its range: each is one line naming the input where there is
    one, exit status 2 from the command line, and no output file."""
    out = tmp_path / "o.pbsdf"
    for args, words in [(("fill", SPECTRALON, out, "--remove-theta-d", 95), ("spectralon_lowres.pbsdf", "[0, 90)")),
                        (("tabulate", "baek2018", out, "--param", "alpha=-1"), ("alpha = -1", "[0.005, 1]")),
                        (("fit", SPECTRALON, "baek2018", "--fix", "n=0.5"), ("spectralon_lowres.pbsdf", "n = 0.5"))]:
        r = cli(*args, check=False)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
        assert all(w in r.stderr for w in words) and not out.exists(), (args, r.stderr)
    for bad in ({"rho_d": float("nan")}, {"ks": -0.1}, {"n": 0.5}, {"k": 11.0}, {"alpha": "rough"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            T.tabulate("hyde2009", out, shape=(5, 4, 4), bands=[550.0], params=bad, progress=False)
    T.tabulate("hyde2009", out, shape=(5, 4, 4), bands=[550.0], params={"n": 0.5, "k": 2.0}, progress=False)  # a conductor
    shape = (5, 4, 4)
    m = np.full(shape + (2, 4, 4), 0.1, np.float32)
    m[..., 1, :, :] = np.nan
    p = tmp_path / "t.pbsdf"
    small_table(p, m, shape)
    with pytest.raises(ValueError, match="t.pbsdf: no measured bin to fill from at 550 nm"):
        T.fill(p, tmp_path / "f.pbsdf")


# --------------------------------------------------------------------- info

def test_info_reports_grids_sizes_and_counts(tmp_path):
    r = json.loads(cli("info", SPECTRALON, "--json").stdout)
    assert r["shape"] == [22, 9, 9, 5] and [g["implicit"] for g in r["grids"]] == [True, True, True, False]
    assert [g["spacing"] for g in r["grids"][:3]] == ["uniform", "uniform", "square"]
    assert r["bytes_in_memory"]["single"] == 22 * 9 * 9 * 5 * 16 * 4 and r["size_on_disk"] == SPECTRALON.stat().st_size
    assert all(b["zero_bins"] == 572 and b["nan_bins"] == 0 for b in r["per_band"])
    shape = (5, 4, 4)
    m = np.full(shape + (2, 4, 4), 0.1, np.float32)
    m[0, 0, 0, 1] = np.nan
    m[1, 1, 1, 1, 0, 0] = -0.5
    m[2, 2, 2, 0] = 0
    p = tmp_path / "t.pbsdf"
    small_table(p, m, shape)
    r = T.info(p)
    assert [(b["nan_bins"], b["zero_bins"], b["negative_m00_bins"]) for b in r["per_band"]] == [(0, 1, 0), (1, 0, 1)]
    assert not any(g["implicit"] for g in r["grids"])


def test_explicit_grids_make_the_builtin_read_a_gridless_file_right(tmp_path):
    require_variant("llvm_ad_spectral_polarized")
    out = tmp_path / "e.pbsdf"
    cli("explicit-grids", SPECTRALON, out)
    assert T.load(out).implicit == [False, False, False]
    wi, wo, _, _, _ = random_queries(3000, 11)
    keep = (wi[2] > 0.15) & (wo[2] > 0.15)
    wi, wo = wi[:, keep], wo[:, keep]
    from pbrdf_mitsuba.core import Bsdf

    ours = Bsdf(SPECTRALON).eval(wi, wo, np.full((4, wi.shape[1]), 550.0))[:, :, :, 0]
    builtin = models.mitsuba_eval({"type": "measured_polarized", "filename": str(out)}, wi, wo, 550.0)
    misread = models.mitsuba_eval({"type": "measured_polarized", "filename": str(SPECTRALON)}, wi, wo, 550.0)
    ref = np.abs(ours[:, 0, 0]).mean()
    assert np.abs(builtin - ours).max() / ref < 1e-3
    assert np.abs(misread[:, 0, 0] - ours[:, 0, 0]).mean() / ref > 0.05


# ------------------------------------------------------------------ tabulate

def _mitsuba_bases(m, a, b):
    """Table-frame matrices onto Mitsuba's bases, with the cosine (what eval returns)."""
    from reference import rotator, stokes_basis

    x1 = x2 = geometry.table_frame_x(a, b)
    r_in, r_out = rotator(-a, x1, stokes_basis(-a)), rotator(b, x2, stokes_basis(b))
    return r_out @ m @ np.transpose(r_in, (0, 2, 1)) * a[2][:, None, None]


@pytest.mark.parametrize("plugin,params,polarized", [
    ("roughconductor", {"material": "Au", "alpha": 0.3}, True),
    # Mitsuba 3.9's roughdielectric is not polarized: its eval is M00 only.
    ("roughdielectric", {"alpha": 0.3, "int_ior": 1.5}, False),
    ("pplastic", {"alpha": 0.3, "diffuse_reflectance": 0.4}, True),
])
def test_a_tabulated_mitsuba_bsdf_agrees_with_mitsubas_own(tmp_path, plugin, params, polarized):
    """All 16 entries on Mitsuba's Stokes bases, both transport modes, at
    random direction pairs: the tabulated BSDF (91 × 46 × 91 nodes) read
    through pbrdf against Mitsuba's own. Interpolation error: median below
    1e-3 of M00, 99th percentile below 3 % (roughconductor: 1.2e-4 and 2.4 %)."""
    require_variant("llvm_ad_spectral_polarized")
    from pbrdf_mitsuba.core import IMPORTANCE, RADIANCE, Bsdf

    d = {"type": plugin, **params}
    p = tmp_path / "t.pbsdf"
    T.tabulate(plugin, p, shape=(91, 46, 91), bands=[550.0], params=params, progress=False)
    wi, wo, _, _, _ = random_queries(4000, 3)
    keep = (wi[2] > 0.2) & (wo[2] > 0.2)
    wi, wo = wi[:, keep], wo[:, keep]
    b = Bsdf(p)
    for mode in (RADIANCE, IMPORTANCE):
        ours = b.eval(wi, wo, np.full((4, wi.shape[1]), 550.0), mode=mode)[..., 0]
        ref = models.mitsuba_eval(d, wi, wo, 550.0, importance=mode == IMPORTANCE)
        err = np.abs(ours - ref) / np.maximum(np.abs(ref[:, :1, :1]), 1e-3 * np.abs(ref[:, 0, 0]).max())
        assert np.median(err) < 1e-3 and np.percentile(err, 99) < 0.03, (mode, np.median(err), np.percentile(err, 99))
        # Polarized ones have entries that change with the bases: the test sees them.
        assert (np.abs(ref[:, 1:, 1:]).max() > 0.01 * np.abs(ref[:, 0, 0]).max()) == polarized


def test_a_sphere_renders_alike_with_the_tabulated_and_the_analytic_conductor(tmp_path):
    """Direct light only (a point light, no BSDF sampling): both renders see
    the same camera rays, so they differ only by the table's interpolation.
    A constant complex index keeps the bands' spectral interpolation exact."""
    require_variant("llvm_ad_spectral_polarized")
    import mitsuba as mi

    params = {"eta": 0.4, "k": 2.6, "alpha": 0.35}
    p = tmp_path / "c.pbsdf"
    T.tabulate("roughconductor", p, shape=(91, 46, 91), params=params, progress=False)

    def render(bsdf):
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "stokes", "integrator": {"type": "direct", "emitter_samples": 1,
                                                                              "bsdf_samples": 0}},
            "sensor": {"type": "orthographic", "to_world": mi.ScalarTransform4f().look_at([0, 0, 5], [0, 0, 0], [0, 1, 0])
                       @ mi.ScalarTransform4f().scale([1.05, 1.05, 1]),
                       "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent", "sample_count": 4}},
            "light": {"type": "point", "position": [4, 1, 1.5], "intensity": {"type": "uniform", "value": 30.0}},
            "s": {"type": "sphere", "bsdf": bsdf}})
        return np.array(mi.render(scene, seed=1))

    ours = render({"type": "pbrdf", "filename": str(p)})
    ref = render({"type": "roughconductor", **params})
    assert ours.shape[-1] == 15  # R, G, B, then S0..S3 as RGB triplets
    s0 = ref[..., 3:6].mean()
    assert ref[..., 3].max() > 0.1 and np.abs(ref[..., 6:12]).max() > 0.03 * ref[..., 3].max()  # linear polarization
    for k in range(3, 15):  # measured: ≤ 1.3e-3 for S0, ≤ 1.3e-4 for S1..S3
        err = np.abs(ours[..., k] - ref[..., k]).mean() / s0
        assert err < (5e-3 if k < 6 else 1e-3), (k, err)


def test_hyde_specular_term_matches_mitsubas_beckmann_conductor():
    """At near-normal directions (where both shadowing terms are 1): the
    Fresnel matrix's handedness and the lobe's normalization agree with Mitsuba."""
    require_variant("llvm_ad_spectral_polarized")
    d = {"type": "roughconductor", "distribution": "beckmann", "alpha": 0.3, "eta": 0.43, "k": 2.45}
    wi, wo, _, _, _ = random_queries(4000, 5)
    keep = (wi[2] > 0.8) & (wo[2] > 0.8)
    wi, wo = wi[:, keep], wo[:, keep]
    ref = models.mitsuba_eval(d, wi, wo, 550.0)
    ours = _mitsuba_bases(models.hyde2009(wo, wi, ks=1.0, alpha=0.3, n=0.43, k=2.45), wo, wi)
    assert np.abs(ours - ref).max() / np.abs(ref[:, 0, 0]).min() < 2e-3


def test_baek_diffuse_polarization_matches_mitsubas_pplastic():
    """Mitsuba's pplastic implements Baek et al. 2018: the polarized diffuse
    part (entries M10, M20, M01, M02 relative to M00) agrees in sign and size."""
    require_variant("llvm_ad_spectral_polarized")
    d = {"type": "pplastic", "alpha": 0.2, "diffuse_reflectance": 0.5, "specular_reflectance": 1.0, "int_ior": 1.5}
    wi, wo, _, _, _ = random_queries(4000, 5)
    mirror = (wi[0] * wo[0] + wi[1] * wo[1]) / np.hypot(wi[0], wi[1]) / np.hypot(wo[0], wo[1])
    keep = (wi[2] > 0.2) & (wo[2] > 0.2) & (mirror > -0.5)  # away from the specular lobe
    wi, wo = wi[:, keep], wo[:, keep]
    ref = models.mitsuba_eval(d, wi, wo, 550.0)
    ours = _mitsuba_bases(models.baek2018(wo, wi, ks=1.0, alpha=0.2, n=1.5, rho_d=0.5), wo, wi)
    for i, j in [(1, 0), (2, 0), (0, 1), (0, 2)]:
        a, b = ours[:, i, j] / ours[:, 0, 0], ref[:, i, j] / ref[:, 0, 0]
        big = np.abs(b) > 0.01
        assert np.mean(np.sign(a[big]) == np.sign(b[big])) > 0.99
        assert np.median(np.abs(a - b)) < 0.005, (i, j)
    assert np.median(np.abs(ours[:, 0, 0] - ref[:, 0, 0]) / ref[:, 0, 0]) < 0.05


# ------------------------------------------------------------------------ fit

def test_fit_recovers_the_parameters_of_a_tabulated_model(tmp_path):
    truth = {"ks": 0.3, "alpha": 0.18, "n": 1.6, "rho_d": 0.45}
    p = tmp_path / "b.pbsdf"
    T.tabulate("baek2018", p, shape=(25, 16, 24), bands=[450.0, 550.0], params=truth, progress=False)
    r = T.fit(p, "baek2018", bands=[550.0], progress=False)["per_band"][0]
    for k, v in truth.items():
        assert r["parameters"][k] == pytest.approx(v, rel=0.01), (k, r["parameters"])
    assert r["relative_rmse"] < 1e-3


def test_a_conductor_fit_recovers_gold_and_reports_what_it_left_at_a_bound(tmp_path):
    """hyde2009 with gold's index at 550 nm (n = 0.43 below 1, k = 2.45) and
    no diffuse term: the fit recovers n (it was held above 1 and reported
    n = 1 as if fitted), leaves rho_d at its lower bound 0 and says so, and
    gives standard errors for the parameters inside their ranges only."""
    truth = {"ks": 1.0, "alpha": 0.2, "n": 0.43, "k": 2.45, "rho_d": 0.0, "rho_v": 0.0}
    p = tmp_path / "au.pbsdf"
    T.tabulate("hyde2009", p, shape=(19, 12, 12), bands=[550.0], params=truth, progress=False)
    b = T.fit(p, "hyde2009", conductor=True, progress=False)["per_band"][0]
    for k in ("ks", "alpha", "n", "k"):
        assert b["parameters"][k] == pytest.approx(truth[k], rel=1e-4), (k, b["parameters"])
        assert b["standard_errors"][k] > 0
    assert b["at_bound"]["rho_d"] == "lower" and b["parameters"]["rho_d"] == 0.0 and b["standard_errors"]["rho_d"] is None
    assert set(b["at_bound"]) <= {"rho_d", "rho_v"} and b["parameters"]["rho_v"] < 1e-6
    assert b["converged"] and b["ranges"]["n"] == [0.01, 10.0] and b["relative_rmse"] < 1e-4


def test_a_fit_that_runs_to_the_end_of_a_range_stops_there_and_says_so(tmp_path):
    """An ideal mirror (a conductor with k → ∞: |rs| = |rp| = 1, retardance
    π) drives hyde2009's index out of any range: the fit stays in range (it
    overflowed the complex index, a traceback) and names, in text and JSON,
    the parameters it left at a bound."""
    shape = (13, 10, 12)
    grids = [g.astype(np.float64) for g in tensor_file.kaist_grids(*shape)] + [np.array([450.0])]
    p = tmp_path / "mirror.pbsdf"
    small_table(p, models.tabulate_analytic("hyde2009", grids, [{"ks": 1.0, "alpha": 0.2, "n": 1.0, "k": 1e6}]), shape)
    b = json.loads(cli("fit", p, "hyde2009", "--conductor", "--json").stdout)["per_band"][0]
    assert b["at_bound"]["k"] == "upper" and b["parameters"]["k"] == models.RANGES["k"][1]
    assert all(lo <= b["parameters"][k] <= hi for k, (lo, hi) in b["ranges"].items()) and b["converged"]
    assert all((b["standard_errors"][k] is None) == (k in b["at_bound"]) for k in b["ranges"])
    text = cli("fit", p, "hyde2009", "--conductor").stdout
    assert "k 10 (at its upper bound)" in text and "converged in" in text and " ± " in text


def test_standard_errors_match_the_scatter_of_fits_to_noisy_tables(tmp_path):
    """Eight fits of baek2018 to one tabulated model plus independent noise
    (0.01, about 7 % of the diffuse M00): the estimates scatter as the
    standard errors say, within a factor of 2 (measured 0.96–1.15; the
    estimate that ignores the weights' effect on the noise is 3× off for ks)."""
    from pbrdf_mitsuba.table import fitting

    truth = {"ks": 0.3, "alpha": 0.18, "n": 1.6, "rho_d": 0.45}
    p = tmp_path / "b.pbsdf"
    T.tabulate("baek2018", p, shape=(13, 9, 12), bands=[550.0], params=truth, progress=False)
    t = T.load(p)
    rng = np.random.default_rng(1)
    lit = t.m[..., :1, :1] != 0
    fits = [fitting.fit_band("baek2018", dataclasses.replace(t, m=t.m + (0.01 * rng.normal(size=t.m.shape) * lit)
                                                             .astype(np.float32)), 0) for _ in range(8)]
    est = np.array([[f["parameters"][k] for k in truth] for f in fits])
    se = np.array([[f["standard_errors"][k] for k in truth] for f in fits]).mean(0)
    ratio = est.std(0, ddof=1) / se
    assert ((0.5 < ratio) & (ratio < 2)).all(), ratio
    assert (np.abs(est.mean(0) - list(truth.values())) < 3 * se).all()


def test_fit_of_real_spectralon_and_its_figure(tmp_path):
    out = tmp_path / "fit.png"
    r = json.loads(cli("fit", SPECTRALON, "baek2018", "--bands", "550", "--png", out, "--json").stdout)
    b = r["per_band"][0]
    hy = T.fit(SPECTRALON, "hyde2009", bands=[550.0], progress=False)["per_band"][0]
    # Spectralon is diffuse, with the diffuse polarization only Baek et al. 2018 model.
    assert 0.4 < b["parameters"]["rho_d"] < 0.8 and b["relative_rmse"] < 0.2
    assert b["relative_rmse"] < hy["relative_rmse"]
    assert hy["parameters"]["k"] == 0.0
    assert out.read_bytes().startswith(b"\x89PNG")


# ----------------------------------------------------------------------- look

def test_look_at_a_lambertian_table_is_exact_and_unpolarized(tmp_path):
    from pbrdf_mitsuba.table import look

    shape = (9, 9, 9)
    m = np.zeros(shape + (2, 4, 4), np.float32)
    m[..., 0, 0] = 0.8 / np.pi
    p = tmp_path / "lambert.pbsdf"
    small_table(p, m, shape)
    mm, g = look.sphere_mueller(p, 48, 40.0, 450.0)
    s = mm[..., :, 0]
    n = g["n"].reshape(3, 48, 48)
    cos = np.maximum((n * g["to_light"][:, :1, None]).sum(0), 0)
    lit = g["lit"]
    assert np.abs(s[..., 0][lit] - 0.8 / np.pi * cos[lit]).max() < 1e-5
    assert np.abs(s[..., 1:][lit]).max() < 1e-6
    st = look.look(p, tmp_path / "l.png", 40.0, 450.0, 48, filters=True)
    assert all(v["mean_abs_difference"] < 1e-6 for v in st["filters"].values())


def test_look_shows_diffuse_polarization_parallel_to_the_exit_plane(tmp_path):
    """Polarized diffuse reflection (baek2018, no specular lobe) lit from near
    the camera: at the sphere's right limb the light leaves polarized in the
    plane of exitance, which there is horizontal (AoLP ≈ 0°), and at the
    top limb vertical (AoLP ≈ 90°)."""
    from pbrdf_mitsuba.table import look

    p = tmp_path / "d.pbsdf"
    T.tabulate("baek2018", p, shape=(37, 24, 24), bands=[550.0], params={"ks": 0.0, "rho_d": 0.7, "n": 1.5},
               progress=False)
    mm, g = look.sphere_mueller(p, 64, 10.0, 550.0)
    s = mm[..., :, 0]
    aolp = np.degrees(0.5 * np.arctan2(s[..., 2], s[..., 1]))
    dop = np.hypot(s[..., 1], s[..., 2]) / np.maximum(s[..., 0], 1e-12)
    right, top = (32, 60), (3, 32)
    assert dop[right] > 0.05 and dop[top] > 0.05 and dop[32, 32] < 0.01
    assert abs(aolp[right]) < 5 and abs(abs(aolp[top]) - 90) < 5
    r = json.loads(cli("look", SPECTRALON, "--light", 118, "--band", 550, "--out", tmp_path / "s.png", "--filters",
                       "--json").stdout)
    assert r["lit_pixels"] > 1000 and 0 < r["dop_mean"] < 0.5 and set(r["filters"]) == set(look.FILTERS)
    # A band outside the table's is clamped, and the summary says so.
    out = cli("look", SPECTRALON, "--band", 700, "--out", tmp_path / "t.png").stdout
    assert "warning" in out and "650 nm band is used" in out
    png = (tmp_path / "s.png").read_bytes()
    assert png.startswith(b"\x89PNG")


def test_a_long_fill_says_how_far_it_is_in_a_log(tmp_path):
    """A fill of large holes, its standard error a log file (not a
    terminal): lines of their own (no carriage returns) with the iterations,
    the residual against the tolerance and an estimate of what is left,
    then the time it took (it used to print one growing line of "running,
    N s" only)."""
    g = tensor_file.kaist_grids(181, 91, 91)
    m = np.zeros((181, 91, 91, 1, 4, 4), np.float32)
    m[..., 0, 0] = 1.0 + np.sin(np.arange(181) / 9.0)[:, None, None, None]
    m[..., 1, 2] = np.cos(np.arange(91) / 7.0)[None, :, None, None]
    m[:, 1:80] = np.nan
    tensor_file.write(tmp_path / "holes.pbsdf", {"phi_d": g[0][None], "theta_d": g[1][None], "theta_h": g[2][None],
                                                 "wvls": np.array([550], np.uint16), "M": m})
    import os

    r = subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.table", "fill", str(tmp_path / "holes.pbsdf"),
                        str(tmp_path / "f.pbsdf"), "--tol", "1e-7"], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PBRDF_PROGRESS_INTERVAL": "0.1"})
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert "\r" not in r.stderr and lines[-1].startswith("fill: done in"), r.stderr
    its = [line for line in lines if "iteration " in line]
    assert len(its) >= 2 and all("largest distance from the neighbours' mean" in line and "(tolerance 1e-07)" in line
                                 for line in its), r.stderr
    assert any("iterations (" in line and "s) left" in line for line in its), r.stderr
    assert np.isfinite(tensor_file.read(tmp_path / "f.pbsdf")["M"]).all()
