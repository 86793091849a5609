"""The KAIST pBRDF dataset's MATLAB files (pbrdf_mitsuba.table.matlab and the
workbench's from-matlab / to-matlab): round trips of the real Spectralon
table through MAT-files v5 and v7.3, the files' layout as MATLAB reads it,
a file written in the dataset's own layout, and one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import SPECTRALON
from pbrdf_mitsuba import table as T
from pbrdf_mitsuba.core import Bsdf
from pbrdf_mitsuba.table import matlab
from pbrdf_mitsuba.table.__main__ import main
from reference import random_queries

sio = pytest.importorskip("scipy.io")
h5py = pytest.importorskip("h5py")


def cli(*args):
    r = subprocess.run([sys.executable, "-m", "pbrdf_mitsuba.table", *map(str, args)], capture_output=True, text=True,
                       timeout=300)
    if r.returncode != 0:
        raise AssertionError(r.stderr)
    return r


def one_line_error(capsys, *args, words=()):
    """Runs the command line in this process: exit status 2, one line on stderr holding ``words``."""
    capsys.readouterr()
    rc = main([str(a) for a in args])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, (args, err)
    assert all(w in err for w in words), (args, err)
    return err


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    """The shipped Spectralon with NaN holes at θd < 5° (its θd = 0 row), grids explicit."""
    t = T.load(SPECTRALON)
    m = t.m.copy()
    m[:, t.grids[1] < np.radians(5)] = np.nan
    p = tmp_path_factory.mktemp("matlab") / "raw.pbsdf"
    T.write_table(p, t, m, {}, explicit=True)
    return p


def same(a, b):
    """Bit for bit, NaN positions included."""
    nan = np.isnan(a)
    return a.shape == b.shape and np.array_equal(nan, np.isnan(b)) and a[~nan].tobytes() == b[~nan].tobytes()


def test_spectralon_round_trips_through_v5_and_v73_bit_for_bit_and_renders_the_same(tmp_path, raw):
    """to-matlab (v5: pbrdf_T_f the workbench's Poisson fill of the holes;
    v7.3: the shipped table as pbrdf_T_f) and back (raw and filled): the
    same matrices, bit for bit, the grids to float32 precision (the
    shipped file's implicit ones written out), and the same BSDF."""
    src, holes = T.load(SPECTRALON), T.load(raw)
    assert np.isnan(holes.m).any((-1, -2)).sum() == 22 * 9 * 5  # θd = 0: every φd, θh and band
    T.fill(raw, tmp_path / "poisson.pbsdf")
    poisson = T.load(tmp_path / "poisson.pbsdf").m
    v5, v73 = tmp_path / "s5.mat", tmp_path / "s73.mat"
    r = json.loads(cli("to-matlab", raw, v5, "--json").stdout)
    assert r["fill"]["missing"] == r["fill"]["filled"] == 22 * 9 * 5 and r["filled"] is None
    assert r["raw_nan_bins"] == [198] * 5 and r["filled_nan_bins"] == [0] * 5 and r["mat_version"] == "5"
    r = T.to_matlab(raw, v73, filled=SPECTRALON, version="7.3")
    assert r["fill"] is None and r["raw_nan_bins"] == [198] * 5
    wi, wo, _, _, _ = random_queries(2000, 3)
    wl = np.full((4, wi.shape[1]), 550.0)
    for mat, filled in ((v5, poisson), (v73, src.m)):
        out_raw, out_filled = tmp_path / f"{mat.stem}_raw.pbsdf", tmp_path / f"{mat.stem}_filled.pbsdf"
        r = json.loads(cli("from-matlab", mat, out_raw, "--raw", "--json").stdout)
        assert r["variable"] == "pbrdf_T" and r["class"] == "single" and r["nan_bins"] == [198] * 5
        assert T.from_matlab(mat, out_filled)["nan_bins"] == [0] * 5
        back_raw, back_filled = T.load(out_raw), T.load(out_filled)
        assert same(back_raw.m, holes.m) and same(back_filled.m, filled)
        assert back_raw.implicit == [False] * 3
        for a, b in zip(back_raw.grids + back_filled.grids, src.grids * 2):
            assert np.array_equal(a.astype(np.float32), b.astype(np.float32))
        h = back_filled.history[-1]
        assert h["command"] == "from-matlab" and h["input"] == str(mat.resolve())
        assert h["parameters"] == {"variable": "pbrdf_T_f"}
    # Converted and original render alike (the v7.3 file's pbrdf_T_f is the shipped table).
    ours = Bsdf(tmp_path / "s73_filled.pbsdf").eval(wi, wo, wl)
    assert np.array_equal(ours, Bsdf(SPECTRALON).eval(wi, wo, wl)) and np.abs(ours).max() > 0


def test_the_files_are_laid_out_as_matlab_reads_them(tmp_path, raw):
    """v7.3: HDF5 behind MATLAB's 512-byte header, each array with its dims
    reversed and its MATLAB_class; v5: what scipy.io.loadmat gives MATLAB's
    dims and classes."""
    t = T.load(raw)
    matlab.write(tmp_path / "a.mat", t.m, t.m, t.grids[:3], t.bands, "7.3")
    head = (tmp_path / "a.mat").read_bytes()[:520]
    assert head.startswith(b"MATLAB 7.3 MAT-file, Platform: ") and b" HDF5 schema 1.00 ." in head[:116]
    assert head[116:124] == bytes(8) and head[124:128] == b"\x00\x02IM" and head[512:520] == b"\x89HDF\r\n\x1a\n"
    with h5py.File(tmp_path / "a.mat", "r") as f:
        assert f.userblock_size == 512 and sorted(f) == ["pbrdf_T", "pbrdf_T_f", "phi_d", "theta_d", "theta_h", "wvls"]
        assert f["pbrdf_T"].shape == (4, 4, 5, 9, 9, 22) and f["phi_d"].shape == (22, 1) and f["wvls"].shape == (5, 1)
        classes = {k: f[k].attrs["MATLAB_class"] for k in f}
        assert classes == {"pbrdf_T": b"single", "pbrdf_T_f": b"single", "phi_d": b"double", "theta_d": b"double",
                           "theta_h": b"double", "wvls": b"uint16"}
        attr = f["wvls"].attrs.get_id("MATLAB_class").get_type()
        assert attr.get_strpad() == h5py.h5t.STR_NULLTERM and attr.get_size() == 6
        assert same(f["pbrdf_T"][()], t.m.transpose()) and f["pbrdf_T"].dtype == np.float32
        assert np.array_equal(f["wvls"][()][:, 0], [450, 500, 550, 600, 650]) and f["wvls"].dtype == np.uint16
    matlab.write(tmp_path / "b.mat", t.m, t.m, t.grids[:3], t.bands, "5")
    assert (tmp_path / "b.mat").read_bytes()[:19] == b"MATLAB 5.0 MAT-file"
    assert {n: (s, c) for n, s, c in sio.whosmat(tmp_path / "b.mat")} == {
        "pbrdf_T": ((22, 9, 9, 5, 4, 4), "single"), "pbrdf_T_f": ((22, 9, 9, 5, 4, 4), "single"),
        "phi_d": ((1, 22), "double"), "theta_d": ((1, 9), "double"), "theta_h": ((1, 9), "double"), "wvls": ((1, 5), "uint16")}
    d = sio.loadmat(tmp_path / "b.mat")
    assert same(d["pbrdf_T"], t.m) and np.array_equal(d["theta_d"][0].astype(np.float32), t.grids[1].astype(np.float32))


def dataset_file(path, shape=(7, 4, 5, 3), drop=(), **replace):
    """A MAT-file written as the dataset's are, by scipy.io.savemat (v5,
    compressed as MATLAB's default -v7 is): pbrdf_T double with NaN,
    pbrdf_T_f, [1, n] double grids (irregular, increasing), [1, n] uint16
    wvls. Each entry encodes its index (φd, θd, θh, band, row, column), so
    a permuted axis shows."""
    idx = np.indices(shape + (4, 4))
    m = sum(i * 10.0 ** -(k + 1) for k, i in enumerate(idx)) + 1.0  # 1.φθθbrc in decimal digits
    raw = m.copy()
    raw[2, 0] = np.nan
    grids = {"phi_d": np.linspace(-np.pi, np.pi, shape[0]) ** 3 / np.pi ** 2, "theta_d": np.radians([0, 10, 45, 89]),
             "theta_h": np.radians([0, 1, 5, 20, 80]), "wvls": np.array([450, 550, 650], np.uint16)}
    v = {"pbrdf_T": raw, "pbrdf_T_f": m, **{k: g[None] for k, g in grids.items()}}
    v.update(replace)
    sio.savemat(path, {k: a for k, a in v.items() if k not in drop}, format="5", do_compression=True)
    return raw, m, grids


def test_a_file_in_the_datasets_layout_reads_right(tmp_path):
    raw, m, grids = dataset_file(tmp_path / "d.mat")
    d = matlab.read(tmp_path / "d.mat", "raw")
    assert d["version"] == "5" and d["class"] == "double" and d["variable"] == "pbrdf_T"
    assert same(d["m"], raw.astype(np.float32)) and d["m"].dtype == np.float32
    assert d["m"][1, 2, 3, 1, 0, 3] == np.float32(1.123103)
    for name, g in zip(matlab.GRIDS, d["grids"]):
        assert g.dtype == np.float64 and np.array_equal(g, grids[name])
    assert np.array_equal(d["bands"], [450.0, 550.0, 650.0]) and d["bands"].dtype == np.float64
    assert same(matlab.read(tmp_path / "d.mat")["m"], m.astype(np.float32))
    r = T.from_matlab(tmp_path / "d.mat", tmp_path / "d.pbsdf")
    assert r["nan_bins"] == [0, 0, 0] and r["shape"] == [7, 4, 5, 3]
    t = T.load(tmp_path / "d.pbsdf")
    assert same(t.m, m.astype(np.float32)) and np.array_equal(t.bands, [450, 550, 650])
    assert all(np.array_equal(a, grids[n].astype(np.float32)) for n, a in zip(matlab.GRIDS, t.grids))
    assert [s for s in t.spacings[:3]] == ["irregular"] * 3


def test_a_v73_file_written_as_matlab_does_reads_right(tmp_path):
    """Written here with h5py alone: MATLAB's header, double tables and
    grids, every array's dims reversed."""
    raw, m, grids = dataset_file(tmp_path / "d.mat")
    p = tmp_path / "h.mat"
    with h5py.File(p, "w", userblock_size=512) as f:
        for name, a in {"pbrdf_T": raw, "pbrdf_T_f": m, **{k: g[None] for k, g in grids.items()}}.items():
            f[name] = a.T
            f[name].attrs["MATLAB_class"] = np.bytes_({"f": "double", "u": "uint16"}[a.dtype.kind])
    with open(p, "r+b") as f:
        f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  6 10:00:00 2020 HDF5 schema 1.00 .".ljust(116)
                + b" " * 8 + b"\x00\x02IM")
    for which, ref in (("raw", raw), ("filled", m)):
        d = matlab.read(p, which)
        assert d["version"] == "7.3" and d["class"] == "double" and same(d["m"], ref.astype(np.float32))
        assert all(np.array_equal(g, grids[n]) for n, g in zip(matlab.GRIDS, d["grids"]))
        assert np.array_equal(d["bands"], [450.0, 550.0, 650.0])


