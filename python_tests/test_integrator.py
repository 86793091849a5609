"""``polarized_prb``, the package's path replay integrator: gradients in
spectral polarized variants (where Mitsuba's ``prb`` stops) against central
finite differences for the light, the geometry and the table, through the
rig's optics (polarizers and quarter-wave plates), where the order of the
Mueller products matters, and from the Stokes channels; equal to ``prb``
without polarization; images and Stokes channels equal to ``volpath``'s
(and the ``stokes`` integrator's); refusals. The rig rendered with it is
checked against the recording in test_rig.py (both acquisition modes)."""

import drjit as dr
import numpy as np
import pytest

import mitsuba as mi
from conftest import require_variant
from test_gradients import AD, BOTH, position_gradient, scene_dict, table_gradient_check

PRB = {"type": "polarized_prb", "max_depth": 3}


def prb_scene(bsdf: dict, fov: float = 30, integrator: dict = PRB, **extra) -> dict:
    d = scene_dict(bsdf, polarized=False, fov=fov)
    d["integrator"] = integrator
    d.update(extra)
    return d


def polarizer_sheets(camera: bool = True) -> dict:
    """The rig's optics: in front of the light a polarizer, then a
    quarter-wave plate (crossed by light sampling); in front of the camera a
    quarter-wave plate, then a polarizer (null vertices whose Mueller
    product multiplies the adjoint). Their products are not symmetric, so a
    product taken in the wrong order, or transposed, changes the result."""
    T = mi.ScalarTransform4f
    light = np.array([1.5, 1.0, 3.0])

    def sheet(to_world, kind, theta):
        bsdf = {"type": kind, "theta": {"type": "uniform", "value": theta}}
        if kind == "retarder":
            bsdf["delta"] = {"type": "uniform", "value": 90.0}
        return {"type": "rectangle", "to_world": to_world, "bsdf": bsdf}

    def facing_sphere(f):
        return T().look_at(origin=(f * light).tolist(), target=[0, 0, 0], up=[0, 1, 0]).scale(0.3)

    sheets = {"light_polarizer": sheet(facing_sphere(0.9), "polarizer", 70.0),
              "light_retarder": sheet(facing_sphere(0.86), "retarder", 25.0)}
    if camera:
        sheets["camera_retarder"] = sheet(T().translate([0, 0, 3.1]).scale(0.5), "retarder", 20.0)
        sheets["camera_polarizer"] = sheet(T().translate([0, 0, 3.3]).scale(0.5), "polarizer", 30.0)
    return sheets


@pytest.mark.parametrize("key", ["light.position", "ball.to_world"])
def test_light_and_geometry_gradients_match_finite_differences(key, tables):
    """Spectral polarized, the measured Spectralon table, forward and
    reverse mode. The camera sees only the sphere's interior (fov 8°), so
    no visible edge moves."""
    require_variant(AD + "spectral_polarized")
    scene = mi.load_dict(prb_scene({"type": "pbrdf", "filename": str(tables["spectralon"])}, fov=8))
    ad, fd = position_gradient(scene, BOTH, key)
    assert abs(fd) > 0
    for mode, g in ad.items():
        assert g == pytest.approx(fd, rel=0.01), f"{key}: {mode} {g:.6g}, finite difference {fd:.6g}"


def test_table_gradient_through_the_rigs_optics_matches_finite_differences(tables):
    """Spectral polarized, the specular table behind the rig's optics: the
    gradient reaches `data` through the camera's sheets (null vertices) and
    light sampling through the light's, for each Mueller entry the render
    weighs (an M00 alone would not see a transposed adjoint: its row and
    column of the throughput share one element)."""
    require_variant(AD + "spectral_polarized")
    bsdf = {"type": "pbrdf", "filename": str(tables["specular"])}
    scene = mi.load_dict(prb_scene(bsdf, **polarizer_sheets()))
    plain = mi.load_dict(prb_scene(bsdf))
    with dr.suspend_grad():  # the sheets are there, and transmit
        through, without = (float(dr.mean(mi.render(s, spp=16).array)[0]) for s in (scene, plain))
    assert 0.01 * without < through < 0.5 * without
    pairs = table_gradient_check(scene, "reverse", each_entry=True)
    assert len(pairs) >= 12, pairs  # the optics make the render weigh (nearly) every entry


