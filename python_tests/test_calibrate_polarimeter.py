"""The polarimeter calibrated as polarimetry labs do (the eigenvalue
calibration method) and the QWPs' retardance per band and arm, from
straight-through photographs of the light through air, two polarizers and
a retarder (16-bit TIFF with shot noise, the region's mean at 10⁻⁴).

A gold sphere photographed through non-ideal optics — QWPs of retardance 84°
with 3 % diattenuation, every element turned by 1–2° — while the capture
records ideal ones at the nominal angles: the table acquired with the
calibration equals the one ideal optics give within 0.3 % of M00 in every
entry (measured 0.07 %; one factor apart, the light's brightness straight
through, which the radiometric step sets); with the ideal model its
polarized entries are 19–21 % off. (Before: no such step; the ideal model
was the only one, and nothing warned.)"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import pbrdf_mitsuba.acquire as A
from conftest import require_variant
from pbrdf_mitsuba import capture as cap
from pbrdf_mitsuba import polarimetry as pm
from pbrdf_mitsuba import rig as R
from pbrdf_mitsuba import tensor_file
from pbrdf_mitsuba.calibrate.__main__ import calibrate, main
from synthetic import photographs_through, reference_capture, reference_samples, rig_optics, rough_gold

K36 = np.degrees(pm.retarder_angles(36))
REAL = rig_optics((84.0, 84.0), 0.03, (1.0, 2.0, -1.5, 1.5))


@pytest.fixture(scope="module")
def gold(tmp_path_factory):
    require_variant("llvm_ad_mono_polarized")
    d = tmp_path_factory.mktemp("polarimeter")
    rough_gold(d / "gold.pbsdf")
    src = R.write_capture(R.Rig(str(d / "gold.pbsdf"), res=40), d / "src", [60.0, 100.0], "physical", K36, spp=8,
                          seed=3).parent
    for name, optics in (("ideal", rig_optics()), ("real", REAL)):
        (d / name).mkdir()
        photographs_through(src, d / name, {550.0: optics})
    return d


def _raw(capture, out, calibration=None):
    A.acquire(capture, out, grid_shape=(37, 19, 19), jitter=1, calibration=calibration, figures=False)
    t = tensor_file.read(out.with_name(out.stem + "_raw.pbsdf"))
    return t["M"][..., 0, :, :], t["count"]


def test_the_eigenvalue_calibration_acquires_through_non_ideal_optics(gold, tmp_path):
    ref = reference_capture(tmp_path / "ref", {550.0: REAL}, K36)
    cal = tmp_path / "cal.json"
    r = calibrate("polarimeter", ref, cal, for_capture=gold / "real")
    found = r["bands"]["550"]["samples"]
    true = {s[0]: s[3] for s in reference_samples()}
    assert [s["kind"] for s in found] == ["polarizer", "polarizer", "retarder"]
    assert abs(found[1]["angle_deg"] - 91.2) < 0.1 and abs(found[2]["angle_deg"] - 31.5) < 0.1, found
    assert abs(found[2]["retardance_deg"] - 87.0) < 0.2 and abs(found[0]["transmission"] - true["p0"][0, 0]) < 1e-3
    assert max(r["bands"]["550"]["misfit"]) < 0.01
    assert any("light QWP's retardance at 550 nm is 83.9" in w for w in r["warnings"]), r["warnings"]
    assert "polarimeter" in json.loads(cal.read_text())

    truth, count = _raw(gold / "ideal", tmp_path / "truth.pbsdf")
    ok = (count > 0) & np.isfinite(truth).all((-1, -2))
    ok &= truth[..., 0, 0] > 0.02 * truth[ok][:, 0, 0].max()
    assert ok.sum() > 500
    errors = {}
    for name, c in (("calibrated", cal), ("ideal model", None)):
        m, _ = _raw(gold / "real", tmp_path / f"{name.replace(' ', '_')}.pbsdf", c)
        k = np.median(truth[ok][:, 0, 0] / m[ok][:, 0, 0])
        assert 0.9 < k < 1.1, (name, k)
        e = np.abs(k * m[ok] - truth[ok]) / truth[ok][:, :1, :1]
        errors[name] = (float(e.max()), float(np.median(e[:, 1:, :].max((1, 2)))))
    assert errors["calibrated"][0] < 3e-3, errors
    assert errors["ideal model"][1] > 0.1, errors


def test_retardance_per_band_and_arm_is_recovered(tmp_path, capsys):
    """QWPs recorded at 90° whose true retardances are 80–95°, differing per
    band and arm, with the QWPs and the camera polarizer turned against the
    light polarizer: each retardance within 0.5° (measured 0.05°), the
    relative angles within 0.1°, and the command line says which differ from
    the capture's record."""
    true = {450.0: (80.0, 95.0), 650.0: (88.0, 83.0)}
    optics = {b: rig_optics(ret, 0.0, (0.0, 1.5, -2.0, 0.7)) for b, ret in true.items()}
    ref = reference_capture(tmp_path / "ref", optics, K36, seed=1)
    cal = tmp_path / "cal.json"
    assert main(["polarimeter", str(ref), "--out", str(cal)]) == 0
    out = capsys.readouterr().out
    assert "warning: the light QWP's retardance at 450 nm is 80.0" in out, out
    el = json.loads(cal.read_text())["steps"]["polarimeter"]["elements"]
    for b, (rl, rc) in true.items():
        got = el["retardance_deg"][format(b, "g")]
        assert abs(got[0] - rl) < 0.5 and abs(got[1] - rc) < 0.5, (b, got)
    assert abs(el["qwp_offsets_deg"]["light_qwp_deg"] - 1.5) < 0.1
    assert abs(el["qwp_offsets_deg"]["camera_qwp_deg"] + 2.0) < 0.1
    assert abs(el["camera_polarizer_offset_deg"] - 0.7) < 0.1


