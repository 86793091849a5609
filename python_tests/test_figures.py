"""Figures a scientist can read: titles naming the light angle, band, mode
and what is shown, colour bars with values, an AoLP hue legend with its
reference axes, signed differences on symmetric scales, errors beside the
γ = 1/5 Mueller grids with the numbers the text gives; EXR images with
named channels and their settings in the header; errors.svg unclipped,
linear or logarithmic; and, without matplotlib, one line saying how to
install it. No rendering: the arrays come from the table's lookup."""

import json
import pathlib
import re
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import mitsuba as mi
from conftest import SPECTRALON
from pbrdf_mitsuba import replica
from pbrdf_mitsuba import rig as R
from pbrdf_mitsuba import visualize as vz
from pbrdf_mitsuba.table import look

pytest.importorskip("matplotlib")  # the test extra installs it; CI's strict mode fails the skip


def texts(fig) -> list[str]:
    from matplotlib.text import Text

    return [t.get_text() for t in fig.findobj(Text) if t.get_text()]


def colour_bars(fig) -> list:
    """The figure's colour bars, each with its tick labels (drawn: the figure was saved)."""
    return [ax._colorbar for ax in fig.axes if hasattr(ax, "_colorbar")]


@pytest.fixture
def saved(monkeypatch):
    """The figures the code under test saves, by file name (still written)."""
    figs, real = {}, vz.save

    def keep(fig, path):
        real(fig, path)
        figs[pathlib.Path(path).name] = fig

    monkeypatch.setattr(vz, "save", keep)
    return figs


@pytest.fixture(scope="module")
def light_angle():
    """The arrays of one light angle (direct mode) from the table's lookup:
    the recording, and a "reconstruction" off by a known pattern."""
    rec, g = look.sphere_mueller(SPECTRALON, 24, 60.0, 550.0)
    rng = np.random.default_rng(1)
    m = rec + 0.01 * rec[..., :1, :1] * rng.standard_normal(rec.shape)
    states = R.direct_light_states()
    outs = m @ states
    arrays = {"m": m, "recorded_mueller": rec, "inner": g["lit"], "stack": outs.reshape(24, 24, 16),
              "rendered": np.moveaxis(outs[..., 0, :], -1, 0), "recorded": np.moveaxis((rec @ states)[..., 0, :], -1, 0),
              "stack_channels": R.stack_channels("direct"), "image_names": R.image_names("direct")}
    row = R.compare(arrays, 60.0, 550.0, "direct")
    return arrays, {**row, "mueller_noise_floor": 0.0123}


def test_rig_figures_name_what_they_show_with_the_reports_numbers(light_angle, tmp_path, saved):
    arrays, row = light_angle
    settings = {"material": "spectralon_lowres.pbsdf", "band": 550.0, "angle": 60.0, "mode": "direct", "res": 24}
    files = R.write_outputs(str(tmp_path / "alpha"), arrays, row, settings)
    assert sorted(pathlib.Path(f).name for f in files) == [
        "alpha_mueller.exr", "alpha_mueller.png", "alpha_mueller_recorded.exr", "alpha_polarization.png",
        "alpha_rendered_vs_recorded.png", "alpha_stack.exr"]
    assert set(saved) == {"alpha_mueller.png", "alpha_polarization.png", "alpha_rendered_vs_recorded.png"}
    for name, fig in saved.items():
        title = fig._suptitle.get_text()
        assert "spectralon_lowres.pbsdf: light at 60°, 550 nm, direct mode" in title, (name, title)
        words = " ".join(texts(fig))
        assert "recorded" in words and ("reconstructed" in words or "rendered" in words), name
        for bar in colour_bars(fig):  # every colour bar has a label and values
            assert bar.ax.get_xlabel() and len([t for t in bar.ax.get_xticklabels() if t.get_text()]) >= 3, name
        assert len(colour_bars(fig)) >= 2, name
    # The Mueller figure: named entries, γ = 1/5 beside a linear difference, the report's errors.
    words = texts(saved["alpha_mueller.png"])
    assert {f"M{i}{j}".translate(vz.SUB) for i in range(4) for j in range(4)} <= set(words)
    assert any("γ = 1/5" in w for w in words) and any("reconstructed − recorded, linear" in w for w in words)
    title = saved["alpha_mueller.png"]._suptitle.get_text()
    assert f"Mueller RMSE / mean M₀₀ {R.error_text(row, 'mueller_rmse_over_m00')}, noise floor 0.0123" in title
    per_entry = R.entry_errors(arrays["m"], arrays["recorded_mueller"], arrays["inner"])
    assert [f"{e:.4f}" for e in per_entry.ravel()] == [w for w in words if re.fullmatch(r"\d\.\d{4}", w)]
    images = saved["alpha_rendered_vs_recorded.png"]._suptitle.get_text()
    assert f"images rel. RMSE {R.error_text(row, 'image_rel_rmse')}" in images
    # The AoLP legend and reference axes; CoP signed.
    words = texts(saved["alpha_polarization.png"])
    assert {"0°", "90°", "AoLP (°) from +x (right) toward +y (up)", "CoP s₃/s₀ (> 0: right-handed)"} <= set(words)
    aolp = next(b for b in colour_bars(saved["alpha_polarization.png"]) if b.ax.get_xlabel().startswith("AoLP"))
    assert [t.get_text() for t in aolp.ax.get_xticklabels()] == ["0", "45", "90", "135", "180"]


