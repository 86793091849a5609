"""The documentation works as written, from any folder: the README's
commands and Python examples run from a temporary folder outside the
repository, with the repository's paths made absolute as the README tells
users to; the render command's --res/--spp work on any scene; the shipped
scenes name their parameters; and docs/POLARIZATION.md's Stokes conventions
hold, its example scene renders and its DoP/AoLP snippet reads the result.
Renders are tiny: the file takes under a minute on 2 cores."""

from __future__ import annotations

import glob
import os
import re
import subprocess

import numpy as np
import pytest

import mitsuba as mi
from conftest import ROOT, has_llvm, require_variant

README = (ROOT / "README.md").read_text()
POLARIZATION = (ROOT / "docs" / "POLARIZATION.md").read_text()
INVERSE = (ROOT / "docs" / "INVERSE.md").read_text()
#: The interpreter every command of the README names.
PYTHON = ROOT / ".venv" / "bin" / "python"

#: Commands the tests do not run, found by a piece of their text, and why.
NOT_RUN = {
    "scripts/setup.sh": "installs the environment these tests run in (pip, cargo)",
    "scripts/test.sh": "runs these tests",
    "pip install": "installs the benchmarks' extra packages",
    "bench/run.py": "the benchmarks take up to hours",
    " ... ": "stands for the arguments above, on a Dask cluster or a job array",
}


