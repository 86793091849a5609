"""The render checks scene authors gate their changes on
(pbrdf_mitsuba.testing) cannot be passed by a broken render and do not fail
a correct one: non-finite values fail, small global shifts of a light or an
albedo fail, re-renders with other seeds and renders that only sample
differently pass, renders of another colour mode are refused before
rendering, failures summarize the image, count the failed tests and write
difference images, and scenes without the stokes integrator and mono
renders are checked against the reference's s0."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

import mitsuba as mi
from conftest import ROOT, require_variant
from pbrdf_mitsuba import testing

pytest_plugins = ["pbrdf_mitsuba.testing", "pytester"]

SCENE = ROOT / "scenes" / "sphere.xml"
REF = ROOT / "scenes" / "references" / "sphere.npz"
VARIANT = "scalar_spectral_polarized"


@pytest.fixture(scope="module")
def passes():
    require_variant(VARIANT)
    ref = testing.Reference.load(REF)
    imgs, channels = testing.render_passes(SCENE, VARIANT, 8, ref.spp, ref.res, seed=7)
    return ref, imgs, channels


def test_a_rerender_with_other_seeds_passes(passes):
    ref, imgs, channels = passes
    c = testing.compare(imgs, ref.spp, ref, channels=channels)
    assert c.ok, c
    # Pixel channels and block means at three scales are all tested.
    assert c.n_tests == 12 * (32 * 32 + 1 + 16 + 64)


def test_non_finite_values_fail_naming_where(passes):
    ref, imgs, channels = passes
    bad = imgs.copy()
    bad[3, 5, 7, 4] = np.nan
    c = testing.compare(bad, ref.spp, ref, channels=channels)
    assert not c.ok and "(y, x) = (5, 7) S1.G" in str(c) and "NaN" in str(c), c
    bad[3, 5, 7, 4] = np.inf
    assert not testing.compare(bad, ref.spp, ref, channels=channels).ok


@pytest.mark.parametrize("param, value", [("light", "12.24"), ("albedo", "0.408")])
def test_a_two_percent_change_fails_naming_the_channel(param, value, render_check, tmp_path):
    """A 2 % brighter light or ground: per-pixel tests alone miss it; the
    whole-image and block means see it. The message names channels with
    test and reference values; difference images are written."""
    require_variant(VARIANT)
    with pytest.raises(AssertionError) as e:
        render_check("../scenes/sphere.xml", "../scenes/references/sphere.npz", VARIANT, **{param: value})
    msg = str(e.value)
    assert "mean of whole image S0.R: test" in msg and "vs reference" in msg, msg
    assert (tmp_path / f"sphere-{VARIANT}-diff.exr").exists() and (tmp_path / f"sphere-{VARIANT}-z.png").exists()


def test_a_failure_summarizes_the_image_and_counts_failures_by_kind_and_channel(passes):
    """S0 1 % brighter: the whole image's change per channel in %, the
    failed tests counted per kind and channel, the worst by |z| first."""
    ref, imgs, channels = passes
    brighter = imgs.copy()
    brighter[..., :3] *= 1.01
    c = testing.compare(brighter, ref.spp, ref, channels=channels)
    msg = str(c)
    assert not c.ok
    shift = {ch: 100 * (t - r) / r for ch, t, r, _ in c.whole_image if ch.startswith("S0")}
    for ch, pct in shift.items():
        assert 0.7 < pct < 1.3 and f"{ch} {pct:+.2f} %" in msg, msg
    assert "mean of whole image: S0." in msg and "S0.R 1" in msg, msg
    z = [abs(f[-1]) for f in c.failures]
    assert z == sorted(z, reverse=True) and len(z) == c.n_failed
    assert f"(z = {c.failures[0][-1]:+.1f})" in msg.split("worst:")[1].splitlines()[1]


def test_a_failure_writes_channels_named_as_rendered_and_a_z_map_marking_failed_blocks(passes, tmp_path):
    """One 8 × 8 block 2 % brighter: the EXR's channels are the render's
    (S0.R …), and the z map outlines exactly that block in cyan above a
    colour bar from black to white."""
    ref, imgs, channels = passes
    changed = imgs.copy()
    changed[:, 8:16, 16:24, :3] *= 1.02
    c = testing.compare(changed, ref.spp, ref, channels=channels)
    assert {b for b, *_ in c.failed_blocks} <= {8, 4} and (8, 1, 2) in c.failed_blocks, c
    exr, png = testing.write_difference(tmp_path / "sphere", changed, ref, channels, c)
    b = mi.Bitmap(exr)
    assert [b.struct_()[i].name for i in range(b.channel_count())] == channels
    assert np.allclose(np.array(b)[10, 20, 0], changed[:, 10, 20, 0].mean() - ref.mean[10, 20, 0], atol=1e-6)
    img = np.array(mi.Bitmap(png))
    up = img.shape[1] // 32
    ys, xs = np.nonzero(np.all(img == (0, 230, 255), -1))
    assert xs.min() == 16 * up and xs.max() == 24 * up - 1 and ys.max() - ys.min() == 8 * up - 1
    rows = img.astype(int)
    bar = (np.diff(rows, axis=1) >= 0).all(axis=(1, 2)) & (rows[:, 0] == 0).all(-1) & (rows[:, -1] == 255).all(-1)
    assert bar.any() and np.nonzero(bar)[0].min() > ys.max()


def test_pytest_shows_the_message_not_the_helpers_source(pytester):
    """The fixture and check_render hide their frames from pytest's
    traceback: a failure shows the test's line and the message only."""
    require_variant(VARIANT)
    pytester.makepyfile(f"""
        pytest_plugins = ["pbrdf_mitsuba.testing"]

        def test_brighter(render_check):
            render_check({str(SCENE)!r}, {str(REF)!r}, {VARIANT!r}, light="13")
    """)
    out = pytester.runpytest_inprocess("-p", "no:cacheprovider").stdout.str()
    assert "1 failed" in out and "mean of whole image" in out, out
    assert "raise AssertionError" not in out and "def check(" not in out, out


