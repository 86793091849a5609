"""The mistakes a lab makes in a capture, each put into an otherwise correct
one: gold (a glossy, strongly polarizing conductor) photographed by the rig
with the paper's 36 settings at two light angles. Each is caught, by an
error that stops the acquisition or by a warning in its report that names
it; the correct capture gets no warning. (Before, every one passed
silently: acquire exited 0 with no warning.)"""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

import pbrdf_mitsuba.acquire as A
from conftest import require_variant
from pbrdf_mitsuba import capture as cap
from pbrdf_mitsuba import geometry as geo
from pbrdf_mitsuba import polarimetry as pm
from pbrdf_mitsuba import rig as R
from pbrdf_mitsuba.calibrate.radiometric import radiometric
from synthetic import rough_gold


@pytest.fixture(scope="module")
def gold(tmp_path_factory):
    require_variant("llvm_ad_mono_polarized")
    d = tmp_path_factory.mktemp("mistakes")
    table = d / "gold.pbsdf"
    rough_gold(table)
    R.write_capture(R.Rig(str(table), res=48), d / "gold", [60.0, 100.0], "physical",
                    np.degrees(pm.retarder_angles(36)), spp=32, seed=3)
    return d / "gold"


def _edit(p, change):
    doc = json.loads((p / "capture.json").read_text())
    change(doc)
    (p / "capture.json").write_text(json.dumps(doc))


def _images(p, change):
    c = cap.load(p)
    peak = max(cap.read_exr(c.folder / im.file).max() for im in c.images)
    for im in c.images:
        cap.write_exr(c.folder / im.file, change(cap.read_exr(c.folder / im.file), peak))


def flipped_arm(p):
    """The arm's sign flipped: each light mirrored across the vertical plane through the camera."""
    c = cap.load(p)
    e0 = c.camera.position - c.sphere_center
    e0[1] = 0.0
    e1 = np.cross(geo.UP, e0 / np.linalg.norm(e0))

    def change(doc):
        for lt in doc["lights"]:
            q = np.asarray(lt["position"]) - c.sphere_center
            lt["position"] = (c.sphere_center + q - 2 * (q @ e1) * e1).tolist()
    _edit(p, change)


def arm_in_radians(p):
    """The lights as arm angles, written in radians."""
    c = cap.load(p)

    def change(doc):
        for lt in doc["lights"]:
            q = np.asarray(lt.pop("position")) - c.sphere_center
            lt["arm_deg"], lt["distance"] = float(np.radians(float(lt["id"][len("alpha"):]))), float(np.linalg.norm(q))
    _edit(p, change)


def srgb_encoded(p):
    def encode(v, peak):
        x = np.maximum(v / peak, 0.0)
        return peak * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    _images(p, encode)


def eight_bit_codes(p):
    _images(p, lambda v, peak: np.round(v / peak * 255))


def wrong_scale(p):
    _edit(p, lambda doc: [im.update(scale=100.0) for im in doc["images"]])


def dark_frame_over_subtracted(p):
    _images(p, lambda v, peak: v - 0.01 * peak)


MISTAKES = {
    flipped_arm: "error: .*the sample's highlight is at pixel .* is the arm's sign or zero flipped",
    arm_in_radians: r"error: .*every light is within 1\.7° of the camera .* the arm angles look like radians",
    srgb_encoded: "warning: 2 of 2 lights and bands .* leave least-squares residuals up to .* values not linear",
    eight_bit_codes: "warning: .*k00.exr: every value is a whole number from 0 to 255: 8-bit codes",
    wrong_scale: r"warning: the measured entries alone reflect \d+(\.\d+)?× the light they receive",
    dark_frame_over_subtracted: "warning: .* below zero by more than 3σ of the pixel noise .* black level",
}


def _outcome(p, out):
    """``error: …`` where the acquisition refuses the capture, else ``warning: …`` per warning (none: empty)."""
    try:
        r = A.acquire(p, out, grid_shape=(37, 19, 19), figures=False, progress=False)
    except cap.CaptureError as e:
        return "error: " + str(e)
    return "\n".join("warning: " + w for w in r["warnings"])


def test_the_correct_capture_has_no_warning(gold, tmp_path):
    assert _outcome(gold, tmp_path / "t.pbsdf") == ""