def test_stokes_images_equal_the_stokes_integrators(tables):
    """`stokes: true`: the channels S0.R … S3.B are those of Mitsuba's
    `stokes` around `volpath` (the same frame, on the horizontal axis of a
    rolled camera, the same colours), under light the rig's light optics
    polarize. Both draw the same random numbers in the same order, so on the
    same seed they agree per pixel to float rounding (measured 5·10⁻⁵ of
    S0's mean), far below any frame or sign error."""
    require_variant(AD + "spectral_polarized")
    bsdf = {"type": "pbrdf", "filename": str(tables["specular"])}
    ref = {"type": "stokes", "integrator": {"type": "volpath", "max_depth": 3}}
    images = []
    for integrator in ({**PRB, "stokes": True}, ref):
        d = prb_scene(bsdf, integrator=integrator, **polarizer_sheets(False))
        # rolled by 30°: the camera's horizontal axis is not Mitsuba's implicit Stokes basis
        d["sensor"]["to_world"] = mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0],
                                                                 up=[np.sin(np.pi / 6), np.cos(np.pi / 6), 0])
        images.append(np.array(mi.render(mi.load_dict(d), seed=1, spp=64)))
    ours, theirs = images
    assert ours.shape == theirs.shape == (16, 16, 15)
    s0 = np.abs(theirs[..., :3]).mean()
    assert all(np.abs(theirs[..., 3 + 3 * i:6 + 3 * i]).mean() > 0.05 * s0 for i in (1, 2, 3))  # polarized light
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-3 * s0)


def test_table_gradient_from_stokes_channels_matches_finite_differences(tables):
    """A loss on S1, S2 and S3 alone: its gradient reaches `data` only
    through the Stokes channels' adjoint, for each Mueller entry weighed."""
    require_variant(AD + "spectral_polarized")
    bsdf = {"type": "pbrdf", "filename": str(tables["specular"])}
    scene = mi.load_dict(prb_scene(bsdf, integrator={**PRB, "stokes": True}, **polarizer_sheets(False)))
    assert len(table_gradient_check(scene, "reverse", each_entry=True, channels=slice(6, 15))) >= 8


def test_equal_to_prb_without_polarization(tables):
    """RGB: renders and the table's gradient equal Mitsuba's `prb` on the
    same samples (a floor adds a second bounce)."""
    require_variant(AD + "rgb")
    floor = {"floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, -1.5]).scale(5),
                       "bsdf": {"type": "diffuse"}}}
    bsdf = {"type": "pbrdf", "filename": str(tables["specular"])}
    out = {}
    for name in ("polarized_prb", "prb"):
        scene = mi.load_dict(prb_scene(bsdf, integrator={"type": name, "max_depth": 3}, **floor))
        params = mi.traverse(scene)
        key = [k for k in params.keys() if k.endswith("bsdf.data")][0]
        dr.enable_grad(params[key])
        params.update()
        img = mi.render(scene, params, seed=3, spp=16)
        dr.backward(dr.sum(img.array))
        out[name] = np.array(img), np.array(dr.grad(params[key]))
    (img, grad), (img_ref, grad_ref) = out["polarized_prb"], out["prb"]
    assert np.abs(grad_ref).max() > 0 and np.isfinite(grad).all()
    np.testing.assert_allclose(img, img_ref, rtol=1e-4, atol=1e-5 * img_ref.max())
    np.testing.assert_allclose(grad, grad_ref, rtol=1e-3, atol=1e-4 * np.abs(grad_ref).max())