def test_paths_are_relative_to_the_test_file(render_check):
    require_variant(VARIANT)
    assert render_check("../scenes/sphere.xml", "../scenes/references/sphere.npz", VARIANT).ok


def test_a_missing_reference_says_how_to_make_it(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"none\.npz: no such render reference.*regenerate"):
        testing.Reference.load(tmp_path / "none.npz")


class _Rendered(Exception):
    pass


def test_another_colour_mode_is_refused_before_rendering(monkeypatch):
    """RGB, spectral and mono renders of one scene differ in expectation: a
    check in another colour mode than the reference's says which two differ
    and renders nothing; RGB against spectral is allowed on request."""
    def render(*args, **kwargs):
        raise _Rendered

    monkeypatch.setattr(testing, "render_passes", render)
    with pytest.raises(ValueError, match=r"sphere\.npz was rendered in scalar_spectral_polarized \(spectral colour\)"
                                         r", this check renders in scalar_rgb \(rgb colour\)"):
        testing.check_render(SCENE, REF, "scalar_rgb")
    rgb = dataclasses.replace(testing.Reference.load(REF), variant="scalar_rgb")
    with pytest.raises(ValueError, match=r"in scalar_rgb \(rgb colour\), this check renders in scalar_spectral "):
        testing.check_render(SCENE, rgb, "scalar_spectral")
    with pytest.raises(ValueError, match=r"\(mono colour\)"):
        testing.check_render(SCENE, REF, "llvm_ad_mono_polarized")
    with pytest.raises(_Rendered):
        testing.check_render(SCENE, rgb, "scalar_spectral", across_colour_modes=True)


