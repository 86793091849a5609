"""Gradients through the symbolic path on Mitsuba's standard route
(`mi.render` + `dr.forward` / `dr.backward`, default flags: symbolic loops
and calls) against central finite differences with the same samples, with
`pplastic` held to the same check as the anchor (it shows the check itself
is sound). The light's position moves only the shading, never a visible
edge, so the image is smooth in it and no edge term is missing."""

import pytest

import mitsuba as mi
from conftest import require_variant

H = 0.02  # the light's displacement for the finite difference (scene units)
SPP = 8


def scene_dict(bsdf: dict, polarized: bool) -> dict:
    inner = {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0}
    return {
        "type": "scene",
        "integrator": {"type": "stokes", "integrator": inner} if polarized else inner,
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": 8}},
        "ball": {"type": "sphere", "bsdf": bsdf},
        "light": {"type": "point", "position": [1.5, 1.0, 3.0], "intensity": {"type": "rgb", "value": 20.0}},
    }


def light_gradient(scene, modes) -> tuple[dict, float]:
    """d(image intensity)/d(light x) in each of ``modes`` ("forward",
    "reverse"), and the central difference. Mitsuba renders the gradient
    pass with ``seed_grad``, so the difference uses that seed: the same
    samples, hence the same estimator differentiated."""
    import drjit as dr

    params = mi.traverse(scene)
    key = "light.position"
    p0 = mi.Point3f(params[key])

    def total(img):  # the intensity (R, G, B or Y: the first channels)
        return dr.sum(img[..., :3].array if img.shape[2] >= 3 else img.array)

    def render_at(x):
        params[key] = p0 + mi.Vector3f(x, 0, 0)
        params.update()
        return total(mi.render(scene, params, seed=7, seed_grad=8, spp=SPP, spp_grad=SPP))

    ad = {}
    for mode in modes:
        x = mi.Float(0.0)
        dr.enable_grad(x)
        t = render_at(x)
        if mode == "forward":
            dr.forward(x)
            ad[mode] = float(dr.grad(t)[0])
        else:
            dr.backward(t)
            ad[mode] = float(dr.grad(x)[0])
    vals = []
    for s in (+1, -1):
        params[key] = p0 + mi.Vector3f(s * H, 0, 0)
        params.update()
        with dr.suspend_grad():
            vals.append(float(total(mi.render(scene, params, seed=8, spp=SPP))[0]))
    params[key] = p0
    params.update()
    return ad, (vals[0] - vals[1]) / (2 * H)


BOTH = ("forward", "reverse")
# pbrdf in every colour mode, both modes and both samplers; the anchor.
CASES = [("llvm_ad_spectral_polarized", "pbrdf", BOTH), ("llvm_ad_rgb", "pbrdf", ("reverse",)),
         ("llvm_ad_mono", "pbrdf", ("forward",)), ("llvm_ad_rgb", "pbrdf tabulated", ("reverse",)),
         ("llvm_ad_spectral_polarized", "pplastic", BOTH)]


@pytest.mark.parametrize("variant,material,modes", CASES)
def test_light_gradients_match_finite_differences(variant, material, modes, tables):
    require_variant(variant)
    bsdf = {"pplastic": {"type": "pplastic"},
            "pbrdf": {"type": "pbrdf", "filename": str(tables["specular"])},
            "pbrdf tabulated": {"type": "pbrdf", "filename": str(tables["specular"]), "sampling": "tabulated"}}[material]
    ad, fd = light_gradient(mi.load_dict(scene_dict(bsdf, "polarized" in variant)), modes)
    assert abs(fd) > 0, "the light's position must change the image"
    for mode, g in ad.items():
        assert g == pytest.approx(fd, rel=0.03), f"{material}: {mode} mode {g:.5g}, finite difference {fd:.5g}"
