"""Render regression checks for polarized scenes (for this project's tests
and for scene authors' own pytest suites).

A reference stores, per pixel and Stokes channel (s0..s3 × RGB), the mean
and per-pass variance of many independent renders. A check renders a few
passes and compares them with a per-pixel z-test at a Šidák-corrected
significance level, the approach of Mitsuba's own render tests
(``src/render/tests/test_renders.py``).

In pytest::

    pytest_plugins = ["pbrdf_mitsuba.testing"]

    def test_my_scene(render_check):
        render_check("scenes/my_scene.xml", "refs/my_scene.npz", "scalar_spectral_polarized")

From the shell, (re)generate references for every scene of a folder::

    python -m pbrdf_mitsuba.testing regenerate scenes/ --out scenes/references
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import pathlib
import sys
import time

import numpy as np

STOKES_CHANNELS = [f"S{k}.{c}" for k in range(4) for c in "RGB"]


def _render_passes(scene_file, variant: str, passes: int, spp: int, res: int, seed: int = 0, **params):
    """(passes, H, W, 12) images of s0..s3 (RGB each). Unpolarized variants
    render intensity only: it fills the s0 channels, s1..s3 are NaN."""
    import mitsuba as mi

    import pbrdf_mitsuba

    mi.set_variant(variant)
    scene_file = os.fspath(scene_file)
    mi.file_resolver().append(os.path.dirname(os.path.abspath(scene_file)))
    if mi.is_polarized:
        scene = mi.load_file(scene_file, spp=spp, res=res, **params)
    else:
        scene = mi.load_string(_without_stokes(scene_file), spp=spp, res=res, **params)
    out = []
    for k in range(passes):
        img = np.array(pbrdf_mitsuba.render(scene, seed=seed + k))
        if mi.is_polarized:
            out.append(img[..., 3:15])
        else:
            s = np.full(img.shape[:2] + (12,), np.nan, np.float32)
            s[..., :3] = img[..., :3]
            out.append(s)
    return np.stack(out)


def _without_stokes(scene_file) -> str:
    """The scene's XML with a top-level ``stokes`` integrator replaced by the
    integrator it wraps (``stokes`` refuses to load in unpolarized variants)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(scene_file).getroot()
    for i, el in enumerate(list(root)):
        if el.tag == "integrator" and el.get("type") == "stokes":
            inner = el.find("integrator")
            root.remove(el)
            if inner is not None:
                root.insert(i, inner)
    return ET.tostring(root, encoding="unicode")


@dataclasses.dataclass
class Reference:
    mean: np.ndarray  # (H, W, 12)
    var: np.ndarray  # per-pass variance, (H, W, 12)
    passes: int
    spp: int
    res: int
    variant: str

    def save(self, path) -> None:
        pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, mean=self.mean, var=self.var, passes=self.passes, spp=self.spp,
                            res=self.res, variant=self.variant)

    @staticmethod
    def load(path) -> "Reference":
        try:
            f = np.load(path)
            return Reference(f["mean"], f["var"], int(f["passes"]), int(f["spp"]), int(f["res"]), str(f["variant"]))
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{path}: not a pbrdf_mitsuba render reference ({e})") from e


def make_reference(scene_file, variant="scalar_spectral_polarized", passes=64, spp=64, res=32, **params) -> Reference:
    imgs = _render_passes(scene_file, variant, passes, spp, res, seed=1_000_000, **params)
    return Reference(imgs.mean(0), imgs.var(0, ddof=1), passes, spp, res, variant)


@dataclasses.dataclass
class Comparison:
    ok: bool
    p_min: float
    threshold: float
    n_tests: int
    n_failed: int
    worst: tuple

    def __str__(self):
        return (f"{'passed' if self.ok else 'FAILED'}: min p-value {self.p_min:.3g} vs Šidák threshold "
                f"{self.threshold:.3g} over {self.n_tests} pixel channels, {self.n_failed} below it"
                + ("" if self.ok else f"; worst at (y, x, channel) = {self.worst}"))


