"""The render checks scene authors gate their changes on
(pbrdf_mitsuba.testing) cannot be passed by a broken render: non-finite
values fail, small global shifts of a light or an albedo fail, re-renders
with other seeds pass, failures name the channel and write difference
images, and scenes without the stokes integrator are checked in RGB."""

import numpy as np
import pytest

from conftest import ROOT, require_variant
from pbrdf_mitsuba import testing

pytest_plugins = ["pbrdf_mitsuba.testing"]

SCENE = ROOT / "scenes" / "sphere.xml"
REF = ROOT / "scenes" / "references" / "sphere.npz"
VARIANT = "scalar_spectral_polarized"


@pytest.fixture(scope="module")
def passes():
    require_variant(VARIANT)
    ref = testing.Reference.load(REF)
    imgs, channels = testing._render_passes(SCENE, VARIANT, 8, ref.spp, ref.res, seed=7)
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


def test_paths_are_relative_to_the_test_file(render_check):
    require_variant(VARIANT)
    assert render_check("../scenes/sphere.xml", "../scenes/references/sphere.npz", VARIANT).ok


def test_a_missing_reference_says_how_to_make_it(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"none\.npz: no such render reference.*regenerate"):
        testing.Reference.load(tmp_path / "none.npz")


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
    with pytest.raises(AssertionError, match=r"(?s)FAILED.*mean of (whole image|block)"):
        testing.check_render(scene, ref, VARIANT, passes=8, light="13", output_dir=tmp_path)