def test_rig_images_are_exr_with_named_channels_and_their_settings(light_angle, tmp_path):
    arrays, row = light_angle
    settings = {"material": "spectralon_lowres.pbsdf", "band": 550.0, "angle": 60.0, "mode": "direct", "res": 24}
    R.write_outputs(str(tmp_path / "alpha"), arrays, row, settings, figures=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["alpha_mueller.exr", "alpha_mueller_recorded.exr",
                                                           "alpha_stack.exr"]
    for name, m in (("alpha_mueller.exr", arrays["m"]), ("alpha_mueller_recorded.exr", arrays["recorded_mueller"])):
        bmp = mi.Bitmap(str(tmp_path / name))
        assert [f.name for f in bmp.struct_()] == [f"M{i}{j}" for i in range(4) for j in range(4)]
        np.testing.assert_array_equal(np.array(bmp).reshape(24, 24, 4, 4), m.astype(np.float32))
        meta = bmp.metadata()
        assert meta["light_angle_deg"] == 60 and meta["band_nm"] == 550 and meta["mode"] == "direct"
        assert json.loads(meta["settings"]) == settings
        assert ("reconstructed" if name == "alpha_mueller.exr" else "recorded") in meta["content"]
    stack = mi.Bitmap(str(tmp_path / "alpha_stack.exr"))
    names = [f.name for f in stack.struct_()]
    assert sorted(names) == sorted(f"{s}.S{c}" for s in R.STATE_NAMES for c in range(4))
    # Read by name: the horizontal light state's s0 is the first rendered image.
    np.testing.assert_array_equal(np.array(stack)[..., names.index("horizontal.S0")], arrays["rendered"][0].astype(np.float32))
    assert R.stack_channels("physical", [0.0, 12.5, 74.5584412]) == ["k00_theta0", "k01_theta12p5", "k02_theta74p56"]


def test_look_filters_are_signed_opposite_differences_on_a_symmetric_scale(tmp_path, saved):
    """The horizontal and vertical polarizers minus ND are each other's
    negatives (their transmissions add to 1, their images to s0)."""
    look.look(SPECTRALON, tmp_path / "look.png", 118.0, 550.0, 48, filters=True)
    fig = saved["look.png"]
    title = fig._suptitle.get_text()
    assert "118°" in title and "550 nm" in title
    panels = {ax.get_title().split(" polarizer")[0]: ax.get_images()[0] for ax in fig.axes if "polarizer − ND" in ax.get_title()}
    assert set(panels) == {"horizontal", "vertical", "right circular"}
    h, v = (np.asarray(panels[k].get_array().filled(np.nan)) for k in ("horizontal", "vertical"))
    lit = np.isfinite(h)
    assert h[lit].min() < 0 < h[lit].max()
    np.testing.assert_allclose(h[lit], -v[lit], atol=1e-7 * np.abs(h[lit]).max())
    for im in panels.values():
        assert im.norm.vmin == -im.norm.vmax and im.get_cmap().name.startswith("RdBu_r")
    assert any(b.ax.get_xlabel().startswith("seen through the filter − T·s₀") for b in colour_bars(fig))


def test_the_validity_map_gives_the_summarys_percentages(tmp_path, saved, capsys):
    """The map's titles carry the same quantities as the printed summary,
    per band and overall (valid over all bins and over measured bins), not a
    mean over nodes of per-node fractions (which weighs a node of one bin
    like a node of many)."""
    from pbrdf_mitsuba.table.__main__ import main

    assert main(["validate", str(SPECTRALON), "--png", str(tmp_path / "map.png")]) == 0
    printed = capsys.readouterr().out.split("worst:")[0]
    fig = saved["map.png"]
    shown = " ".join(texts(fig))
    pct = lambda s: sorted(re.findall(r"\d+\.\d\d %", s))  # noqa: E731
    assert pct(shown) == pct(printed) and len(pct(shown)) == 2 + 2 * 5
    assert "θh (°)" in shown and "θd (°)" in shown and "nm" in fig.axes[0].get_title()


def test_the_fit_figure_shows_the_summarys_errors(tmp_path, saved, capsys):
    from pbrdf_mitsuba.table.__main__ import main

    assert main(["fit", str(SPECTRALON), "baek2018", "--bands", "550", "--png", str(tmp_path / "fit.png")]) == 0
    printed = capsys.readouterr().out
    fig = saved["fit.png"]
    words = texts(fig)
    per_entry = printed.split("per entry: ")[1].split("\n")[0].replace("|", " ").split()
    assert [w for w in words if re.fullmatch(r"\d\.\d{3}", w)] == per_entry
    rmse = re.search(r"relative RMSE (\S+) over (\d+) bins", printed).group(0)
    assert rmse in fig._suptitle.get_text() and "550 nm" in fig._suptitle.get_text()
    assert any("fitted − measured" in w for w in words)


def manifests(series):
    """Minimal manifests for errors.svg: {(material, band, mode): [(angle, error, floor)]}."""
    return [{"task": {"material": f"/x/{mat}.pbsdf", "band": band, "mode": mode, "angle": a},
             "result": {"mueller_rmse_over_m00": e, "mueller_noise_floor": f}}
            for (mat, band, mode), pts in series.items() for a, e, f in pts]


@pytest.mark.parametrize("log", [False, True])
def test_errors_svg_labels_fit_inside_and_the_axis_is_linear_or_log(tmp_path, log):
    mans = manifests({("a_material_with_a_very_long_file_name_indeed", 450.0, "physical"): [(9, 0.2, 0.1), (90, 0.02, 0.01)],
                      ("spectralon", 550.0, "direct"): [(60, 0.0004, 0.0003), (173, 0.003, None)]})
    path = tmp_path / "errors.svg"
    replica._error_plot(mans, path, log)
    root = ET.parse(path).getroot()
    ns = "{http://www.w3.org/2000/svg}"
    w, h = float(root.get("width")), float(root.get("height"))
    labels = []
    for t in root.iter(f"{ns}text"):
        size = float(t.get("font-size", replica.SVG_FONT))
        width = replica.text_width(t.text, size)
        x, y = float(t.get("x")), float(t.get("y"))
        if t.get("transform"):  # the rotated y label: its extent runs vertically
            assert x - size >= 0 and y - width / 2 >= 0 and y + width / 2 <= h, t.text
        else:
            left = {"middle": x - width / 2, "end": x - width}.get(t.get("text-anchor"), x)
            assert left >= 0 and left + width <= w and y - size >= 0 and y <= h, t.text
        labels.append(t.text)
    assert "a_material_with_a_very_long_file_name_indeed, 450 nm, physical mode" in labels
    assert "light angle α (°) from the camera" in labels
    assert ("Mueller RMSE / mean M₀₀ (log scale)" in labels) == log
    assert ({"10⁻⁴", "10⁻³", "10⁻²", "10⁻¹", "10⁰"} <= set(labels)) == log
    assert len(list(root.iter(f"{ns}circle"))) == 4 + 2  # every point, and the legend's


def test_without_matplotlib_figure_commands_say_how_to_install_it(tmp_path):
    """One line and exit status 2 for commands that make figures, before any
    work; the others work."""
    def run(module, *args):
        code = (f"import sys; sys.modules['matplotlib'] = None; from {module} import main; "
                "sys.exit(main(sys.argv[1:]))")
        return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, timeout=300)

    table = "pbrdf_mitsuba.table.__main__"
    for r in (run(table, "look", SPECTRALON, "--out", tmp_path / "l.png"),
              run(table, "validate", SPECTRALON, "--png", tmp_path / "v.png"),
              run("pbrdf_mitsuba.rig.__main__", "run", "--material", SPECTRALON, "--angles", "60", "--out", tmp_path / "rig")):
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and vz.INSTALL in lines[0], r.stderr[-2000:]
    assert "--no-figures" in lines[0] and not (tmp_path / "rig").exists()
    assert not list(tmp_path.glob("*.png"))
    assert run(table, "validate", SPECTRALON).returncode == 0
    (tmp_path / "empty").mkdir()
    assert run("pbrdf_mitsuba.rig.__main__", "report", tmp_path / "empty").returncode == 0
    assert (tmp_path / "empty" / "errors.svg").exists()