def compare(imgs: np.ndarray, spp: int, ref: Reference, alpha: float = 0.01, channels=None) -> Comparison:
    """z-test of the mean of ``imgs`` (passes, H, W, 12) rendered at ``spp``
    against ``ref``. The variance of one sample is taken as the larger of the
    reference's and the test's own estimate (robust to a test whose variance
    differs from the reference's)."""
    if imgs.shape[1:] != ref.mean.shape:
        raise ValueError(f"image shape {imgs.shape[1:]} does not match the reference's {ref.mean.shape}")
    sel = slice(None) if channels is None else channels
    test_mean = imgs.mean(0)[..., sel]
    mean = ref.mean[..., sel]
    k = imgs.shape[0]
    own = imgs.var(0, ddof=1)[..., sel] * spp if k > 1 else 0.0
    var_sample = np.maximum(ref.var[..., sel] * ref.spp, own)
    se2 = var_sample / (k * spp) + ref.var[..., sel] / ref.passes
    diff = np.abs(test_mean - mean)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(se2 > 0, diff / np.sqrt(se2), np.where(diff <= 1e-5 * np.maximum(1, np.abs(mean)), 0, np.inf))
    valid = np.isfinite(mean) & ~np.isnan(test_mean)
    z = np.where(valid, z, 0)
    p = np.vectorize(lambda v: math.erfc(v / math.sqrt(2)))(z)
    n = int(valid.sum())
    threshold = 1 - (1 - alpha) ** (1 / max(n, 1))
    failed = (p < threshold) & valid
    worst = tuple(int(i) for i in np.unravel_index(np.argmin(np.where(valid, p, 1)), p.shape))
    return Comparison(not failed.any(), float(p[valid].min()) if n else 1.0, threshold, n, int(failed.sum()), worst)


def check_render(scene_file, reference, variant: str, passes: int = 8, spp: int | None = None,
                 alpha: float = 0.01, channels=None, **params) -> Comparison:
    """Renders ``scene_file`` in ``variant`` and z-tests it against
    ``reference`` (a path or a Reference); raises AssertionError on failure."""
    ref = reference if isinstance(reference, Reference) else Reference.load(reference)
    spp = spp or ref.spp
    imgs = _render_passes(scene_file, variant, passes, spp, ref.res, seed=0, **params)
    import mitsuba as mi

    if channels is None and not mi.is_polarized:
        channels = slice(0, 3)
    c = compare(imgs, spp, ref, alpha, channels)
    if not c.ok:
        raise AssertionError(f"{scene_file} in {variant} vs {getattr(reference, 'variant', reference)}: {c}")
    return c


try:
    import pytest

    @pytest.fixture
    def render_check():
        """``render_check(scene_file, reference, variant, **kw)``: see check_render."""
        return check_render
except ImportError:  # pytest is only needed for the fixture
    pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pbrdf_mitsuba.testing", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("regenerate", help="(re)generate references for scene files")
    g.add_argument("scenes", nargs="+", help="scene XML files or folders of them")
    g.add_argument("--out", help="output folder (default: <scene folder>/references)")
    g.add_argument("--variant", default="scalar_spectral_polarized")
    g.add_argument("--passes", type=int, default=64)
    g.add_argument("--spp", type=int, default=64)
    g.add_argument("--res", type=int, default=32)
    a = ap.parse_args(argv)
    files = []
    for s in a.scenes:
        p = pathlib.Path(s)
        files += sorted(p.glob("*.xml")) if p.is_dir() else [p]
    for f in files:
        t = time.time()
        out = pathlib.Path(a.out) if a.out else f.parent / "references"
        ref = make_reference(f, a.variant, a.passes, a.spp, a.res)
        ref.save(out / f"{f.stem}.npz")
        print(f"{f}: {a.passes} passes x {a.spp} spp at {a.res}² in {a.variant} -> {out / (f.stem + '.npz')} "
              f"({time.time() - t:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
