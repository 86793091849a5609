"""Whole renders: the scene regression of every scene in scenes/ (per-pixel
z-test against its stored reference, Šidák-corrected), render parity with
the built-in, and unpolarized/RGB variants against s0 of the polarized
reference."""

import gc
import re

import numpy as np
import pytest

import mitsuba as mi
import pbrdf_mitsuba
from conftest import ROOT, require_variant
from pbrdf_mitsuba import testing

SCENES = sorted((ROOT / "scenes").glob("*.xml"))
REFS = ROOT / "scenes" / "references"


def test_every_scene_has_a_reference():
    assert SCENES
    for s in SCENES:
        assert (REFS / f"{s.stem}.npz").exists(), f"run: python -m pbrdf_mitsuba.testing regenerate {s}"


@pytest.mark.parametrize("variant", ["scalar_spectral_polarized", "llvm_ad_spectral_polarized",
                                     "scalar_spectral", "scalar_rgb", "llvm_ad_rgb"])
@pytest.mark.parametrize("scene", SCENES, ids=lambda p: p.stem)
def test_scene_regression(scene, variant):
    """Polarized variants: s0..s3; unpolarized ones: their intensity against
    s0; RGB ones against the spectral reference (the scenes' other spectra
    are flat, so the expectations agree)."""
    require_variant(variant)
    c = testing.check_render(scene, REFS / f"{scene.stem}.npz", variant, passes=8, spp=32, across_colour_modes=True)
    print(variant, scene.stem, c)


def test_render_parity_with_builtin(tables):
    """Built-in and pbrdf on the same table at equal spp: each matches the
    high-spp reference within noise, and they match each other."""
    require_variant("scalar_spectral_polarized")
    scene = ROOT / "scenes" / "sphere.xml"
    ref = testing.Reference.load(REFS / "sphere.npz")
    kw = dict(passes=8, spp=32, res=ref.res, table=str(tables["spectralon"]))
    ours, _ = testing.render_passes(scene, "scalar_spectral_polarized", **kw)
    builtin, channels = testing.render_passes(scene, "scalar_spectral_polarized", bsdf="measured_polarized", **kw)
    for name, imgs in (("pbrdf", ours), ("measured_polarized", builtin)):
        c = testing.compare(imgs, 32, ref)
        assert c.ok, f"{name}: {c}"
    as_ref = testing.Reference.from_passes(builtin, channels, 32, "builtin")
    c = testing.compare(ours, 32, as_ref)
    assert c.ok, f"pbrdf vs built-in: {c}"
    # The comparison has power: the sphere's s1, s2 are clearly non-zero.
    sphere = np.abs(ref.mean[..., 3:9]).max()
    assert sphere > 10 * np.sqrt(ref.var[..., 3:9].max() / ref.passes)


def test_a_wrong_render_fails_the_check():
    """The z-test has power: it detects a change of the sphere's
    radiance by 30 %, and a flipped s2 (a Stokes frame convention error)."""
    require_variant("scalar_spectral_polarized")
    scene = ROOT / "scenes" / "sphere.xml"
    ref = testing.Reference.load(REFS / "sphere.npz")
    imgs, _ = testing.render_passes(scene, "scalar_spectral_polarized", passes=8, spp=32, res=ref.res)
    mask = np.zeros(imgs.shape[1:3], bool)
    mask[ref.res // 4: ref.res // 2, ref.res // 3: 2 * ref.res // 3] = True  # the sphere
    assert testing.compare(imgs, 32, ref).ok
    brighter = imgs.copy()
    brighter[:, mask] *= 1.3
    assert not testing.compare(brighter, 32, ref).ok
    flipped = imgs.copy()
    flipped[..., 6:9] *= -1
    assert not testing.compare(flipped, 32, ref).ok


def _with_bsdf_strings(xml: str, **bsdf_params) -> str:
    """scenes/sphere.xml's text with extra string parameters of its pbrdf BSDF."""
    extra = "".join(f'<string name="{k}" value="{v}"/>' for k, v in bsdf_params.items())
    xml, n = re.subn(r'(<float name="alpha_sample" value="\$alpha" ?/>)', lambda m: m.group(1) + extra, xml)
    assert n == 1
    return xml


def test_batch_path_recording_is_refused_with_instructions():
    """The batch path evaluates on the host: recording it symbolically fails
    with the flags to set; pbrdf_mitsuba.render() sets them."""
    require_variant("llvm_ad_spectral_polarized")
    mi.file_resolver().append(str(ROOT / "scenes"))
    scene = mi.load_string(_with_bsdf_strings((ROOT / "scenes" / "sphere.xml").read_text(), jit_path="batch"),
                           res=8, spp=1)
    with pytest.raises(Exception) as info:
        mi.render(scene)
    chain, e = [], info.value
    while e is not None:
        chain.append(str(e))
        e = e.__cause__ or e.__context__
    assert any("dr.JitFlag.SymbolicLoops, False" in m and "dr.JitFlag.SymbolicCalls, False" in m
               and "pbrdf_mitsuba.render" in m for m in chain), chain
    assert np.isfinite(np.array(pbrdf_mitsuba.render(scene))).all()
    # While that batch-path BSDF is alive, Dr.Jit traces it in every symbolic
    # render, even of another scene: pbrdf_mitsuba.render() falls back then.
    other = mi.load_file(str(ROOT / "scenes" / "sphere.xml"), res=8, spp=1)
    with pytest.raises(RuntimeError):
        mi.render(other)
    assert np.isfinite(np.array(pbrdf_mitsuba.render(other))).all()
    del scene, info, e
    gc.collect()
    assert np.isfinite(np.array(mi.render(other))).all()


def test_only_the_batch_refusal_is_retried(monkeypatch):
    """Any other failure of a symbolic render (out of memory, a changed file,
    an interrupt) is raised at once, not paid for with a second render."""
    require_variant("llvm_ad_rgb")
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("out of memory")

    monkeypatch.setattr(mi, "render", failing)
    with pytest.raises(RuntimeError, match="out of memory"):
        pbrdf_mitsuba.render(None)
    assert len(calls) == 1


@pytest.mark.parametrize("variant", ["llvm_ad_spectral_polarized", "llvm_ad_rgb"])
def test_symbolic_and_batch_renders_agree(variant):
    """The default symbolic render (a plain mi.render) and the batch path,
    same seed: the same image up to float summation order."""
    require_variant(variant)
    mi.file_resolver().append(str(ROOT / "scenes"))
    xml = (ROOT / "scenes" / "sphere.xml").read_text()
    if not mi.is_polarized:
        xml = pbrdf_mitsuba.without_stokes(ROOT / "scenes" / "sphere.xml")
    symbolic = np.array(mi.render(mi.load_string(xml, res=32, spp=16), seed=3))
    batch = np.array(pbrdf_mitsuba.render(mi.load_string(_with_bsdf_strings(xml, jit_path="batch"), res=32, spp=16),
                                          seed=3))
    assert np.abs(symbolic - batch).max() <= 1e-4 * np.abs(batch).max()
