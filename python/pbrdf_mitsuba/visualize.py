"""False-colour images of Stokes and Mueller data (Wilkie &
Weidlich 2010; paper Fig. 5), as uint8 RGB arrays."""

from __future__ import annotations

import colorsys

import numpy as np


def _hsv(h, s, v):
    return np.vectorize(colorsys.hsv_to_rgb, otypes=[float, float, float])(h, s, v)


def signed(img, scale, gamma=1 / 5):
    """Red positive, blue negative, |v/scale|^γ brightness."""
    v = np.clip(np.abs(img) / max(scale, 1e-30), 0, 1) ** gamma
    return np.stack([np.where(img > 0, v, 0), np.zeros_like(v), np.where(img < 0, v, 0)], -1)


def mueller_grid(m, mask=None, gamma=1 / 5, gap=2):
    """A 4×4 grid image of a Mueller image (H, W, 4, 4), each entry in signed
    colour at γ = 1/5, normalized by the largest |M00|."""
    h, w = m.shape[:2]
    scale = np.abs(m[..., 0, 0]).max()
    out = np.ones((4 * h + 3 * gap, 4 * w + 3 * gap, 3))
    for i in range(4):
        for j in range(4):
            tile = signed(m[..., i, j], scale, gamma)
            if mask is not None:
                tile = tile * mask[..., None]
            out[i * (h + gap): i * (h + gap) + h, j * (w + gap): j * (w + gap) + w] = tile
    return to_uint8(out)


def stokes_maps(s, mask):
    """DoP (grey), AoLP (hue, brightness by DoP so that unpolarized regions
    are dark rather than noise-coloured), CoP (yellow left / blue right,
    |s3|/s0) and ToP (cyan linear ↔ yellow circular) of a Stokes image
    (H, W, 4)."""
    s0 = np.maximum(s[..., 0], 1e-30)
    lin = np.hypot(s[..., 1], s[..., 2])
    pol = np.sqrt(lin ** 2 + s[..., 3] ** 2)
    dop = np.clip(pol / s0, 0, 1)
    aolp = 0.5 * np.arctan2(s[..., 2], s[..., 1])
    chi = 0.5 * np.arcsin(np.clip(s[..., 3] / np.maximum(pol, 1e-30), -1, 1))
    m = mask[..., None].astype(float)
    maps = {"dop": np.repeat(dop[..., None], 3, -1)}
    bright = np.clip(dop / max(float(dop[mask].max()) if mask.any() else 1.0, 1e-6), 0, 1)
    maps["aolp"] = np.stack(_hsv((aolp / np.pi) % 1.0, np.ones_like(dop), bright), -1)
    strength = np.clip(np.abs(s[..., 3]) / s0, 0, 1)[..., None]
    yellow, blue, cyan = np.array([1.0, 0.9, 0.0]), np.array([0.1, 0.3, 1.0]), np.array([0.0, 0.9, 1.0])
    maps["cop"] = strength * np.where((s[..., 3] < 0)[..., None], yellow, blue)
    t = np.clip(np.abs(2 * chi) / (np.pi / 2), 0, 1)[..., None]
    maps["top"] = dop[..., None] * ((1 - t) * cyan + t * yellow)
    return {k: to_uint8(v * m) for k, v in maps.items()}


def to_uint8(img):
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def tonemap(img, scale=None):
    scale = scale or max(float(np.percentile(img, 99.5)), 1e-30)
    x = np.clip(img / scale, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def side_by_side(rendered, recorded, gap=2):
    """Rows of (rendered | recorded | difference ×4) for a stack (K, H, W)."""
    k, h, w = rendered.shape
    scale = max(float(np.percentile(recorded, 99.5)), 1e-30)
    rows = []
    for a, b in zip(rendered, recorded):
        diff = signed(4 * (a - b), scale, gamma=1.0)
        tiles = [np.repeat(tonemap(a, scale)[..., None], 3, -1), np.repeat(tonemap(b, scale)[..., None], 3, -1), diff]
        row = np.ones((h, 3 * w + 2 * gap, 3))
        for c, t in enumerate(tiles):
            row[:, c * (w + gap): c * (w + gap) + w] = t
        rows.append(row)
        rows.append(np.ones((gap, 3 * w + 2 * gap, 3)))
    return to_uint8(np.concatenate(rows[:-1]))
