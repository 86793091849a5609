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
from conftest import jit_interaction, require_variant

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


# Forward mode over the whole table: RGB and mono polarized here, spectral polarized with a path
# integrator below (and for the light, above).
@pytest.mark.parametrize("variant,mode", [(AD + "spectral_polarized", "reverse"), (AD + "rgb", "forward"),
                                          (AD + "mono_polarized", "forward"), (AD + "mono_polarized", "reverse")])
def test_table_entries_gradients_match_finite_differences(variant, mode, tables):
    """`data` (the table as held) is a differentiable scene parameter: the
    gradient of a render with respect to its entries equals the central
    difference (a render is linear in them as long as no M00 turns negative,
    where the lookup clamps it, so the check is tight), in reverse mode for
    the most influential entry and in forward mode along a random relative
    change of all entries."""
    require_variant(variant)
    table_gradient_check(mi.load_dict(scene_dict({"type": "pbrdf", "filename": str(tables["specular"])},
                                                 "polarized" in variant)), mode)


@pytest.mark.parametrize("variant", [AD + "spectral_polarized", AD + "rgb"])
def test_table_gradients_where_a_path_reads_the_table_twice(variant, tables):
    """The same checks with a path integrator, where each path reads the
    table in more than one lookup (its light sample's eval and its next
    direction's sample), in forward and in reverse mode. Forward mode through
    symbolic loops that share a differentiable input stops at Mitsuba's
    isolated gradient scope: the plugin must not read the table in one."""
    require_variant(variant)
    polarized = "polarized" in variant
    d = scene_dict({"type": "pbrdf", "filename": str(tables["specular"])}, polarized)
    path = {"type": "path", "max_depth": 3}
    d["integrator"] = {"type": "stokes", "integrator": path} if polarized else path
    for mode in ("forward", "reverse"):
        table_gradient_check(mi.load_dict(d), mode)


RGB = slice(0, 3)


def table_gradient_check(scene, mode: str, each_entry: bool = False, channels: slice = RGB) -> list:
    """The gradient of the image's sum over ``channels`` (R, G, B) with
    respect to ``data`` against the central difference: reverse mode for the
    most influential entry (with ``each_entry``, the most influential node
    of each of the 16 Mueller entries the render weighs), forward mode along
    a random relative change of all entries. Returns the (AD, difference)
    pairs."""
    import drjit as dr
    import numpy as np

    params = mi.traverse(scene)
    key = _table_key(params)
    data = mi.TensorXf(params[key])
    assert len(data.shape) == 5
    flat = np.array(data).ravel()

    def total(img):
        return dr.sum(img[..., channels].array)

    def render_with(t, seed=7):  # the gradient pass renders with seed_grad (8): the differences use it
        params[key] = t
        params.update()
        return total(mi.render(scene, params, seed=seed, seed_grad=8 if seed != 8 else 9, spp=SPP, spp_grad=SPP))

    def difference(direction, h):
        with dr.suspend_grad():
            vals = [float(render_with(mi.TensorXf((flat + s * h * direction).reshape(data.shape)), 8)[0])
                    for s in (+1, -1)]
        return (vals[0] - vals[1]) / (2 * h)

    t = mi.TensorXf(data)
    dr.enable_grad(t)
    if mode == "forward":  # relative: no entry changes sign (M00 < 0 would be clamped, a kink)
        rng = np.random.default_rng(5)
        direction = (flat * rng.uniform(-1, 1, flat.size)).astype(np.float32)
        dr.set_grad(t, mi.TensorXf(direction.reshape(data.shape)))
        out = render_with(t)
        dr.forward_to(out)
        pairs = [(float(dr.grad(out)[0]), difference(direction, 0.1))]
    else:
        dr.backward(render_with(t))
        grad = np.array(dr.grad(t)).ravel()
        assert np.isfinite(grad).all() and np.abs(grad).max() > 0
        entries = data.shape[-1]
        chosen = [int(np.argmax(np.abs(grad)))]
        if each_entry:  # per entry, its most influential node, where the render weighs it
            g = np.abs(grad).reshape(-1, entries)
            chosen = [int(np.argmax(g[:, e])) * entries + e for e in range(entries) if g[:, e].max() >= 0.01 * g.max()]
        pairs = []
        for i in chosen:
            direction = np.zeros_like(grad)
            direction[i] = 1.0
            # The node's M00 sets the step (other entries may be near 0): a tenth
            # of it for M00 itself, which must not cross 0 (a kink), all of it
            # for the others, in which a render is linear.
            m00 = abs(float(flat[i - i % entries]))
            step = max(m00, abs(float(flat[i]))) * (0.1 if i % entries == 0 else 1.0)
            pairs.append((float(grad[i]), difference(direction, step)))
    # 1e-2: the float32 image sums round at ~1e-6 of the total, a small change of it.
    for ad, fd in pairs:
        assert abs(fd) > 0 and ad == pytest.approx(fd, rel=1e-2), pairs
    return pairs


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
    lights = _cone_lights(13)  # the last is held out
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


