"""Groundwork of the capture rig: next-event estimation reaches a
point light through Mitsuba's null-transmission optics with the volpath
integrator (path renders it black), and the optics obey Mueller calculus
(paper Eq. 2) at normal incidence: Malus's law through two polarizers, and a
quarter-wave plate turning linear into circular light."""

import numpy as np
import pytest

import mitsuba as mi
from conftest import require_variant
from pbrdf_mitsuba import polarimetry as pm


def render_floor(optics, integrator="volpath"):
    """Mean s0 of a diffuse floor lit by a point light 5 units above it
    through sheets of optics (kind, Mitsuba theta in degrees) facing the
    light; the camera sees a small patch so that the light crosses the
    sheets within 2° of their normal."""
    d = {"type": "scene",
         "integrator": {"type": "stokes", "integrator": {"type": integrator, "max_depth": 8}},
         "sensor": {"type": "perspective", "fov": 4,
                    "to_world": mi.ScalarTransform4f().look_at(origin=[3, 0, 1.5], target=[0, 0, 0], up=[0, 0, 1]),
                    "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}},
                    "sampler": {"type": "independent", "sample_count": 64}},
         "light": {"type": "point", "position": [0, 0, 5], "intensity": {"type": "uniform", "value": 10}},
         "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(6),
                   "bsdf": {"type": "diffuse", "reflectance": {"type": "uniform", "value": 0.8}}}}
    for i, (kind, theta) in enumerate(optics):
        bsdf = {"type": kind, "theta": {"type": "uniform", "value": theta}}
        if kind == "retarder":
            bsdf["delta"] = {"type": "uniform", "value": 90}
        d[f"optic{i}"] = {"type": "rectangle", "bsdf": bsdf,
                          "to_world": mi.ScalarTransform4f().translate([0, 0, 4.5 - 0.1 * i]).scale(2)}
    return float(np.array(mi.render(mi.load_dict(d), seed=0))[..., 3:6].mean())


@pytest.fixture(scope="module")
def polarized_light():
    require_variant("scalar_spectral_polarized")
    base = render_floor([])
    p0 = render_floor([("polarizer", 0)])
    assert abs(p0 / base - 0.5) < 0.01  # an ideal polarizer halves unpolarized light
    return p0


def test_nee_needs_volpath():
    require_variant("scalar_spectral_polarized")
    assert render_floor([("polarizer", 0)], integrator="path") == 0.0
    assert render_floor([("polarizer", 0)]) > 0.01


@pytest.mark.parametrize("phi", [0, 30, 45, 60, 90])
def test_malus_law(polarized_light, phi):
    ratio = render_floor([("polarizer", 0), ("polarizer", phi)]) / polarized_light
    assert abs(ratio - np.cos(np.radians(phi)) ** 2) < 0.01


@pytest.mark.parametrize("theta", [0, 22.5, 45, 67.5, 112.5])
def test_quarter_wave_plate_matches_mueller_calculus(polarized_light, theta):
    """P(0) → QWP(θ) → P(45°): ½(1 + cos2θ·sin2θ) by Eq. 2. Mitsuba measures
    the angle of a sheet facing the light with the opposite sign (θ → −θ);
    the rig converts its angles accordingly."""
    ratio = render_floor([("polarizer", 0), ("retarder", -theta), ("polarizer", 45)]) / polarized_light
    model = pm.linear_polarizer(np.radians(45)) @ pm.retarder(np.radians(theta)) @ np.array([1.0, 1.0, 0, 0])
    assert abs(ratio - model[0]) < 0.015, (ratio, model[0])


@pytest.mark.parametrize("phi", [0, 45, 90, 135])
def test_qwp_at_45_makes_circular_light(polarized_light, phi):
    """Circular light passes any linear polarizer by half."""
    ratio = render_floor([("polarizer", 0), ("retarder", 45), ("polarizer", phi)]) / polarized_light
    assert abs(ratio - 0.5) < 0.015
