"""Shared fixtures: real and synthetic tables, variant helpers, vectorised queries."""

from __future__ import annotations

import os
import pathlib

import pytest

import mitsuba as mi
import pbrdf_mitsuba  # noqa: F401  (registers the plugin, points Dr.Jit at libLLVM 19)
import synthetic
from pbrdf_mitsuba.table import explicit_grids

ROOT = pathlib.Path(__file__).resolve().parent.parent
SPECTRALON = ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf"


#: Set by CI (.ci/run): a test that cannot run is a failure, not a skip, so
#: that a green run cannot hide an untested variant family.
STRICT = os.environ.get("PBRDF_STRICT") == "1"


def has_llvm() -> bool:
    return "llvm_ad_rgb" in mi.variants() and bool(os.environ.get("DRJIT_LIBLLVM_PATH"))


def require_variant(variant: str) -> None:
    if variant.startswith("llvm") and not has_llvm():
        pytest.skip("LLVM variants need libLLVM 19 (apt-get install libllvm19); DRJIT_LIBLLVM_PATH is unset")
    if variant.startswith("cuda"):
        import drjit as dr

        if not dr.has_backend(dr.JitBackend.CUDA):
            pytest.skip("CUDA variants need a GPU (scripts/device_check.sh runs them on one)")
    mi.set_variant(variant)


def pytest_sessionfinish(session, exitstatus):
    """In strict mode any skipped test fails the run, listing what did not run."""
    if not STRICT:
        return
    skipped = [r for r in session.config.pluginmanager.get_plugin("terminalreporter").stats.get("skipped", [])]
    if skipped:
        tr = session.config.pluginmanager.get_plugin("terminalreporter")
        tr.write_line(f"PBRDF_STRICT: {len(skipped)} tests were skipped, which CI counts as failures:", red=True)
        for r in skipped:
            tr.write_line(f"  {r.nodeid}: {r.longrepr[-1] if isinstance(r.longrepr, tuple) else r.longrepr}", red=True)
        session.exitstatus = 1


@pytest.fixture(scope="session")
def tables(tmp_path_factory) -> dict[str, pathlib.Path]:
    """'spectralon': the real table with its implicit grids written in
    (readable by the built-in); 'specular': a synthetic gold-like table with
    strong diattenuation and retardance (α = 0.15); 'sharp': the same with
    α = 0.02; 'layered': two GGX lobes and a retro-reflective one
    (`synthetic.layered_table`); 'spectralon_gridless': the shipped file."""
    d = tmp_path_factory.mktemp("tables")
    explicit_grids(SPECTRALON, d / "spectralon.pbsdf")
    synthetic.specular_table(d / "specular.pbsdf")
    synthetic.specular_table(d / "sharp.pbsdf", alpha=0.02, shape=(24, 16, 48))
    synthetic.layered_table(d / "layered.pbsdf")
    return {"spectralon": d / "spectralon.pbsdf", "specular": d / "specular.pbsdf", "sharp": d / "sharp.pbsdf",
            "layered": d / "layered.pbsdf", "spectralon_gridless": SPECTRALON}


def jit_interaction(wi, wl):
    """A SurfaceInteraction3f of the current JIT variant with the given wi and wavelengths."""
    import drjit as dr

    n = wi.shape[1]
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(wi)
    if mi.is_spectral:
        si.wavelengths = mi.UnpolarizedSpectrum(*[mi.Float(w) for w in wl])
    return si
