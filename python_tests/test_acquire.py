"""The acquisition, proven by round trips: table T → the rig's photographs
(Mitsuba light transport through the optics, Monte Carlo noise) → capture →
acquisition → T′, on the real Spectralon table and on a strongly polarizing
gold conductor; and the calibration steps, each recovering an error injected
into a rig capture.

The photographs' light angles are α = 2·θd of grid nodes, and the
acquisitions use one lookup at each node (``jitter=1``), so that T′ is
compared with T at its own nodes: what remains is the photographs' noise,
the bilinear interpolation of the pixels and θd's variation over the sphere
(the camera and light at 400 radii: ±0.07°).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

import pbrdf_mitsuba.acquire as A
from pbrdf_mitsuba import geometry as geo
from conftest import SPECTRALON, require_variant
from synthetic import camera_capture, consistent_capture, expected_photographs, flat_capture, lab_capture, rough_gold
from pbrdf_mitsuba import capture as cap
from pbrdf_mitsuba import polarimetry as pm
from pbrdf_mitsuba import rig as R
from pbrdf_mitsuba import table as T
from pbrdf_mitsuba import tensor_file

K36 = np.degrees(pm.retarder_angles(36))
# Gold's injected optics misalignment (light polarizer, light QWP, camera QWP, camera polarizer), degrees.
OFFSETS = (1.5, -1.0, 1.5, 0.5)


def _errors(raw, ref, count, floor: float = 1e-6):
    """Over measured entries whose M00 is at least ``floor`` of the largest
    at their θd: |ΔM00|/M00 and max|ΔM|/M00, and their θd node index. (In
    a specular lobe's tail M00 falls by orders of magnitude per cell, and a
    pixel, which averages over its footprint, overestimates it there.)"""
    peak = ref[..., 0, 0].max(axis=(0, 2), keepdims=True)
    ok = (count > 0) & (ref[..., 0, 0] > floor * peak)
    d = raw[ok] - ref[ok]
    m00 = ref[ok][:, 0, 0]
    return np.abs(d[:, 0, 0]) / m00, np.abs(d).max((1, 2)) / m00, np.nonzero(ok)[1]


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    require_variant("llvm_ad_mono_polarized")
    d = tmp_path_factory.mktemp("acquire")
    gold = d / "gold.pbsdf"
    rough_gold(gold)
    lambert = d / "lambert.pbsdf"
    grids = tensor_file.kaist_grids(5, 4, 4)
    m = np.zeros((5, 4, 4, 1, 4, 4), np.float32)
    m[..., 0, 0] = 0.99 / np.pi
    tensor_file.write(lambert, {"phi_d": grids[0][None], "theta_d": grids[1][None], "theta_h": grids[2][None],
                                "wvls": np.array([550], np.uint16), "M": m})
    out = {"gold_table": gold}
    # Spectralon: θd nodes of its 22 × 9 × 9 grid are k·11.25°; photographs at θd 11.25°–45°.
    out["spectralon"] = R.write_capture(R.Rig(str(SPECTRALON), res=40), d / "spectralon", [22.5, 45.0, 67.5, 90.0],
                                        "physical", K36, bands=[550.0], spp=32, seed=1)
    out["spectralon_direct"] = R.write_capture(R.Rig(str(SPECTRALON), res=40), d / "spectralon_direct", [45.0, 90.0],
                                               "direct", bands=[450.0, 650.0], spp=32, seed=2)
    # Gold on its 37 × 19 × 19 grid (θd nodes k·5°), photographed by a misaligned rig.
    out["gold"] = R.write_capture(R.Rig(str(gold), res=48), d / "gold", [60.0, 100.0], "physical", K36, spp=32, seed=3,
                                  offsets=OFFSETS)
    out["lambert"] = R.write_capture(R.Rig(str(lambert), res=32), d / "lambert", [40.0, 80.0], "direct", spp=32, seed=4)
    out["dir"] = d
    return out


def test_spectralon_round_trip(captures, tmp_path):
    """Physical mode (K = 36): T′ equals T at the measured nodes within
    the photographs' noise (32 spp: median |ΔM00|/M00 measured 1–2 %), the
    whole matrix too; holes exactly at the θd nodes no photograph has (0°
    and ≥ 56.25°), zeros below the horizon, and the filled table has none."""
    r = A.acquire(captures["spectralon"], tmp_path / "t.pbsdf", grid_shape=(22, 9, 9), jitter=1, figures=True)
    raw = tensor_file.read(tmp_path / "t_raw.pbsdf")
    count = raw["count"]
    ref = T.load(SPECTRALON).m[..., 2, :, :]  # 550 nm
    rel00, rel, td = _errors(raw["M"][..., 0, :, :], ref, count)
    for j in (1, 2, 3, 4):
        assert np.median(rel00[td == j]) < 0.04 and np.median(rel[td == j]) < 0.06, j
    assert np.quantile(rel00, 0.9) < 0.15
    feas = geo.above_horizon(A.kaist_grids((22, 9, 9)))
    nan = np.isnan(raw["M"][..., 0, 0, 0])
    seen = np.isin(np.arange(9), [1, 2, 3, 4])
    assert nan[:, ~seen][feas[:, ~seen]].all(), "an entry no photograph sees must be a hole"
    assert (raw["M"][~feas] == 0).all() and (count[~feas] == 0).all()
    assert (count[:, seen][feas[:, seen]] > 0).mean() > 0.85  # grazing θh is where pixels run out
    filled = T.load(tmp_path / "t.pbsdf")
    assert np.isfinite(filled.m).all()
    assert r["coverage"] < 0.6 and np.allclose(r["theta_d_seen_deg"], [11.25, 45.0])
    assert (tmp_path / "t_coverage.png").stat().st_size > 1000
    hist = tensor_file.history(raw)
    assert hist[-1]["command"] == "acquire" and hist[-1]["parameters"]["jitter"] == 1


def test_direct_mode_several_bands(captures, tmp_path):
    """The direct scheme (4 light states × 4 analyzers) at two bands; a band
    the capture lacks is refused naming the capture."""
    A.acquire(captures["spectralon_direct"], tmp_path / "t.pbsdf", grid_shape=(22, 9, 9), jitter=1, figures=False)
    raw = tensor_file.read(tmp_path / "t_raw.pbsdf")
    assert list(raw["wvls"]) == [450, 650]
    ref = T.load(SPECTRALON).m
    for k, band in ((0, 0), (1, 4)):
        rel00, rel, td = _errors(raw["M"][..., k, :, :], ref[..., band, :, :], raw["count"])
        assert np.median(rel00) < 0.04 and np.median(rel) < 0.06, band
    with pytest.raises(cap.CaptureError, match=r"capture\.json: no images at 550 nm"):
        A.acquire(captures["spectralon_direct"], tmp_path / "u.pbsdf", grid_shape=(22, 9, 9), bands=[550.0])


def test_optics_offsets_are_recovered_and_matter(captures, tmp_path):
    """Gold photographed through optics rotated by OFFSETS (the capture
    records the nominal angles): the calibration recovers each offset within
    0.2° (the same in worker processes); the table acquired with it matches T in its specular lobe (M00 ≥
    20 % of the peak at each θd: median max|ΔM|/M00 4.5 % measured), signs included (M23 and M32
    of gold are large and of opposite signs), and left uncorrected the same
    offsets raise its error by more than 40 %."""
    from pbrdf_mitsuba.calibrate.__main__ import calibrate

    cal = tmp_path / "cal.json"
    r = calibrate("optics", captures["gold"], cal)
    assert np.abs(np.array(r["offsets_deg"]) - OFFSETS).max() < 0.2, r
    r2 = calibrate("optics", captures["gold"], tmp_path / "cal2.json", workers=2)  # the lights as jobs of two workers
    np.testing.assert_allclose(r2["offsets_deg"], r["offsets_deg"], atol=1e-9)
    assert r2["peak_memory_bytes"] > 0 and not list(tmp_path.glob(".pbrdf-results-*"))
    ref = T.load(captures["gold_table"]).m[..., 0, :, :]
    errs = {}
    for name, c in (("corrected", cal), ("uncorrected", None)):
        A.acquire(captures["gold"], tmp_path / f"{name}.pbsdf", grid_shape=(37, 19, 19), jitter=1, calibration=c,
                  figures=False)
        raw = tensor_file.read(tmp_path / f"{name}_raw.pbsdf")
        rel00, rel, td = _errors(raw["M"][..., 0, :, :], ref, raw["count"], floor=0.2)
        errs[name] = float(np.median(rel))
        if name == "corrected":
            assert np.median(rel) < 0.05 and set(np.unique(td)) == {6, 10}
            m = raw["M"][..., 0, :, :]
            ok = (raw["count"] > 0) & (np.abs(ref[..., 2, 3]) > 0.2 * ref[..., 0, 0])
            assert ok.sum() > 100
            for i, j in ((2, 3), (3, 2)):
                assert (np.sign(m[ok][:, i, j]) == np.sign(ref[ok][:, i, j])).mean() > 0.95, (i, j)
    assert errs["uncorrected"] > 1.4 * errs["corrected"], errs  # measured 7.7 % against 4.5 %


def test_optics_calibration_refuses_a_sample_that_barely_polarizes(captures, tmp_path):
    """Spectralon polarizes too little for the optics' offsets to show: the
    step says so instead of writing offsets fitted to noise."""
    from pbrdf_mitsuba.calibrate.__main__ import calibrate

    with pytest.raises(cap.CaptureError, match="polarizes too little"):
        calibrate("optics", captures["spectralon"], tmp_path / "cal.json")
    assert not (tmp_path / "cal.json").exists()


def test_radiometric_calibration_recovers_the_light(captures, tmp_path):
    """A diffuse sphere of albedo 0.99 whose capture misstates the light's
    intensity by 30 %: the radiometric step recovers the true intensity
    within 1 % (the same in worker processes), and a table acquired with it
    has M00 = 0.99/π within 2 %."""
    from pbrdf_mitsuba.calibrate.__main__ import calibrate

    src = json.loads(captures["lambert"].read_text())
    true = src["light"]["intensity"]["550"]
    src["light"]["intensity"]["550"] = 1.3 * true
    captures["lambert"].write_text(json.dumps(src))
    cal = tmp_path / "cal.json"
    r = calibrate("radiometric", captures["lambert"], cal, albedo=0.99)
    assert abs(r["intensity"]["550"] / true - 1) < 0.01, r
    # The lights as jobs of two worker processes: the same answer, their scratch removed.
    r2 = calibrate("radiometric", captures["lambert"], tmp_path / "cal2.json", albedo=0.99, workers=2)
    assert r2["intensity"] == r["intensity"] and r2["pixels"] == r["pixels"] and r2["peak_memory_bytes"] > 0
    assert not list(tmp_path.glob(".pbrdf-results-*"))
    A.acquire(captures["lambert"], tmp_path / "t.pbsdf", grid_shape=(13, 10, 10), jitter=1, calibration=cal,
              figures=False)
    raw = tensor_file.read(tmp_path / "t_raw.pbsdf")
    m00 = raw["M"][..., 0, 0, 0][raw["count"] > 0]
    assert abs(np.median(m00) * np.pi / 0.99 - 1) < 0.02


def test_shards_and_resume_equal_one_run(captures, tmp_path):
    """Two shards, then a plain run that assembles, give the serial run's
    table; parts of a capture rewritten in place since (same sizes and
    modification times) are not reused."""
    import os
    import shutil

    src = tmp_path / "cap"
    shutil.copytree(captures["spectralon_direct"].parent, src)
    a = tmp_path / "serial.pbsdf"
    A.acquire(src, a, grid_shape=(11, 9, 9), jitter=3, figures=False)
    b = tmp_path / "sharded.pbsdf"
    for i in range(2):
        r = A.acquire(src, b, grid_shape=(11, 9, 9), jitter=3, shard=(i, 2), figures=False)
        assert "shard" in r and not b.exists()
    A.acquire(src, b, grid_shape=(11, 9, 9), jitter=3, figures=False)
    serial = tensor_file.read(a.with_name("serial_raw.pbsdf"))["M"]
    np.testing.assert_array_equal(serial, tensor_file.read(b.with_name("sharded_raw.pbsdf"))["M"])
    c = tmp_path / "again.pbsdf"
    A.acquire(src, c, grid_shape=(11, 9, 9), jitter=3, shard=(0, 2), figures=False)
    for f in src.rglob("*.exr"):  # twice as bright, rewritten in place, times kept
        st = f.stat()
        cap.write_exr(f, 2 * cap.read_exr(f))
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
        assert f.stat().st_size == st.st_size
    A.acquire(src, c, grid_shape=(11, 9, 9), jitter=3, figures=False)
    np.testing.assert_allclose(tensor_file.read(c.with_name("again_raw.pbsdf"))["M"], 2 * serial, rtol=1e-5, atol=1e-7)


def test_command_line(captures, tmp_path):
    """``python -m pbrdf_mitsuba.acquire``: a summary, refusal to overwrite,
    and one line naming the file for a bad capture."""
    run = lambda *a: subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.acquire", *map(str, a)], capture_output=True,
                                    text=True)
    p = run(captures["spectralon_direct"].parent, "--out", tmp_path / "t.pbsdf", "--grid", "11,9,9", "--no-figures")
    assert p.returncode == 0, p.stderr
    assert "feasible entries measured" in p.stdout and "fill: " in p.stdout and "\r" not in p.stderr
    # --no-fill: the raw table and the report, no filled table.
    p = run(captures["spectralon_direct"].parent, "--out", tmp_path / "n.pbsdf", "--grid", "11,9,9", "--no-figures",
            "--no-fill", "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["out"] is None and r["fill"] is None and not (tmp_path / "n.pbsdf").exists()
    assert np.isnan(tensor_file.read(tmp_path / "n_raw.pbsdf")["M"]).any()
    assert json.loads((tmp_path / "n_acquisition.json").read_text())["measured"] == r["measured"]
    # Again into the same output with other settings (--force): no earlier output is left describing another table.
    p = run(captures["spectralon_direct"].parent, "--out", tmp_path / "t.pbsdf", "--grid", "13,5,5", "--force")
    assert p.returncode == 0 and (tmp_path / "t_coverage.png").exists(), p.stderr
    p = run(captures["spectralon_direct"].parent, "--out", tmp_path / "t.pbsdf", "--grid", "11,9,9", "--force",
            "--no-figures")
    assert p.returncode == 0 and not (tmp_path / "t_coverage.png").exists(), p.stderr
    assert tensor_file.read(tmp_path / "t.pbsdf")["M"].shape[:3] == (11, 9, 9)
    assert json.loads((tmp_path / "t_acquisition.json").read_text())["grid"] == [11, 9, 9]
    assert "(default: 0/1)" in " ".join(run("--help").stdout.split())
    p = run(captures["spectralon_direct"].parent, "--out", tmp_path / "t.pbsdf", "--grid", "11,9,9")
    assert p.returncode == 2 and "exists" in p.stderr
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "capture.json").write_text("{")
    p = run(bad, "--out", tmp_path / "u.pbsdf")
    assert p.returncode == 2 and str(bad / "capture.json") in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_sphere_centre_from_the_rigs_silhouette(captures, tmp_path):
    """A sample placed off the arm's axis by (0.12, −0.08, 0.2) radii while
    the capture says nothing of where: the sphere step finds the centre from
    the rig's silhouette (laterally within 1 % of the radius: the edge is
    located to ~0.05 px over ~140 points; along the view only within 0.5
    radii, since at 400 radii a sphere's distance changes its image by
    1/400 per radius), and the table acquired with it matches T as well as
    with the true centre, while the arm's centre, assumed, misplaces every
    lookup."""
    from pbrdf_mitsuba.calibrate.__main__ import calibrate

    true = np.array([0.06, -0.04, 0.1])
    rig = R.Rig(str(SPECTRALON), res=48, center=tuple(true), frame=1.3)
    p = R.write_capture(rig, tmp_path / "cap", [45.0, 90.0], "direct", spp=32, seed=5, silhouette=True,
                        recorded_center=None)
    with pytest.raises(cap.CaptureError, match="no centre"):
        A.acquire(p, tmp_path / "x.pbsdf", grid_shape=(22, 9, 9), jitter=1)
    cal = tmp_path / "cal.json"
    r = calibrate("sphere", p, cal)
    err = np.array(r["sphere_center"]) - true
    assert np.hypot(err[0], err[1]) < 0.01 * rig.radius and abs(err[2]) < 0.5 * rig.radius, r
    ref = T.load(SPECTRALON).m[..., 2, :, :]
    errs = {}
    for name, center in (("calibrated", None), ("true", true), ("assumed", np.zeros(3))):
        c = cal
        if center is not None:
            c = tmp_path / f"{name}.json"
            c.write_text(json.dumps({"format": "pbrdf-calibration", "sphere_center": center.tolist()}))
        A.acquire(p, tmp_path / f"{name}.pbsdf", grid_shape=(22, 9, 9), jitter=1, calibration=c, figures=False)
        raw = tensor_file.read(tmp_path / f"{name}_raw.pbsdf")
        errs[name] = float(np.median(_errors(raw["M"][..., 0, :, :], ref, raw["count"])[1]))
    assert errs["calibrated"] < 1.2 * errs["true"] + 0.005 and errs["assumed"] > 1.5 * errs["calibrated"], errs


def test_what_cannot_be_acquired_is_refused(tmp_path):
    """A light inside the sphere or straight above it, a capture whose
    photographs measure nothing (a radius in the wrong unit), a calibration
    with a negative intensity, a two-number centre, a non-EXR image: one
    clear error each, and no table written."""
    def refused(p, match, **kw):
        with pytest.raises(cap.CaptureError, match=match):
            A.acquire(p, tmp_path / "t.pbsdf", grid_shape=(7, 5, 5), jitter=1, figures=False, **kw)
        assert not (tmp_path / "t.pbsdf").exists() and not (tmp_path / "t_raw.pbsdf").exists()

    refused(flat_capture(tmp_path / "a", [60.0], extra_lights={"inside": np.array([0.1, 0.0, 0.0])}),
            r"light 'inside' .* not outside the sphere")
    refused(flat_capture(tmp_path / "b", [60.0], extra_lights={"up": np.array([0.0, 50.0, 0.0])}),
            r"light 'up' is within 1° of straight above")
    refused(flat_capture(tmp_path / "c", [60.0], radius=0.005), r"no photograph measures any entry")
    good = flat_capture(tmp_path / "d", [60.0])
    for cal, match in (({"intensity": {"550": -3.0}}, "must be positive"), ({"sphere_center": [0, 0]}, "3 finite"),
                       ({"offsets_deg": [1, 2]}, "4 finite")):
        f = tmp_path / "cal.json"
        f.write_text(json.dumps({"format": "pbrdf-calibration", **cal}))
        refused(good, match, calibration=f)
    (tmp_path / "d" / "a60" / "00.exr").write_bytes(b"GIF89a" + bytes(64))
    refused(good, r"00\.exr .*not an OpenEXR, TIFF or PNG file")
    (tmp_path / "d" / "a60" / "00.exr").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    refused(good, r"00\.exr .*not a readable PNG image")


def test_coverage_of_the_papers_rig(tmp_path):
    """The paper's 147 arm angles (9°–173°) on the KAIST θd grid (1°): no
    photograph has θd below 4.5° or above 86.5°, so θd nodes 0°–3° and
    88°–90° are holes (the published dataset's θd < 5° hole is this one);
    every node from 5° to 70° is measured over most of its (φd, θh); above,
    the lit and visible crescent narrows (180° − α wide) until, at 64 pixels
    across, fewer than two pixels hold it (θd ≳ 78°): what a rig's images
    resolve. Coverage depends on geometry alone: flat images suffice."""
    p = flat_capture(tmp_path / "cap", R.PAPER_ANGLES, res=64)
    r = A.acquire(p, tmp_path / "t.pbsdf", grid_shape=(13, 91, 10), jitter=3, figures=False)
    cov = {round(row["theta_d"]): row["coverage"] for row in r["per_theta_d"]}
    shown = {t: v if v is None else round(v, 2) for t, v in cov.items()}
    assert all(not cov[t] for t in (0, 1, 2, 3, 88, 89, 90)), shown
    assert all(cov[t] > 0.7 for t in range(5, 71)), shown
    assert 0 < cov[75] < cov[65] and not any(cov[t] for t in range(80, 91)), shown
    assert r["theta_d_seen_deg"][0] >= 4 and r["theta_d_seen_deg"][1] <= 87


def test_rig_captures_for_the_calibration_steps(tmp_path):
    """``rig capture`` writes what the calibration steps need: an off-axis
    sphere whose capture records no centre, with its silhouette (calibrate
    sphere finds where it really is), and a light intensity other than the
    one recorded; the API's physical mode without retarder angles uses the
    K = 36 design (it raised a TypeError)."""
    from pbrdf_mitsuba.calibrate.__main__ import calibrate

    true = np.array([0.05, -0.03, 0.0])
    p = subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.rig", "capture", "--material", str(SPECTRALON),
                        "--angles", "60", "--mode", "direct", "--res", "40", "--spp", "8", "--sphere-center",
                        ",".join(map(str, true)), "--recorded-center", "none", "--silhouette", "--intensity", "20000",
                        "--recorded-intensity", "26000", "--frame", "1.3", "--out", str(tmp_path / "cap")],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    c = cap.load(tmp_path / "cap")
    assert c.sphere_center is None and c.silhouette.is_file() and c.intensity[550.0] == 26000
    r = calibrate("sphere", tmp_path / "cap", tmp_path / "cal.json")
    assert np.abs(np.array(r["sphere_center"])[:2] - true[:2]).max() < 0.02 * R.Rig("x").radius, r
    s = cap.read_exr(c.folder / c.images[0].file)
    plain = R.write_capture(R.Rig(str(SPECTRALON), res=40, center=tuple(true), frame=1.3), tmp_path / "plain", [60.0],
                            "direct", spp=8)
    brighter = cap.read_exr(cap.load(plain).folder / c.images[0].file)  # 40000, the rig's default
    inner = (s > 0.05 * s.max()) & (brighter > 0.05 * brighter.max())
    assert abs(np.median(brighter[inner]) / np.median(s[inner]) - 2) < 0.3
    k36 = R.write_capture(R.Rig(str(SPECTRALON), res=8), tmp_path / "k36", [60.0], spp=1)
    assert len(cap.load(k36).images) == 36


@pytest.mark.parametrize("radii", [10, 20, 50, 400])
def test_lab_distances_measure_what_the_photographs_see_on_the_default_grid(tmp_path, radii):
    """At lab distances a photograph's θd varies over the sphere by more than
    the default grid's 1° θd cells (±1.3° at 40 radii): every θd node the
    photographs see is measured over ~90 % of its feasible entries at 10, 20,
    50 and 400 radii alike (at 40 radii nodes 41°–49° used to be 0–1 %
    measured, the fill making up the rest), and what the usable pixels see
    (found forward, pixel → entry) is nearly all measured."""
    p = lab_capture(tmp_path / "cap", radii)
    r = A.acquire(p, tmp_path / "t.pbsdf", jitter=1, figures=False, progress=False, fill=False)
    rows = [x for x in r["per_theta_d"] if (x["seen"] or 0) >= 0.03]
    shown = {round(x["theta_d"]): tuple(None if x[k] is None else round(x[k], 3)
                                        for k in ("coverage", "seen", "seen_unmeasured"))
             for x in r["per_theta_d"] if x["coverage"]}
    assert sum(x["coverage"] > 0.85 for x in rows) >= 8, shown  # the nodes inside the photographs' θd range
    assert all(x["seen_unmeasured"] < 0.1 for x in rows), shown
    assert r["rejected_lookups"] == 0 and not r["warnings"], r["warnings"]


def test_each_light_is_solved_once_and_its_stored_solve_gives_the_table(tmp_path, monkeypatch):
    """Each light's photographs are solved once per acquisition, however
    many θd chunks look them up (at 40 radii a light reaches ~3 of the
    default grid's 1° nodes) and across shards, and the table from the
    stored solves is the one from solving in memory, bit for bit."""
    from pbrdf_mitsuba.acquire import backward, photos

    path = lab_capture(tmp_path / "cap", 40.0, res=48)
    c = cap.load(path)
    solved = []
    real = photos.mueller_solve
    monkeypatch.setattr(photos, "mueller_solve", lambda c_, light, *a, **k: solved.append(light) or real(c_, light, *a, **k))
    monkeypatch.setattr(photos.Photos, "CACHE_BYTES", 1)  # as at full size, where a worker's memory holds about one light
    out = tmp_path / "t.pbsdf"
    run = dict(grid_shape=(37, 91, 19), jitter=2, figures=False, progress=False, fill=False)
    A.acquire(path, out, shard=(0, 3), **run)
    first = list(solved)
    assert set(list(c.lights)[0::3]) <= set(first)  # its share, and the lights its chunks asked for besides
    r = A.acquire(path, out, **run)  # the other shards' chunks, then the table
    assert sorted(solved) == sorted(c.lights), "each light solved once"
    assert r["chunks"]["resumed"] == len(range(0, 91, 3))
    raw = tensor_file.read(out.with_name("t_raw.pbsdf"))["M"]
    s = A.Settings(A.kaist_grids((37, 91, 19)), (550.0,), 2, 0, center=tuple(float(x) for x in c.sphere_center))
    nodes = [int(np.argmin(np.abs(np.asarray(s.grids[1]) - np.radians(t)))) for t in (42.0, 45.0, 48.0)]
    mem = backward.tabulate_nodes(c, s, nodes, photos.Photos(c, s, c.sphere_center))[0]
    assert np.isfinite(mem).sum() > 1000
    np.testing.assert_array_equal(raw[:, nodes], mem)


def test_a_stored_solve_damaged_or_rewritten_is_solved_again_never_misread(tmp_path):
    """A light's stored solve whose matrices are damaged, or whose folder
    another acquisition (another identity) rewrote after a worker cached
    it, is solved again: the matrices are the light's, never the wrong
    rows or a crash."""
    from pbrdf_mitsuba.acquire import photos

    c = cap.load(lab_capture(tmp_path / "cap", 40.0, res=32))
    s = A.Settings(A.kaist_grids((37, 91, 19)), (550.0,), 1, 0, center=tuple(float(x) for x in c.sphere_center))
    store, light = tmp_path / "lights", list(c.lights)[3]
    want = np.array(photos.Photos(c, s, c.sphere_center).get(light)[0])  # solved in memory
    first = photos.Photos(c, s, c.sphere_center, store, "X")
    np.testing.assert_array_equal(first.get(light)[0], want)
    folder = next(store.iterdir())
    (folder / "m.npy").write_bytes(b"damaged")
    np.testing.assert_array_equal(photos.Photos(c, s, c.sphere_center, store, "X").get(light)[0], want)
    np.testing.assert_array_equal(first.get(light)[0], want)  # its cached entry maps the solve written again
    other = photos.Photos(c, s, c.sphere_center, store, "Y")
    np.testing.assert_array_equal(other.get(light)[0], want)
    assert json.loads((folder / "light.json").read_text())["identity"] == "Y"
    np.testing.assert_array_equal(first.get(light)[0], want)  # rewritten by "Y": "X" solves it again
    assert json.loads((folder / "light.json").read_text())["identity"] == "X"
    assert not list(store.glob(".tmp-*"))


@pytest.mark.parametrize("radii", [10, 20])
def test_solved_points_see_their_entry_or_are_rejected(radii):
    """The sphere point that sees (φd, θh) at finite distances, iterated to
    convergence: where it converges its own angles are the target's within
    1e-7° (8 fixed iterations left 0.03° at 20 radii and 110° at 10, light
    at α = 160°); where it does not it is flagged, never returned as the
    entry's."""
    from pbrdf_mitsuba.acquire.backward import solve_points

    rng = np.random.default_rng(radii)
    phi, th = rng.uniform(-np.pi, np.pi, 20000), rng.uniform(0, np.pi / 2, 20000)
    for alpha in (20.0, 90.0, 160.0):
        light = 0.8 * radii * geo.arm_direction(alpha)
        x, n, a, b, td, converged = solve_points(phi, th, light, np.array([0.0, 0.0, radii]), np.zeros(3), 1.0)
        ok = converged & (geo.dot(n, a) > 1e-3) & (geo.dot(n, b) > 1e-3)
        p2, d2, h2 = geo.rusinkiewicz_angles(n, a, b)
        err = np.maximum(np.abs(h2 - th), np.abs(np.angle(np.exp(1j * (p2 - phi)))) * np.sin(th))
        assert ok.sum() > 100 and np.degrees(err[ok].max()) < 1e-7, (alpha, ok.sum(), np.degrees(err[ok].max()))
        np.testing.assert_allclose(d2[ok], td[ok], atol=1e-12)


def test_what_the_photographs_see_but_the_lookups_lose_is_not_made_up(tmp_path, monkeypatch):
    """Lookups lost where the pixels see the entries (simulated: 70 % of the
    valid lookups dropped at random): each θd node so affected is a warning
    naming it, and nodes the photographs cover but that came out mostly
    unmeasured stop the acquisition before the fill (the raw table and the
    report written, no filled table), instead of a table the fill made up."""
    from pbrdf_mitsuba.acquire import backward

    real, rng = backward.corners, np.random.default_rng(0)

    def lossy(*a):
        idx, wts, ok = real(*a)
        return idx, wts, ok & (rng.random(ok.shape) > 0.7)

    monkeypatch.setattr(backward, "corners", lossy)
    p = flat_capture(tmp_path / "cap", np.linspace(20.0, 160.0, 8), res=32)
    with pytest.raises(RuntimeError, match=r"at θd .* the photographs see .* most of those were not measured"):
        A.acquire(p, tmp_path / "t.pbsdf", grid_shape=(37, 19, 19), jitter=1, figures=False, progress=False)
    assert (tmp_path / "t_raw.pbsdf").exists() and not (tmp_path / "t.pbsdf").exists()
    report = json.loads((tmp_path / "t_acquisition.json").read_text())
    assert any("not measured: the fill supplies them" in w for w in report["warnings"]), report["warnings"]
    assert report["seen_unmeasured"] > 0.5 * report["seen"]
    monkeypatch.setattr(backward, "corners", real)  # the same capture, nothing lost: no warning, a filled table
    r = A.acquire(p, tmp_path / "u.pbsdf", grid_shape=(37, 19, 19), jitter=1, figures=False, progress=False)
    assert r["out"] and not [w for w in r["warnings"] if "fill supplies" in w], r["warnings"]


@pytest.mark.parametrize("where", ["light", "image", "capture"])
def test_exclusion_masks_keep_a_holders_reflection_out(captures, tmp_path, where):
    """The holder reflected on the sphere's lower part (simulated: those
    pixels 5× too bright in every image of one light), masked out by an
    exclusion mask of the light, of one of its images, or of the whole
    capture: the table equals the clean capture's wherever it is measured,
    entries only the masked pixels would measure are holes, and nothing of
    the reflection gets in (ignored, the masks used to let it all through)."""
    import shutil

    src = captures["spectralon_direct"].parent
    clean, dirty = tmp_path / "clean", tmp_path / "dirty"
    shutil.copytree(src, clean)
    shutil.copytree(src, dirty)
    doc = json.loads((dirty / "capture.json").read_text())
    c = cap.load(dirty)
    rows = np.arange(c.camera.height)[:, None] >= int(0.7 * c.camera.height)
    region = np.broadcast_to(rows, (c.camera.height, c.camera.width))
    light = "alpha90"
    for im in c.images:
        if im.light == light:
            f = dirty / im.file
            cap.write_exr(f, np.where(region, 5.0, 1.0) * cap.read_exr(f))
    cap.write_exr(dirty / "holder.exr", region.astype(np.float32))
    if where == "light":
        next(lt for lt in doc["lights"] if lt["id"] == light)["exclude"] = "holder.exr"
    elif where == "image":
        next(im for im in doc["images"] if im["light"] == light)["exclude"] = "holder.exr"
    else:
        doc["exclude"] = "holder.exr"
    (dirty / "capture.json").write_text(json.dumps(doc))
    kw = dict(grid_shape=(22, 9, 9), jitter=1, figures=False, progress=False)
    A.acquire(clean, tmp_path / "c.pbsdf", **kw)
    A.acquire(dirty, tmp_path / "d.pbsdf", **kw)
    a, b = (tensor_file.read(tmp_path / f"{n}_raw.pbsdf") for n in "cd")
    both = (a["count"] > 0) & (b["count"] > 0)
    assert both.sum() > 100 and ((a["count"] > 0) & (b["count"] == 0)).sum() > 0
    assert ((b["count"] > 0) <= (a["count"] > 0)).all()  # a mask never adds an entry
    np.testing.assert_array_equal(a["M"][both], b["M"][both])
    doc["exclude"] = "nowhere.exr"
    (dirty / "capture.json").write_text(json.dumps(doc))
    with pytest.raises(cap.CaptureError, match=r"nowhere\.exr \(listed in .*capture\.json\): no such exclusion mask"):
        cap.load(dirty)


def _bracketed(src, dst, exposures, saturation_of_peak: float, black: float = 0.02):
    """``src`` rewritten as a lab's camera records it: each photograph at
    several exposures (a bracket: relative exposure e, ``scale`` 1/e), as
    raw values L·e·E + black clipped at the camera's saturation, which the
    brightest pixel of the longest exposure exceeds ``saturation_of_peak``
    times; the capture states both levels. Returns the saturation level."""
    doc = json.loads((src / "capture.json").read_text())
    c = cap.load(src)
    peak = max(cap.read_exr(c.folder / im.file).max() for im in c.images)
    gain = 1.0 / peak  # raw units per radiance unit at e = 1
    sat = black + saturation_of_peak ** -1 * peak * gain * max(exposures)
    images = []
    for entry, im in zip(doc["images"], c.images):
        rad = cap.read_exr(c.folder / im.file)
        for k, e in enumerate(exposures):
            raw = np.minimum(rad * gain * e + black, sat)
            name = f"{entry['file'][:-4]}_e{k}.exr"
            cap.write_exr(dst / name, raw)
            images.append({**entry, "file": name, "scale": 1.0 / (gain * e)})
    doc["images"] = images
    doc["camera"].update(saturation=sat, black_level=black)
    (dst / "capture.json").write_text(json.dumps(doc))
    return sat


def test_exposure_brackets_with_saturated_highlights_give_the_unsaturated_table(captures, tmp_path):
    """Gold (its specular peak the brightest), each photograph bracketed at
    exposures 1, 1/4 and 1/16 with a black level. With the peak below the
    saturation level, the brackets merge into the table of the original
    photographs within float32 rounding. With the peak 3× over in the
    longest exposure (the shorter ones used there, weighted by the noise
    model as the noisier measurement), and 20× over (every exposure of some
    settings saturated there: those pixels solved from the settings they
    have where these still determine the matrix well, the others not
    measured), no entry is invented, the report counts the pixels lacking a
    setting, and the specular lobe is as close to the true table as the
    unsaturated acquisition's (its error against the truth, median and
    95th percentile, within 25 % of that one's: the photographs' noise).
    (Ignoring saturation and brackets, the old reading took clipped values
    and each exposure for a setting of its own.)"""
    src = captures["dir"] / "gold_plain"
    if not src.exists():
        R.write_capture(R.Rig(str(captures["gold_table"]), res=32), src, [100.0], "physical", K36, spp=8, seed=7)
    kw = dict(grid_shape=(37, 19, 19), jitter=1, figures=False, progress=False)
    A.acquire(src, tmp_path / "plain.pbsdf", **kw)
    ref = tensor_file.read(tmp_path / "plain_raw.pbsdf")
    truth = T.load(captures["gold_table"]).m[..., 0, :, :]
    lobe = (ref["count"] > 0) & (ref["M"][..., 0, 0, 0] > 0.2 * np.nanmax(ref["M"][..., 0, 0, 0]))
    assert lobe.sum() > 20

    def error(m, where):  # max |ΔM| / M00 per entry, against the truth
        return np.abs(m[where][:, 0] - truth[where]).max((1, 2)) / truth[where][:, 0, 0]

    for over in (0.5, 3.0, 20.0):
        dst = tmp_path / f"bracketed{over:g}"
        dst.mkdir()
        _bracketed(src, dst, (1.0, 0.25, 1 / 16), over)
        r = A.acquire(dst, tmp_path / f"b{over:g}.pbsdf", **kw)
        got = tensor_file.read(tmp_path / f"b{over:g}_raw.pbsdf")
        measured = got["count"] > 0
        assert (measured <= (ref["count"] > 0)).all()  # saturation never invents an entry
        assert (sum(r["saturated_pixels"].values()) > 0) == (over > 16), r["saturated_pixels"]
        if over < 1:
            np.testing.assert_array_equal(measured, ref["count"] > 0)
            m00 = ref["M"][lobe][:, 0, 0, 0][:, None, None]
            assert (np.abs(got["M"][lobe] - ref["M"][lobe])[:, 0] / m00).max() < 1e-4
            continue
        both = lobe & measured
        assert both.sum() > 0.8 * lobe.sum(), (both.sum(), lobe.sum())
        plain, sat = error(ref["M"], both), error(got["M"], both)
        for q in (0.5, 0.95):
            assert np.quantile(sat, q) < 1.25 * np.quantile(plain, q), (q, np.quantile(sat, q), np.quantile(plain, q))


def test_sixteen_bit_tiff_and_png_photographs_acquire_as_exr(captures, tmp_path):
    """A machine-vision camera's 16-bit counts, as TIFF and as PNG, acquire
    into the table the same counts give as float EXR, bit for bit; an
    integer image's largest value counts as saturated without a stated
    level; 8-bit images (gamma-encoded as a rule), colour images and other
    integer types are refused, naming the file. (Before: every TIFF and
    PNG refused as "not an OpenEXR file".)"""
    import mitsuba as mi
    import tifffile

    src = tmp_path / "src"
    R.write_capture(R.Rig(str(captures["gold_table"]), res=32), src, [100.0], "physical", K36, spp=4, seed=5)
    f = expected_photographs(src)
    counts = 40000.0 / max(v.max() for v in f.values())
    doc = json.loads((src / "capture.json").read_text())
    tables = {}
    for kind in ("exr", "tif", "png"):
        d = tmp_path / kind
        images = []
        for entry in doc["images"]:
            v = np.round(f[entry["file"]] * counts) + 64
            name = entry["file"][:-4] + "." + kind
            (d / name).parent.mkdir(parents=True, exist_ok=True)
            if kind == "exr":
                cap.write_exr(d / name, v)
            elif kind == "tif":
                tifffile.imwrite(d / name, v.astype(np.uint16))
            else:
                mi.Bitmap(v.astype(np.uint16)[..., None], mi.Bitmap.PixelFormat.Y).write(str(d / name))
            images.append({**entry, "file": name, "scale": 1.0 / counts})
        (d / "capture.json").write_text(json.dumps({**doc, "images": images,
                                                    "camera": {**doc["camera"], "black_level": 64.0}}))
        A.acquire(d, tmp_path / f"{kind}.pbsdf", grid_shape=(37, 19, 19), jitter=1, figures=False, progress=False,
                  fill=False)
        tables[kind] = tensor_file.read(tmp_path / f"{kind}_raw.pbsdf")
    assert (tables["exr"]["count"] > 0).sum() > 100
    for kind in ("tif", "png"):
        for field in ("M", "count", "stderr"):
            np.testing.assert_array_equal(tables[kind][field], tables["exr"][field])

    c = cap.load(tmp_path / "tif")
    im = c.images[0]
    v = tifffile.imread(c.folder / im.file)
    v[3, 4] = 65535
    tifffile.imwrite(c.folder / im.file, v)
    assert not c.exposure(im).ok[3, 4] and c.exposure(im).ok.sum() == v.size - 1
    cap.write_exr(c.folder / "full.exr", v.astype(np.float64))
    assert cap.load(tmp_path / "exr").exposure(cap.Image("../tif/full.exr", im.light, im.band, im.optics)).ok.all()
    bad = tmp_path / "bad"
    tifffile.imwrite(bad / "8.tif" if bad.mkdir() is None else None, (v // 257).astype(np.uint8))
    mi.Bitmap((v // 257).astype(np.uint8)[..., None], mi.Bitmap.PixelFormat.Y).write(str(bad / "8.png"))
    tifffile.imwrite(bad / "rgb.tif", np.stack([v] * 3, -1))
    tifffile.imwrite(bad / "i32.tif", v.astype(np.int32))
    for name, match in (("8.tif", "an 8-bit image"), ("8.png", "an 8-bit image"), ("rgb.tif", "expected one channel"),
                        ("i32.tif", "pixel type int32")):
        with pytest.raises(cap.CaptureError, match=re.escape(str(bad / name)) + ": " + match):
            cap.read_image(bad / name)


def _z(got, ref, which):
    """(got − ref) / got's standard error over the entries ``which``: all 16 per band."""
    z = ((got["M"] - ref["M"]) / got["stderr"])[which]
    assert np.isfinite(z).all()
    return z.ravel()


def _calibrated(z, what):
    """Standard scores of a calibrated uncertainty: mean ≈ 0, spread ≈ 1, ±2σ covering 90–98 %."""
    inside = float((np.abs(z) < 2).mean())
    assert abs(z.mean()) < 0.15 and 0.85 < z.std() < 1.2 and 0.90 <= inside <= 0.98, (what, z.size, z.mean(), z.std(),
                                                                                        inside)


def test_standard_errors_describe_the_camera_noise(captures, tmp_path):
    """Gold photographed by a 16-bit camera (shot noise at 0.5 counts per
    photoelectron, read noise 3 counts, black level 64; each setting
    bracketed at exposures 1, 1/4, 1/16), its noise model stated: each
    measured entry's error against the noise-free acquisition, divided by
    its standard error, has mean ≈ 0 and spread ≈ 1 (±2σ covering 90–98 %),
    with one lookup per entry and with ten (their median); so too with the
    specular peak saturating the longest exposure, and with float
    photographs whose noise model is not stated (the shot noise's scale
    estimated from the residuals). The saturated capture's table equals
    the unsaturated one's within their joint standard errors, and the
    residuals match the stated model (χ² per degree of freedom ≈ 1).
    ``table validate`` on the raw table weighs each invalid bin against its
    standard errors: of a valid truth, noise makes a quarter invalid, and
    more than 95 % are valid within their noise. (Before: no standard error, unweighted least squares,
    TIFF refused.)"""
    src = tmp_path / "src"
    R.write_capture(R.Rig(str(captures["gold_table"]), res=48), src, [60.0, 100.0], "physical", K36, spp=8, seed=6)
    clean = tmp_path / "clean"
    clean.mkdir()
    consistent_capture(src, clean)
    kw = dict(grid_shape=(37, 19, 19), figures=False, progress=False, fill=False)
    peak = 1e5  # electrons: 50 064 counts at the peak, below the 16-bit limit
    variants = {"plain": dict(seed=1), "saturated": dict(seed=2, saturation=64 + 0.33 * 0.5 * peak),
                "unstated": dict(seed=3, stated=False, integer=False)}
    for jitter in (1, 10):
        A.acquire(clean, tmp_path / f"clean{jitter}.pbsdf", jitter=jitter, **kw)
        ref = tensor_file.read(tmp_path / f"clean{jitter}_raw.pbsdf")
        measured = ref["count"] > 0
        assert measured.sum() > 500
        got = {}
        for name, opts in variants.items():
            info = camera_capture(src, tmp_path / f"{name}{jitter}", peak_electrons=peak, **opts)
            assert (info["clipped"] > 0) == (name == "saturated"), info
            r = A.acquire(tmp_path / f"{name}{jitter}", tmp_path / f"{name}{jitter}.pbsdf", jitter=jitter, **kw)
            got[name] = tensor_file.read(tmp_path / f"{name}{jitter}_raw.pbsdf")
            if name != "unstated":
                assert all(0.8 < v < 1.25 for v in r["noise"]["fit"].values()), r["noise"]
                assert not [w for w in r["warnings"] if "noise model" in w], r["warnings"]
            both = measured & (got[name]["count"] > 0)
            assert both.sum() > 0.95 * measured.sum()
            _calibrated(_z(got[name], ref, both), (name, jitter))
        both = (got["plain"]["count"] > 0) & (got["saturated"]["count"] > 0)
        d = (got["saturated"]["M"] - got["plain"]["M"]) / np.hypot(got["saturated"]["stderr"], got["plain"]["stderr"])
        _calibrated(d[both].ravel(), ("saturated against plain", jitter))

    # The noise-free photographs are of valid matrices, so are the entries
    # (one lookup each: a convex combination of pixels); noise makes many
    # invalid (gold's matrices are nearly pure, on the valid set's edge),
    # within their noise.
    raw = tmp_path / "plain1_raw.pbsdf"
    v = T.validate(raw, progress=False)
    assert v["valid_measured_bins"] < 0.8 and v["valid_within_noise_measured_bins"] > 0.95, v
    fields = tensor_file.read(raw)
    p, d_, h = np.argwhere(fields["count"] > 0)[0]
    fields["M"][p, d_, h, 0] = -fields["M"][p, d_, h, 0]  # a matrix of negative intensity, far beyond its noise
    tensor_file.write(tmp_path / "broken.pbsdf", fields)
    w = T.validate(tmp_path / "broken.pbsdf", progress=False)
    assert w["invalid_beyond_noise_bins"] == v["invalid_beyond_noise_bins"] + 1
    del fields["stderr"]
    tensor_file.write(tmp_path / "plain.pbsdf", fields)
    assert T.validate(tmp_path / "plain.pbsdf", progress=False)["valid_within_noise_measured_bins"] is None


def test_standard_errors_at_a_lab_distance_on_the_default_grid(captures, tmp_path):
    """Where a lab lives: gold photographed with the camera at 20 sphere
    radii and the light at 16 (three lights, 4° of arm apart), by the 16-bit
    camera of the test above with its specular peak saturating the longest
    exposure, acquired onto the default 361 × 91 × 91 grid with ten lookups
    per entry: the standard errors are calibrated against the noise-free
    acquisition (mean ≈ 0, spread ≈ 1, ±2σ covering 90–98 %), every
    measured θd node reports them (the photographs' own nodes: a median
    0.3 % of M00 for M00), and the residuals match the model."""
    rig = R.Rig(str(captures["gold_table"]), res=64, camera_distance=20.0, light_distance=16.0)
    src = tmp_path / "src"
    R.write_capture(rig, src, [86.0, 90.0, 94.0], "physical", K36, spp=4, seed=11)
    clean = tmp_path / "clean"
    clean.mkdir()
    consistent_capture(src, clean)
    kw = dict(figures=False, progress=False, fill=False)
    A.acquire(clean, tmp_path / "clean.pbsdf", **kw)
    info = camera_capture(src, tmp_path / "lab", peak_electrons=1e5, saturation=64 + 0.33 * 0.5 * 1e5, seed=12)
    assert info["clipped"] > 0
    r = A.acquire(tmp_path / "lab", tmp_path / "lab.pbsdf", **kw)
    ref, got = (tensor_file.read(tmp_path / f"{k}_raw.pbsdf") for k in ("clean", "lab"))
    both = (ref["count"] > 0) & (got["count"] > 0)
    assert both.sum() > 20000 and both.sum() > 0.95 * (ref["count"] > 0).sum()
    _calibrated(_z(got, ref, both), "lab distance")
    rows = [x for x in r["per_theta_d"] if x["coverage"]]
    assert all(x["stderr_m00"] for x in rows), rows
    main = [x for x in rows if x["coverage"] > 0.5]  # the photographs' own nodes (the others: their fringes)
    assert len(main) == 3 and all(0 < x["stderr_m00"][0] < 0.01 for x in main), main
    assert all(0.8 < v < 1.25 for v in r["noise"]["fit"].values()), r["noise"]


def test_rendered_round_trip_at_a_lab_distance_on_the_default_grid(tmp_path):
    """The rig rendered (Mitsuba light transport, Monte Carlo noise) with the
    camera at 40 sphere radii and the light at 32, a light every 2° of arm
    angle from 86° to 94°, acquired onto the default 361 × 91 × 91 grid: the
    1° θd nodes 44°–47° are measured over more than 80 % of their feasible
    entries, and the measured entries equal the real Spectralon table
    (interpolated at the nodes by the tests' float64 oracle) within the
    photographs' noise (median |ΔM00|/M00 < 1.5 %, median max|ΔM|/M00 < 3 %;
    measured 0.4 % and 1.0 % over ~95 000 entries). The code before measured
    0–1 % of these nodes."""
    from reference import Table

    rig = R.Rig(str(SPECTRALON), res=64, camera_distance=20.0, light_distance=16.0)
    p = R.write_capture(rig, tmp_path / "cap", [86.0, 88.0, 90.0, 92.0, 94.0], "direct", spp=32, seed=9)
    r = A.acquire(p, tmp_path / "t.pbsdf", jitter=1, figures=False, progress=False, fill=False)
    cov = {round(x["theta_d"]): x["coverage"] for x in r["per_theta_d"]}
    assert all(cov[t] > 0.8 for t in range(44, 48)), {t: round(v, 3) for t, v in cov.items() if v}
    raw = tensor_file.read(tmp_path / "t_raw.pbsdf")
    grids = [raw[k].astype(np.float64).ravel() for k in ("phi_d", "theta_d", "theta_h")]
    ok = raw["count"] > 0
    ok[:, :44] = ok[:, 48:] = False
    P, D, H = np.nonzero(ok)
    ref = Table(SPECTRALON).interpolate((grids[0][P], grids[1][D], grids[2][H], np.full(P.size, 550.0)))
    got = raw["M"][P, D, H, 0].astype(np.float64)
    m00 = ref[:, 0, 0]
    keep = m00 > 1e-3 * m00.max()
    rel00 = np.abs(got[keep, 0, 0] - m00[keep]) / m00[keep]
    rel = np.abs(got[keep] - ref[keep]).max((1, 2)) / m00[keep]
    assert keep.sum() > 10000 and np.median(rel00) < 0.015 and np.median(rel) < 0.03, (np.median(rel00), np.median(rel))
