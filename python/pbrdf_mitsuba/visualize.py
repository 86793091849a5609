"""False-colour images of Stokes and Mueller data (Wilkie &
Weidlich 2010; paper Fig. 5), as uint8 RGB arrays."""

from __future__ import annotations

import colorsys
import os

import numpy as np


# A 3 × 5 pixel font for figure labels (no imaging library needed).
_GLYPHS = {
    "A": "010101111101101", "B": "110101110101110", "C": "011100100100011", "D": "110101101101110",
    "E": "111100110100111", "F": "111100110100100", "G": "011100101101011", "H": "101101111101101",
    "I": "111010010010111", "J": "001001001101010", "K": "101101110101101", "L": "100100100100111",
    "M": "101111111101101", "N": "110101101101101", "O": "010101101101010", "P": "110101110100100",
    "Q": "010101101110011", "R": "110101110101101", "S": "011100010001110", "T": "111010010010010",
    "U": "101101101101111", "V": "101101101101010", "W": "101101111111101", "X": "101101010101101",
    "Y": "101101010010010", "Z": "111001010100111", "0": "111101101101111", "1": "010110010010111",
    "2": "110001010100111", "3": "110001010001110", "4": "101101111001001", "5": "111100110001110",
    "6": "011100111101111", "7": "111001010010010", "8": "111101111101111", "9": "111101111001110",
    "/": "001001010100100", "+": "000010111010000", "-": "000000111000000", ".": "000000000000010",
    "=": "000111000111000", ":": "000010000010000", "|": "010010010010010", "(": "010100100100010",
    ")": "010001001001010", "%": "101001010100101", ",": "000000000010100", " ": "000000000000000",
    "^": "010101000000000", "<": "001010100010001", ">": "100010001010100",
}


def text_image(text: str, scale: int = 2, colour=(1.0, 1.0, 1.0)) -> np.ndarray:
    """``text`` (upper-cased) drawn in the 3 × 5 font, (7·scale, …, 3) floats on black."""
    cells = []
    for ch in text.upper():
        g = np.array([int(b) for b in _GLYPHS.get(ch, _GLYPHS[" "])], float).reshape(5, 3)
        cells.append(np.pad(g, ((1, 1), (0, 1))))
    bitmap = np.concatenate(cells, axis=1) if cells else np.zeros((7, 1))
    big = np.kron(bitmap, np.ones((scale, scale)))
    return big[..., None] * np.asarray(colour, float)


