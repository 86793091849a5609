"""The sphere's centre from its silhouette (pbrdf_mitsuba.calibrate.sphere):
analytic anti-aliased images, binary masks, noisy images and a Mitsuba
render, each held to the accuracy its edge localisation allows.

The bounds follow from the module's error model. An edge point's error of
RMS s pixels, zero-mean over the contour, with N ≈ 8ρ points on a contour of
apparent radius ρ pixels, moves the centre's image by s √(2/N) px per axis
(a circle fit: Σ cos² θ = N/2), i.e. σ_lat = s √(2/N) / ρ sphere radii
sideways, and the apparent radius by s/√N plus the curvature's inward bias
1/(24ρ) px, i.e. σ_depth = (s/√N + 1/(24ρ)) / ρ of the distance. Every
image here has ρ = 29.3 px (N ≈ 235).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from conftest import require_variant
from pbrdf_mitsuba.calibrate import center_from_silhouette
from pbrdf_mitsuba.capture import Camera

# The sphere's apparent radius in pixels; not a whole number, since a centre on the pixel grid would let the edge errors
# cancel by symmetry.
RHO = 29.3
RADIUS = 0.0127  # a one-inch sphere, in metres: nothing depends on the units


def setup(distance, k1=0.0, shift=(0.2, 0.1), size=(112, 96)):
    """A camera ``distance`` radii from a target, zoomed so that the sphere
    appears RHO pixels in radius, and the sphere's centre ``shift`` radii
    (right, up) from the target in the image plane."""
    target = np.array([0.05, 0.12, -0.03])
    pos = target + distance * RADIUS * np.array([0.3, 0.25, 1.0]) / np.linalg.norm([0.3, 0.25, 1.0])
    f = RHO * np.sqrt(distance**2 - 1)  # tan β = 1/√(d² − 1)
    camera = Camera.look_at(size[0], size[1], 2 * np.degrees(np.arctan(size[0] / 2 / f)), pos, target)
    camera.distortion = (k1, 0.0)
    return camera, target + RADIUS * (shift[0] * camera.rotation[0] - shift[1] * camera.rotation[1])


def coverage(camera, center, s=8):
    """The fraction of each pixel's s × s sub-pixel rays that hit the sphere
    (the box-filtered image to 1/s² quantization)."""
    d = camera.pixel_rays(s)
    oc = (center - camera.position)[:, None]
    t = (d * oc).sum(0)
    hit = (t > 0) & ((oc * oc).sum(0) - t * t < RADIUS**2)
    return hit.reshape(camera.height, camera.width, s * s).mean(2)


def errors(result, camera, center):
    """The fit's lateral error in sphere radii and its depth error relative to the distance."""
    d = center - camera.position
    v = d / np.linalg.norm(d)
    e = result["center"] - center
    assert abs(result["distance"] - np.linalg.norm(result["center"] - camera.position)) < 1e-9 * result["distance"]
    return np.linalg.norm(e - (e @ v) * v) / RADIUS, abs(e @ v) / np.linalg.norm(d)


@pytest.mark.parametrize("distance,k1,shift,size", [
    (10, 0.0, (0.2, 0.1), (112, 96)), (10, -0.05, (0.2, 0.1), (112, 96)),
    (40, -0.05, (0.2, 0.1), (112, 96)), (400, 0.0, (0.2, 0.1), (112, 96)), (400, -0.05, (0.2, 0.1), (112, 96)),
    # 7° off the axis at 10 radii: the silhouette is an ellipse whose centre is not the centre's image.
    (10, -0.05, (1.3, -0.9), (160, 128)),
])
def test_antialiased(distance, k1, shift, size):
    """An anti-aliased (8 × 8 supersampled) image. Linear interpolation of a
    box-filtered edge errs by at most 0.086 px (RMS 0.06 along a pixel axis,
    less for oblique edges) and the 1/64 quantization by at most 1/16 px:
    s ≈ 0.05 px measured (rms_px), s ≤ 0.07 px allowed, so σ_lat ≤ 2.2e-4
    radii per axis and σ_depth ≤ 2e-4 of the distance. Asserted: 1e-3 radii
    sideways and 1e-3 of the distance in depth (≈ 5σ, and well inside 1 % of
    the distance). Measured: 1.4e-4 to 2.2e-4 radii, 0.7e-4 to 1.8e-4."""
    camera, center = setup(distance, k1, shift, size)
    r = center_from_silhouette(coverage(camera, center), camera, RADIUS)
    lateral, depth = errors(r, camera, center)
    assert lateral < 1e-3 and depth < 1e-3, (lateral, depth)
    assert r["rms_px"] < 0.1 and r["edge_points"] > 200, r


@pytest.mark.parametrize("distance", [10, 400])
def test_binary_mask(distance):
    """A binary mask (coverage > 0.5): edge points are pixel midpoints, off by
    up to ½ px, uniformly over the phases (s = 1/√12 = 0.29 px): σ_lat =
    9.1e-4 radii per axis, σ_depth = 6.4e-4 of the distance; the staircase's
    runs along the contour's horizontal and vertical stretches correlate the
    radial errors, which inflates the latter (measured over 100 sub-pixel
    placements: 8.8e-4 radii per axis and 8.6e-4 of the distance RMS, at most
    2.5e-3 and 1.9e-3). Asserted: 4e-3 radii and
    5e-3 of the distance (≈ 4.5σ and 6σ), rms_px below 0.35 (the errors'
    0.29 px)."""
    camera, center = setup(distance, -0.05)
    mask = (coverage(camera, center) > 0.5).astype(np.float64)
    r = center_from_silhouette(mask, camera, RADIUS)
    lateral, depth = errors(r, camera, center)
    assert lateral < 4e-3 and depth < 5e-3, (lateral, depth)
    assert r["rms_px"] < 0.35, r


