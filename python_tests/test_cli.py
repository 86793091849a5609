"""Every command-line entry point answers a bad argument or a bad input file
with one line and exit status 2, never a traceback; and does what it says
with good ones."""

import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, SPECTRALON, has_llvm

SCENE = str(ROOT / "scenes" / "sphere.xml")


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=300, cwd=cwd)


def assert_user_error(r, *needles):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert len(lines) == 1 and "Traceback" not in r.stderr and "error:" in lines[0], r.stderr[-2000:]
    for n in needles:
        assert n in lines[0], (n, lines[0])


@pytest.mark.parametrize("args, needles", [
    (["--spp", "0"], ["--spp", "positive integer"]),
    (["--res", "0"], ["--res", "positive integer"]),
    (["-D", "alpha"], ["-D alpha", "NAME=VALUE"]),
    (["--variant", "scalar_nonsense"], ["unknown variant"]),
    (["-D", "table=/nonexistent/t.pbsdf"], ["/nonexistent/t.pbsdf"]),
])
def test_render_cli_refuses_bad_arguments(args, needles, tmp_path):
    assert_user_error(run("pbrdf_mitsuba", "render", SCENE, "--out", str(tmp_path / "x"), *args), *needles)


def test_render_cli_refuses_a_missing_scene(tmp_path):
    assert_user_error(run("pbrdf_mitsuba", "render", str(tmp_path / "none.xml")), "none.xml", "no such scene file")


def test_render_cli_takes_an_extension_in_out(tmp_path):
    r = run("pbrdf_mitsuba", "render", SCENE, "--out", str(tmp_path / "x.exr"), "--res", "8", "--spp", "2")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.exr", "x.png"]


@pytest.mark.parametrize("args, needles", [
    (["--spp", "0"], ["--spp"]),
    (["--res", "-3"], ["--res"]),
    (["--band", "700"], ["700", "not one of the table's bands", "450, 500, 550, 600, 650"]),
    (["--band", "55o"], ["--band"]),
    (["--angles", "0"], ["--angles", "outside (0, 180)"]),
    (["--angles", "180"], ["--angles", "outside (0, 180)"]),
    (["--angles", "60,abc"], ["--angles", "'abc' is not a number"]),
    (["--mode", "physical", "--k", "0"], ["--k"]),
    (["--mode", "physical", "--k", "8"], ["--k 8", "at least 16"]),
    (["--plugin", "diffuse"], ["--plugin", "diffuse"]),
    (["--retardance", "0"], ["--retardance"]),
    (["--band", "550,600", "--retardance", "90,91,92"], ["--retardance"]),
])
def test_rig_cli_refuses_bad_arguments(args, needles, tmp_path):
    r = run("pbrdf_mitsuba.rig", "run", "--material", str(SPECTRALON), "--angles", "60", "--out", str(tmp_path), *args)
    assert_user_error(r, *needles)


def test_rig_cli_refuses_a_missing_or_bad_table(tmp_path):
    assert_user_error(run("pbrdf_mitsuba.rig", "run", "--material", str(tmp_path / "no.pbsdf")), "no.pbsdf", "no such file")
    bad = tmp_path / "bad.pbsdf"
    bad.write_bytes(b"not a table")
    assert_user_error(run("pbrdf_mitsuba.rig", "run", "--material", str(bad), "--angles", "60"), "bad.pbsdf", "TensorFile")


def test_testing_cli_refuses_bad_arguments(tmp_path):
    assert_user_error(run("pbrdf_mitsuba.testing", "regenerate", SCENE, "--passes", "1"), "--passes", "at least 2")
    assert_user_error(run("pbrdf_mitsuba.testing", "regenerate", str(tmp_path / "none.xml")), "none.xml")
    no_res = tmp_path / "fixed.xml"
    no_res.write_text(open(SCENE).read().replace("$res", "16"))
    assert_user_error(run("pbrdf_mitsuba.testing", "regenerate", str(no_res), "--out", str(tmp_path)),
                      "fixed.xml", "'res'")


def test_help_shows_defaults():
    for mod in (["pbrdf_mitsuba", "render"], ["pbrdf_mitsuba.rig", "run"], ["pbrdf_mitsuba.testing", "regenerate"]):
        r = run(*mod, "--help")
        assert r.returncode == 0 and "default:" in r.stdout, r.stdout
        assert "(default: None)" not in r.stdout and "(default: False)" not in r.stdout, r.stdout


def _subcommands():
    from pbrdf_mitsuba._cli import subcommands
    from pbrdf_mitsuba.rig.__main__ import parser as rig
    from pbrdf_mitsuba.table.__main__ import parser as table

    return {f"{ap.prog} {name}": p for ap in (rig(), table()) for name, p in subcommands(ap).items()}


def test_every_option_has_help_that_states_its_default_at_most_once():
    """No "(default: all) (default: None)": a help that says its default
    gets none appended, and None, False, [] and flags show none."""
    from pbrdf_mitsuba._cli import HelpFormatter

    for name, p in _subcommands().items():
        fmt = HelpFormatter(name)
        for a in p._actions:
            text = fmt._get_help_string(a)
            assert a.help and text.count("default") <= 1, (name, a.dest, text)
            assert not re.search(r"\(default: (None|False|True|\[\])\)", text), (name, a.dest, text)
    assert "(default: all the table's)" in " ".join(_subcommands()["python -m pbrdf_mitsuba.table fit"].format_help().split())