def labelled(img: np.ndarray, lines, min_width: int = 256) -> np.ndarray:
    """``img`` (uint8 or float RGB) upscaled by whole pixels to at least
    ``min_width`` wide, with text ``lines`` above it; uint8."""
    x = img.astype(float) / 255 if img.dtype == np.uint8 else np.asarray(img, float)
    k = max(1, -(-min_width // x.shape[1]))
    x = np.repeat(np.repeat(x, k, 0), k, 1)
    scale = max(1, x.shape[1] // 200)
    strips = []
    for line in [lines] if isinstance(lines, str) else lines:
        t = text_image(line, scale)[:, : max(x.shape[1] - scale, 0)]
        strips.append(np.pad(t, ((scale, 0), (scale, x.shape[1] - t.shape[1] - scale), (0, 0)))[:, : x.shape[1]])
    return to_uint8(np.concatenate(strips + [x]))


def colour_bar(width: int, gamma: float, height: int = 6) -> np.ndarray:
    """The signed colour scale from −1 (blue) through 0 to +1 (red) at ``gamma``."""
    v = np.linspace(-1, 1, width)[None].repeat(height, 0)
    return signed(v, 1.0, gamma)



def _hsv(h, s, v):
    return np.vectorize(colorsys.hsv_to_rgb, otypes=[float, float, float])(h, s, v)


def signed(img, scale, gamma=1 / 5):
    """Red positive, blue negative, |v/scale|^γ brightness."""
    v = np.clip(np.abs(img) / max(scale, 1e-30), 0, 1) ** gamma
    return np.stack([np.where(img > 0, v, 0), np.zeros_like(v), np.where(img < 0, v, 0)], -1)


def mueller_grid(m, mask=None, gamma=1 / 5, gap=2, min_tile=96):
    """A labelled 4×4 grid image of a Mueller image (H, W, 4, 4): each entry
    Mij in signed colour (red positive, blue negative) at |Mij / max M00|^γ,
    with a colour bar."""
    h, w = m.shape[:2]
    k = max(1, -(-min_tile // w))
    scale = np.abs(m[..., 0, 0]).max()
    tiles = []
    for i in range(4):
        row = []
        for j in range(4):
            tile = signed(m[..., i, j], scale, gamma)
            if mask is not None:
                tile = tile * mask[..., None]
            tile = np.repeat(np.repeat(tile, k, 0), k, 1)
            name = text_image(f"M{i}{j}", max(1, tile.shape[1] // 64))
            tile[: name.shape[0], : name.shape[1]] = np.maximum(tile[: name.shape[0], : name.shape[1]], name)
            row.append(np.pad(tile, ((0, gap), (0, gap), (0, 0)), constant_values=1))
        tiles.append(np.concatenate(row, 1))
    grid = np.concatenate(tiles, 0)[:-gap, :-gap]
    bar = colour_bar(grid.shape[1], gamma, height=max(4, grid.shape[0] // 60))
    return labelled(np.concatenate([grid, bar]), [
        f"MUELLER IMAGE M / MAX M00 ({scale:.3g}), GAMMA 1/{1 / gamma:g}",
        "RED +, BLUE -; BAR BELOW: -1 TO +1"], min_width=grid.shape[1])


def stokes_maps(s, mask):
    """Labelled maps of a Stokes image (H, W, 4) under unpolarized light:
    DoP (grey, white at its largest value in ``mask``), AoLP (hue over
    0–180°, brightness by DoP so that unpolarized regions are dark rather
    than noise-coloured), CoP (yellow left / blue right, |s3|/s0, white at
    its largest value) and ToP (cyan linear ↔ yellow circular)."""
    s0 = np.maximum(s[..., 0], 1e-30)
    lin = np.hypot(s[..., 1], s[..., 2])
    pol = np.sqrt(lin ** 2 + s[..., 3] ** 2)
    dop = np.clip(pol / s0, 0, 1)
    aolp = 0.5 * np.arctan2(s[..., 2], s[..., 1])
    chi = 0.5 * np.arcsin(np.clip(s[..., 3] / np.maximum(pol, 1e-30), -1, 1))
    m = mask[..., None].astype(float)
    peak = lambda v: max(float(v[mask].max()) if mask.any() else 1.0, 1e-6)  # noqa: E731
    dop_max = peak(dop)
    maps = {"dop": (np.repeat((dop / dop_max)[..., None], 3, -1), f"DOP, WHITE = {dop_max:.3g}")}
    maps["aolp"] = (np.stack(_hsv((aolp / np.pi) % 1.0, np.ones_like(dop), np.clip(dop / dop_max, 0, 1)), -1),
                    "AOLP: HUE 0-180 DEG, BRIGHTNESS BY DOP")
    cop = np.clip(np.abs(s[..., 3]) / s0, 0, 1)
    cop_max = peak(cop)
    yellow, blue, cyan = np.array([1.0, 0.9, 0.0]), np.array([0.1, 0.3, 1.0]), np.array([0.0, 0.9, 1.0])
    maps["cop"] = ((cop / cop_max)[..., None] * np.where((s[..., 3] < 0)[..., None], yellow, blue),
                   f"COP |S3|/S0: YELLOW LEFT, BLUE RIGHT, FULL = {cop_max:.3g}")
    t = np.clip(np.abs(2 * chi) / (np.pi / 2), 0, 1)[..., None]
    maps["top"] = ((dop / dop_max)[..., None] * ((1 - t) * cyan + t * yellow), "TOP: CYAN LINEAR - YELLOW CIRCULAR")
    return {k: labelled(to_uint8(v * m), label) for k, (v, label) in maps.items()}


def to_uint8(img):
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def tonemap(img, scale=None):
    scale = scale or max(float(np.percentile(img, 99.5)), 1e-30)
    x = np.clip(img / scale, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def side_by_side(rendered, recorded, gap=2, min_tile=96):
    """Rows of (rendered | recorded | difference × 4) for a stack (K, H, W),
    tonemapped on the recording's scale; the difference in signed colour."""
    k, h, w = rendered.shape
    scale = max(float(np.percentile(recorded, 99.5)), 1e-30)
    up = max(1, -(-min_tile // w))
    rows = []
    for a, b in zip(rendered, recorded):
        diff = signed(4 * (a - b), scale, gamma=1.0)
        tiles = [np.repeat(tonemap(a, scale)[..., None], 3, -1), np.repeat(tonemap(b, scale)[..., None], 3, -1), diff]
        row = np.ones((h * up, 3 * w * up + 2 * gap, 3))
        for c, t in enumerate(tiles):
            row[:, c * (w * up + gap): c * (w * up + gap) + w * up] = np.repeat(np.repeat(t, up, 0), up, 1)
        rows.append(row)
        rows.append(np.ones((gap, 3 * w * up + 2 * gap, 3)))
    img = np.concatenate(rows[:-1])
    return labelled(img, ["RENDERED | RECORDED | (RENDERED - RECORDED) X 4",
                          f"ONE ROW PER IMAGE; WHITE = {scale:.3g}; DIFFERENCE RED +, BLUE -"], min_width=img.shape[1])


def write_png(path, img) -> None:
    """Writes an RGB image (uint8, or floats in [0, 1]) as a PNG, with no
    imaging library (zlib only)."""
    import struct
    import zlib

    a = np.asarray(img)
    a = to_uint8(a) if a.dtype != np.uint8 else a
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, -1)
    h, w = a.shape[:2]
    raw = b"".join(b"\0" + a[y, :, :3].tobytes() for y in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "wb") as f:
        f.write(png)


def heat(v):
    """A sequential colour scale for values in [0, 1]: black, red, yellow, white."""
    v = np.clip(np.asarray(v, float), 0, 1)[..., None]
    stops = np.array([[0, 0, 0], [0.8, 0, 0], [1, 0.85, 0], [1, 1, 1]], float)
    x = v * 3
    i = np.clip(np.floor(x).astype(int), 0, 2)
    f = x - i
    return stops[i[..., 0]] * (1 - f) + stops[i[..., 0] + 1] * f