@pytest.mark.parametrize("seed", [0, 1])
def test_noise(seed):
    """Gaussian noise σ = 0.05 on the coverage moves an edge crossing by
    σ √((1 − t)² + t²) / |Δcoverage| ≈ 0.045 px, which adds to the
    interpolation's 0.05 in quadrature: s ≈ 0.07 px, σ_lat ≈ 2.2e-4 radii per
    axis, σ_depth ≈ 2e-4 (measured over 200 seeds, with this placement's own
    interpolation error: 3e-4 radii per axis and 1.9e-4 RMS, at most 1.3e-3 and
    5.7e-4). Asserted: 1.5e-3 in both (≈ 5σ), rms_px < 0.1."""
    camera, center = setup(40, -0.05)
    img = coverage(camera, center) + np.random.default_rng(seed).normal(0, 0.05, (camera.height, camera.width))
    r = center_from_silhouette(img, camera, RADIUS)
    lateral, depth = errors(r, camera, center)
    assert lateral < 1.5e-3 and depth < 1.5e-3, (lateral, depth)
    assert r["rms_px"] < 0.1, r


def test_mitsuba_render():
    """A Mitsuba render: a black diffuse sphere before a constant environment
    of radiance 1, box-filtered, 64 spp, coverage = 1 − image. Each pixel is a
    binomial estimate of its coverage, σ ≤ ½/√64 = 0.0625 at the edge, which
    is the noise test's case: asserted 1.5e-3 radii and 1.5e-3 of the
    distance (measured over 30 seeds: 2.8e-4 radii per axis and 1.8e-4 RMS,
    at most 6.7e-4 and 4.2e-4)."""
    require_variant("scalar_rgb")
    import mitsuba as mi

    camera, center = setup(12, 0.0, (0.9, -0.4), (128, 96))
    fov = 2 * np.degrees(np.arctan(camera.width / 2 / camera.fx))
    target = camera.position + camera.rotation[2]
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2},
        "sensor": {"type": "perspective", "fov": fov, "fov_axis": "x",
                   "to_world": mi.ScalarTransform4f().look_at(origin=camera.position.tolist(), target=target.tolist(),
                                                              up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                            "rfilter": {"type": "box"}, "pixel_format": "luminance"},
                   "sampler": {"type": "independent", "sample_count": 64}},
        "emitter": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
        "sphere": {"type": "sphere", "center": center.tolist(), "radius": RADIUS,
                   "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}},
    })
    cov = 1 - np.array(mi.render(scene, seed=7), np.float64)[..., 0]
    # Mitsuba's look_at puts the camera's local +x along up × forward (left), and its film's +x runs along −x
    # (right) and its +y down, pixel (i, j) covering [i, i + 1] × [j, j + 1] about a principal point at the
    # film's centre: the image Camera.look_at describes (pixel i's centre at u = i, cx = (width − 1)/2), with
    # no flip. Checked: the render's silhouette centroid is 0.2 px from the projected centre (a flipped x or y
    # would put it 2(u − cx) = 53 px or 2(v − cy) = 23 px away; an off-axis sphere's silhouette is an ellipse,
    # whose centroid is not exactly its centre's image) and within 0.01 px of the analytic image's centroid
    # (a half-pixel offset of the conventions would show as 0.5 px).
    u, v, _ = camera.project(center[:, None])
    j, i = np.mgrid[:camera.height, :camera.width]
    centroid = lambda c: np.array([(c * i).sum(), (c * j).sum()]) / c.sum()
    assert np.hypot(*(centroid(cov) - [u[0], v[0]])) < 0.5
    assert np.hypot(*(centroid(cov) - centroid(coverage(camera, center)))) < 0.05
    r = center_from_silhouette(cov, camera, RADIUS)
    lateral, depth = errors(r, camera, center)
    assert lateral < 1.5e-3 and depth < 1.5e-3, (lateral, depth)
    assert r["rms_px"] < 0.1, r


def test_speck():
    """A speck of dust (a 3 × 3 px blob away from the sphere) adds 12 edge
    points far off the cone: the rejection rounds drop them (and, here, no
    good point), and the fit is as good as the clean image's."""
    camera, center = setup(40, -0.05)
    img = coverage(camera, center)
    img[5:8, 5:8] = 1
    r = center_from_silhouette(img, camera, RADIUS)
    lateral, depth = errors(r, camera, center)
    assert 12 <= r["rejected"] <= 20 and lateral < 1e-3 and depth < 1e-3, (r, lateral, depth)


def test_errors():
    camera, center = setup(40)
    good = coverage(camera, center)
    where = "capture.json: sphere.silhouette (sil.exr)"
    tiny_camera, tiny_center = setup(400)
    tiny_camera.fx = tiny_camera.fy = tiny_camera.fx / 15  # a sphere 4 px across
    cases = [
        (good[:, :-1], "the image is 111 × 96 pixels, the camera has 112 × 96"),
        (np.where(np.arange(camera.width) == 50, np.nan, good), "96 pixels are not finite"),
        (np.zeros_like(good), "no edge found: the image is empty"),
        (np.ones_like(good), "no edge found: the image is full"),
        (np.roll(good, 40, axis=1), "the silhouette touches the image border: the sphere is not entirely in the image"),
    ]
    for img, message in cases:
        with pytest.raises(ValueError, match="^" + re.escape(where) + ": " + message):
            center_from_silhouette(img, camera, RADIUS, where=where)
    with pytest.raises(ValueError, match="^" + re.escape(where) + r": only \d+ edge points, at least 20 are needed"):
        center_from_silhouette(coverage(tiny_camera, tiny_center), tiny_camera, RADIUS, where=where)