def _twelve_views(variant, tmp_path):
    """A low-resolution specular table (12 × 8 × 12) rendered under twelve
    light positions: the scene's parameters, the table's key and values, a
    render at light k with a given table, the targets, and each entry's
    influence (the renders' summed gradient)."""
    import drjit as dr
    import numpy as np

    import synthetic

    require_variant(variant)
    synthetic.specular_table(tmp_path / "low.pbsdf", alpha=0.3, shape=(12, 8, 12))
    scene = mi.load_dict(scene_dict({"type": "pbrdf", "filename": str(tmp_path / "low.pbsdf")}, "polarized" in variant))
    params = mi.traverse(scene)
    key = _table_key(params)
    truth = np.array(params[key])
    lights = _cone_lights(12)

    def render_at(k, table):
        params["light.position"] = mi.Point3f(lights[k])
        params[key] = table
        params.update()
        return mi.render(scene, params, seed=k, seed_grad=k + 100, spp=SPP, spp_grad=SPP)

    with dr.suspend_grad():
        targets = [mi.TensorXf(render_at(k, mi.TensorXf(truth))) for k in range(len(lights))]
    t = mi.TensorXf(truth)
    dr.enable_grad(t)
    dr.backward(sum(dr.sum(render_at(k, t).array) for k in range(len(lights))))
    return params, key, truth, render_at, targets, np.abs(np.array(dr.grad(t)))


def _fit(render_at, targets, opt, table, steps: int = 240) -> list:
    """Adam over the twelve views in turn (``table(opt)``: the table the
    parameters give); the losses."""
    import drjit as dr

    losses = []
    for it in range(steps):
        k = it % len(targets)
        loss = dr.mean(dr.square(render_at(k, table(opt)) - targets[k]).array)
        dr.backward(loss)
        losses.append(float(loss[0]))
        opt.step()
    return losses


@pytest.mark.parametrize("variant", [AD + "spectral_polarized", AD + "rgb"])
def test_entries_pushed_below_zero_still_learn(variant, tmp_path):
    """Every M00 entry starts at −0.05 (an optimizer's overshoot, which the
    lookup renders as 0): the clamp passes its gradient straight through, so
    Adam on `data` raises the entries the twelve views weigh (influence ≥ 5 %
    of the largest) and brings them toward the truth. Spectral polarized:
    before, the clamp's gradient was zero everywhere and nothing moved. RGB
    (colour channels, which keep no clamp): the same optimization recovers
    them alike."""
    import numpy as np

    _, _, truth, render_at, targets, influence = _twelve_views(variant, tmp_path)
    seen = influence[..., 0] >= 0.05 * influence[..., 0].max()
    start = truth.copy()
    start[..., 0] = -0.05
    opt = mi.ad.Adam(lr=0.02)
    opt["m"] = mi.TensorXf(start)
    losses = _fit(render_at, targets, opt, lambda o: o["m"])
    got = np.array(opt["m"])[..., 0]
    before = np.abs(start[..., 0] - truth[..., 0])[seen].mean()
    after = np.abs(got - truth[..., 0])[seen].mean()
    first, last = np.mean(losses[:12]), np.mean(losses[-12:])
    raised = (got[seen] > 0).mean()
    print(f"{seen.sum()} M00 entries weigh most: {raised:.1%} raised above 0, error {before:.4f} -> {after:.4f}; "
          f"loss {first:.3g} -> {last:.3g}")
    assert seen.sum() > 20 and np.isfinite(got).all()
    assert last < first / 4 and raised > 0.85 and after < before / 2, (first, last, raised, before, after)


