"""The C ABI as the plugin and Python meet it: one core per process (the
plugin's handles are the ones Python counts), no handle leaked by a failed
load, BSDFs sharing a file that answer as if alone, and absurd entries
refused like infinite ones."""

import gc
import shutil

import numpy as np
import pytest

import mitsuba as mi
import pbrdf_mitsuba.core
from conftest import SPECTRALON, jit_interaction, require_variant
from pbrdf_mitsuba import tensor_file


def live() -> int:
    gc.collect()
    return pbrdf_mitsuba.core.library().pbrdf_bsdf_live_count()


def test_the_plugin_and_python_share_one_core():
    """A BSDF loaded through Mitsuba is a handle of the core Python loaded:
    one table cache and one thread pool per process."""
    require_variant("scalar_spectral_polarized")
    before = live()
    bsdf = mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON)})
    assert live() == before + 1
    del bsdf
    assert live() == before


def test_a_failed_load_frees_its_handle(tmp_path):
    """The symbolic path uploads the table after opening it: a table that
    fails there (an infinite entry) leaves no handle behind."""
    require_variant("llvm_ad_spectral_polarized")
    f = tensor_file.read(SPECTRALON)
    m = f["M"].copy()
    m[:, 8, 4, 0, 0, 1] = np.inf
    tensor_file.write(tmp_path / "inf.pbsdf", {**f, "M": m})
    before = live()
    for _ in range(3):
        with pytest.raises(RuntimeError, match="infinite value"):
            mi.load_dict({"type": "pbrdf", "filename": str(tmp_path / "inf.pbsdf")})
    assert live() == before


@pytest.mark.parametrize("variant", ["scalar_spectral_polarized", "llvm_ad_spectral_polarized"])
def test_entries_too_large_for_the_lookup_are_refused(variant, tmp_path):
    """2e38 is finite but a lookup's products would overflow: the query
    reaching it (or the upload) fails naming the file and the entry."""
    require_variant(variant)
    f = tensor_file.read(SPECTRALON)
    m = f["M"].copy()
    m[..., 0, 0, 1] = 2e38  # M01 of the first band, everywhere
    tensor_file.write(tmp_path / "huge.pbsdf", {**f, "M": m})
    at = r"huge\.pbsdf: field 'M' holds 2e38 at index \[\d+, \d+, \d+, 0, 0, 1\]: entries must be finite and within"
    with pytest.raises(RuntimeError, match=at):
        mi.load_dict({"type": "pbrdf", "filename": str(tmp_path / "huge.pbsdf"), "precision": "half"})
    if variant.startswith("llvm"):
        with pytest.raises(RuntimeError, match=at):
            mi.load_dict({"type": "pbrdf", "filename": str(tmp_path / "huge.pbsdf")})
    else:
        bsdf = mi.load_dict({"type": "pbrdf", "filename": str(tmp_path / "huge.pbsdf")})
        si = mi.SurfaceInteraction3f()
        si.wavelengths = [450, 500, 550, 600]
        si.wi = mi.Vector3f(0.6, 0.0, 0.8)
        with pytest.raises(RuntimeError, match=at):
            bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(-0.6, 0.0, 0.8))


# Option sets whose tables differ (bands kept, entries, precision, sampling).
OPTIONS = [{}, {"wavelength": 450.0}, {"wavelength": 600.0}, {"precision": "half"}, {"sampling": "tabulated"}]


def _answers(variant, bsdf):
    """eval at four wavelengths and pdf, for a few direction pairs."""
    wi = np.array([[0.3, 0.1, 0.9], [0.6, 0.0, 0.8], [-0.2, 0.5, 0.84]]).T
    wo = np.array([[-0.2, 0.4, 0.8], [-0.5, 0.1, 0.86], [0.1, -0.3, 0.95]]).T
    wo = wo / np.linalg.norm(wo, axis=0)
    if variant.startswith("llvm"):
        si = jit_interaction(wi, [np.full(3, w) for w in (450.0, 500.0, 550.0, 600.0)])
        v, p = bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(wo)), bsdf.pdf(mi.BSDFContext(), si, mi.Vector3f(wo))
        return np.concatenate([np.array(v, dtype=np.float64).ravel(), np.array(p, dtype=np.float64).ravel()])
    out = []
    si = mi.SurfaceInteraction3f()
    si.wavelengths = [450, 500, 550, 600]
    for k in range(wi.shape[1]):
        si.wi = mi.Vector3f(*map(float, wi[:, k]))
        w = mi.Vector3f(*map(float, wo[:, k]))
        out += [np.array(bsdf.eval(mi.BSDFContext(), si, w), dtype=np.float64).ravel(), [bsdf.pdf(mi.BSDFContext(), si, w)]]
    return np.concatenate(out)