def test_a_capture_of_the_sample_alone_cannot_see_a_retardance_error():
    """Why the retardance needs the reference photographs: the settings'
    design rows at retardance δ′ are those at δ times one fixed matrix, so
    every pixel's Mueller matrix absorbs the error and the least-squares
    residual — all that the optics step has — is the same."""
    rows = lambda d: np.array([pm.optics_row((0.0, t, 5 * t, 0.0), d) for t in K36])
    a, b = rows((90.0, 90.0)), rows((80.0, 95.0))
    t = np.linalg.lstsq(a, b, rcond=None)[0]
    assert np.abs(a @ t - b).max() < 1e-12
    f = np.random.default_rng(0).normal(size=(len(K36), 50))
    res = lambda d: np.linalg.norm(f - d @ np.linalg.lstsq(d, f, rcond=None)[0])
    assert abs(res(a) - res(b)) < 1e-9 * res(a)


def _edit(ref, change):
    doc = json.loads(ref.read_text())
    change(doc)
    ref.write_text(json.dumps(doc))


@pytest.mark.parametrize("mistake, match", [
    ("no retarder", r"reference\.json: 550 nm: the eigenvalue calibration needs air \(first\), at least one polarizer "
                    r"and at least one retarder"),
    ("mirror", "cannot tell the polarimeter from its mirror image"),
    ("turned polarizer", "the polarizers' the same throughout"),
    ("saturated", "every exposure saturates in the region"),
    ("too few settings", "do not determine the polarimeter"),
    ("unknown sample", r"images\[0\] .*: unknown sample 'p45'"),
])
def test_a_reference_that_cannot_calibrate_is_refused(tmp_path, mistake, match):
    samples = [s for s in reference_samples() if not (mistake == "no retarder" and s[1] == "retarder")]
    if mistake == "mirror":
        samples = [s if s[1] != "retarder" else (s[0], s[1], 0.0, pm.diattenuating_retarder(0.0, 1, 0, 1.5))
                   for s in samples]
    thetas = K36[:20] if mistake == "too few settings" else K36
    ref = reference_capture(tmp_path / "ref", {550.0: rig_optics()}, thetas, samples=samples)
    if mistake == "turned polarizer":
        _edit(ref, lambda d: d["images"][3].update(light_polarizer_deg=5.0))
    if mistake == "saturated":
        _edit(ref, lambda d: d["camera"].update(saturation=1000.0))
    if mistake == "unknown sample":
        _edit(ref, lambda d: d["images"][0].update(sample="p45"))
    with pytest.raises(cap.CaptureError, match=match):
        calibrate("polarimeter", ref, tmp_path / "cal.json")
    assert not (tmp_path / "cal.json").exists()


def test_a_capture_photographed_with_other_polarizers_is_refused(gold, tmp_path):
    """The calibration holds for the polarizers it was photographed with: a
    capture whose polarizer stands elsewhere is refused before any work."""
    ref = reference_capture(tmp_path / "ref", {550.0: REAL}, K36)
    _edit(ref, lambda d: [im.update(camera_polarizer_deg=90.0) for im in d["images"]])
    cal = tmp_path / "cal.json"
    calibrate("polarimeter", ref, cal)
    shutil.copytree(gold / "real", tmp_path / "real")
    with pytest.raises(cap.CaptureError, match=r"light 'alpha60', 550 nm: optics .*calibrated with the polarizers at "
                                               r"0° \(light\) and 90° \(camera\)"):
        A.acquire(tmp_path / "real", tmp_path / "t.pbsdf", grid_shape=(37, 19, 19), calibration=cal, figures=False)
    with pytest.raises(cap.CaptureError, match=r"no reference photographs at 550 nm, which the capture .* has"):
        calibrate("polarimeter", reference_capture(tmp_path / "ref450", {450.0: REAL}, K36), tmp_path / "c2.json",
                  for_capture=gold / "real")


def test_a_calibration_without_the_band_or_with_a_broken_polarimeter_is_refused(tmp_path):
    from pbrdf_mitsuba import calibration

    ref = reference_capture(tmp_path / "ref", {550.0: REAL}, K36)
    cal = tmp_path / "cal.json"
    calibrate("polarimeter", ref, cal)
    assert calibration.load(cal, [550.0])
    with pytest.raises(cap.CaptureError, match=r"cal\.json: no polarimeter calibration at 450 nm"):
        calibration.load(cal, [450.0])
    _edit(cal, lambda d: d["polarimeter"]["550"].pop("analyzer"))
    with pytest.raises(cap.CaptureError, match=r"cal\.json: polarimeter at 550 nm: "):
        calibration.load(cal)