def test_bad_files_are_one_line_errors_naming_them(tmp_path, capsys, raw):
    out = tmp_path / "o.pbsdf"
    dataset_file(tmp_path / "nogrid.mat", drop=("theta_h",))
    one_line_error(capsys, "from-matlab", tmp_path / "nogrid.mat", out,
                   words=("nogrid.mat", "no variable theta_h", "it holds pbrdf_T, pbrdf_T_f, phi_d, theta_d, wvls"))
    dataset_file(tmp_path / "nofill.mat", drop=("pbrdf_T_f",))
    one_line_error(capsys, "from-matlab", tmp_path / "nofill.mat", out, words=("nofill.mat", "no variable pbrdf_T_f"))
    dataset_file(tmp_path / "rows.mat", pbrdf_T=np.zeros((7, 4, 5, 3, 3, 4)))
    one_line_error(capsys, "from-matlab", tmp_path / "rows.mat", out, "--raw",
                   words=("rows.mat", "pbrdf_T is 7 × 4 × 5 × 3 × 3 × 4", "× 4 × 4"))
    dataset_file(tmp_path / "long.mat", theta_d=np.radians([[0, 10, 45, 60, 89]]))
    one_line_error(capsys, "from-matlab", tmp_path / "long.mat", out,
                   words=("long.mat", "theta_d has 5 nodes, but pbrdf_T_f has 4"))
    dataset_file(tmp_path / "down.mat", theta_h=np.radians([[0, 5, 1, 20, 80]]))
    one_line_error(capsys, "from-matlab", tmp_path / "down.mat", out, words=("down.mat", "theta_h is not increasing"))
    dataset_file(tmp_path / "inf.mat", phi_d=np.array([[-3, -2, -1, 0, 1, 2, np.inf]]))
    one_line_error(capsys, "from-matlab", tmp_path / "inf.mat", out, words=("inf.mat", "phi_d", "not finite"))
    (tmp_path / "text.mat").write_text("phi_d = [0 1 2];\n" * 20)
    one_line_error(capsys, "from-matlab", tmp_path / "text.mat", out, words=("text.mat", "not a MATLAB MAT-file"))
    # A v7.3 file missing a grid.
    t = T.load(raw)
    matlab.write(tmp_path / "h.mat", t.m, t.m, t.grids[:3], t.bands, "7.3")
    with h5py.File(tmp_path / "h.mat", "r+") as f:
        del f["theta_d"]
    one_line_error(capsys, "from-matlab", tmp_path / "h.mat", out,
                   words=("h.mat", "no variable theta_d", "it holds pbrdf_T, pbrdf_T_f, phi_d, theta_h, wvls"))
    assert not out.exists()
    # to-matlab: tables on different grids, an output that exists.
    T.write_table(tmp_path / "other.pbsdf", None, t.m, {}, grids=[t.grids[0], t.grids[1] * 0.9, t.grids[2]], bands=t.bands)
    one_line_error(capsys, "to-matlab", raw, tmp_path / "x.mat", "--filled", tmp_path / "other.pbsdf",
                   words=("other.pbsdf", "theta_d", "share grids and bands"))
    assert not (tmp_path / "x.mat").exists()
    one_line_error(capsys, "to-matlab", raw, tmp_path / "h.mat", words=("h.mat", "exists", "--force"))


