"""The plugin as users meet it: XML scenes, the mitsuba command line,
replacing the built-in by name, parameters, and clear errors for bad files."""

import ctypes
import os
import subprocess
import sys

import numpy as np
import pytest

import mitsuba as mi
import pbrdf_mitsuba
import pbrdf_mitsuba.core
from conftest import ROOT, SPECTRALON, require_variant
from pbrdf_mitsuba import tensor_file


def run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_xml_and_dict_forms_agree():
    require_variant("scalar_spectral_polarized")
    xml = f"""<bsdf version="3.0.0" type="pbrdf">
        <string name="filename" value="{SPECTRALON}"/>
        <float name="alpha_sample" value="0.3"/>
    </bsdf>"""
    a = mi.load_string(xml)
    b = mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON), "alpha_sample": 0.3})
    si = mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(0.3, 0.1, 0.9)
    si.wavelengths = [450, 500, 550, 600]
    wo = mi.Vector3f(-0.2, 0.4, 0.8)
    np.testing.assert_array_equal(np.array(a.eval(mi.BSDFContext(), si, wo)), np.array(b.eval(mi.BSDFContext(), si, wo)))
    assert "alpha_sample = 0.3" in str(a) and "spectralon_lowres.pbsdf" in str(a)


def test_unknown_parameters_are_an_error():
    require_variant("scalar_spectral_polarized")
    with pytest.raises(RuntimeError, match=r"(?s)unreferenced property.*alpha_smaple"):
        mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON), "alpha_smaple": 0.3})