def test_mono_renders_are_checked_against_a_mono_stokes_reference(tmp_path):
    """Mono Stokes channels hold Y in every colour slot: a mono render's Y is
    checked against S0.R, and passes; a brighter light fails."""
    require_variant("llvm_ad_mono_polarized")
    ref = testing.make_reference(SCENE, "llvm_ad_mono_polarized", passes=16, spp=32, res=16)
    assert ref.channels == testing.STOKES_CHANNELS
    c = testing.check_render(SCENE, ref, "llvm_ad_mono", passes=8)
    assert c.n_tests == 16 * 16 + 1 + 4 + 16, c
    with pytest.raises(AssertionError, match=r"mean of whole image Y"):
        testing.check_render(SCENE, ref, "llvm_ad_mono", passes=8, light="13", output_dir=tmp_path)


def test_scenes_without_the_stokes_integrator_are_checked_in_rgb(tmp_path):
    """In a polarized variant, a scene without ``stokes`` gives an RGB
    reference (never an empty one), and a check against it passes; a wrong
    render fails."""
    require_variant(VARIANT)
    scene = tmp_path / "plain.xml"
    xml = SCENE.read_text().replace('<integrator type="stokes">', "").replace(
        "</integrator>\n    </integrator>", "</integrator>")
    scene.write_text(xml.replace("data/spectralon_lowres.pbsdf", str(ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf")))
    ref = testing.make_reference(scene, VARIANT, passes=16, spp=32, res=16)
    assert ref.channels == ["R", "G", "B"] and ref.mean.shape == (16, 16, 3) and ref.mean.mean() > 0.05
    assert testing.check_render(scene, ref, VARIANT, passes=8).ok
    with pytest.raises(AssertionError, match=r"(?s)FAILED.*mean of (whole image|\d+×\d+ px blocks)"):
        testing.check_render(scene, ref, VARIANT, passes=8, light="13", output_dir=tmp_path)


@pytest.fixture(scope="module")
def rough_gold(tmp_path_factory):
    """A rough gold sphere (Mitsuba's roughconductor, α 0.3, tabulated) and
    its reference with the scene's default sampling (alpha_sample 0.6)."""
    require_variant(VARIANT)
    table = tmp_path_factory.mktemp("rough_gold") / "gold.pbsdf"
    subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.table", "tabulate", "roughconductor", str(table),
                    "--param", "alpha=0.3", "--param", "material=Au", "--shape", "24,16,32"],
                   check=True, capture_output=True)
    return str(table), testing.make_reference(SCENE, VARIANT, table=str(table))


# Seeds whose checks failed while block means were tested with a pooled
# variance (the reference's, as it has 64 passes to the check's 8).
SAMPLING_SEEDS = (400, 500, 900)


def test_a_sampling_only_change_passes_and_a_real_change_still_fails(rough_gold):
    """alpha_sample 0.02 instead of 0.6 on a rough conductor: the same
    expected image with three times the variance of the whole image's mean.
    Checks with the seeds where a pooled variance failed pass; a 5 % brighter
    light under the same sampling change fails (+2 % moves this image's
    mean by 0.5 %, below what 8 passes resolve at this noise)."""
    table, ref = rough_gold
    for seed in SAMPLING_SEEDS:
        imgs, channels = testing.render_passes(SCENE, VARIANT, 8, ref.spp, ref.res, seed=seed, table=table,
                                                alpha="0.02")
        c = testing.compare(imgs, ref.spp, ref, channels=channels)
        assert c.ok, f"seed {seed}: {c}"
    imgs, channels = testing.render_passes(SCENE, VARIANT, 8, ref.spp, ref.res, seed=SAMPLING_SEEDS[0], table=table,
                                            alpha="0.02", light="12.6")
    c = testing.compare(imgs, ref.spp, ref, channels=channels)
    assert not c.ok and "mean of whole image" in {f[0] for f in c.failures}, c