def test_renders_equal_volpath_through_the_rigs_optics(tables):
    """Spectral polarized, the rig's optics in front of camera and light,
    and an area light (both sampling strategies, weighed by MIS; the two
    integrators' random numbers part after the first bounce): per pixel
    within the renders' noise (measured from two volpath renders), and the
    image's mean within four standard errors."""
    require_variant(AD + "spectral_polarized")
    bsdf = {"type": "pbrdf", "filename": str(tables["specular"])}
    area = {"area": {"type": "rectangle",
                     "to_world": mi.ScalarTransform4f().translate([-2, 0, 2]).rotate([0, 1, 0], 90).scale(0.5),
                     "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 3.0}}}}
    ours, theirs, again = (
        np.array(mi.render(mi.load_dict(prb_scene(bsdf, integrator={"type": name, "max_depth": 3},
                                                  **polarizer_sheets(), **area)), seed=seed, spp=256))[..., :3]
        for name, seed in (("polarized_prb", 1), ("volpath", 2), ("volpath", 3)))
    assert theirs.mean() > 0
    d = (ours - theirs).ravel()
    noise = np.sqrt(np.mean(np.square(theirs - again)) / 2)
    assert np.sqrt(np.mean(np.square(d))) <= 2 * np.sqrt(2) * noise, (np.sqrt(np.mean(np.square(d))), noise)
    assert abs(d.mean()) < 4 * d.std() / np.sqrt(d.size), (d.mean(), d.std())


def test_an_unbounded_depth_and_stokes_unpolarized_are_refused():
    require_variant(AD + "spectral_polarized")
    with pytest.raises(Exception, match="max_depth must be finite"):
        mi.load_dict({"type": "polarized_prb", "max_depth": -1})
    require_variant(AD + "rgb")
    with pytest.raises(Exception, match="stokes=true needs a polarized variant"):
        mi.load_dict({"type": "polarized_prb", "stokes": True})


@pytest.mark.parametrize("variant", ["llvm_ad_spectral", "llvm_ad_mono"])
def test_hidden_emitters_and_unpolarized_variants(variant, tables):
    """An area light seen around the sphere is hidden with `hide_emitters`
    and lit without; the table's gradient is finite and reaches it."""
    require_variant(variant)
    area = {"area": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, -2]).scale(3),
                     "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}}}
    images = {}
    for hide in (True, False):
        scene = mi.load_dict(prb_scene({"type": "pbrdf", "filename": str(tables["spectralon"])},
                                       integrator={**PRB, "hide_emitters": hide}, **area))
        params = mi.traverse(scene)
        key = [k for k in params.keys() if k.endswith("bsdf.data")][0]
        dr.enable_grad(params[key])
        params.update()
        img = mi.render(scene, params, spp=4)
        dr.backward(dr.sum(img.array))
        grad = np.array(dr.grad(params[key]))
        assert np.isfinite(grad).all() and np.abs(grad).max() > 0
        images[hide] = np.array(img)[..., 0]
    # Corners see the area light past the sphere: hidden, only light the
    # emitter's surface reflects remains (as in Mitsuba's path).
    corner = (slice(0, 2), slice(0, 2))
    assert (images[False][corner] > 0.5).all() and (images[True][corner] < 1e-3 * images[False][corner]).all()
    assert images[True][8, 8] == pytest.approx(images[False][8, 8], rel=1e-5)  # the sphere's centre


def test_a_gradient_render_too_large_to_keep_is_refused(tables):
    """What reverse mode keeps is indexed in 32 bits: beyond, the render is
    refused with what to change (1024² px × 4 spp, 17 vertices: 17 GiB)."""
    require_variant(AD + "spectral_polarized")
    d = prb_scene({"type": "pbrdf", "filename": str(tables["spectralon"])},
                  integrator={**PRB, "max_depth": 8, "max_null": 8})
    d["sensor"]["film"].update(width=1024, height=1024)
    scene = mi.load_dict(d)
    params = mi.traverse(scene)
    key = [k for k in params.keys() if k.endswith("bsdf.data")][0]
    dr.enable_grad(params[key])
    params.update()
    with pytest.raises(RuntimeError, match="reverse mode would keep 17 GiB .* fewer samples per pass"):
        dr.backward(dr.sum(mi.render(scene, params, spp=4).array))