@pytest.mark.parametrize("variant,path", [("scalar_spectral_polarized", None), ("llvm_ad_spectral_polarized", "symbolic"),
                                          ("llvm_ad_spectral_polarized", "batch")])
def test_bsdfs_on_one_file_answer_as_if_alone(variant, path, tmp_path):
    """Every ordered pair of option sets on one file: the second BSDF (and
    the first) answers as the same BSDF on a file of its own."""
    require_variant(variant)
    import drjit as dr

    extra = {} if path is None else {"jit_path": path}
    if path == "batch":
        dr.set_flag(dr.JitFlag.SymbolicLoops, False)
        dr.set_flag(dr.JitFlag.SymbolicCalls, False)
    try:
        def load(file, o):
            return mi.load_dict({"type": "pbrdf", "filename": str(file), **extra, **o})

        alone = []
        for k, o in enumerate(OPTIONS):
            shutil.copy(SPECTRALON, tmp_path / f"alone{k}.pbsdf")
            alone.append(_answers(variant, load(tmp_path / f"alone{k}.pbsdf", o)))
        for i, a in enumerate(OPTIONS):
            for j, b in enumerate(OPTIONS):
                shutil.copy(SPECTRALON, tmp_path / f"pair{i}{j}.pbsdf")
                first = load(tmp_path / f"pair{i}{j}.pbsdf", a)
                second = load(tmp_path / f"pair{i}{j}.pbsdf", b)
                np.testing.assert_array_equal(_answers(variant, second), alone[j], err_msg=f"{b} opened after {a}")
                np.testing.assert_array_equal(_answers(variant, first), alone[i], err_msg=f"{a} opened before {b}")
    finally:
        dr.set_flag(dr.JitFlag.SymbolicLoops, True)
        dr.set_flag(dr.JitFlag.SymbolicCalls, True)


def test_every_ctypes_struct_matches_the_header(tmp_path):
    """Each struct Python passes across the ABI has the header's size, field
    names and field offsets, as the C compiler lays them out."""
    import re
    import subprocess

    from conftest import ROOT

    header = (ROOT / "include" / "pbrdf.h").read_text()
    structs = pbrdf_mitsuba.core.STRUCTS
    lines = []
    for name, cls in structs.items():
        body = re.search(r"typedef struct \{([^{}]*)\} " + name + ";", header)
        assert body, f"{name} is not in include/pbrdf.h"
        code = re.sub(r"/\*.*?\*/", "", body.group(1), flags=re.S)
        fields = re.findall(r"(\w+)(?:\[\w+\])?;", code)
        assert fields == [f[0] for f in cls._fields_], f"{name}: header fields {fields}, ctypes {[f[0] for f in cls._fields_]}"
        lines.append(f'printf("{name} %zu\\n", sizeof({name}));')
        lines += [f'printf("{name}.{f} %zu\\n", offsetof({name}, {f}));' for f in fields]
    src = tmp_path / "layout.c"
    head = '#include <stddef.h>\n#include <stdio.h>\n#include "pbrdf.h"\nint main(void) {\n'
    src.write_text(head + "\n".join(lines) + "\nreturn 0;\n}\n")
    subprocess.run(["cc", "-std=c11", "-I", str(ROOT / "include"), str(src), "-o", str(tmp_path / "layout")], check=True)
    c = dict(line.rsplit(" ", 1) for line in subprocess.run([str(tmp_path / "layout")], capture_output=True, text=True,
                                                              check=True).stdout.splitlines())
    import ctypes

    for name, cls in structs.items():
        assert int(c[name]) == ctypes.sizeof(cls), f"{name}: sizeof {c[name]} in C, {ctypes.sizeof(cls)} in ctypes"
        for f, *_ in cls._fields_:
            assert int(c[f"{name}.{f}"]) == getattr(cls, f).offset, f"{name}.{f}: offset {c[name + '.' + f]} in C"