@pytest.mark.parametrize("variant", [AD + "spectral_polarized", AD + "rgb"])
def test_a_physical_parameterization_ends_valid_and_closer(variant, tmp_path):
    """A start with negative M00 (a third of the entries) and matrices no
    material has (off-diagonal entries beyond M00), fitted through
    `physical_parameters` / `physical_table` (coherency matrices by their
    Cholesky factors; M00 = |p| in RGB): every table the optimizer reaches is
    physically realizable (H = L·Lᴴ ⪰ 0, M00 ≥ 0), and the entries the
    twelve views weigh (the first column under unpolarized light) end closer
    to the truth than the start."""
    import numpy as np

    import pbrdf_mitsuba
    from pbrdf_mitsuba.trained import coherency

    _, _, truth, render_at, targets, influence = _twelve_views(variant, tmp_path)
    rng = np.random.default_rng(4)
    start = truth * rng.uniform(0.5, 1.5, truth.shape).astype(np.float32)
    start[..., 0] *= np.where(rng.uniform(size=truth.shape[:-1]) < 1 / 3, -1.0, 1.0).astype(np.float32)
    if truth.shape[-1] == 16:
        start[..., 1:] += (rng.normal(size=start[..., 1:].shape) * np.abs(truth[..., :1])).astype(np.float32)
    column = [0, 4, 8, 12] if truth.shape[-1] == 16 else [0]
    seen = influence[..., column] >= 0.05 * influence[..., column].max()
    opt = mi.ad.Adam(lr=0.01)
    opt["p"] = pbrdf_mitsuba.physical_parameters(start)
    losses = _fit(render_at, targets, opt, lambda o: pbrdf_mitsuba.physical_table(o["p"]))
    got = np.array(pbrdf_mitsuba.physical_table(opt["p"]), np.float64)
    before = np.abs(start[..., column] - truth[..., column])[seen].mean()
    after = np.abs(got[..., column] - truth[..., column])[seen].mean()
    print(f"{seen.sum()} entries weigh most: error {before:.4f} -> {after:.4f}; loss {np.mean(losses[:12]):.3g} -> "
          f"{np.mean(losses[-12:]):.3g}")
    assert np.isfinite(got).all() and (got[..., 0] >= 0).all()
    if truth.shape[-1] == 16:
        assert (np.linalg.eigvalsh(coherency(got)).min(1) >= -1e-5 * got.reshape(-1, 16)[:, 0]).all()
        assert (np.abs(got[..., 1:]) <= got[..., :1] * (1 + 1e-5)).all()  # |M_ij| ≤ M00
        assert (np.abs(start[..., 1:]) > np.abs(start[..., :1])).any()  # the start was not
    # Twelve small views do not determine every entry's noise (the renders fit far better than the entries).
    assert after < 0.7 * before, (before, after)


def _cone_lights(n: int) -> list:
    """Light positions on a cone around the camera (a rig's arm at several angles and azimuths)."""
    import numpy as np

    ang = np.radians(np.arange(n) * 27.7)
    tilt = np.radians(10 + 60 * (np.arange(n) % 4) / 3)
    return (4 * np.stack([np.sin(tilt) * np.cos(ang), np.sin(tilt) * np.sin(ang), np.cos(tilt)], 1)).tolist()