def outside(fig) -> bool:
    """Whether anything drawn (texts included) reaches outside the figure: clipped in the file."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    b = fig.get_tightbbox(FigureCanvasAgg(fig).get_renderer())  # inches, drawn artists only
    w, h = fig.get_size_inches()
    return b.x0 < -0.01 or b.y0 < -0.01 or b.x1 > w + 0.01 or b.y1 > h + 0.01


def shade(path, fig, ax, theta_h, theta_d):
    """The RGB colour the saved PNG has at data point (θh, θd) of ``ax``."""
    import matplotlib.image

    img = matplotlib.image.imread(path)
    x, y = ax.transData.transform((theta_h, theta_d))
    return img[int(round(img.shape[0] - y)), int(round(x)), :3]


def test_acquisition_and_validity_figures_tell_measured_filled_holes_and_horizon_apart(tmp_path, saved):
    """An acquisition whose photographs see θd 15°–60° only: its coverage
    figure and the validity maps of its raw and filled tables keep every text
    inside the figure; below the horizon is white, a hole grey, and in the
    filled table's map a filled node blue (not counted as measured); the
    titles say which shade is which."""
    import pbrdf_mitsuba.acquire as A
    from pbrdf_mitsuba import table as T
    from synthetic import flat_capture

    p = flat_capture(tmp_path / "cap", np.linspace(30, 120, 4), res=32)
    r = A.acquire(p, tmp_path / "t.pbsdf", grid_shape=(37, 19, 19), jitter=1, progress=False)
    cov = saved["t_coverage.png"]
    raw = T.validate(tmp_path / "t_raw.pbsdf", png=tmp_path / "raw.png", progress=False)
    filled = T.validate(tmp_path / "t.pbsdf", png=tmp_path / "filled.png", progress=False)
    for name in ("t_coverage.png", "raw.png", "filled.png"):
        assert not outside(saved[name]), name
    white, grey, blue = np.ones(3), np.full(3, 0.8), np.array([0x5E, 0x8F, 0xB8]) / 255
    close = lambda a, b: np.abs(a - b).max() < 0.02  # noqa: E731
    # θd 85°, θh 88.9°: below the horizon; θd 5°: a hole (no photograph there); θd 45°, θh 10°: measured.
    assert close(shade(r["coverage_png"], cov, cov.axes[1], 88.9, 85), white)
    assert close(shade(r["coverage_png"], cov, cov.axes[1], 10, 5), grey)
    assert "white: no feasible entry" in texts(cov)[0] + " ".join(texts(cov))
    fm, rm = saved["filled.png"].axes[0], saved["raw.png"].axes[0]
    assert close(shade(tmp_path / "filled.png", None, fm, 10, 5), blue)
    assert close(shade(tmp_path / "raw.png", None, rm, 10, 5), grey)
    assert close(shade(tmp_path / "raw.png", None, rm, 88.9, 85), white)
    assert not close(shade(tmp_path / "raw.png", None, rm, 10, 45), grey)
    assert raw["filled_bins"] is None and filled["filled_bins"] == r["fill"]["filled"] > 0
    assert filled["measured_bins"] == raw["measured_bins"] == r["measured"]
    assert filled["below_horizon_bins"] == raw["below_horizon_bins"] > 0
    shown = " ".join(texts(saved["filled.png"]))
    assert "filled bins (blue)" in shown and "holes grey" in shown and "below the horizon white" in shown