@pytest.mark.parametrize("mistake", list(MISTAKES), ids=lambda f: f.__name__)
def test_a_mistake_in_the_capture_is_caught(gold, tmp_path, mistake):
    p = tmp_path / "capture"
    shutil.copytree(gold, p)
    mistake(p)
    got = _outcome(p, tmp_path / "t.pbsdf")
    assert any(re.search(MISTAKES[mistake], line) for line in got.splitlines() or [""]), got


def test_a_glossy_sphere_is_refused_as_the_diffuse_reference(gold):
    with pytest.raises(cap.CaptureError, match=r"spreads over \d+% of its median .* not a diffuse reference"):
        radiometric(cap.load(gold))


def test_the_light_polarizer_and_qwp_swapped_in_the_direct_scheme_is_caught(tmp_path):
    """The direct scheme's 16 settings fit any photographs exactly, so its
    residuals cannot see a mistake in the optics. With the light's QWP
    before its polarizer the light leaves linear whatever the QWP's angle:
    the "circular" state photographs as the horizontal one (here: the
    horizontal state rendered again, with other noise), the gold table's
    entries are off by 100 % of M00 in the median (its circular column
    made up), and the photographs' likeness says so. The correct capture:
    no warning."""
    require_variant("llvm_ad_mono_polarized")
    rough_gold(tmp_path / "gold.pbsdf")
    rig = R.Rig(str(tmp_path / "gold.pbsdf"), res=48)
    for name, seed in (("right", 3), ("again", 4)):
        R.write_capture(rig, tmp_path / name, [60.0, 100.0], "direct", spp=32, seed=seed)
    assert _outcome(tmp_path / "right", tmp_path / "right.pbsdf") == ""
    shutil.copytree(tmp_path / "right", tmp_path / "swapped")
    doc = json.loads((tmp_path / "right" / "capture.json").read_text())
    key = lambda e, p, q: (e["light"], e["band"], p, q, e["camera_qwp_deg"], e["camera_polarizer_deg"])
    horizontal = {key(e, 0.0, 0.0): e["file"] for e in doc["images"]
                  if (e["light_polarizer_deg"], e["light_qwp_deg"]) == (0.0, 0.0)}
    n = 0
    for e in doc["images"]:
        if (e["light_polarizer_deg"], e["light_qwp_deg"]) == (0.0, 45.0):  # the circular state, really horizontal
            shutil.copy(tmp_path / "again" / horizontal[key(e, 0.0, 0.0)], tmp_path / "swapped" / e["file"])
            n += 1
    assert n == 8  # 4 analyzers × 2 lights
    got = _outcome(tmp_path / "swapped", tmp_path / "swapped.pbsdf")
    assert re.search(r"warning: 2 of 2 lights and bands \(e\.g\. alpha\d+ 550\) photograph the light's states "
                     r"\(polarizer 0°, QWP 0°\) and \(polarizer 0°, QWP 45°\) alike through every state of the other "
                     r"arm.*the light's QWP before its polarizer", got), got


def test_the_two_arms_swapped_are_the_transposed_sample():
    """Why the arms swapped cannot be caught from photographs: with the
    light's and the camera's optics records exchanged, every setting's
    design row is that of the true one for D·Mᵀ·D (D = diag(1, 1, 1, −1)),
    at any retardance, so each pixel's least squares fits D·Mᵀ·D with the
    true residual; a linear polarizer or retarder, the only references a
    rig has, equals its own D·Mᵀ·D, and so does Fresnel reflection:
    only a sample whose response is not reciprocal in that sense can tell."""
    rng = np.random.default_rng(1)
    dd = np.diag([1.0, 1.0, 1.0, -1.0])
    for ret in ((90.0, 90.0), (84.0, 93.0)):
        for th in np.degrees(pm.retarder_angles(36)):
            o = (0.0, th, 5 * th, 90.0)
            row, swapped = pm.optics_row(o, ret), pm.optics_row((o[3], o[2], o[1], o[0]), ret[::-1])
            m = rng.normal(size=(4, 4))
            assert abs(row @ m.ravel() - swapped @ (dd @ m.T @ dd).ravel()) < 1e-12
    for m in (pm.linear_polarizer(0.3), pm.retarder(0.7, 1.4), pm.fresnel_mueller(np.array([0.6]), 0.2 + 3.1j)[0]):
        np.testing.assert_allclose(dd @ m.T @ dd, m, atol=1e-12)