def test_mitsuba_command_line(tmp_path):
    exe = os.path.join(os.path.dirname(sys.executable), "mitsuba")
    out = tmp_path / "cli.exr"
    r = subprocess.run([exe, "-m", "scalar_spectral_polarized", "-a", pbrdf_mitsuba.plugin_dir(),
                        "-D", "res=8", "-D", "spp=4", "-o", str(out), str(ROOT / "scenes" / "sphere.xml")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert out.exists()


def test_replace_builtin_makes_existing_scenes_use_pbrdf(tmp_path):
    """... and writes nothing at run time (it used to leave a 2.3 MB temporary folder per process)."""
    r = run_python(f"""
import os
os.environ['TMPDIR'] = {str(tmp_path)!r}
import tempfile
tempfile.tempdir = None
import mitsuba as mi
mi.set_variant('scalar_spectral_polarized')
import pbrdf_mitsuba
pbrdf_mitsuba.register(replace_builtin=True)
b = mi.load_dict({{'type': 'measured_polarized', 'filename': {str(SPECTRALON)!r}}})
print(str(b).splitlines()[0])
""")
    assert r.returncode == 0 and r.stdout.strip().endswith("Pbrdf["), r.stdout + r.stderr
    assert list(tmp_path.iterdir()) == []


def test_replace_builtin_after_the_builtin_loaded_is_a_clear_error():
    r = run_python(f"""
import mitsuba as mi
mi.set_variant('scalar_spectral_polarized')
import pbrdf_mitsuba
mi.load_dict({{'type': 'measured_polarized', 'filename': {str(SPECTRALON)!r}}})
pbrdf_mitsuba.register(replace_builtin=True)
""")
    assert r.returncode != 0 and "already loaded" in r.stderr, r.stderr


def test_core_library_loads_with_ctypes():
    lib = ctypes.CDLL(pbrdf_mitsuba.library_path())
    lib.pbrdf_version.restype = ctypes.c_char_p
    assert lib.pbrdf_version().decode() == pbrdf_mitsuba.__version__
    assert lib.pbrdf_abi_version() == pbrdf_mitsuba.core.ABI_VERSION


def _bad_tables(d):
    f = tensor_file.read(SPECTRALON)
    m = f["M"].copy()
    phi, td, th = tensor_file.kaist_grids(*m.shape[:3])
    good = {"phi_d": phi[None], "theta_d": td[None], "theta_h": th[None], "wvls": f["wvls"], "M": m}
    out = {}
    tensor_file.write(d / "decreasing.pbsdf", {**good, "theta_h": th[::-1][None].copy()})
    out["decreasing"] = "not strictly increasing"
    tensor_file.write(d / "full.pbsdf", good)
    data = (d / "full.pbsdf").read_bytes()
    (d / "truncated.pbsdf").write_bytes(data[: len(data) // 2])
    out["truncated"] = "truncated or corrupt"
    # An offset past the end of the file (the built-in crashes with SIGSEGV).
    bad = bytearray(data)
    pos = data.index(b"M\x06\x00") + 4
    bad[pos:pos + 8] = (10**9).to_bytes(8, "little")
    (d / "offset.pbsdf").write_bytes(bytes(bad))
    out["offset"] = "truncated or corrupt"
    (d / "text.pbsdf").write_text("not a table")
    out["text"] = "not a TensorFile"
    tensor_file.write(d / "nomatrix.pbsdf", {"wvls": f["wvls"]})
    out["nomatrix"] = "no field 'M'"
    return out


@pytest.mark.parametrize("variant", ["scalar_spectral_polarized", "llvm_ad_rgb"])
def test_bad_files_give_clear_errors(variant, tmp_path):
    require_variant(variant)
    for name, message in _bad_tables(tmp_path).items():
        path = tmp_path / f"{name}.pbsdf"
        with pytest.raises(RuntimeError) as e:
            mi.load_dict({"type": "pbrdf", "filename": str(path)})
        assert str(path) in str(e.value) and message in str(e.value), (name, str(e.value))
    for bad, message in [({"alpha_sample": 0.0}, "alpha_sample must be positive"),
                         ({"alpha_sample": "fit"}, "alpha_sample must be a number or \"auto\""),
                         ({"precision": "double"}, "precision must be \"single\" or \"half\""),
                         ({"sampling": "data"}, "sampling must be \"proxy\" or \"tabulated\""),
                         ({"sampling": "tabulated", "alpha_sample": 0.1}, "no effect with sampling=\"tabulated\"")]:
        with pytest.raises(RuntimeError, match=message):
            mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON), **bad})


@pytest.mark.parametrize("variant", ["scalar_spectral_polarized", "llvm_ad_spectral_polarized"])
def test_infinite_entries_are_found_when_first_reached(variant, tmp_path):
    """A mapped table is checked row by row on first use (so opening reads
    nothing): the query that reaches an infinite entry fails with the file and
    the entry; a query elsewhere, or a conversion that does not keep the
    entry, is unaffected. A converted or uploaded table is checked at load."""
    require_variant(variant)
    f = tensor_file.read(SPECTRALON)
    phi, td, th = tensor_file.kaist_grids(*f["M"].shape[:3])
    good = {"phi_d": phi[None], "theta_d": td[None], "theta_h": th[None], "wvls": f["wvls"]}
    m = f["M"].copy()
    m[:, 8, 4, 0, 0, 1] = np.inf  # M01 in the rows of the last θd node (π/2)
    tensor_file.write(tmp_path / "m01.pbsdf", {**good, "M": m})
    m00 = f["M"].copy()
    m00[3, 2, 1, 0, 0, 0] = np.inf
    tensor_file.write(tmp_path / "m00.pbsdf", {**good, "M": m00})

    si = mi.SurfaceInteraction3f()
    si.wavelengths = [450, 500, 550, 600]
    batch = {"jit_path": "batch"} if variant.startswith("llvm") else {}
    bsdf = mi.load_dict({"type": "pbrdf", "filename": str(tmp_path / "m01.pbsdf"), **batch})
    si.wi = mi.Vector3f(0.6, 0.0, 0.8)
    value = bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(-0.6, 0.0, 0.8))  # θd = 37°: rows of θd nodes 3, 4
    assert np.isfinite(np.array(value)).all() and np.array(value)[0, 0, 0] > 0
    si.wi = mi.Vector3f(0.99, 0.0, 0.141)
    with pytest.raises(RuntimeError, match=r"m01\.pbsdf: field 'M' holds an infinite value at index \[\d+, 8, 4, 0, 0, 1\]"):
        bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(-0.99, 0.0, 0.141))  # θd = 82°: reaches the last θd node

    if variant.startswith("llvm"):
        # The symbolic path uploads the whole table at load: checked then.
        with pytest.raises(RuntimeError, match=r"m01\.pbsdf: field 'M' holds an infinite value at index \[\d+, 8, 4, 0, 0, 1\]"):
            mi.load_dict({"type": "pbrdf", "filename": str(tmp_path / "m01.pbsdf")})
    # Half precision converts the whole table at load.
    with pytest.raises(RuntimeError, match=r"m01\.pbsdf: field 'M' holds an infinite value at index \[0, 8, 4, 0, 0, 1\]"):
        mi.load_dict({"type": "pbrdf", "filename": str(tmp_path / "m01.pbsdf"), "precision": "half"})
    # Intensity-only variants keep only M00: M01 does not matter, an infinite M00 is found at load.
    mi.set_variant(variant.replace("_polarized", ""))
    mi.load_dict({"type": "pbrdf", "filename": str(tmp_path / "m01.pbsdf")})
    with pytest.raises(RuntimeError, match=r"m00\.pbsdf: field 'M' holds an infinite value at index \[3, 2, 1, 0, 0, 0\]"):
        mi.load_dict({"type": "pbrdf", "filename": str(tmp_path / "m00.pbsdf")})


