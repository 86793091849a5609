"""The capture rig re-rendered: renders through the rig's optics
against the "recording" (the table's prediction computed from the geometry
with the core's C ABI, without Mitsuba's light transport), both acquisition
modes, and the frame conversion of paper Eq. 6 against the raw table.

Tolerances come from Monte Carlo noise measured in the same test (two
independent renders) plus a floor of 0.5 % of the mean intensity for what
Mitsuba's optics model approximates (its retarder axis at 0.15° incidence)."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from conftest import SPECTRALON, require_variant
from pbrdf_mitsuba import polarimetry as pm
from pbrdf_mitsuba import rig as R
from reference import Table as Reference
from reference import normalize

ALPHA = 60.0
RES, SPP = 24, 128


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def noise(a, b):
    """Per-render Monte Carlo noise from two independent renders."""
    return rms(a - b) / np.sqrt(2)


@pytest.fixture(scope="module")
def setup(tables):
    require_variant("llvm_ad_mono_polarized")
    rigs = {k: R.Rig(str(tables[k]), res=RES) for k in ("specular", "spectralon")}
    recs = {k: R.record(r, ALPHA, np.degrees(pm.retarder_angles(36)), supersample=6) for k, r in rigs.items()}
    return rigs, recs


def close(a, b, noise, scale, what):
    err = rms(a - b)
    assert err <= 1.5 * noise + 0.005 * scale, f"{what}: rms {err:.4g} > 1.5 × noise {noise:.4g} + {0.005 * scale:.3g}"
    return err


@pytest.mark.parametrize("table", ["specular", "spectralon"])
def test_direct_mode_renders_match_the_recording(setup, table):
    require_variant("llvm_ad_mono_polarized")
    rigs, recs = setup
    rig, rec = rigs[table], recs[table]
    inner = rec["interior"]
    assert inner.sum() > 150
    m1, out1 = R.acquire_direct(rig, ALPHA, SPP, seed=0)
    m2, out2 = R.acquire_direct(rig, ALPHA, SPP, seed=100)
    scale = float(np.abs(rec["mueller"][inner][:, 0, 0]).mean())
    predicted = rec["mueller"] @ R.direct_light_states()
    for k in range(4):
        for c in range(4):
            sigma = noise(out1[inner][:, c, k], out2[inner][:, c, k])
            close(out1[inner][:, c, k], predicted[inner][:, c, k], sigma, scale, f"state {k} s{c}")
    close(m1[inner], rec["mueller"][inner], noise(m1[inner], m2[inner]), scale, "direct-mode Mueller image")


def test_direct_mode_uses_the_rigs_retardance(tables):
    """A light-arm plate of 70° (not a quarter wave) changes the fourth light
    state: the direct mode reconstructs with the plate the scene has, so
    its Mueller image still matches the recording."""
    require_variant("llvm_ad_mono_polarized")
    rig = R.Rig(str(tables["specular"]), res=16, retardance_light=70.0, retardance_camera=70.0)
    rec = R.record(rig, ALPHA, None, supersample=4)
    inner = rec["interior"]
    m1, _ = R.acquire_direct(rig, ALPHA, 64, seed=0)
    m2, _ = R.acquire_direct(rig, ALPHA, 64, seed=100)
    scale = float(np.abs(rec["mueller"][inner][:, 0, 0]).mean())
    close(m1[inner], rec["mueller"][inner], noise(m1[inner], m2[inner]), scale, "direct-mode Mueller image at 70°")


@pytest.mark.parametrize("table", ["specular", "spectralon"])
def test_physical_mode_matches_the_recording_and_the_direct_mode(setup, table):
    require_variant("llvm_ad_mono_polarized")
    rigs, recs = setup
    rig, rec = rigs[table], recs[table]
    inner = rec["interior"]
    thetas = np.degrees(pm.retarder_angles(36))
    mp1, f1, design = R.acquire_physical(rig, ALPHA, thetas, SPP, seed=0)
    mp2, f2, _ = R.acquire_physical(rig, ALPHA, thetas, SPP, seed=1000)
    assert design.rank == 16 and design.condition < 13.1
    scale = float(np.abs(rec["mueller"][inner][:, 0, 0]).mean())
    for k in range(len(thetas)):  # every retarder setting
        sigma = noise(f1[inner][:, k], f2[inner][:, k])
        close(f1[inner][:, k], rec["intensities"][inner][:, k], sigma, scale / 4, f"setting {k} intensities")
    noise_p = noise(mp1[inner], mp2[inner])
    close(mp1[inner], rec["mueller"][inner], noise_p, scale, "physical-mode Mueller image")
    md, _ = R.acquire_direct(rig, ALPHA, SPP, seed=7)
    md2, _ = R.acquire_direct(rig, ALPHA, SPP, seed=77)
    noise_d = noise(md[inner], md2[inner])
    close(mp1[inner], md[inner], np.hypot(noise_p, noise_d), scale, "physical vs direct mode")


def test_the_rig_rendered_with_polarized_prb_matches_the_recording(setup):
    """The differentiable integrator through both optics arms (null
    vertices before the sphere, light sampling through the light's sheets):
    every fifth retarder setting's intensities (physical mode) and the
    direct mode's Mueller image from its Stokes channels match the recording
    as volpath's do. The settings differ by up to 4× at a pixel, so a
    Mueller product in the wrong order or a sheet missed fails."""
    from pbrdf_mitsuba import render

    require_variant("llvm_ad_mono_polarized")
    rigs, recs = setup
    rig, rec = dataclasses.replace(rigs["specular"], integrator="polarized_prb"), recs["specular"]
    inner = rec["interior"]
    scale = float(np.abs(rec["mueller"][inner][:, 0, 0]).mean())
    settings = R.physical_settings(np.degrees(pm.retarder_angles(36)))
    for k in range(0, 36, 5):
        scene = rig.scene(ALPHA, *settings[k], spp=SPP, stokes=False)
        assert "polarized_prb" in str(scene.integrator())
        f1, f2 = (np.array(render(scene, seed=seed))[..., 0] for seed in (k, k + 1000))
        assert np.isfinite(f1).all()
        close(f1[inner], rec["intensities"][inner][:, k], noise(f1[inner], f2[inner]), scale / 4, f"setting {k}")
    m1, _ = R.acquire_direct(rig, ALPHA, SPP, seed=0)
    m2, _ = R.acquire_direct(rig, ALPHA, SPP, seed=100)
    close(m1[inner], rec["mueller"][inner], noise(m1[inner], m2[inner]), scale, "direct-mode Mueller image")


@pytest.mark.parametrize("table", ["specular", "spectralon"])
def test_recording_converts_to_the_raw_table(setup, tables, table):
    """Eq. 6: C_outᵀ · M_camera · C_inᵀ is the table's matrix at each
    sample's (θh, θd, φd), times cosθi and the light's falloff."""
    rigs, _ = setup
    rig = rigs[table]
    g = rig.pixel_geometry(ALPHA, 1)
    from pbrdf_mitsuba.core import Bsdf

    m = rig.camera_mueller(g, Bsdf(rig.material, wavelength=rig.band))
    c_in, c_out = rig.table_frames(g)
    lit = g["lit"]
    mt = (np.transpose(c_out, (0, 2, 1)) @ m @ np.transpose(c_in, (0, 2, 1)))[lit]
    a, b, n = g["to_light"][:, lit], g["to_camera"][:, lit], g["n"][:, lit]
    # Rusinkiewicz angles about the normal, from the spec's formulas.
    h = normalize(a + b)
    theta_h = np.arccos(np.clip((h * n).sum(0), -1, 1))
    theta_d = np.arccos(np.clip((h * a).sum(0), -1, 1))
    bb = normalize(np.cross(n, h, axis=0))
    tt = normalize(np.cross(bb, h, axis=0))
    ip = normalize(a - (a * h).sum(0) * h)
    phi_d = np.arctan2((bb * ip).sum(0), (tt * ip).sum(0))
    raw = Reference(tables[table]).interpolate([phi_d, theta_d, theta_h, np.full(phi_d.shape, rig.band)])
    expect = raw * (rig.light_intensity / g["dist2"][lit] * (a * n).sum(0))[:, None, None]
    scale = np.abs(expect[:, 0, 0]).max()
    assert np.abs(mt - expect).max() < 1e-3 * scale


def test_builtin_through_the_same_pipeline_agrees(setup, tables):
    """Mitsuba's measured_polarized in the same rig (explicit-grid table)
    gives the same direct-mode Mueller image as pbrdf, within noise."""
    require_variant("llvm_ad_mono_polarized")
    rigs, recs = setup
    ours = rigs["spectralon"]
    builtin = R.Rig(ours.material, plugin="measured_polarized", res=RES)
    inner = recs["spectralon"]["interior"]
    m1, _ = R.acquire_direct(ours, ALPHA, SPP, seed=0)
    m2, _ = R.acquire_direct(ours, ALPHA, SPP, seed=100)
    mb, _ = R.acquire_direct(builtin, ALPHA, SPP, seed=200)
    scale = float(np.abs(recs["spectralon"]["mueller"][inner][:, 0, 0]).mean())
    close(mb[inner], m1[inner], np.sqrt(2) * noise(m1[inner], m2[inner]), scale, "built-in vs pbrdf")


def test_command_writes_figures_and_report(tables, tmp_path, capfd):
    """The reduced rig from the command line: two arm angles, one band; no
    "Monochrome mode enabled" warning per render (the film asks for
    luminance, as the mono variant has it)."""
    require_variant("llvm_ad_mono_polarized")
    from pbrdf_mitsuba.rig.__main__ import main

    assert main(["run", "--material", str(tables["specular"]), "--angles", "60,173", "--band", "550",
                   "--mode", "direct", "--out", str(tmp_path), "--res", "16", "--spp", "32"]) == 0
    out, err = capfd.readouterr()
    assert "Monochrome mode" not in out + err, (out + err)[-2000:]
    d = tmp_path / "specular" / "550nm" / "direct" / "alpha060.0"
    for suffix in ("mueller.exr", "mueller_recorded.exr", "stack.exr", "mueller.png", "polarization.png",
                   "rendered_vs_recorded.png"):
        assert (d / f"alpha_{suffix}").stat().st_size > 0
    report = (tmp_path / "report.md").read_text()
    assert "| specular | 550 | direct | 60 |" in report and "%" in report and "| 173 |" in report


def test_a_rank_deficient_design_is_refused_before_anything_renders(tmp_path):
    """A design that leaves Mueller entries undetermined is an error, not a
    warning: uniform K = 16 (rank 14) in the API; on the command line a
    nearly zero retardance (rank 8), one line and exit status 2."""
    with pytest.raises(ValueError, match=r"determine only 14 of the 16 Mueller entries \(rank 14 of 16\)"):
        R.physical_design(np.degrees(pm.uniform_angles(16)))
    r = subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.rig", "run", "--material", str(SPECTRALON), "--angles", "60",
                        "--mode", "physical", "--k", "16", "--retardance", "1", "--res", "8", "--spp", "2",
                        "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=600)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "rank 8 of 16" in lines[0] and "--retardance 1" in lines[0], r.stderr
    assert not (tmp_path / "out").exists()
