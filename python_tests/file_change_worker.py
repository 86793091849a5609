"""Runs in its own process (a SIGBUS must fail the test, not kill pytest):
loads BSDFs of one storage route on copies of a table, changes each file on
disk in one way, queries again and prints what happened as JSON.

    python file_change_worker.py ROUTE TABLE WORKDIR

Routes: scalar, llvm_batch, core (ctypes), half, m00, band, jit_upload,
tabulated (the sampling distributions built, on first use, after the change).
Changes: truncate, rewrite (in place, same size, entries doubled), replace
(a doubled table renamed over the file)."""

from __future__ import annotations

import json
import os
import shutil
import sys

import numpy as np

ROUTES = {
    # route: (variant or None for the ctypes core, plugin parameters, reads on demand)
    "scalar": ("scalar_spectral_polarized", {}, True),
    "llvm_batch": ("llvm_ad_spectral_polarized", {"jit_path": "batch"}, True),
    "core": (None, {}, True),
    "half": ("scalar_spectral_polarized", {"precision": "half"}, False),
    "m00": ("scalar_spectral", {}, False),
    "band": ("scalar_spectral_polarized", {"wavelength": 550.0}, False),
    "jit_upload": ("llvm_ad_spectral_polarized", {}, False),
    "tabulated": ("scalar_spectral_polarized", {"sampling": "tabulated"}, True),
}
CHANGES = ("truncate", "rewrite", "replace")


def queries(grazing: bool):
    """Direction pairs near the normal (the first θd rows) or grazing (the last)."""
    t = np.linspace(-0.3, 0.3, 7)
    if grazing:
        wi = np.stack([np.full_like(t, 0.99), t * 0.1, np.full_like(t, 0.141)])
        wo = np.stack([np.full_like(t, -0.99), -t * 0.1, np.full_like(t, 0.141)])
    else:
        wi = np.stack([0.2 + 0.1 * t, t * 0.5, np.ones_like(t)])
        wo = np.stack([-0.2 + 0.1 * t, 0.3 * t, np.ones_like(t)])
    norm = lambda v: (v / np.linalg.norm(v, axis=0)).astype(np.float32)  # noqa: E731
    return norm(wi), norm(wo)


WAVELENGTHS = [450.0, 500.0, 550.0, 600.0]


class Route:
    def __init__(self, route: str):
        self.variant, self.params, self.on_demand = ROUTES[route]
        if self.variant:
            import mitsuba as mi

            mi.set_variant(self.variant)
            import pbrdf_mitsuba  # noqa: F401

            self.mi = mi

    def load(self, path):
        if self.variant is None:
            from pbrdf_mitsuba.core import Bsdf

            return Bsdf(path)
        return self.mi.load_dict({"type": "pbrdf", "filename": str(path), **self.params})

    def pdf(self, bsdf) -> float:
        """One pdf query (scalar variants): builds tabulated distributions."""
        mi = self.mi
        si = mi.SurfaceInteraction3f()
        si.wi = mi.Vector3f(0.3, 0.1, 0.9)
        return float(bsdf.pdf(mi.BSDFContext(), si, mi.Vector3f(-0.3, 0.0, 0.9)))

    def eval(self, bsdf, grazing: bool) -> np.ndarray:
        wi, wo = queries(grazing)
        if self.variant is None:
            return bsdf.eval(wi, wo, np.array(WAVELENGTHS)[:, None]).ravel()
        mi = self.mi
        if self.variant.startswith("llvm"):
            si = mi.SurfaceInteraction3f()
            si.wi = mi.Vector3f(wi)
            if mi.is_spectral:
                si.wavelengths = mi.UnpolarizedSpectrum(*[mi.Float(np.full(wi.shape[1], w)) for w in WAVELENGTHS])
            return np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(wo))).ravel()
        out = []
        for k in range(wi.shape[1]):
            si = mi.SurfaceInteraction3f()
            si.wi = mi.Vector3f(*wi[:, k])
            si.wavelengths = WAVELENGTHS
            out.append(np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(*wo[:, k]))).ravel())
        return np.concatenate(out)


def doubled(table, out):
    from pbrdf_mitsuba import tensor_file

    f = tensor_file.read(table)
    f["M"] = f["M"] * 2
    tensor_file.write(out, f)


def change(path, how: str, work: str) -> None:
    if how == "truncate":
        with open(path, "r+b") as f:
            f.truncate(os.path.getsize(path) // 3)
    elif how == "rewrite":
        tmp = os.path.join(work, "doubled.pbsdf")
        doubled(path, tmp)
        data = open(tmp, "rb").read()
        assert len(data) == os.path.getsize(path)
        with open(path, "wb") as f:  # what every exporter does
            f.write(data)
    else:
        tmp = path + ".new"
        doubled(path, tmp)
        os.replace(tmp, path)


def main(route: str, table: str, work: str) -> dict:
    r = Route(route)
    pristine = r.load(table)
    expect = {g: r.eval(pristine, g) for g in (False, True)}
    result = {}
    for how in CHANGES:
        path = os.path.join(work, f"{how}.pbsdf")
        shutil.copy(table, path)
        bsdf = r.load(path)
        before = r.eval(bsdf, False)  # reads the near-normal rows
        change(path, how, work)
        after = r.eval(bsdf, False)
        try:
            if r.params.get("sampling") == "tabulated":
                r.pdf(bsdf)  # builds the distributions: reads every row
            grazing = r.eval(bsdf, True)  # rows not read before the change
            outcome = {"grazing_equal": bool(np.array_equal(grazing, expect[True])), "error": None}
        except RuntimeError as e:
            outcome = {"grazing_equal": None, "error": str(e)}
        result[how] = {"before_equal": bool(np.array_equal(before, expect[False])),
                       "after_equal": bool(np.array_equal(after, expect[False])), **outcome}
        # A BSDF loaded after the change sees the new file (or refuses a truncated one).
        if how != "truncate":
            fresh = r.eval(r.load(path), True)
            result[how]["fresh_doubled"] = bool(np.allclose(fresh, 2 * expect[True], rtol=1e-5, atol=1e-7))
    return result


if __name__ == "__main__":
    print(json.dumps(main(*sys.argv[1:4])))