@pytest.mark.parametrize("variant", [AD + "spectral_polarized", AD + "rgb"])
def test_odd_values_assigned_are_refused_and_never_rendered(variant, tables):
    """NaN, ±Inf and values beyond ±1e30 assigned to `data` are refused at
    `update()` naming the file, and so are a tensor of another shape and an
    empty one; the render refuses until good values are assigned, and then
    renders them."""
    import drjit as dr
    import numpy as np

    require_variant(variant)
    scene = mi.load_dict(scene_dict({"type": "pbrdf", "filename": str(tables["specular"])}, "polarized" in variant))
    params = mi.traverse(scene)
    key = _table_key(params)
    good = np.array(params[key])
    odd_values = r"specular\.pbsdf: \"data\" was assigned 1 values that are NaN, infinite or beyond ±1e30: refused"
    other_shape = r"specular\.pbsdf: \"data\" must keep the table's shape"
    bad_tables = [(odd, odd_values) for odd in (np.nan, np.inf, -np.inf, 1e35)] + [("shape", other_shape),
                                                                                  ("empty", other_shape)]
    with dr.suspend_grad():
        for odd, message in bad_tables:
            bad = good.copy()
            if odd == "shape":
                bad = bad[:1]
            elif odd == "empty":
                bad = bad[:0]
            else:
                bad.flat[7] = odd
            params[key] = mi.TensorXf(bad)
            with pytest.raises(Exception, match=message):
                params.update()
            with pytest.raises(Exception) as refused:
                mi.render(scene, spp=1)
            chain, e = [], refused.value
            while e is not None and len(chain) < 16:  # Mitsuba's render op wraps the BSDF's error
                chain.append(str(e))
                e = e.__cause__ or e.__context__
            assert any('specular.pbsdf: "data" holds values update() refused' in m for m in chain), chain
        params[key] = mi.TensorXf(good)
        params.update()
        img = np.array(mi.render(scene, spp=4))
    assert np.isfinite(img).all() and img.max() > 0


def test_a_trained_table_is_saved_and_renders_as_it_did(tables, tmp_path):
    """`save_table` writes what `data` holds (here the table with entries
    changed, as an optimizer leaves it) as a .pbsdf with a history entry:
    reloaded, it renders what the changed table rendered. RGB refuses to
    save (it holds the bands integrated into colours) saying which variant
    to use, and the loaded file is never written over."""
    import drjit as dr
    import numpy as np

    import pbrdf_mitsuba
    from pbrdf_mitsuba import tensor_file

    require_variant(AD + "spectral_polarized")
    source = tables["specular"]
    scene = mi.load_dict(scene_dict({"type": "pbrdf", "filename": str(source)}, True))
    params = mi.traverse(scene)
    key = _table_key(params)
    changed = np.array(params[key]) * np.random.default_rng(2).uniform(0.5, 1.5, params[key].shape).astype(np.float32)
    params[key] = mi.TensorXf(changed)
    params.update()
    with dr.suspend_grad():
        before = np.array(mi.render(scene, seed=3, spp=SPP))
    out = pbrdf_mitsuba.save_table(params, tmp_path / "trained.pbsdf")
    saved = tensor_file.read(out)
    assert np.array_equal(saved["M"].reshape(changed.shape), changed)
    entry = tensor_file.history(saved)[-1]
    assert entry["step"] == "save_table" and entry["source"] == str(source) and "spectral_polarized" in entry["variant"]
    again = mi.load_dict(scene_dict({"type": "pbrdf", "filename": str(out)}, True))
    with dr.suspend_grad():
        after = np.array(mi.render(again, seed=3, spp=SPP))
    # Within float32 rounding (measured 2e-7): the reloaded BSDF fits its sampling proxy to the trained table.
    assert np.abs(after - before).max() <= 1e-6 * np.abs(before).max()
    with pytest.raises(ValueError, match="the table .* was loaded from: write the trained one elsewhere"):
        pbrdf_mitsuba.save_table(params, source)

    require_variant(AD + "rgb")
    rgb = mi.traverse(mi.load_dict(scene_dict({"type": "pbrdf", "filename": str(source)}, False)))
    with pytest.raises(ValueError, match="holds specular.pbsdf's table as its bands integrated into colour channels, "
                                         "not as stored: optimize in a spectral polarized variant"):
        pbrdf_mitsuba.save_table(rgb, tmp_path / "rgb.pbsdf")
    assert not (tmp_path / "rgb.pbsdf").exists()


