"""Command line: ``python -m pbrdf_mitsuba render SCENE.xml --out out/demo``
renders a scene and writes ``out/demo.exr`` (all channels, s0..s3 in
polarized variants) and ``out/demo.png`` (a preview: s0 tonemapped, then
s1, s2, s3 in false colour, red positive and blue negative)."""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np


def _srgb(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def preview(img: np.ndarray, polarized: bool) -> np.ndarray:
    """uint8 RGB preview of a rendered image (H, W, C)."""
    s0 = img[..., 3:6] if polarized else img[..., :3]
    scale = 1.0 / max(float(np.percentile(s0, 99.5)), 1e-8)
    panels = [_srgb(s0 * scale)]
    if polarized:
        lum = img[..., 3:6].mean(-1)
        for k in (1, 2, 3):
            s = img[..., 3 + 3 * k: 6 + 3 * k].mean(-1) / np.maximum(lum, 1e-8)
            v = np.clip(np.abs(s) * 4, 0, 1)  # |s_k|/s0 = 0.25 saturates
            rgb = np.stack([np.where(s > 0, v, 0), np.zeros_like(v), np.where(s < 0, v, 0)], -1)
            panels.append(_srgb(rgb) * (lum > 0)[..., None])
    return (np.concatenate(panels, axis=1) * 255 + 0.5).astype(np.uint8)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pbrdf_mitsuba", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render a scene to EXR and PNG")
    r.add_argument("scene")
    r.add_argument("--out", default="out/render", help="output path without extension")
    r.add_argument("--variant", default="scalar_spectral_polarized")
    r.add_argument("--spp", type=int, default=None)
    r.add_argument("--res", type=int, default=None)
    r.add_argument("-D", action="append", default=[], metavar="NAME=VALUE", help="scene parameter")
    a = ap.parse_args(argv)

    import mitsuba as mi

    mi.set_variant(a.variant)
    import pbrdf_mitsuba

    params = dict(kv.split("=", 1) for kv in a.D)
    if a.spp:
        params["spp"] = a.spp
    if a.res:
        params["res"] = a.res
    if not os.path.exists(a.scene):
        print(f"error: {a.scene}: no such scene file", file=sys.stderr)
        return 2
    t = time.time()
    scene = mi.load_file(a.scene, **params)
    img = pbrdf_mitsuba.render(scene)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    bitmap = scene.sensors()[0].film().bitmap()
    bitmap.write(a.out + ".exr")
    mi.Bitmap(preview(np.array(img), mi.is_polarized)).write(a.out + ".png")
    print(f"{a.scene} ({a.variant}) rendered in {time.time() - t:.1f} s -> {a.out}.exr, {a.out}.png "
          f"[{bitmap.channel_count()} channels]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