def test_tabulate_and_fit_help_list_the_models_parameters_and_ranges():
    from pbrdf_mitsuba.table import models

    for cmd in ("tabulate", "fit"):
        text = _subcommands()[f"python -m pbrdf_mitsuba.table {cmd}"].format_help()
        for model, (_, names) in models.MODELS.items():
            assert model in text
            for name in names:
                lo, hi = models.ranges(model, False)[name]
                assert re.search(rf"\b{name}\s+{re.escape(models.MEANINGS[name])}\s+\[{lo:g}, {hi:g}\]", text), (cmd, name)
        assert f"[{models.CONDUCTOR_N[0]:g}, {models.CONDUCTOR_N[1]:g}]" in text
        assert ("default 0.2" in text) == (cmd == "tabulate")


@pytest.mark.skipif(not has_llvm(), reason="the rig renders in llvm_ad_mono_polarized")
def test_rig_cli_runs_all_bands(tmp_path):
    r = run("pbrdf_mitsuba.rig", "run", "--material", str(SPECTRALON), "--angles", "60", "--band", "all",
            "--res", "16", "--spp", "4", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    bands = tmp_path / "spectralon_lowres"
    assert sorted(p.name for p in bands.iterdir()) == ["450nm", "500nm", "550nm", "600nm", "650nm"]
    assert (tmp_path / "report.md").exists() and (tmp_path / "errors.svg").exists()
    assert "Monochrome mode" not in r.stdout + r.stderr
    import mitsuba as mi

    for fig in ("mueller", "polarization", "rendered_vs_recorded"):
        png = np.array(mi.Bitmap(str(bands / "550nm" / "direct" / "alpha060.0" / f"alpha_{fig}.png")))
        assert png.shape[0] > 500 and png.shape[1] > 900, (fig, png.shape)


@pytest.mark.parametrize("variant", ["scalar_rgb", "scalar_spectral", "llvm_ad_mono_polarized", "llvm_ad_rgb"])
def test_the_demo_renders_in_every_variant(variant, tmp_path):
    """The README's demo scene renders in unpolarized and mono variants too
    (the stokes integrator is dropped where it cannot load), and the preview
    reads the right channels (mono polarized: Y, then S0.R …)."""
    if variant.startswith("llvm") and not has_llvm():
        pytest.skip("LLVM variants need libLLVM 19")
    r = run("pbrdf_mitsuba", "render", SCENE, "--variant", variant, "--out", str(tmp_path / "x"), "--res", "16",
            "--spp", "4")
    assert r.returncode == 0, r.stderr[-2000:]
    import mitsuba as mi

    png = np.array(mi.Bitmap(str(tmp_path / "x.png")))
    panels = 4 if variant.endswith("polarized") else 1
    assert png.shape[1] == 256 * panels and png.shape[0] > 256 and png[-256:, :256].max() > 100, png.shape


def test_a_cuda_variant_without_a_gpu_says_so(tmp_path):
    import drjit as dr

    if dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("this machine has a GPU: scripts/device_check.sh covers the CUDA variants")
    r = run("pbrdf_mitsuba", "render", SCENE, "--variant", "cuda_ad_rgb", "--out", str(tmp_path / "x"))
    assert_user_error(r, "no CUDA device or driver was found")


def test_the_preview_reads_channels_by_name():
    """The mono polarized layout (Y, then S0.R …) and the spectral one (R, G,
    B, then S0.R …) give the same panels: s0 white, s1/s0 = +0.25 full red."""
    from pbrdf_mitsuba.__main__ import preview

    stokes = [f"S{k}.{c}" for k in range(4) for c in "RGB"]
    s = np.zeros((4, 4, 12), np.float32)
    s[..., 0:3], s[..., 3:6] = 1.0, 0.25
    for lead in (["Y"], ["R", "G", "B"]):
        img = np.concatenate([np.full((4, 4, len(lead)), 0.5, np.float32), s], -1)
        png = preview(img, lead + stokes)
        assert png.shape[1] == 4 * 256
        body = png[-256:]
        assert (body[:, :256] > 250).all(), lead  # s0: white
        assert (body[:, 256:512, 0] > 250).all() and (body[:, 256:512, 2] == 0).all(), lead  # s1/s0: red
        assert (body[:, 512:] < 5).all(), lead  # s2, s3: zero


def test_the_render_command_shows_progress(tmp_path):
    r = run("pbrdf_mitsuba", "render", SCENE, "--out", str(tmp_path / "x"), "--res", "8", "--spp", "600")
    assert r.returncode == 0 and "pass 1/3" in r.stdout and "pass 3/3" in r.stdout, r.stdout + r.stderr


def test_progress_in_a_log_is_lines_not_a_redrawn_bar(capsys, monkeypatch):
    """Where stderr is not a terminal (a log file, a batch scheduler's
    output), a progress bar writes whole lines, at most one per interval
    and the last, instead of one line redrawn with carriage returns (20 KB
    on one line in a log)."""
    from pbrdf_mitsuba import _cli

    monkeypatch.setattr(_cli, "LOG_INTERVAL", 3600.0)
    bar = _cli.Progress(100, "chunks", label="acquire", always=True)
    for _ in range(100):
        bar.step()
    err = capsys.readouterr().err
    assert "\r" not in err and "#" not in err, err
    assert err.splitlines() == [err.splitlines()[0], err.splitlines()[-1]] and "100/100 chunks" in err.splitlines()[-1]
