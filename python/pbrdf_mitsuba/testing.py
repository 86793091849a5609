"""Render regression checks for scenes (this project's tests and scene
authors' own pytest suites).

A reference stores, per pixel and channel, the mean and per-pass variance of
many independent renders, and the same for block means at a few scales (the
whole image, blocks of 8 and of 4 pixels). A check renders a few passes with
other seeds and z-tests every pixel channel and every block mean against the
reference, the whole family at one false-positive rate (Šidák-corrected
over all tests), as Mitsuba's own render tests do per pixel
(``src/render/tests/test_renders.py``). The block means see small global
shifts that per-pixel tests cannot (a 2 % change of a light or an albedo);
the README and ``bench/render_checks.md`` have the measured false-positive
rate and power.

Channels: scenes with the ``stokes`` integrator give s0..s3 per colour
(``S0.R`` … ``S3.B``); others, and every unpolarized variant (which renders
the ``stokes`` integrator's inner integrator), give ``R``, ``G``, ``B`` (mono
variants: ``Y``). An RGB render is checked against the s0 channels of a
Stokes reference.

Scenes take the image size as a parameter ``res`` (``<default name="res"
value="..."/>``, used as the film's width and height); the sample count is
set by the check. A non-finite value in a test render fails the check.

In pytest (paths are relative to the test file)::

    pytest_plugins = ["pbrdf_mitsuba.testing"]

    def test_my_scene(render_check):
        render_check("scenes/my_scene.xml", "refs/my_scene.npz", "scalar_spectral_polarized")

From the shell, (re)generate references for every scene of a folder::

    python -m pbrdf_mitsuba.testing regenerate scenes/ --out scenes/references
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import sys
import time

import numpy as np

STOKES_CHANNELS = [f"S{k}.{c}" for k in range(4) for c in "RGB"]
RGB_CHANNELS = ["R", "G", "B"]
#: Block sizes (pixels) of the aggregate tests; 0 is the whole image.
SCALES = (0, 8, 4)


def _load_scene(scene_file, res: int, **params):
    """The scene in the current variant (see ``pbrdf_mitsuba.load_scene``) at ``res``² pixels."""
    import pbrdf_mitsuba

    text = pathlib.Path(scene_file).read_text()
    if "$res" not in text:
        raise ValueError(f"{scene_file}: render checks set the image size through a parameter 'res': declare "
                         "<default name=\"res\" value=\"64\"/> and use value=\"$res\" for the film's width and height")
    return pbrdf_mitsuba.load_scene(scene_file, res=res, **params)


def _render_passes(scene_file, variant: str, passes: int, spp: int, res: int, seed: int = 0, **params):
    """(passes, H, W, C) images and their channel names: s0..s3 per colour
    with the ``stokes`` integrator in a polarized variant, RGB otherwise."""
    import pbrdf_mitsuba

    pbrdf_mitsuba.set_variant(variant)
    scene = _load_scene(scene_file, res, **params)
    out, sel = [], None
    for k in range(passes):
        img = np.array(pbrdf_mitsuba.render(scene, seed=seed + k, spp=spp))
        if sel is None:
            names = pbrdf_mitsuba.channel_names(scene)
            channels = STOKES_CHANNELS if "S0.R" in names else [c for c in names if c in ("R", "G", "B", "Y")]
            sel = [names.index(c) for c in channels]
        out.append(img[..., sel])
    return np.stack(out), channels


def block_means(imgs: np.ndarray, block: int) -> np.ndarray:
    """(..., H, W, C) → (..., H // block, W // block, C) means of block ×
    block pixels (a remainder is left out); block 0: the whole image."""
    if block == 0:
        return imgs.mean(axis=(-3, -2), keepdims=True)
    h, w = imgs.shape[-3] // block, imgs.shape[-2] // block
    x = imgs[..., :h * block, :w * block, :]
    x = x.reshape(x.shape[:-3] + (h, block, w, block, x.shape[-1]))
    return x.mean(axis=(-4, -2))


def _nonfinite(imgs: np.ndarray, channels, what: str) -> str | None:
    bad = ~np.isfinite(imgs)
    if not bad.any():
        return None
    idx = np.argwhere(bad)
    where = ", ".join(f"pass {p} (y, x) = ({y}, {x}) {channels[c]}" for p, y, x, c in idx[:3])
    return f"{len(idx)} non-finite values in {what} ({'NaN' if np.isnan(imgs[bad]).any() else 'Inf'}), at {where}"


@dataclasses.dataclass
class Reference:
    mean: np.ndarray  # (H, W, C)
    var: np.ndarray  # per-pass variance, (H, W, C)
    passes: int
    spp: int
    res: int
    variant: str
    channels: list
    #: block size → (mean, per-pass variance) of the block means.
    blocks: dict

    def save(self, path) -> None:
        pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
        blocks = {f"block{b}_{k}": v for b, (m, s) in self.blocks.items() for k, v in (("mean", m), ("var", s))}
        np.savez_compressed(path, mean=self.mean, var=self.var, passes=self.passes, spp=self.spp, res=self.res,
                            variant=self.variant, channels=np.array(self.channels), **blocks)

    @staticmethod
    def load(path) -> "Reference":
        path = pathlib.Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such render reference; create it with: "
                                    "python -m pbrdf_mitsuba.testing regenerate SCENE.xml --out "
                                    f"{path.parent}")
        try:
            f = np.load(path)
            blocks = {b: (f[f"block{b}_mean"], f[f"block{b}_var"]) for b in SCALES}
            return Reference(f["mean"], f["var"], int(f["passes"]), int(f["spp"]), int(f["res"]), str(f["variant"]),
                             [str(c) for c in f["channels"]], blocks)
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{path}: not a pbrdf_mitsuba render reference of this version ({e}); regenerate it with "
                             "python -m pbrdf_mitsuba.testing regenerate SCENE.xml") from e

    @staticmethod
    def from_passes(imgs: np.ndarray, channels, spp: int, variant: str) -> "Reference":
        """A reference from independent renders (passes, H, W, C) at ``spp``."""
        blocks = {}
        for b in SCALES:
            m = block_means(imgs, b)
            blocks[b] = (m.mean(0), m.var(0, ddof=1))
        return Reference(imgs.mean(0), imgs.var(0, ddof=1), imgs.shape[0], spp, imgs.shape[1], variant,
                         list(channels), blocks)


def make_reference(scene_file, variant="scalar_spectral_polarized", passes=64, spp=64, res=32, **params) -> Reference:
    """Renders ``passes`` independent passes (seeds 10⁶ on) and keeps their statistics."""
    if passes < 2:
        raise ValueError(f"a reference needs at least 2 passes to estimate its variance, got {passes}")
    imgs, channels = _render_passes(scene_file, variant, passes, spp, res, seed=1_000_000, **params)
    bad = _nonfinite(imgs, channels, f"the reference render of {scene_file}")
    if bad:
        raise ValueError(bad)
    return Reference.from_passes(imgs, channels, spp, variant)


@dataclasses.dataclass
class Comparison:
    ok: bool
    p_min: float
    threshold: float
    n_tests: int
    n_failed: int
    #: The worst tests: (what, location, channel, test value, reference value, z).
    failures: list
    #: Why the check failed without a test (non-finite values), if it did.
    reason: str | None = None
    #: Per pixel, the largest |z| over the channels (for a difference image).
    z_pixels: np.ndarray | None = None

    def __str__(self):
        if self.reason:
            return f"FAILED: {self.reason}"
        s = (f"{'passed' if self.ok else 'FAILED'}: min p-value {self.p_min:.3g} vs Šidák threshold "
             f"{self.threshold:.3g} over {self.n_tests} tests (pixel channels and block means), "
             f"{self.n_failed} below it")
        for what, loc, ch, t, r, z in self.failures[:5]:
            s += f"\n  {what} {loc} {ch}: test {t:.6g} vs reference {r:.6g} (z = {z:.1f})"
        return s


def _z(diff, se2, scale):
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(se2 > 0, np.abs(diff) / np.sqrt(se2),
                        np.where(np.abs(diff) <= 1e-5 * np.maximum(1, np.abs(scale)), 0, np.inf))


def _betainc(a, b, x):
    """The regularized incomplete beta function I_x(a, b), elementwise
    (continued fraction, modified Lentz; Numerical Recipes §6.4)."""
    a, b, x = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float), np.clip(np.asarray(x, float), 0, 1))
    lgamma = np.frompyfunc(math.lgamma, 1, 1)
    swap = x > (a + 1) / (a + b + 2)
    a2, b2, x2 = np.where(swap, b, a), np.where(swap, a, b), np.where(swap, 1 - x, x)
    tiny = 1e-300
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        log_front = (lgamma(a2 + b2) - lgamma(a2) - lgamma(b2)).astype(float) + a2 * np.log(x2) + b2 * np.log1p(-x2)
        c, d = np.ones_like(x2), 1 - (a2 + b2) * x2 / (a2 + 1)
        d = 1 / np.where(np.abs(d) < tiny, tiny, d)
        h = d.copy()
        for m in range(1, 300):
            for aa in (m * (b2 - m) * x2 / ((a2 - 1 + 2 * m) * (a2 + 2 * m)),
                       -(a2 + m) * (a2 + b2 + m) * x2 / ((a2 + 2 * m) * (a2 + 1 + 2 * m))):
                d = 1 + aa * d
                d = 1 / np.where(np.abs(d) < tiny, tiny, d)
                c = 1 + aa / c
                c = np.where(np.abs(c) < tiny, tiny, c)
                h = h * d * c
        part = np.where(x2 > 0, np.exp(log_front) * h / a2, 0.0)
    return np.where(swap, 1 - part, part)


def _p_two_sided(z, dof):
    """P(|T| ≥ z) for Student's t with ``dof`` degrees of freedom."""
    z = np.asarray(z, float)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x = np.where(np.isinf(z), 0.0, dof / (dof + z * z))
    return np.where(z <= 0, 1.0, _betainc(dof / 2, 0.5, x))


def compare(imgs: np.ndarray, spp: int, ref: Reference, alpha: float = 0.01, channels=None) -> Comparison:
    """z-tests the mean of ``imgs`` (passes, H, W, C) rendered at ``spp``
    against ``ref``: every pixel channel and every block mean, at overall
    false-positive rate ``alpha``. ``channels`` names the image's channels
    (default: the reference's; RGB images are matched to S0.R, S0.G, S0.B).
    p-values are Student's t: per pixel with the larger of the reference's
    (scaled to ``spp``) and the test's own variance and Welch–Satterthwaite
    degrees of freedom (pixels are heavy-tailed, and 8 passes estimate a
    variance poorly); per block mean with the pooled variance of test and
    reference (the classical two-sample t-test: block means are
    near-Gaussian)."""
    channels = list(ref.channels if channels is None else channels)
    names = {c: c for c in ref.channels}
    names.update({c: f"S0.{c}" for c in RGB_CHANNELS if f"S0.{c}" in ref.channels})
    try:
        sel = [ref.channels.index(names[c]) for c in channels]
    except KeyError as e:
        raise ValueError(f"channel {e} is not in the reference's channels {ref.channels}") from None
    if imgs.shape[1:3] != ref.mean.shape[:2] or imgs.shape[-1] != len(channels):
        raise ValueError(f"image shape {imgs.shape[1:]} does not match the reference's {ref.mean.shape[:2]} "
                         f"with channels {channels}")
    bad = _nonfinite(imgs, channels, "the test render")
    if bad:
        return Comparison(False, 0.0, 0.0, 0, 1, [], reason=bad)
    k = imgs.shape[0]
    zs, tests = [], []
    for what, t_all, r_mean, r_var in [("pixel", imgs, ref.mean, ref.var)] + [
            (f"block{b}", block_means(imgs, b), *ref.blocks[b]) for b in SCALES]:
        t_mean = t_all.mean(0)
        rm, rv = r_mean[..., sel], r_var[..., sel]
        own = t_all.var(0, ddof=1)
        scaled = rv * ref.spp / spp  # the reference's per-pass variance at the test's spp
        p1, k1 = ref.passes - 1, k - 1
        if what == "pixel":
            # Pixels are heavy-tailed (a rare bright path inflates both a
            # pass's mean and the test's own variance): the larger variance,
            # Welch–Satterthwaite degrees of freedom (k − 1 for the test's
            # term when its own variance is used).
            test_term, ref_term = np.maximum(scaled, own) / k, rv / ref.passes
            dof_test = np.where(own >= scaled, k1, p1)
            with np.errstate(divide="ignore", invalid="ignore"):
                dof = (test_term + ref_term) ** 2 / (test_term ** 2 / dof_test + ref_term ** 2 / p1)
            dof = np.where(np.isfinite(dof) & (dof > 0), dof, p1)
        else:
            # Block means are near-Gaussian and, under the null, test and
            # reference share one per-pass variance: the pooled estimate
            # (the classical two-sample t-test, k + passes − 2 dof).
            pooled = (k1 * own * spp / ref.spp + p1 * rv) / (k1 + p1)
            test_term, ref_term = pooled * ref.spp / spp / k, pooled / ref.passes
            dof = np.full(rm.shape, float(k1 + p1))
        se2 = test_term + ref_term
        z = _z(t_mean - rm, se2, rm)
        valid = np.isfinite(rm) & np.isfinite(rv)
        zs.append(np.where(valid, z, 0))
        tests.append((what, t_mean, rm, valid, dof))
    n = int(sum(t[3].sum() for t in tests))
    threshold = 1 - (1 - alpha) ** (1 / max(n, 1))
    failures, p_min, n_failed = [], 1.0, 0
    for z, (what, t_mean, rm, valid, dof) in zip(zs, tests):
        p = np.where(valid, _p_two_sided(z, dof), 1.0)
        p_min = min(p_min, float(p.min()))
        fail = p < threshold
        n_failed += int(fail.sum())
        for idx in np.argwhere(fail):
            y, x, c = (int(i) for i in idx)
            loc = f"(y, x) = ({y}, {x})" if what == "pixel" else (
                "whole image" if what == "block0" else f"block (row, col) = ({y}, {x}) of {what[5:]}×{what[5:]} px")
            failures.append((p[y, x, c], what if what == "pixel" else "mean of", loc, channels[c],
                             float(t_mean[y, x, c]), float(rm[y, x, c]), float(z[y, x, c])))
    failures.sort(key=lambda f: f[0])
    return Comparison(n_failed == 0, p_min, threshold, n, n_failed, [f[1:] for f in failures],
                      z_pixels=zs[0].max(-1))


def write_difference(path_stem, imgs: np.ndarray, ref: Reference, channels, c: Comparison) -> list[str]:
    """Writes ``<stem>-diff.exr`` (test mean − reference mean, per channel)
    and ``<stem>-z.png`` (per pixel the largest |z|; white at the failure
    threshold) for a failed check; returns the paths."""
    import mitsuba as mi

    stem = pathlib.Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    names = {n: i for i, n in enumerate(ref.channels)}
    sel = [names.get(ch, names.get(f"S0.{ch}")) for ch in channels]
    diff = np.ascontiguousarray(imgs.mean(0) - ref.mean[..., sel], np.float32)
    exr = mi.Bitmap(diff, mi.Bitmap.PixelFormat.MultiChannel, [ch.replace(".", "_") for ch in channels])
    exr.write(str(stem) + "-diff.exr")
    written = [str(stem) + "-diff.exr"]
    if c.z_pixels is not None and c.threshold > 0:
        z_fail = math.sqrt(2) * _erfcinv(c.threshold)
        v = np.clip(np.nan_to_num(c.z_pixels.astype(float), posinf=1e9) / z_fail, 0, 1)
        png = (np.repeat(v[..., None], 3, -1) * 255 + 0.5).astype(np.uint8)
        mi.Bitmap(np.repeat(np.repeat(png, 8, 0), 8, 1)).write(str(stem) + "-z.png")
        written.append(str(stem) + "-z.png")
    return written


def _erfcinv(p: float) -> float:
    """x with erfc(x) = p (bisection; p in (0, 1])."""
    lo, hi = 0.0, 40.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if math.erfc(mid) > p else (lo, mid)
    return lo


def check_render(scene_file, reference, variant: str, passes: int = 8, spp: int | None = None,
                 alpha: float = 0.01, output_dir=None, **params) -> Comparison:
    """Renders ``scene_file`` in ``variant`` (``passes`` passes of ``spp``
    samples, default the reference's) and tests it against ``reference`` (a
    path or a Reference); raises AssertionError on failure, naming the worst
    channels and writing a difference image into ``output_dir`` (default:
    the current folder's ``render_check_failures/``)."""
    ref = reference if isinstance(reference, Reference) else Reference.load(reference)
    spp = spp or ref.spp
    if passes < 2:
        raise ValueError(f"a check needs at least 2 passes to estimate its own variance, got {passes}")
    imgs, channels = _render_passes(scene_file, variant, passes, spp, ref.res, seed=0, **params)
    c = compare(imgs, spp, ref, alpha, channels)
    if not c.ok:
        out = pathlib.Path(output_dir or "render_check_failures") / f"{pathlib.Path(scene_file).stem}-{variant}"
        files = write_difference(out, imgs, ref, channels, c)
        raise AssertionError(f"{scene_file} in {variant} vs {getattr(reference, 'variant', reference)}: {c}\n"
                             f"  difference images: {', '.join(files)}")
    return c


try:
    import pytest

    @pytest.fixture
    def render_check(request, tmp_path):
        """``render_check(scene_file, reference, variant, **kw)``: see
        check_render; relative paths are taken from the test file's folder,
        and difference images of a failure go to the test's tmp_path."""
        base = pathlib.Path(str(request.fspath)).parent

        def check(scene_file, reference, variant, **kw):
            resolve = lambda p: p if isinstance(p, Reference) else (base / p)  # noqa: E731
            kw.setdefault("output_dir", tmp_path)
            return check_render(resolve(scene_file), resolve(reference), variant, **kw)

        return check
except ImportError:  # pytest is only needed for the fixture
    pass


def main(argv=None) -> int:
    from ._cli import Parser, positive_int, run

    ap = Parser(prog="python -m pbrdf_mitsuba.testing", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("regenerate", help="(re)generate references for scene files")
    g.add_argument("scenes", nargs="+", help="scene XML files or folders of them")
    g.add_argument("--out", help="output folder (default: <scene folder>/references)")
    g.add_argument("--variant", default="scalar_spectral_polarized", help="Mitsuba variant of the reference")
    g.add_argument("--passes", type=positive_int, default=64, help="independent passes (at least 2)")
    g.add_argument("--spp", type=positive_int, default=64, help="samples per pixel of each pass")
    g.add_argument("--res", type=positive_int, default=32, help="image width and height")
    a = ap.parse_args(argv)
    if a.passes < 2:
        g.error(f"--passes {a.passes}: at least 2 are needed to estimate the variance")
    files = []
    for s in a.scenes:
        p = pathlib.Path(s)
        if not p.exists():
            g.error(f"{s}: no such file or folder")
        files += sorted(p.glob("*.xml")) if p.is_dir() else [p]

    def body():
        for f in files:
            t = time.time()
            out = pathlib.Path(a.out) if a.out else f.parent / "references"
            ref = make_reference(f, a.variant, a.passes, a.spp, a.res)
            ref.save(out / f"{f.stem}.npz")
            print(f"{f}: {a.passes} passes x {a.spp} spp at {a.res}² in {a.variant}, channels "
                  f"{ref.channels[0]}..{ref.channels[-1]} -> {out / (f.stem + '.npz')} ({time.time() - t:.1f} s)",
                  flush=True)
        return 0

    return run(ap.prog, body)


if __name__ == "__main__":
    sys.exit(main())
