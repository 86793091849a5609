"""Command line: ``python -m pbrdf_mitsuba render SCENE.xml --out out/demo``
(or ``pbrdf-render SCENE.xml --out out/demo``) renders a scene and writes
``out/demo.exr`` (all channels, s0..s3 in polarized variants) and
``out/demo.png`` (a preview: s0 tonemapped, then s1, s2, s3 in false colour,
red positive and blue negative). ``--res`` and ``--spp`` are set on the
scene's film and sampler, so a scene need not declare ``$res`` or ``$spp``."""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from ._cli import Parser, positive_int, run


def _srgb(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def preview(img: np.ndarray, channels: list[str]) -> np.ndarray:
    """uint8 RGB preview of a rendered image (H, W, C) with the given
    channel names, each panel labelled and at least 256 pixels wide: s0
    tonemapped, then (with Stokes channels) s1/s0, s2/s0 and s3/s0 in false
    colour, red positive and blue negative, full at ±0.25."""
    from .visualize import labelled

    idx = {c: i for i, c in enumerate(channels)}
    polarized = "S0.R" in idx
    colour = [f"S0.{c}" for c in "RGB"] if polarized else [c for c in ("R", "G", "B") if c in idx] or ["Y"] * 3
    s0 = img[..., [idx[c] for c in colour]]
    top = max(float(np.percentile(s0, 99.5)), 1e-8)
    panels = [labelled(_srgb(s0 / top), ["S0" if polarized else "INTENSITY", f"SRGB, WHITE = {top:.3g}"])]
    if polarized:
        lum = s0.mean(-1)
        for k in (1, 2, 3):
            s = img[..., [idx[f"S{k}.{c}"] for c in "RGB"]].mean(-1) / np.maximum(lum, 1e-8)
            v = np.clip(np.abs(s) * 4, 0, 1)  # |s_k|/s0 = 0.25 saturates
            rgb = np.stack([np.where(s > 0, v, 0), np.zeros_like(v), np.where(s < 0, v, 0)], -1)
            panels.append(labelled(_srgb(rgb) * (lum > 0)[..., None], [f"S{k}/S0", "RED +, BLUE -, FULL AT 0.25"]))
    return np.concatenate(panels, axis=1)


def _arguments(r) -> None:
    r.add_argument("scene", help="a Mitsuba scene XML file")
    r.add_argument("--out", default="out/render",
                   help="output path; .exr and .png are written (an .exr or .png extension given is dropped)")
    r.add_argument("--variant", default="scalar_spectral_polarized", help="Mitsuba variant")
    r.add_argument("--spp", type=positive_int, default=None, help="samples per pixel (default: the scene's sampler's)")
    r.add_argument("--res", type=positive_int, default=None,
                   help="image width and height, the crop window reset to the whole film (default: the scene's film)")
    r.add_argument("-D", action="append", default=[], metavar="NAME=VALUE",
                   help="scene parameter ($NAME in the XML); repeatable")


def _run(a, r) -> int:
    params = {}
    for kv in a.D:
        name, eq, value = kv.partition("=")
        if not eq or not name:
            r.error(f"-D {kv}: expected NAME=VALUE")
        params[name] = value
    if not os.path.isfile(a.scene):
        r.error(f"{a.scene}: no such scene file")
    out = a.out[:-4] if a.out.lower().endswith((".exr", ".png")) else a.out
    return run(r.prog, lambda: _render(a.scene, a.variant, out, params, a.res, a.spp))


def main(argv=None) -> int:
    """``python -m pbrdf_mitsuba render ...``."""
    ap = Parser(prog="python -m pbrdf_mitsuba", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("render", help="render a scene to EXR and PNG", description=__doc__.split("\n\n")[0])
    _arguments(r)
    return _run(ap.parse_args(argv), r)


def render_main(argv=None) -> int:
    """``pbrdf-render ...``: the render subcommand as a command of its own."""
    r = Parser(prog="pbrdf-render", description=__doc__.split("\n\n")[0])
    _arguments(r)
    return _run(r.parse_args(argv), r)


def _set_resolution(sensor, res: int) -> None:
    """Makes the sensor's film res × res pixels with the crop window on the
    whole film, whatever the scene file says (passing ``res`` as a scene
    parameter instead would be refused by a scene that does not use ``$res``)."""
    import mitsuba as mi

    p = mi.traverse(sensor)
    p["film.size"] = p["film.crop_size"] = mi.ScalarVector2u(res, res)
    p["film.crop_offset"] = mi.ScalarPoint2u(0, 0)
    p.update()


def _render(scene_file, variant, out, params, res, spp) -> int:
    import mitsuba as mi

    import pbrdf_mitsuba

    pbrdf_mitsuba.set_variant(variant)

    t = time.time()
    scene = pbrdf_mitsuba.load_scene(scene_file, **params)
    sensor = scene.sensors()[0]
    if res:
        _set_resolution(sensor, res)
    p = mi.traverse(scene)
    for key in sorted(k for k in p.keys() if k.endswith(".cosine_weight")):
        stem = key[: -len(".cosine_weight")]
        print(f"{stem}: sampling proxy alpha_sample = {p[stem + '.alpha_sample']:.4g}, "
              f"cosine_weight = {p[key]:.3g}", flush=True)
    spp = spp or sensor.sampler().sample_count()
    passes = max(1, -(-spp // 256))  # passes of ≤ 256 spp, with progress
    total = None
    for k in range(passes):
        n = spp // passes + (k < spp % passes)
        img = np.array(pbrdf_mitsuba.render(scene, seed=k, spp=n), np.float64)
        total = img * n if total is None else total + img * n
        if passes > 1:
            el = time.time() - t
            print(f"pass {k + 1}/{passes}: {el:.0f} s, about {el / (k + 1) * (passes - k - 1):.0f} s left", flush=True)
    img = (total / spp).astype(np.float32)
    names = pbrdf_mitsuba.channel_names(scene)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    mi.Bitmap(img, mi.Bitmap.PixelFormat.MultiChannel, names).write(out + ".exr")
    mi.Bitmap(preview(img, names)).write(out + ".png")
    print(f"{scene_file} ({variant}, {spp} spp) rendered in {time.time() - t:.1f} s -> {out}.exr, {out}.png "
          f"[{len(names)} channels: {', '.join(names)}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
