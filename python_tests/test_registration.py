"""Registration: the retarders' refraction moves each photograph with the
optics' angles; ``calibrate registration`` measures every photograph's
homography from a checkerboard in view and the acquisition reads the
photographs through them.

A gold sphere's photographs (noise-free, so that what is measured is the
registration), each moved by 0.5–2 px with the camera QWP's angle, a
checkerboard (5.6 px squares, blurred by 0.5 px) beside it: the shifts are
measured within 0.05 px, and the table acquired with them is as close to
the unmoved photographs' as the true shifts make it (the 95th percentile of
the entries' error 6.2 % of M00 against 5.5 %, the median polarized entry
1.1 % against 1.1 %: bilinear resampling of a 48-pixel sphere); as
photographed, 72 % and 13 %. (Before: no registration; every photograph
was read as if taken through the reference's optics.)"""

from __future__ import annotations

import json

import numpy as np
import pytest

import pbrdf_mitsuba.acquire as A
from conftest import require_variant
from pbrdf_mitsuba import capture as cap
from pbrdf_mitsuba import polarimetry as pm
from pbrdf_mitsuba import registration as reg
from pbrdf_mitsuba import rig as R
from pbrdf_mitsuba import tensor_file
from pbrdf_mitsuba.calibrate.__main__ import calibrate, main
from synthetic import rough_gold, shifted_capture

K36 = np.degrees(pm.retarder_angles(36))


def refraction(entry):
    """0.5–2 px, turning with the camera QWP; none at its 0° (the reference photograph's)."""
    t = np.radians(entry["camera_qwp_deg"])
    if abs(np.sin(t)) < 1e-9:
        return 0.0, 0.0
    r = 0.5 + 1.5 * np.sin(t) ** 2
    return r * np.cos(2 * t + 0.4), r * np.sin(2 * t + 0.4)


@pytest.fixture(scope="module")
def gold(tmp_path_factory):
    require_variant("llvm_ad_mono_polarized")
    d = tmp_path_factory.mktemp("registration")
    rough_gold(d / "gold.pbsdf")
    src = R.write_capture(R.Rig(str(d / "gold.pbsdf"), res=48), d / "src", [60.0, 100.0], "physical", K36, spp=8,
                          seed=5).parent
    info = {}
    for name, shift in (("still", lambda e: (0.0, 0.0)), ("moved", refraction)):
        (d / name).mkdir()
        info[name] = shifted_capture(src, d / name, shift)
    return d, info


def _raw(capture, out, calibration=None):
    A.acquire(capture, out, grid_shape=(37, 19, 19), jitter=1, calibration=calibration, figures=False)
    t = tensor_file.read(out.with_name(out.stem + "_raw.pbsdf"))
    return t["M"][..., 0, :, :], t["count"]


def test_registered_photographs_acquire_as_unmoved_ones(gold, tmp_path, capsys):
    d, info = gold
    region = info["moved"]["region"]
    shifts = info["moved"]["shifts"]
    assert 0.49 < min(np.hypot(*s) for s in shifts.values() if any(s)) and max(np.hypot(*s) for s in shifts.values()) < 2.01
    cal = tmp_path / "cal.json"
    assert main(["registration", str(d / "moved"), "--board", "6x5", "--region", ",".join(map(str, region)),
                 "--out", str(cal)]) == 0
    assert "photographs registered to" in capsys.readouterr().out
    got = json.loads(cal.read_text())["registration"]
    err = [np.hypot(*(np.array(got[f])[:2, 2] - s)) for f, s in shifts.items()]
    assert max(err) < 0.05, max(err)

    truth, count = _raw(d / "still", tmp_path / "truth.pbsdf")
    ok = (count > 0) & np.isfinite(truth).all((-1, -2)) & (truth[..., 0, 0] > 0.02 * np.nanmax(truth[..., 0, 0]))
    assert ok.sum() > 500
    exact = tmp_path / "exact.json"  # the true shifts: what is left is the resampling's own error
    exact.write_text(json.dumps({"format": "pbrdf-calibration", "registration": {
        f: [[1, 0, s[0]], [0, 1, s[1]], [0, 0, 1]] for f, s in shifts.items()}}))
    errors = {}
    for name, c in (("registered", cal), ("exact", exact), ("as photographed", None)):
        m, cnt = _raw(d / "moved", tmp_path / f"{name.replace(' ', '_')}.pbsdf", c)
        both = ok & (cnt > 0) & np.isfinite(m).all((-1, -2))
        assert both.sum() > 0.9 * ok.sum(), name
        e = (np.abs(m[both] - truth[both]) / truth[both][:, :1, :1]).reshape(-1, 16)
        errors[name] = (float(np.percentile(e.max(1), 95)), float(np.median(e[:, 4:].max(1))))
    assert errors["registered"][0] < 1.25 * errors["exact"][0] + 0.005, errors
    assert errors["registered"][1] < 0.02, errors
    assert errors["as photographed"][1] > 5 * errors["registered"][1], errors