def test_the_fitted_proxy_is_visible_in_traverse():
    """With alpha_sample="auto", mi.traverse shows the fitted roughness and
    the read-only cosine-lobe weight: the values the core fitted."""
    require_variant("scalar_spectral_polarized")
    bsdf = mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON), "alpha_sample": "auto"})
    p = mi.traverse(bsdf)
    info = pbrdf_mitsuba.core.Bsdf(SPECTRALON, alpha_sample="auto").info
    assert p["alpha_sample"] == pytest.approx(info["alpha_sample"]) and p["alpha_sample"] != pytest.approx(0.1)
    assert p["cosine_weight"] == pytest.approx(info["cosine_weight"])
    with pytest.raises(Exception, match="Read-Only"):  # Mitsuba raises a bare Exception
        p["cosine_weight"] = 0.5


def test_tabulated_sampling_reports_what_it_uses():
    """With tabulated sampling the proxy's parameters do nothing: they are
    neither reported nor writable."""
    require_variant("scalar_spectral_polarized")
    bsdf = mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON), "sampling": "tabulated"})
    assert "sampling = tabulated" in str(bsdf) and "alpha_sample" not in str(bsdf)
    assert not any("alpha_sample" in k or "cosine_weight" in k for k in mi.traverse(bsdf).keys())
    proxy = mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON)})
    assert "sampling = proxy" in str(proxy) and "alpha_sample = 0.1" in str(proxy)


@pytest.mark.parametrize("bad", [0.0, -5.0, 2000.0, 100.0])
def test_a_wavelength_outside_the_spectral_range_is_an_error(bad):
    """It used to be reinterpreted: 0 and -5 rendered all bands, 2000 the 650 nm band."""
    require_variant("scalar_spectral_polarized")
    msg = r"spectralon_lowres\.pbsdf: wavelength must be in Mitsuba's spectral range 360.830 nm"
    with pytest.raises(RuntimeError, match=msg):
        mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON), "wavelength": bad})


def test_a_wavelength_outside_the_bands_says_what_is_used():
    code = f"""
import mitsuba as mi
mi.set_variant('scalar_spectral_polarized')
import pbrdf_mitsuba
mi.load_dict({{'type': 'pbrdf', 'filename': {str(SPECTRALON)!r}, 'wavelength': 700.0}})
"""
    r = run_python(code)
    assert r.returncode == 0 and "wavelength 700 nm lies outside the table's bands" in r.stdout + r.stderr, r.stderr
    assert "the 650 nm band is used" in r.stdout + r.stderr


def test_the_batch_path_refuses_gradients():
    """The batch path evaluates on the host, where no gradient can flow: a
    query whose directions carry gradients is an error, not a zero gradient."""
    require_variant("llvm_ad_rgb")
    import drjit as dr

    dr.set_flag(dr.JitFlag.SymbolicLoops, False)
    dr.set_flag(dr.JitFlag.SymbolicCalls, False)
    try:
        bsdf = mi.load_dict({"type": "pbrdf", "filename": str(SPECTRALON), "jit_path": "batch"})
        si = dr.zeros(mi.SurfaceInteraction3f, 4)
        si.wi = mi.Vector3f(0.3, 0.1, 0.9)
        wo = mi.Vector3f(-0.2, 0.4, 0.8)
        assert np.all(np.array(bsdf.eval(mi.BSDFContext(), si, wo)) > 0)  # no gradient asked: fine
        dr.enable_grad(wo)
        with pytest.raises(RuntimeError, match='jit_path="batch" evaluates the table on the host, where no gradient'):
            bsdf.eval(mi.BSDFContext(), si, wo)
    finally:
        dr.set_flag(dr.JitFlag.SymbolicLoops, True)
        dr.set_flag(dr.JitFlag.SymbolicCalls, True)