def test_v5_refuses_a_variable_of_2_gib_and_missing_modules_name_the_extra(tmp_path, capsys, raw, monkeypatch):
    t = T.load(raw)
    monkeypatch.setattr(matlab, "V5_LIMIT", t.m.nbytes)  # as if this table were 2 GiB
    with pytest.raises(ValueError, match=r"big\.mat: pbrdf_T is .* GiB .* below 2 GiB: write version 7\.3"):
        matlab.write(tmp_path / "big.mat", t.m, t.m, t.grids[:3], t.bands, "5")
    assert not (tmp_path / "big.mat").exists()
    monkeypatch.setitem(sys.modules, "h5py", None)  # import h5py fails
    one_line_error(capsys, "to-matlab", raw, tmp_path / "y.mat", "--mat-version", "7.3",
                   words=("h5py is not installed", "pip install 'pbrdf-mitsuba[matlab]'"))
    assert not (tmp_path / "y.mat").exists()


def test_grids_in_degrees_are_refused_naming_the_variable(tmp_path, capsys):
    """A dataset file whose θd grid is in degrees (0–90, the table would read
    θd up to 5157° and render 45 % too bright) is refused, naming theta_d."""
    t = T.load(SPECTRALON)
    grids = [t.grids[0], np.degrees(t.grids[1]), t.grids[2]]
    sio.savemat(tmp_path / "deg.mat", {"pbrdf_T": t.m, "pbrdf_T_f": t.m, "phi_d": grids[0][None],
                                       "theta_d": grids[1][None], "theta_h": grids[2][None],
                                       "wvls": t.bands.astype(np.uint16)[None]})
    one_line_error(capsys, "from-matlab", tmp_path / "deg.mat", tmp_path / "x.pbsdf",
                   words=("deg.mat", "theta_d", "in degrees?"))
    assert not (tmp_path / "x.pbsdf").exists()