def test_a_board_not_found_is_refused_with_the_photograph(gold, tmp_path):
    d, info = gold
    with pytest.raises(cap.CaptureError, match=r"alpha60.*: no 6 × 5 checkerboard \(inner corners\) found"):
        calibrate("registration", d / "moved", tmp_path / "cal.json", board=(6, 5), region=(0, 0, 40, 40))
    assert not (tmp_path / "cal.json").exists()


def test_warp_reads_the_photograph_at_the_homography():
    """A linear ramp moved by a homography reads back exactly; the pixels
    whose neighbours leave the photograph or are unusable are unusable; the
    variance factor is Σw² of the bilinear weights."""
    v, u = np.mgrid[0:20, 0:30].astype(np.float64)
    photo = 3.0 * u - 2.0 * v + 1.0
    h = reg.parse([[1.01, 0.02, 0.7], [-0.01, 0.99, -1.3], [0.0, 0.0, 1.0]])
    m = np.reshape(h, (3, 3))
    ok = np.ones(photo.shape, bool)
    ok[10, 12] = False
    out, good, spread = reg.warp(photo, ok, h)
    x = m[0, 0] * u + m[0, 1] * v + m[0, 2]
    y = m[1, 0] * u + m[1, 1] * v + m[1, 2]
    inside = (x >= 0) & (y >= 0) & (x <= 29) & (y <= 19)
    assert good.sum() > 0.8 * good.size
    assert not (good & ~inside).any()
    np.testing.assert_allclose(out[good], (3.0 * x - 2.0 * y + 1.0)[good], atol=1e-9)
    near = (np.abs(x - 12) < 1) & (np.abs(y - 10) < 1)
    assert not good[near].any()
    fx, fy = x - np.floor(x), y - np.floor(y)
    np.testing.assert_allclose(spread, ((1 - fx) ** 2 + fx ** 2) * ((1 - fy) ** 2 + fy ** 2), atol=1e-12)
    win = (slice(3, 17), slice(5, 26))  # a window of the camera model's pixels reads the same
    w_out, w_good, w_spread = reg.warp(photo, ok, h, win)
    assert np.array_equal(w_out, out[win]) and np.array_equal(w_good, good[win]) and np.array_equal(w_spread, spread[win])
    still, good0, s0 = reg.warp(photo, np.ones(photo.shape, bool), reg.parse(np.eye(3)))
    assert good0.all() and np.array_equal(still, photo) and (s0 == 1).all()


@pytest.mark.parametrize("h, match", [([[1, 0], [0, 1]], "3 × 3 matrix"), ([[1, 0, 0], [0, 1, 0], [0, 0, 0]], "invertible"),
                                      ([[1, 0, float("nan")], [0, 1, 0], [0, 0, 1]], "finite")])
def test_a_bad_homography_is_refused_with_the_file(gold, tmp_path, h, match):
    d, _ = gold
    doc = json.loads((d / "still" / "capture.json").read_text())
    doc["images"][3]["homography"] = h
    for entry in doc["images"]:
        entry["file"] = str(d / "still" / entry["file"])
    (tmp_path / "capture.json").write_text(json.dumps(doc, allow_nan=True))
    with pytest.raises(cap.CaptureError, match=rf"capture\.json: images\[3\].*homography must be .*{match}"):
        cap.load(tmp_path / "capture.json")


@pytest.mark.parametrize("model", ["translation", "affine", "homography"])
def test_each_model_recovers_its_own_motion(model):
    """Corners moved by a motion of the model come back (misfit 0);
    a translation fitted to an affine motion says how far it misses."""
    from pbrdf_mitsuba.calibrate.registration import fit

    g = np.stack(np.meshgrid(np.arange(6) * 5.6 + 60, np.arange(5) * 5.6 + 8), -1).reshape(-1, 2)
    h = {"translation": [[1, 0, 1.3], [0, 1, -0.7], [0, 0, 1]],
         "affine": [[1.01, 0.02, 1.3], [-0.015, 0.995, -0.7], [0, 0, 1]],
         "homography": [[1.01, 0.02, 1.3], [-0.015, 0.995, -0.7], [1e-4, -2e-4, 1]]}[model]
    q = np.hstack([g, np.ones((len(g), 1))]) @ np.array(h).T
    got, rms = fit(g, q[:, :2] / q[:, 2:], model)
    np.testing.assert_allclose(got, np.array(h) / h[2][2], atol=1e-4)  # OpenCV's homography: single precision
    assert rms < 1e-4
    if model != "translation":
        assert fit(g, q[:, :2] / q[:, 2:], "translation")[1] > 0.1


@pytest.mark.parametrize("entry, match", [
    ([[1, 0, 0]], r"registration at alpha60/550nm/k00\.exr: homography must be a 3 × 3 matrix"),
    ("none", r"registration must map image files to 3 × 3 homographies"),
])
def test_a_bad_registration_in_a_calibration_is_refused(tmp_path, entry, match):
    from pbrdf_mitsuba import calibration

    f = tmp_path / "cal.json"
    f.write_text(json.dumps({"format": "pbrdf-calibration",
                             "registration": entry if isinstance(entry, str) else {"alpha60/550nm/k00.exr": entry}}))
    with pytest.raises(cap.CaptureError, match=rf"cal\.json: {match}"):
        calibration.load(f)