def blocks(markdown: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", markdown, re.S | re.M)


def commands(block: str) -> list[str]:
    """A shell block's commands: continuation lines joined, comments
    dropped, ``a && b`` split in two."""
    lines = [re.sub(r"\s+#.*$", "", line) for line in block.replace("\\\n", " ").splitlines()]
    return [c.strip() for line in lines for c in line.split(" && ") if c.strip()]


def absolute(command: str) -> str:
    """The README's rule for running a command elsewhere: the checkout's path
    in front of the repository's paths."""
    return re.sub(r"(?<![\w./~$-])(\.venv|scenes|scripts|bench)/", lambda m: f"{ROOT}/{m.group(1)}/", command)


def tiny(command: str) -> str:
    """The same command at test sizes: renders at 16² px and 4 spp (the
    ``mitsuba`` executable through the scene's own parameters), the full
    replica over one light angle."""
    if re.search(r"pbrdf_mitsuba render |pbrdf_mitsuba\.rig run ", command):
        command = re.sub(r" --(res|spp) \d+", "", command) + " --res 16 --spp 4"
        command = command.replace("--angles paper", "--angles 60")
    return command.replace("bin/mitsuba ", "bin/mitsuba -D res=8 -D spp=1 ", 1)


def outputs(command: str) -> list[str]:
    """What a command says it writes: its ``out/…`` paths (a path or the
    stem of files) and the file after ``-o``."""
    return re.findall(r"(?<![\w/.])out/[\w./-]+", command) + re.findall(r" -o (\S+)", command)


def runnable(block: str) -> list[str]:
    return [c for c in commands(block) if not any(k in c for k in NOT_RUN)]


def run_commands(cmds: list[str], cwd) -> None:
    """Runs the commands as one bash script (a block's variables carry over
    between its lines) in ``cwd``, then checks that each wrote what it
    names."""
    assert ROOT not in cwd.parents, "the point is to run outside the checkout"
    script = "set -euxo pipefail\n" + "\n".join(tiny(absolute(c)) for c in cmds)
    r = subprocess.run(["bash", "-c", script], cwd=cwd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{script}\n--- stderr:\n{r.stderr[-4000:]}"
    for c in cmds:
        for out in outputs(c):
            assert glob.glob(str(cwd / out) + "*"), (c, out, sorted(os.listdir(cwd)))


def section(markdown: str, block: str) -> str:
    """The heading a block stands under (a test id)."""
    return re.findall(r"^#+ (.*)$", markdown[: markdown.index(block)], re.M)[-1]


README_BLOCKS = [b for b in blocks(README, "bash") if runnable(b)]


@pytest.mark.parametrize("block", README_BLOCKS, ids=lambda b: section(README, b))
def test_readme_commands_run_from_another_folder(block, tmp_path):
    """Each shell block of the README, run from a folder outside the
    repository with the paths made absolute as the README says (at test
    sizes; set-up, the test suite, the benchmarks and the cluster lines
    excepted), succeeds and writes the outputs it names."""
    if "pbrdf_mitsuba.rig" in block and not has_llvm():
        pytest.skip("the rig renders in llvm_ad_mono_polarized, which needs libLLVM 19")
    run_commands(runnable(block), tmp_path)


def test_the_readme_leaves_out_only_what_it_cannot_run():
    """What test_readme_commands_run_from_another_folder does not run is the
    set-up, the test suite, the benchmarks and the two cluster lines, no
    more: a new README command is run unless it is added to NOT_RUN."""
    left_out = [c for b in blocks(README, "bash") for c in commands(b) if c not in runnable(b)]
    assert [next(k for k in NOT_RUN if k in c) for c in left_out] == [
        "scripts/setup.sh", "scripts/test.sh", " ... ", " ... ", "pip install", "bench/run.py"], left_out
    assert commands(blocks(README, "bash")[0]) == [
        "bash scripts/setup.sh",
        ".venv/bin/python -m pbrdf_mitsuba render scenes/sphere.xml --out out/demo --res 256 --spp 64",
        "bash scripts/test.sh"]


def test_readme_python_example_runs_from_another_folder(tmp_path):
    """The README's Python example (the first Python block; the third is a
    test-file template that needs the reader's scene) finds the example
    table and scene from any working directory and reads a parameter by
    the name the scene's ids give it."""
    example = blocks(README, "python")[0]
    assert "render_check" in blocks(README, "python")[2]
    r = subprocess.run([str(PYTHON), "-c", example], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    channels, alpha = r.stdout.strip().rsplit(" ", 1)
    assert channels.endswith("'S3.B']") and float(alpha) == pytest.approx(0.6), r.stdout


def test_readme_gradient_example_fits_the_table(tmp_path):
    """The README's inverse-rendering example (the second Python block)
    runs from another folder, and its loss falls at least fivefold."""
    require_variant("llvm_ad_rgb")
    example = blocks(README, "python")[1]
    assert "ball.bsdf.data" in example
    r = subprocess.run([str(PYTHON), "-c", example], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    # Mitsuba's log may leave colour codes before a line.
    (first, start), (last, end) = re.findall(r"^(?:\x1b\[[0-9;]*m)*(\d+) ([-+.e\d]+)$", r.stdout, re.M)[-2:]
    assert (first, last) == ("0", "19") and float(end) < float(start) / 5, r.stdout


def test_the_whole_mueller_matrix_example_recovers_all_16_entries(tmp_path):
    """docs/INVERSE.md's example (polarized illumination through the rig's
    light optics, a Stokes camera, every entry of the shipped Spectralon
    table perturbed) runs from another folder, and every one of the 16
    entries ends closer to the truth than it started."""
    require_variant("llvm_ad_mono_polarized")
    (example,) = blocks(INVERSE, "python")
    r = subprocess.run([str(PYTHON), "-c", example], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    ratios = np.array([float(v) for v in re.findall(r"[\d.]+", r.stdout.split("per entry:")[1])])
    assert ratios.shape == (16,) and (ratios < 1).all(), r.stdout


def test_render_sets_res_and_spp_on_a_scene_that_does_not_declare_them(tmp_path):
    """--res and --spp act on the film and the sampler: on a scene with a
    fixed size and sample count (which refuses res as a scene parameter)
    they give an image of that size with that many samples; on
    scenes/sphere.xml the result equals passing them as its parameters."""
    require_variant("scalar_spectral_polarized")
    sphere = ROOT / "scenes" / "sphere.xml"
    fixed = tmp_path / "fixed.xml"
    xml = sphere.read_text().replace('value="$res"', 'value="48"').replace('value="$spp"', 'value="3"')
    fixed.write_text(re.sub(r' *<default name="(res|spp)".*\n', "", xml).replace(
        '"data/spectralon_lowres.pbsdf"', f'"{ROOT}/scenes/data/spectralon_lowres.pbsdf"'))
    with pytest.raises(RuntimeError, match="unused parameters"):
        mi.load_file(str(fixed), res=8)

    def render(scene, *args):
        r = subprocess.run([str(PYTHON), "-m", "pbrdf_mitsuba", "render", str(scene), *args], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        return r.stdout, np.array(mi.Bitmap(str(tmp_path / f"{args[args.index('--out') + 1]}.exr")))

    out, img = render(fixed, "--res", "8", "--spp", "2", "--out", "a")
    assert img.shape == (8, 8, 15) and "2 spp" in out, (img.shape, out)
    assert render(fixed, "--out", "b")[1].shape == (48, 48, 15)
    via_film = render(sphere, "--res", "8", "--spp", "2", "--out", "c")[1]
    via_params = render(sphere, "-D", "res=8", "-D", "spp=2", "--out", "d")[1]
    assert np.array_equal(via_film, via_params)


@pytest.mark.parametrize("scene", sorted((ROOT / "scenes").rglob("*.xml")), ids=lambda p: p.stem)
def test_shipped_scenes_name_every_parameter(scene):
    """Every object of a shipped scene has an id, so mi.traverse names its
    parameters after it (ball.bsdf.alpha_sample), never object_<address>."""
    require_variant("scalar_spectral_polarized")
    keys = list(mi.traverse(mi.load_file(str(scene), res=8, spp=1)).keys())
    assert "ball.bsdf.alpha_sample" in keys and not [k for k in keys if k.startswith("object_")], keys


def _stokes(scene: dict, spp: int = 16) -> np.ndarray:
    """(H, W, 4) Stokes image (colours averaged) of a scene dict with a
    level camera at z = 5 looking along −z (the image's right is +x)."""
    img = np.array(mi.render(mi.load_dict({
        "type": "scene", "integrator": {"type": "stokes", "integrator": {"type": "path", "max_depth": 4}},
        "sensor": {"type": "perspective", "fov": 20,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 9, "height": 9, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": spp}},
        **scene})))
    return img[..., 3:].reshape(9, 9, 4, 3).mean(-1)


def test_the_stokes_conventions_of_the_polarization_page():
    """docs/POLARIZATION.md's table and polarizer rules, on renders: the
    image's right is world +x; a floor's reflection is s1 > 0 (Fresnel's
    s-polarization, horizontal: +s1 is horizontal); a polarizer rotated by
    +45° about its normal toward the camera (counter-clockwise as seen, so
    along the lower-left-to-upper-right diagonal) passes s2 > 0 light, as
    theta = −45 does, while theta = +45 passes s2 < 0 on that sheet and
    s2 > 0 on one facing away; s3 > 0 is Mitsuba's right circular."""
    require_variant("scalar_spectral_polarized")
    T = mi.ScalarTransform4f
    backlight = {"type": "rectangle", "to_world": T().translate([0, 0, -1]) @ T().scale(3),
                 "emitter": {"type": "area", "radiance": {"type": "uniform", "value": 1.0}}}

    def through_sheet(theta, to_world):
        s = _stokes({"light": backlight, "sheet": {
            "type": "rectangle", "to_world": to_world,
            "bsdf": {"type": "polarizer", "theta": {"type": "uniform", "value": theta}}}})[4, 4]
        return np.round(s / s[0], 3)

    marker = _stokes({"marker": {"type": "sphere", "center": [0.6, 0.6, 0], "radius": 0.1,
                                 "emitter": {"type": "area", "radiance": {"type": "uniform", "value": 1.0}}}})
    row, col = np.unravel_index(np.argmax(marker[..., 0]), (9, 9))
    assert row < 4 and col > 4, (row, col)  # at +x, +y: in the image's top right

    floor = _stokes({"floor": {"type": "rectangle", "to_world": T().translate([0, -1, 0]) @ T().rotate([1, 0, 0], -90)
                               @ T().scale(20), "bsdf": {"type": "dielectric"}},
                     "sky": {"type": "rectangle", "to_world": T().translate([0, 4, 0]) @ T().rotate([1, 0, 0], 90)
                             @ T().scale(200), "emitter": {"type": "area", "radiance": {"type": "uniform", "value": 1.0}}}},
                    spp=64)[8, 4]
    assert floor[1] / floor[0] > 0.2 and abs(floor[2]) < 1e-3 * floor[0], floor

    toward_camera = T()  # a rectangle's normal is its local +z, here toward the camera
    away = T().rotate([0, 1, 0], 180)
    assert np.allclose(through_sheet(0, toward_camera), [1, 1, 0, 0])
    assert np.allclose(through_sheet(0, T().rotate([0, 0, 1], 45) @ toward_camera), [1, 0, 1, 0])
    assert np.allclose(through_sheet(-45, toward_camera), [1, 0, 1, 0])
    assert np.allclose(through_sheet(45, toward_camera), [1, 0, -1, 0])
    assert np.allclose(through_sheet(45, away), [1, 0, 1, 0])
    assert np.allclose(np.array(mi.mueller.right_circular_polarizer())[:, 0], [0.5, 0, 0, 0.5])


def test_the_polarization_page_example_renders_and_its_snippet_reads_it(tmp_path, monkeypatch):
    """docs/POLARIZATION.md's command, run from another folder as the README
    says, renders the polarizer example; its snippet, run where the EXR
    is, gives DoP 1 wherever s0 > 0 and the command's angle as the AoLP at
    the centre (within a degree) and everywhere within two, as the page
    says. The page's claim about the ground holds too: at angle 0 its
    reflection of the sky is brighter than at angle 90."""
    (block,) = blocks(POLARIZATION, "bash")
    (command,) = commands(block)
    angle = float(re.search(r"-D angle=(\S+)", command).group(1))
    run_commands([command], tmp_path)
    monkeypatch.chdir(tmp_path)
    ns = {}
    exec(blocks(POLARIZATION, "python")[0], ns)
    lit, dop, aolp = ns["lit"], ns["dop"], ns["aolp"]
    h, w = aolp.shape[:2]
    assert lit.mean() > 0.9 and np.abs(dop[lit] - 1).max() < 1e-3, dop
    assert np.abs(aolp[h // 2, w // 2] - angle).max() < 1 and np.abs(aolp[lit] - angle).max() < 2, aolp

    require_variant("scalar_spectral_polarized")
    import pbrdf_mitsuba

    scene = ROOT / "scenes" / "examples" / "polarizer.xml"
    ground = [np.array(mi.render(pbrdf_mitsuba.load_scene(scene, angle=a, res=16, spp=16)))[12:, :, 3:6].mean()
              for a in (0, 90)]
    assert ground[0] > 1.1 * ground[1], ground
