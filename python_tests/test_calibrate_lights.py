"""The lights' positions from a mirror sphere's highlights (paper §6): a
chrome sphere (a Cr conductor of roughness 0.01) photographed by the rig
at a lab's distances (camera at 20 sphere radii, the arm at 16), four
lights from 40° to 130° of arm angle, recorded on the arm (``arm_deg``).
The arm's zero offset is recovered (within 0.2°; measured 0.05°), the
calibrated positions reproject onto the highlights within 0.2 px (measured
0.03 px) and the acquisition uses them;
an arm whose sign is flipped or whose angles are in radians is refused,
saying which. (Before: no such step; the acquisition took the recorded
positions, flipped or not.)"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

import pbrdf_mitsuba.acquire as A
from conftest import require_variant
from pbrdf_mitsuba import capture as cap
from pbrdf_mitsuba import rig as R
from pbrdf_mitsuba import table as T
from pbrdf_mitsuba.calibrate.lights import lights

ANGLES = (40.0, 70.0, 100.0, 130.0)


@pytest.fixture(scope="module")
def chrome(tmp_path_factory):
    require_variant("llvm_ad_mono_polarized")
    d = tmp_path_factory.mktemp("chrome")
    T.tabulate("roughconductor", d / "chrome.pbsdf", shape=(37, 19, 46), bands=[550.0],
               params={"material": "Cr", "alpha": 0.01}, progress=False)
    rig = R.Rig(str(d / "chrome.pbsdf"), res=128, camera_distance=20.0, light_distance=16.0)
    R.write_capture(rig, d / "positions", list(ANGLES), "direct", spp=16, seed=1)
    return d


def on_the_arm(src, dst, recorded):
    """``src`` with its lights recorded as arm angles ``recorded(α)`` (degrees) and their distances."""
    shutil.copytree(src, dst)
    doc = json.loads((dst / "capture.json").read_text())
    for lt in doc["lights"]:
        q = np.asarray(lt.pop("position")) - np.asarray(doc["sphere"]["center"])
        lt["arm_deg"], lt["distance"] = float(recorded(float(lt["id"][len("alpha"):]))), float(np.linalg.norm(q))
    (dst / "capture.json").write_text(json.dumps(doc))
    return dst


def _angle_deg(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


@pytest.mark.parametrize("offset", [0.0, 3.0])
def test_the_arms_zero_offset_is_recovered(chrome, tmp_path, offset):
    truth = cap.load(chrome / "positions").lights
    p = on_the_arm(chrome / "positions", tmp_path / "arm", lambda a: a - offset)
    r = lights(cap.load(p))
    assert r["model"]["kind"] == "arm" and r["lights_seen"] == len(ANGLES)
    assert abs(r["model"]["zero_offset_deg"] - offset) < 0.2, r["model"]  # measured: 0.05°
    assert r["rms_px"] < 0.2 and max(r["calibrated_px"].values()) < 0.3, r  # measured: 0.03 px
    assert all(_angle_deg(r["light_positions"][k], truth[k]) < 0.2 for k in truth), r["light_positions"]
    if offset:  # as recorded, the highlights are off by the offset's half (the normal turns half as far)
        assert max(r["recorded_px"].values()) > 2 * max(r["calibrated_px"].values()), r


@pytest.mark.parametrize("recorded, match", [(lambda a: -a, "the arm turns the other way"),
                                             (np.radians, "the arm angles look like radians")],
                         ids=["flipped sign", "radians"])
def test_a_wrong_arm_is_refused(chrome, tmp_path, recorded, match):
    p = on_the_arm(chrome / "positions", tmp_path / "arm", recorded)
    with pytest.raises(cap.CaptureError, match=r"the arm's model misses the mirror sphere's highlights by .* " + match):
        lights(cap.load(p))


def test_free_positions_are_turned_onto_their_highlights(chrome, tmp_path):
    """Lights given by positions, each recorded 2° off around the vertical: turned back within 0.5°."""
    truth = cap.load(chrome / "positions").lights
    p = tmp_path / "turned"
    shutil.copytree(chrome / "positions", p)
    doc = json.loads((p / "capture.json").read_text())
    t = np.radians(2.0)
    turn = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    for lt in doc["lights"]:
        lt["position"] = (turn @ np.asarray(lt["position"])).tolist()
    (p / "capture.json").write_text(json.dumps(doc))
    r = lights(cap.load(p))
    assert r["model"]["kind"] == "free" and r["rms_px"] < 0.05
    assert all(_angle_deg(r["light_positions"][k], truth[k]) < 0.5 for k in truth), \
        {k: _angle_deg(r["light_positions"][k], truth[k]) for k in truth}
    assert min(r["recorded_px"].values()) > 0.4  # as recorded: visibly off


def test_the_command_writes_the_positions_and_the_acquisition_uses_them(chrome, tmp_path):
    p = on_the_arm(chrome / "positions", tmp_path / "arm", lambda a: a - 3.0)
    cal = tmp_path / "cal.json"
    run = subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.calibrate", "lights", str(p), "--out", str(cal),
                          "--workers", "2"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "zero offset +" in run.stdout and "reprojection" in run.stdout, run.stdout
    positions = json.loads(cal.read_text())["light_positions"]
    assert positions == lights(cap.load(p))["light_positions"]  # each light's highlight in a worker: the same
    kw = dict(grid_shape=(37, 19, 19), jitter=1, figures=False, progress=False, fill=False)
    before = A.acquire(p, tmp_path / "before.pbsdf", **kw)
    after = A.acquire(p, tmp_path / "after.pbsdf", calibration=cal, **kw)
    truth = A.acquire(chrome / "positions", tmp_path / "truth.pbsdf", **kw)
    # The photographs' θd range: half the light–camera angle, off by the offset's half as recorded.
    t0, t1, t2 = (r["photographs_theta_d_deg"] for r in (truth, before, after))
    assert abs(t1[0] - t0[0]) > 1.0 and abs(t2[0] - t0[0]) < 0.3 and abs(t2[1] - t0[1]) < 0.3, (t0, t1, t2)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "pbrdf-calibration", "light_positions": {"nowhere": [0.0, 1.0, 2.0]}}))
    with pytest.raises(cap.CaptureError, match="light_positions names lights the capture .* lacks: nowhere"):
        A.acquire(p, tmp_path / "bad.pbsdf", calibration=bad, **kw)