def test_to_matlab_keeps_an_acquisitions_counts_and_the_history(tmp_path):
    """A raw table's per-entry lookup counts and its history travel into the
    MAT-file (``count``, and ``history`` with the to-matlab step), in v5 and
    v7.3."""
    from pbrdf_mitsuba import tensor_file

    src = tensor_file.read(SPECTRALON)
    count = np.arange(np.prod(src["M"].shape[:3]), dtype=np.uint16).reshape(src["M"].shape[:3])
    tensor_file.write(tmp_path / "raw.pbsdf", tensor_file.with_history({**src, "count": count}, {"command": "acquire"}))
    for version in ("5", "7.3"):
        out = tmp_path / f"t{version}.mat"
        cli("to-matlab", tmp_path / "raw.pbsdf", out, "--mat-version", version)
        if version == "5":
            d = sio.loadmat(out)
            got, hist = d["count"], d["history"].ravel()
        else:
            with h5py.File(out, "r") as f:
                got, hist = f["count"][()].transpose(), f["history"][()].ravel()
                assert f["count"].attrs["MATLAB_class"] == b"uint16" and f["history"].attrs["MATLAB_class"] == b"uint8"
        np.testing.assert_array_equal(got, count)
        steps = [json.loads(line)["command"] for line in bytes(hist.astype(np.uint8)).decode().splitlines()]
        assert steps[-2:] == ["acquire", "to-matlab"], steps