@pytest.mark.parametrize("variant", [AD + "spectral_polarized", AD + "rgb"])
def test_bsdfs_on_one_file_share_one_device_table(variant, tables):
    """Ten BSDFs (here in ten scenes) on one file hold one device copy of
    its table: their `data` is one Dr.Jit variable, one buffer; another file
    has its own. Assigning one BSDF's `data` gives it its own table and
    leaves the others' renders bit-identical."""
    import drjit as dr
    import numpy as np

    require_variant(variant)
    polarized = "polarized" in variant
    scenes = [mi.load_dict(scene_dict({"type": "pbrdf", "filename": str(tables["specular"])}, polarized))
              for _ in range(10)]
    params = [mi.traverse(s) for s in scenes]
    key = _table_key(params[0])
    assert len({p[key].array.index for p in params}) == 1
    other = mi.traverse(mi.load_dict(scene_dict({"type": "pbrdf", "filename": str(tables["sharp"])}, polarized)))
    assert other[_table_key(other)].array.index != params[0][key].array.index
    with dr.suspend_grad():
        before = [np.array(mi.render(s, seed=1, spp=4)) for s in scenes[:2]]
        params[0][key] = params[0][key] * 0.5
        params[0].update()
        after = [np.array(mi.render(s, seed=1, spp=4)) for s in scenes[:2]]
    assert np.array_equal(after[1], before[1]) and not np.array_equal(after[0], before[0])
    assert params[1][key].array.index == params[9][key].array.index != params[0][key].array.index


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


def test_forward_mode_with_an_opaque_tangent_compiles_once(tables):
    """The documented rule for forward mode: a tangent set as a Python number
    is a literal compiled into the kernels, so every new direction makes new
    kernels; one made opaque (`dr.opaque`) is a kernel input, and a second
    direction runs the kernels of the first (compared by their hashes, so
    Dr.Jit's on-disk cache of an earlier run does not hide a new kernel)."""
    import drjit as dr

    require_variant(AD + "mono")
    scene = mi.load_dict(scene_dict({"type": "pbrdf", "filename": str(tables["spectralon"])}, False))
    params = mi.traverse(scene)
    p0 = mi.Point3f(params["light.position"])

    def kernels(tangent) -> set:
        """The kernels one forward-mode render runs."""
        x = mi.Float(0.0)
        dr.enable_grad(x)
        params["light.position"] = p0 + mi.Vector3f(x, 0, 0)
        params.update()
        dr.set_grad(x, tangent)
        dr.kernel_history()  # clears it
        grad = dr.forward_to(mi.render(scene, params, spp=4))
        dr.eval(grad)
        assert dr.all(dr.isfinite(grad.array)) and dr.any(grad.array != 0)
        return {k["hash"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT}

    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        first = kernels(dr.opaque(mi.Float, 0.3))
        assert first and kernels(dr.opaque(mi.Float, 0.7)) <= first
        assert kernels(0.71) - first  # a literal: compiled in


@pytest.mark.parametrize("variant", [AD + "spectral_polarized", AD + "rgb"])
def test_gradients_do_not_depend_on_loop_optimization(variant, tables):
    """The lookup runs in a symbolic loop that carries the directions
    unchanged; Dr.Jit's sum-style reverse mode needs them recognised as
    unchanged, which it does only with `JitFlag.OptimizeLoops` (on by
    default). With the flag off, eval's gradient with respect to ωo must
    still be the one it is with the flag on."""
    import drjit as dr
    import numpy as np

    require_variant(variant)
    bsdf = mi.load_dict({"type": "pbrdf", "filename": str(tables["spectralon"])})
    rng = np.random.default_rng(4)

    def hemisphere(n=256):
        v = rng.normal(size=(3, n))
        v[2] = np.abs(v[2]) + 0.1
        return v / np.linalg.norm(v, axis=0)

    si = jit_interaction(hemisphere(), rng.uniform(400, 700, (4, 256)))
    wo = hemisphere()
    grads = []
    for optimize in (True, False):
        with dr.scoped_set_flag(dr.JitFlag.OptimizeLoops, optimize):
            w = mi.Vector3f(wo)
            dr.enable_grad(w)
            dr.backward(dr.sum(dr.ravel(bsdf.eval(mi.BSDFContext(), si, w))))
            grads.append(np.array(dr.grad(w)))
    assert np.isfinite(grads[0]).all() and np.abs(grads[0]).max() > 0
    assert np.allclose(grads[0], grads[1], rtol=1e-6, atol=0)
