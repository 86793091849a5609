"""Render regression checks for scenes (this project's tests and scene
authors' own pytest suites).

A reference stores, per pixel and channel, the mean and per-pass variance of
many independent renders, and the same for block means at a few scales (the
whole image, blocks of 8 and of 4 pixels). A check renders a few passes with
other, fixed seeds and t-tests every pixel channel and every block mean
against the reference, the whole family at one false-positive rate
(Šidák-corrected over all tests), as Mitsuba's own render tests do per pixel
(``src/render/tests/test_renders.py``). The block means see small global
shifts that per-pixel tests cannot (a 2 % change of a light or an albedo).

Test and reference may sample differently (another ``alpha_sample``,
sampler or backend) and so differ in variance: every test is Welch's, each
side with its own variance and Welch–Satterthwaite degrees of freedom
(Mitsuba's estimators are heavy-tailed, so each estimate is guarded; see
``compare``). ``bench/render_checks.md`` has the measured
false-positive rates (also under sampling-only changes) and power.

Channels: scenes with the ``stokes`` integrator give s0..s3 per colour
(``S0.R`` … ``S3.B``; in mono variants every colour slot holds Y); others,
and every unpolarized variant (which renders the ``stokes`` integrator's
inner integrator), give ``R``, ``G``, ``B`` (mono variants: ``Y``). A render
and a reference must share the colour mode (mono, RGB or spectral: their
expected images differ); an intensity render is checked against the s0
channels of a Stokes reference.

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
INTENSITY_CHANNELS = ["R", "G", "B", "Y"]
#: Block sizes (pixels) of the aggregate tests; 0 is the whole image.
SCALES = (0, 8, 4)
COLOUR_MODES = ("mono", "rgb", "spectral")


def colour_mode(variant: str) -> str | None:
    """mono, rgb or spectral: what a Mitsuba variant renders colour as (None
    for a name that is not a variant's)."""
    return next((m for m in COLOUR_MODES if m in variant.split("_")), None)


def _load_scene(scene_file, res: int, **params):
    """The scene in the current variant (see ``pbrdf_mitsuba.load_scene``) at ``res``² pixels."""
    import pbrdf_mitsuba

    text = pathlib.Path(scene_file).read_text()
    if "$res" not in text:
        raise ValueError(f"{scene_file}: render checks set the image size through a parameter 'res': declare "
                         "<default name=\"res\" value=\"64\"/> and use value=\"$res\" for the film's width and height")
    return pbrdf_mitsuba.load_scene(scene_file, res=res, **params)


def render_passes(scene_file, variant: str, passes: int, spp: int, res: int, seed: int = 0, **params):
    """(passes, H, W, C) images and their channel names: s0..s3 per colour
    with the ``stokes`` integrator in a polarized variant, the intensity
    otherwise."""
    import pbrdf_mitsuba

    pbrdf_mitsuba.set_variant(variant)
    scene = _load_scene(scene_file, res, **params)
    out, sel = [], None
    for k in range(passes):
        img = np.array(pbrdf_mitsuba.render(scene, seed=seed + k, spp=spp))
        if sel is None:
            names = pbrdf_mitsuba.channel_names(scene)
            channels = STOKES_CHANNELS if "S0.R" in names else [c for c in names if c in INTENSITY_CHANNELS]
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

    def channel_of(self, channel: str) -> int:
        """The index of the channel that a render's ``channel`` (of this
        colour mode) estimates: the same name, or for an intensity channel
        the s0 of its colour (Y: S0.R, as mono Stokes channels hold Y in
        every colour slot)."""
        if channel in self.channels:
            return self.channels.index(channel)
        s0 = "S0.R" if channel == "Y" and colour_mode(self.variant) == "mono" else f"S0.{channel}"
        if channel in INTENSITY_CHANNELS and s0 in self.channels:
            return self.channels.index(s0)
        raise ValueError(f"the render's channel {channel} is not in the reference's ({', '.join(self.channels)}"
                         f", rendered in {self.variant})")


def make_reference(scene_file, variant="scalar_spectral_polarized", passes=64, spp=64, res=32, **params) -> Reference:
    """Renders ``passes`` independent passes (seeds 10⁶ on) and keeps their statistics."""
    if passes < 2:
        raise ValueError(f"a reference needs at least 2 passes to estimate its variance, got {passes}")
    imgs, channels = render_passes(scene_file, variant, passes, spp, res, seed=1_000_000, **params)
    bad = _nonfinite(imgs, channels, f"the reference render of {scene_file}")
    if bad:
        raise ValueError(bad)
    return Reference.from_passes(imgs, channels, spp, variant)


#: Test kinds by their key in ``compare``, as messages name them.
_KINDS = {"pixel": "pixel", "block0": "mean of whole image",
          **{f"block{b}": f"mean of {b}×{b} px blocks" for b in SCALES if b}}


@dataclasses.dataclass
class Comparison:
    ok: bool
    p_min: float
    threshold: float
    n_tests: int
    n_failed: int
    #: The failed tests, largest |z| first: (what, location, channel, test value, reference value, z).
    failures: list
    #: Why the check failed without a test (non-finite values), if it did.
    reason: str | None = None
    #: Per channel, the whole image's (channel, test mean, reference mean, z).
    whole_image: list = dataclasses.field(default_factory=list)
    #: Per pixel, the largest |z| over the channels' pixel tests, as the
    #: normal quantile of each test's p-value (so that one threshold holds
    #: for tests of any degrees of freedom).
    z_pixels: np.ndarray | None = None
    #: The failed block means: (block size, row, column); size 0 is the whole image.
    failed_blocks: list = dataclasses.field(default_factory=list)

    def __str__(self):
        if self.reason:
            return f"FAILED: {self.reason}"
        s = (f"{'passed' if self.ok else 'FAILED'}: {self.n_failed} of {self.n_tests} tests (pixel channels and "
             f"block means) below the Šidák threshold p < {self.threshold:.3g}; smallest p {self.p_min:.3g}")
        s += "\n  whole image, test vs reference (Stokes s1..s3 in % of the reference's s0):"
        ref = {ch: r for ch, _, r, _ in self.whole_image}
        rows = {}  # one per Stokes component
        for ch, t, r, z in self.whole_image:
            scale = abs(ref.get("S0" + ch[2:], r) if ch[:2] in ("S1", "S2", "S3") else r)
            rel = f"{100 * (t - r) / scale:+.2f} %" if scale > 0 else f"{t - r:+.3g}"
            rows.setdefault(ch.split(".")[0] if "." in ch else "", []).append(f"{ch} {rel} (z {z:+.1f})")
        s += "".join("\n    " + ", ".join(row) for row in rows.values())
        if self.failures:
            counts = {}
            for what, _, ch, *_ in self.failures:  # in order of |z|: each kind and channel where first seen
                counts.setdefault(what, {}).setdefault(ch, 0)
                counts[what][ch] += 1
            s += "\n  failed, per test kind and channel (largest |z| first): " + "; ".join(
                f"{what}: " + ", ".join(f"{ch} {n}" for ch, n in chs.items()) for what, chs in counts.items())
            s += "\n  worst:"
            for what, loc, ch, t, r, z in self.failures[:5]:
                s += f"\n    {what}{loc} {ch}: test {t:.6g} vs reference {r:.6g} (z = {z:+.1f})"
        return s


def _z(diff, se2, scale):
    """diff / √se2; where se2 is 0 (every sample agreed), 0 for a rounding-sized diff, else ±inf."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(se2 > 0, diff / np.sqrt(se2),
                        np.where(np.abs(diff) <= 1e-5 * np.maximum(1, np.abs(scale)), 0, np.sign(diff) * np.inf))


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
    """P(|T| ≥ |z|) for Student's t with ``dof`` degrees of freedom."""
    z = np.abs(np.asarray(z, float))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x = np.where(np.isinf(z), 0.0, dof / (dof + z * z))
    return np.where(z == 0, 1.0, _betainc(dof / 2, 0.5, x))


def _normal_z(p):
    """|z| of the standard normal whose two-sided p-value is ``p`` (bisection; at most 38)."""
    p = np.asarray(p, float)
    erfc = np.vectorize(math.erfc)
    lo, hi = np.zeros_like(p), np.full_like(p, 38.0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        above = erfc(mid / math.sqrt(2)) > p
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    return lo


# Variance estimates are pairs (per-pass variance, degrees of freedom).

def _satterthwaite(total, sq_over_dof):
    """The degrees of freedom of a sum of variance estimates, (Σ v)² / Σ v²/dof (inf where all are 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sq_over_dof > 0, total * total / sq_over_dof, np.inf)


def _largest(*estimates):
    """Elementwise the largest estimate, with its degrees of freedom."""
    v = np.stack([e[0] for e in estimates])
    dof = np.stack([np.broadcast_to(e[1], v.shape[1:]) for e in estimates])
    i = v.argmax(0)[None]
    return np.take_along_axis(v, i, 0)[0], np.take_along_axis(dof, i, 0)[0]


def _around(x, fill=0.0):
    """``x`` (H, W, C) at the 9 positions of each pixel's 3 × 3 neighbourhood (``fill`` outside the image)."""
    h, w = x.shape[:2]
    x = np.pad(x, ((1, 1), (1, 1), (0, 0)), constant_values=fill)
    return [x[dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)]


def _neighbourhood(v, dof):
    """Per pixel, over its 3 × 3 neighbourhood in the image: the mean of the
    estimates, and the largest."""
    dof = np.broadcast_to(dof, v.shape)
    total = sum(_around(v))
    mean = (total / sum(_around(np.ones(v.shape[:2] + (1,)))), _satterthwaite(total, sum(_around(v * v / dof))))
    return mean, _largest(*zip(_around(v), _around(dof, 1.0)))


def _block_sums(est, block: int, n: int):
    """The per-pass variance of the means of blocks of ``n`` pixels that vary
    independently, each as ``est`` says, with its degrees of freedom."""
    v, dof = est
    mean, sq = block_means(v, block), block_means(v * v / dof, block)
    return mean / n, _satterthwaite(n * mean, n * sq)


def _filter_correlation(ref: Reference, sel, block: int, n: int) -> float:
    """How much more the reference's block means vary than their pixels'
    variances add up to, averaged over blocks and channels (at least 1):
    neighbouring pixels share samples through the film's reconstruction
    filter (Mitsuba's default Gaussian: about 2.3 for 4 × 4 px blocks, 3 for a
    32² image; box filter: 1)."""
    summed = block_means(ref.var[..., sel], block) / n
    ok = summed > 0
    return max(1.0, float(np.mean(ref.blocks[block][1][..., sel][ok] / summed[ok]))) if ok.any() else 1.0


def compare(imgs: np.ndarray, spp: int, ref: Reference, alpha: float = 0.01, channels=None) -> Comparison:
    """t-tests the mean of ``imgs`` (passes, H, W, C) rendered at ``spp``
    against ``ref``: every pixel channel and every block mean, at overall
    false-positive rate ``alpha``. ``channels`` names the image's channels
    (default: the reference's; see ``Reference.channel_of``), in the
    reference's colour mode.

    Welch's test, as test and reference may sample differently: each side's
    own per-pass variance and Welch–Satterthwaite degrees of freedom. The
    estimators are heavy-tailed and skewed (rare bright paths carry much of
    a pixel's mean), so passes that missed them give a mean and a variance
    both too small; a pixel's neighbours integrate nearly the same light and
    rarely all missed them. So a pixel's variance is the largest estimate in
    its 3 × 3 neighbourhood, the test's at least the reference's (scaled to
    ``spp``). A block mean's variance is summed from its pixels' (many
    degrees of freedom, where the block means' own variance over 8 passes
    has 7): the test's from the larger of their own estimates and their
    neighbourhoods' means, the reference's from the pixel tests' estimates,
    which are larger still, as a reference's misses are shared by every
    check against it (and weigh 1/64 to the test's 1/8); both times the
    reference's ratio of its block-mean variances to the sums of its pixel
    variances (pixels correlated by the film's filter)."""
    channels = list(ref.channels if channels is None else channels)
    sel = [ref.channel_of(c) for c in channels]
    if imgs.shape[1:3] != ref.mean.shape[:2] or imgs.shape[-1] != len(channels):
        raise ValueError(f"image shape {imgs.shape[1:]} does not match the reference's {ref.mean.shape[:2]} "
                         f"with channels {channels}")
    bad = _nonfinite(imgs, channels, "the test render")
    if bad:
        return Comparison(False, 0.0, 0.0, 0, 1, [], reason=bad)
    k, passes = imgs.shape[0], ref.passes
    t_mean, r_var = imgs.mean(0), ref.var[..., sel]
    own, r_own = (imgs.var(0, ddof=1), k - 1), (r_var, passes - 1)
    (near, near_max), (_, r_max) = _neighbourhood(*own), _neighbourhood(*r_own)
    tests = [("pixel", t_mean, ref.mean[..., sel], _largest(near_max, (r_var * ref.spp / spp, passes - 1)), r_max)]
    for b in SCALES:
        n = t_mean.shape[0] * t_mean.shape[1] if b == 0 else b * b
        rho = _filter_correlation(ref, sel, b, n)
        tv, td = _largest(_block_sums(own, b, n), _block_sums(near, b, n))
        rv, rd = _block_sums(r_max, b, n)
        tests.append((f"block{b}", block_means(t_mean, b), ref.blocks[b][0][..., sel], (rho * tv, td), (rho * rv, rd)))
    n_tests = sum(t[1].size for t in tests)
    threshold = 1 - (1 - alpha) ** (1 / n_tests)
    failures, failed_blocks, p_min, z_pixels, whole = [], [], 1.0, None, []
    for what, tm, rm, (tv, td), (rv, rd) in tests:
        se_t, se_r = tv / k, rv / passes
        with np.errstate(divide="ignore", invalid="ignore"):
            dof = (se_t + se_r) ** 2 / (se_t ** 2 / td + se_r ** 2 / rd)
        z = _z(tm - rm, se_t + se_r, rm)
        p = _p_two_sided(z, np.where(np.isfinite(dof) & (dof > 0), dof, passes - 1))
        p_min = min(p_min, float(p.min()))
        if what == "pixel":
            z_pixels = _normal_z(p.min(-1))
        if what == "block0":
            whole = [(ch, float(tm[0, 0, c]), float(rm[0, 0, c]), float(z[0, 0, c])) for c, ch in enumerate(channels)]
        for y, x, c in np.argwhere(p < threshold):
            loc = (f" (y, x) = ({y}, {x})" if what == "pixel" else "" if what == "block0" else
                   f" (row, col) = ({y}, {x})")
            failures.append((_KINDS[what], loc, channels[c], float(tm[y, x, c]), float(rm[y, x, c]), float(z[y, x, c])))
            if what != "pixel":
                failed_blocks.append((int(what[5:]), int(y), int(x)))
    failures.sort(key=lambda f: -abs(f[-1]))
    return Comparison(not failures, p_min, threshold, n_tests, len(failures), failures, None, whole, z_pixels,
                      sorted(set(failed_blocks)))


def write_difference(path_stem, imgs: np.ndarray, ref: Reference, channels, c: Comparison) -> list[str]:
    """Writes ``<stem>-diff.exr`` (test mean − reference mean, channels
    named as the render's) and ``<stem>-z.png`` (the z map; see ``_z_map``)
    for a failed check; returns the paths."""
    import mitsuba as mi

    from .visualize import write_png

    stem = pathlib.Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    diff = np.ascontiguousarray(imgs.mean(0) - ref.mean[..., [ref.channel_of(ch) for ch in channels]], np.float32)
    mi.Bitmap(diff, mi.Bitmap.PixelFormat.MultiChannel, list(channels)).write(str(stem) + "-diff.exr")
    written = [str(stem) + "-diff.exr"]
    if c.z_pixels is not None:
        write_png(str(stem) + "-z.png", _z_map(c))
        written.append(str(stem) + "-z.png")
    return written


def _z_map(c: Comparison) -> np.ndarray:
    """Per pixel the largest |z| of its channels' tests (black 0, yellow at
    the failure threshold, white from 1.5 times it) with a colour bar, and
    the failed block means outlined in cyan (the whole image: its frame)."""
    from .visualize import heat, labelled, text_image

    h, w = c.z_pixels.shape
    z_fail = float(_normal_z(c.threshold))
    up = -(-400 // w)  # labels at twice the font's size
    img = np.repeat(np.repeat(heat(c.z_pixels / (1.5 * z_fail)), up, 0), up, 1)
    for b, row, col in c.failed_blocks:
        y0, x0, bh, bw = (0, 0, h * up, w * up) if b == 0 else (row * b * up, col * b * up, b * up, b * up)
        for ys, xs in ((slice(y0, y0 + 2), slice(x0, x0 + bw)), (slice(y0 + bh - 2, y0 + bh), slice(x0, x0 + bw)),
                       (slice(y0, y0 + bh), slice(x0, x0 + 2)), (slice(y0, y0 + bh), slice(x0 + bw - 2, x0 + bw))):
            img[ys, xs] = (0.0, 0.9, 1.0)
    bar = np.repeat(heat(np.linspace(0, 1, img.shape[1]))[None], 12, 0)
    ticks = np.zeros((16, img.shape[1], 3))
    for frac, label in ((0, "0"), (2 / 3, f"{z_fail:.1f}"), (1, f"{1.5 * z_fail:.1f}")):
        t = text_image(label, 2)
        x0 = min(max(int(frac * img.shape[1]) - t.shape[1] // 2, 0), img.shape[1] - t.shape[1])
        ticks[2:2 + t.shape[0], x0:x0 + t.shape[1]] = t
    return labelled(np.concatenate([img, np.zeros((4, img.shape[1], 3)), bar, ticks]), [
        "PER PIXEL THE LARGEST |Z| OVER THE CHANNELS",
        f"FAILS AT {z_fail:.1f} (YELLOW), CYAN: FAILED BLOCK MEANS"], min_width=img.shape[1])


def _check_colour_modes(ref: Reference, variant: str, reference, across_colour_modes: bool) -> None:
    """Refuses, before rendering, a render whose expected image differs from
    the reference's by construction: another colour mode."""
    __tracebackhide__ = True
    mine, theirs = colour_mode(variant), colour_mode(ref.variant)
    if mine == theirs or (across_colour_modes and {mine, theirs} == {"rgb", "spectral"}):
        return
    raise ValueError(f"{reference} was rendered in {ref.variant} ({theirs or 'unknown'} colour), this check renders "
                     f"in {variant} ({mine} colour): their expected images differ, so the check cannot tell a "
                     "regression from the colour mode; make a reference in a "
                     f"{mine} variant (python -m pbrdf_mitsuba.testing regenerate SCENE.xml --variant {variant})")


def check_render(scene_file, reference, variant: str, passes: int = 8, spp: int | None = None,
                 alpha: float = 0.01, output_dir=None, across_colour_modes: bool = False, **params) -> Comparison:
    """Renders ``scene_file`` in ``variant`` (``passes`` passes of ``spp``
    samples, default the reference's, seeds 0 on: a failure repeats until
    the reference or the scene changes) and tests it against ``reference``
    (a path or a Reference); raises AssertionError on failure, with a
    summary and the worst tests, writing difference images into
    ``output_dir`` (default: the current folder's
    ``render_check_failures/``). The variant must have the reference's
    colour mode; ``across_colour_modes`` allows RGB against spectral, whose
    expectations agree where every spectrum but the tables' is flat (grey
    surfaces, white lights) and each path meets one table, as in
    ``scenes/sphere.xml``."""
    __tracebackhide__ = True
    ref = reference if isinstance(reference, Reference) else Reference.load(reference)
    _check_colour_modes(ref, variant, "the reference" if isinstance(reference, Reference) else reference,
                        across_colour_modes)
    spp = spp or ref.spp
    if passes < 2:
        raise ValueError(f"a check needs at least 2 passes to estimate its own variance, got {passes}")
    imgs, channels = render_passes(scene_file, variant, passes, spp, ref.res, seed=0, **params)
    c = compare(imgs, spp, ref, alpha, channels)
    if not c.ok:
        out = pathlib.Path(output_dir or "render_check_failures") / f"{pathlib.Path(scene_file).stem}-{variant}"
        files = write_difference(out, imgs, ref, channels, c)
        raise AssertionError(f"{scene_file} in {variant} vs reference in {ref.variant}: {c}\n"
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
            __tracebackhide__ = True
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
