"""Gradients through the symbolic path on Mitsuba's standard route
(`mi.render` + `dr.forward` / `dr.backward`, default flags: symbolic loops
and calls) against central finite differences with the same samples, with
`pplastic` held to the same check as the anchor (it shows the check itself
is sound). The light's position moves only the shading, never a visible
edge, and the sphere is moved under a camera that sees only its interior:
the image is smooth in both, so no edge term is missing."""

import os

import pytest

import mitsuba as mi
from conftest import require_variant

H = 0.02  # the light's displacement for the finite difference (scene units)
SPP = 8


def scene_dict(bsdf: dict, polarized: bool, fov: float = 30) -> dict:
    inner = {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0}
    return {
        "type": "scene",
        "integrator": {"type": "stokes", "integrator": inner} if polarized else inner,
        "sensor": {"type": "perspective", "fov": fov,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": 8}},
        "ball": {"type": "sphere", "bsdf": bsdf},
        "light": {"type": "point", "position": [1.5, 1.0, 3.0], "intensity": {"type": "rgb", "value": 20.0}},
    }


def position_gradient(scene, modes, key: str = "light.position") -> tuple[dict, float]:
    """d(image intensity)/d(x) in each of ``modes`` ("forward", "reverse"),
    and the central difference, where x moves the light (or, with ``key``
    "ball.to_world", the sphere) along x. Mitsuba renders the gradient pass
    with ``seed_grad``, so the difference uses that seed: the same samples,
    hence the same estimator differentiated."""
    import drjit as dr

    params = mi.traverse(scene)
    p0 = type(params[key])(params[key])

    def moved(x):
        if key.endswith("to_world"):
            return mi.Transform4f().translate(mi.Vector3f(x, 0, 0)) @ p0
        return p0 + mi.Vector3f(x, 0, 0)

    def total(img):  # the intensity (R, G, B or Y: the first channels)
        return dr.sum(img[..., :3].array if img.shape[2] >= 3 else img.array)

    def render_at(x):
        params[key] = moved(x)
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
        params[key] = moved(s * H)
        params.update()
        with dr.suspend_grad():
            vals.append(float(total(mi.render(scene, params, seed=8, spp=SPP))[0]))
    params[key] = p0
    params.update()
    return ad, (vals[0] - vals[1]) / (2 * H)


# PBRDF_JIT_BACKEND=cuda runs the same checks on the GPU (scripts/device_check.sh).
AD = os.environ.get("PBRDF_JIT_BACKEND", "llvm") + "_ad_"
BOTH = ("forward", "reverse")
# pbrdf in every colour mode, both modes and both samplers; the anchor.
CASES = [(AD + "spectral_polarized", "pbrdf", BOTH), (AD + "rgb", "pbrdf", ("reverse",)),
         (AD + "mono", "pbrdf", ("forward",)), (AD + "rgb", "pbrdf tabulated", ("reverse",)),
         (AD + "spectral_polarized", "pplastic", BOTH)]


@pytest.mark.parametrize("variant,material,modes", CASES)
def test_light_gradients_match_finite_differences(variant, material, modes, tables, capfd):
    """…and the gradient pass logs nothing about the degenerate mean's loop:
    Mitsuba's C++ integrators turn symbolic loops off there, and Dr.Jit logs
    an `ad_loop` line at every render for a loop it must then force back to
    symbolic mode inside a symbolic call."""
    require_variant(variant)
    bsdf = {"pplastic": {"type": "pplastic"},
            "pbrdf": {"type": "pbrdf", "filename": str(tables["specular"])},
            "pbrdf tabulated": {"type": "pbrdf", "filename": str(tables["specular"]), "sampling": "tabulated"}}[material]
    ad, fd = position_gradient(mi.load_dict(scene_dict(bsdf, "polarized" in variant)), modes)
    assert abs(fd) > 0, "the light's position must change the image"
    for mode, g in ad.items():
        assert g == pytest.approx(fd, rel=0.03), f"{material}: {mode} mode {g:.5g}, finite difference {fd:.5g}"
    log = "".join(capfd.readouterr())
    assert "ad_loop" not in log, log[-2000:]


@pytest.mark.parametrize("variant,material", [(AD + "spectral_polarized", "pbrdf"), (AD + "rgb", "pbrdf"),
                                              (AD + "spectral_polarized", "pplastic")])
def test_geometry_gradients_match_finite_differences(variant, material, tables):
    """d(image)/d(sphere position), reverse mode: moving the sphere turns
    its normals, so both directions of every lookup change (the measured
    Spectralon table). The camera sees only the sphere's interior (fov 8°),
    so no silhouette edge moves and no edge term is missing."""
    require_variant(variant)
    bsdf = {"pplastic": {"type": "pplastic"}, "pbrdf": {"type": "pbrdf", "filename": str(tables["spectralon"])}}[material]
    ad, fd = position_gradient(mi.load_dict(scene_dict(bsdf, "polarized" in variant, fov=8)), ("reverse",), "ball.to_world")
    assert abs(fd) > 0, "the sphere's position must change the image"
    assert ad["reverse"] == pytest.approx(fd, rel=0.03), f"{material}: reverse {ad['reverse']:.5g}, difference {fd:.5g}"


def _table_key(params) -> str:
    (key,) = [k for k in params.keys() if k.endswith("bsdf.data")]
    return key


# Forward mode over the whole spectral polarized table makes a kernel that LLVM takes minutes to compile;
# forward mode is checked in RGB and mono polarized (and in spectral polarized for the light, above).
@pytest.mark.parametrize("variant,mode", [(AD + "spectral_polarized", "reverse"), (AD + "rgb", "forward"),
                                          (AD + "mono_polarized", "forward"), (AD + "mono_polarized", "reverse")])
def test_table_entries_gradients_match_finite_differences(variant, mode, tables):
    """`data` (the table as held) is a differentiable scene parameter: the
    gradient of a render with respect to its entries equals the central
    difference (a render is linear in them as long as no M00 turns negative,
    where the lookup clamps it, so the check is tight), in reverse mode for
    the most influential entry and in forward mode along a random relative
    change of all entries."""
    import drjit as dr
    import numpy as np

    require_variant(variant)
    scene = mi.load_dict(scene_dict({"type": "pbrdf", "filename": str(tables["specular"])}, "polarized" in variant))
    params = mi.traverse(scene)
    key = _table_key(params)
    data = mi.TensorXf(params[key])
    assert len(data.shape) == 5

    def total(img):
        return dr.sum(img[..., :3].array)

    def render_with(t, seed=7):  # the gradient pass renders with seed_grad (8): the differences use it
        params[key] = t
        params.update()
        return total(mi.render(scene, params, seed=seed, seed_grad=8 if seed != 8 else 9, spp=SPP, spp_grad=SPP))

    rng = np.random.default_rng(5)
    t = mi.TensorXf(data)
    dr.enable_grad(t)
    if mode == "reverse":
        dr.backward(render_with(t))
        grad = np.array(dr.grad(t)).ravel()
        assert np.isfinite(grad).all() and np.abs(grad).max() > 0
        direction = np.zeros_like(grad)
        direction[np.argmax(np.abs(grad))] = 1.0
        ad = float(grad @ direction)
    else:  # relative: no entry changes sign (M00 < 0 would be clamped, a kink)
        direction = (np.array(data).ravel() * rng.uniform(-1, 1, dr.width(data.array))).astype(np.float32)
        dr.set_grad(t, mi.TensorXf(direction.reshape(data.shape)))
        out = render_with(t)
        dr.forward_to(out)
        ad = float(dr.grad(out)[0])
    h = 0.1 if mode == "forward" else 0.1 * abs(float(np.array(data).ravel() @ direction))
    with dr.suspend_grad():
        vals = [float(render_with(mi.TensorXf((np.array(data).ravel() + s * h * direction).reshape(data.shape)), 8)[0])
                for s in (+1, -1)]
    fd = (vals[0] - vals[1]) / (2 * h)
    # 1e-2: the float32 image sums round at ~1e-6 of the total, a small change of it.
    assert abs(fd) > 0 and ad == pytest.approx(fd, rel=1e-2), (ad, fd)


def test_inverse_rendering_recovers_a_perturbed_table(tmp_path):
    """Gradient descent on `data` recovers a table from renders: the targets
    render a low-resolution specular table (12 × 8 × 12, α = 0.3) at 32² under
    twelve light positions, with the same samples as the fit (so the minimum is
    the table itself, not the noise's); the start is that
    table with every entry scaled by a random factor in [0.5, 1.5]. The
    unknowns are relative corrections (entries span orders of magnitude),
    fitted by Adam to the images' squared error. Asserted: the entries the
    renders weigh most (influence, the image sum's gradient, ≥ 5 % of the
    largest) come within half of their starting error (measured: 0.26 →
    0.10), and a thirteenth, held-out light position renders within a fifth
    of its starting image error (measured: 0.090 → 0.004). Entries the
    renders barely weigh are not identifiable from them."""
    import drjit as dr
    import numpy as np

    import synthetic

    require_variant(AD + "rgb")
    synthetic.specular_table(tmp_path / "low.pbsdf", alpha=0.3, shape=(12, 8, 12))
    d = scene_dict({"type": "pbrdf", "filename": str(tmp_path / "low.pbsdf")}, False)
    d["sensor"]["film"].update(width=32, height=32)
    scene = mi.load_dict(d)
    params = mi.traverse(scene)
    key = _table_key(params)
    truth = np.array(params[key])
    # Lights on a cone around the camera (a rig's arm at several angles and azimuths); the last is held out.
    ang = np.radians(np.arange(13) * 27.7)
    tilt = np.radians(10 + 60 * (np.arange(13) % 4) / 3)
    lights = (4 * np.stack([np.sin(tilt) * np.cos(ang), np.sin(tilt) * np.sin(ang), np.cos(tilt)], 1)).tolist()
    train = range(12)
    held = 12

    def render_at(k, seed, table):
        params["light.position"] = mi.Point3f(lights[k])
        params[key] = table
        params.update()
        return mi.render(scene, params, seed=seed, seed_grad=seed + 1000, spp=32, spp_grad=32)

    with dr.suspend_grad():
        targets = [mi.TensorXf(render_at(k, 100 + k, mi.TensorXf(truth))) for k in range(len(lights))]
    t = mi.TensorXf(truth)
    dr.enable_grad(t)
    dr.backward(sum(dr.sum(render_at(k, 200 + k, t).array) for k in train))
    influence = np.abs(np.array(dr.grad(t))).ravel()
    seen = influence >= 0.05 * influence.max()

    rng = np.random.default_rng(3)
    start = (truth * rng.uniform(0.5, 1.5, truth.shape)).astype(np.float32)
    opt = mi.ad.Adam(lr=0.02)
    opt["scale"] = dr.zeros(mi.TensorXf, truth.shape)
    for it in range(360):
        k = train[it % len(train)]
        loss = dr.mean(dr.square(render_at(k, 100 + k, mi.TensorXf(start) * (1.0 + opt["scale"])) - targets[k]).array)
        dr.backward(loss)
        opt.step()
    got = (start * (1.0 + np.array(opt["scale"]))).ravel()

    def image_error(table):
        with dr.suspend_grad():
            img = np.array(render_at(held, 100 + held, mi.TensorXf(table.reshape(truth.shape))))
        return np.abs(img - np.array(targets[held])).sum() / np.abs(np.array(targets[held])).sum()

    before = np.abs(start.ravel() - truth.ravel())[seen].mean() / np.abs(truth.ravel())[seen].mean()
    after = np.abs(got - truth.ravel())[seen].mean() / np.abs(truth.ravel())[seen].mean()
    img_before, img_after, noise = image_error(start.ravel()), image_error(got), image_error(truth.ravel())
    print(f"{seen.sum()} of {seen.size} entries weigh ≥ 5 %: relative error {before:.3f} -> {after:.3f}; held-out "
          f"image error {img_before:.3f} -> {img_after:.3f} (the true table's, i.e. noise: {noise:.3f})")
    assert seen.sum() > 100 and after < before / 2, (before, after)
    assert img_after < img_before / 5, (img_before, img_after)


def test_data_is_exposed_where_it_can_be_differentiated_and_keeps_its_shape(tables):
    """`data` is there in AD variants on the symbolic path, with the table's
    shape; a tensor of another shape is refused naming the file; half
    precision and the batch path do not expose it."""
    import drjit as dr

    require_variant(AD + "rgb")
    name = str(tables["specular"])
    params = mi.traverse(mi.load_dict({"type": "pbrdf", "filename": name}))
    assert params["data"].shape[:3] == (24, 16, 32) and params["data"].shape[3:] == (3, 1)
    params["data"] = dr.zeros(mi.TensorXf, (2, 2))
    with pytest.raises(Exception, match="must keep the table's shape"):
        params.update()
    for extra in ({"precision": "half"}, {"jit_path": "batch"}):
        assert "data" not in mi.traverse(mi.load_dict({"type": "pbrdf", "filename": name, **extra})).keys()
