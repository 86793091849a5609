"""Figures of Stokes and Mueller data, drawn with matplotlib on its Agg
canvas (files only: no pyplot, no display, no global state): Mueller images
as 4 × 4 grids of signed entries, polarization under unpolarized light
(Wilkie & Weidlich 2010; paper Fig. 5) with colour bars and an AoLP hue
legend, and image comparisons with signed differences. matplotlib is an
optional dependency: without it, figure code raises ``MissingMatplotlib``,
whose one line says how to install it. The PNG writer and the small bitmap
font at the end need numpy alone (quick previews, the render checks' maps)."""

from __future__ import annotations

import os

import numpy as np

INSTALL = "pip install 'pbrdf-mitsuba[figures]'"
DPI = 100
GAMMA = 1 / 5
SIGNED = "RdBu_r"  # red positive, blue negative, white zero
LEFT_OUT = "0.8"  # grey: pixels or bins a figure leaves out (not lit, not measured)
SUB = str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉")


class MissingMatplotlib(RuntimeError):
    """matplotlib is not installed; the message says how to install it."""


def require_matplotlib(alternative: str = "") -> None:
    """Raises MissingMatplotlib unless matplotlib imports (its message ends
    with ``alternative``): commands that make figures call it before doing
    any work."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise MissingMatplotlib(f"figures need matplotlib, which is not installed: {INSTALL}{alternative}") from None


def save(fig, path) -> None:
    """Writes ``fig`` (PNG, or the format of the extension)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=DPI, facecolor="white")


def colormap(name: str):
    """A matplotlib colour map with NaN drawn in the left-out grey."""
    import matplotlib

    return matplotlib.colormaps[name].with_extremes(bad=LEFT_OUT)


def signed_norm(limit: float, gamma: float = 1.0):
    """Colour normalization of [−limit, limit], symmetric about zero; with
    γ < 1, sign(v)·|v/limit|^γ, so that small entries show."""
    from matplotlib import colors

    limit = max(float(limit), 1e-30)
    if gamma == 1:
        return colors.Normalize(-limit, limit)
    return colors.FuncNorm((lambda v: np.sign(v) * np.abs(v / limit) ** gamma,
                            lambda t: np.sign(t) * np.abs(t) ** (1 / gamma) * limit), vmin=-limit, vmax=limit)


def cell_edges(nodes_deg):
    """Cell edges around grid nodes (degrees): midpoints, the ends at the first and last node."""
    mid = (nodes_deg[1:] + nodes_deg[:-1]) / 2
    return np.concatenate([[nodes_deg[0]], mid, [nodes_deg[-1]]])


def _peak(v) -> float:
    """The largest |v|, at least 1e-30: a scale to divide by."""
    v = np.abs(np.asarray(v))
    return max(float(v.max()) if v.size else 0.0, 1e-30)


class Grid:
    """A figure of square panels (``panel`` inches) in ``cols`` columns and
    rows, in blocks of ``blocks[i]`` rows each followed by a row for colour
    bars, laid out in inches with margins that hold this module's labels (a
    layout engine would cost more than the whole figure, and a replica makes
    figures per task); ``title_lines``: the lines of the figure's title."""

    BAR = 0.13  # a colour bar's height, inches

    def __init__(self, blocks, cols, panel=3.0, title_lines=1, gap=0.3, panel_title=0.32, xlabels=0.5, left=1.0):
        require_matplotlib()
        from matplotlib.figure import Figure

        self.panel, self.gap, self.left = panel, gap, left
        head = 0.2 + 0.24 * title_lines
        self.w = left + cols * panel + (cols - 1) * gap + 0.45
        self.h = head + sum(n * (panel_title + panel) + xlabels + self.BAR + 0.62 for n in blocks)
        self.fig = Figure(figsize=(self.w, self.h), dpi=DPI)
        self.blocks, y = [], self.h - head  # y: inches from the bottom
        for n in blocks:
            axes = np.empty((n, cols), object)
            for r in range(n):
                y -= panel_title + panel
                for c in range(cols):
                    axes[r, c] = self.fig.add_axes(self._box(self._x(c), y, panel, panel))
            y -= xlabels + self.BAR
            self.blocks.append((axes, y))  # the block's axes, and where its colour bars go
            y -= 0.62  # the colour bars' values and labels

    def _x(self, c):
        return self.left + c * (self.panel + self.gap)

    def _box(self, x, y, w, h):
        return [x / self.w, y / self.h, w / self.w, h / self.h]

    def bar(self, block, cols, mappable, label, ticks=None, ticklabels=None) -> None:
        """A horizontal colour bar with its values under columns ``cols``
        (an index or a slice) of block ``block``."""
        c0, c1 = (cols, cols + 1) if isinstance(cols, int) else (cols.start or 0, cols.stop)
        inset = 0.06 * self.panel
        x0, x1 = self._x(c0) + inset, self._x(c1 - 1) + self.panel - inset
        cb = self.fig.colorbar(mappable, cax=self.fig.add_axes(self._box(x0, self.blocks[block][1], x1 - x0, self.BAR)),
                               orientation="horizontal")
        cb.set_label(label)
        if ticks is not None:
            cb.set_ticks(ticks, labels=ticklabels)
        else:  # tick labels at least about an inch apart, so that they never touch
            from matplotlib.ticker import MaxNLocator

            cb.locator = MaxNLocator(nbins=max(2, int((x1 - x0) / 1.2)), symmetric=mappable.norm.vmin == -mappable.norm.vmax)

    def title(self, text) -> None:
        """The figure's title, its font made smaller where a line would not fit the figure's width."""
        longest = max(len(line) for line in text.splitlines())
        size = min(12.0, 0.95 * self.w * 72 / (0.52 * max(longest, 1)))  # ~0.5 em per character of this font
        self.fig.suptitle(text, y=1 - 0.12 / self.h, va="top", fontsize=size)


def _sphere_axes(axes, extent, names=None) -> tuple:
    """Labels a block of sphere images in sphere radii (outer axes only),
    each row's name beside its y axis; returns the images' extent."""
    # Fixed ticks on the outer axes only: ticks are matplotlib's costliest artists.
    ticks = np.arange(-np.floor(extent), np.floor(extent) + 1)
    for r, row in enumerate(axes):
        for c, ax in enumerate(row):
            ax.set_xticks(ticks if r == len(axes) - 1 else [])
            ax.set_yticks([] if c else ticks)
        row[0].set_ylabel(("" if names is None else f"{names[r]}\n") + "y / sphere radius")
    for ax in axes[-1]:
        ax.set_xlabel("x / sphere radius")
    return (-extent, extent, -extent, extent)


# --------------------------------------------------------------- Mueller grids

BOX = {"facecolor": "white", "alpha": 0.75, "edgecolor": "none", "pad": 1.0}
GAMMA_TICKS = [-1, -0.1, -0.01, 0, 0.01, 0.1, 1]
GAP = 0.06  # between tiles, in tiles


def _mueller_axes(ax, m, mask, norm, labels=None):
    """Draws a Mueller image (H, W, 4, 4; square) on ``ax`` as a 4 × 4 grid
    of tiles (M₀₀ top left) with white gaps, grey outside ``mask``, each tile
    named and, with ``labels`` (4 × 4 strings), labelled in its lower right
    corner; returns a mappable for its colour bar. One image for all tiles:
    sixteen would cost sixteen times matplotlib's per-image work."""
    from matplotlib import cm

    h, w = m.shape[:2]
    g = max(1, round(GAP * w))
    cmap = colormap(SIGNED)
    img = np.ones((4 * h + 3 * g, 4 * w + 3 * g, 4))
    for i in range(4):
        for j in range(4):
            img[i * (h + g): i * (h + g) + h, j * (w + g): j * (w + g) + w] = cmap(norm(np.where(mask, m[..., i, j], np.nan)))
    step = 1 + g / w  # a tile and a gap, in tiles
    ax.imshow(img, extent=(0, 4 * step - g / w, 4 * step - g / w, 0), interpolation="nearest")
    for i in range(4):
        for j in range(4):
            x, y = j * step, i * step
            ax.text(x + 0.03, y + 0.04, f"M{i}{j}".translate(SUB), ha="left", va="top", fontsize=9)
            if labels is not None:
                ax.text(x + 0.97, y + 0.96, labels[i][j], ha="right", va="bottom", fontsize=7.5, bbox=BOX)
    ax.set_axis_off()
    return cm.ScalarMappable(norm, cmap)


def mueller_comparison(a, b, mask, names, title, entry_labels=None, entry_what=""):
    """Mueller images ``a`` and ``b`` (H, W, 4, 4) side by side on one signed
    γ = 1/5 scale (relative to b's largest |M₀₀| in ``mask``), then a − b on
    a linear scale symmetric about zero, its tiles labelled with
    ``entry_labels`` (4 × 4 strings, described by ``entry_what``)."""
    scale = _peak(b[..., 0, 0][mask])
    g = Grid([1], 3, panel=4.6, title_lines=title.count("\n") + 2, gap=0.35, panel_title=0.55, xlabels=0.05,
             left=0.3)
    axes = g.blocks[0][0][0]
    gamma = signed_norm(1.0, GAMMA)
    for c, (m, name) in enumerate(zip((a, b), names)):
        g.bar(0, c, _mueller_axes(axes[c], m / scale, mask, gamma),
              f"Mᵢⱼ / max |M₀₀| (colour ∝ sign·|value|^γ, γ = 1/{1 / GAMMA:g})", GAMMA_TICKS,
              [f"{t:g}".replace("-", "−") for t in GAMMA_TICKS])
        axes[c].set_title(f"{name}: Mᵢⱼ / max |M₀₀|, γ = 1/{1 / GAMMA:g}")
    d = (a - b) / scale
    g.bar(0, 2, _mueller_axes(axes[2], d, mask, signed_norm(_peak(d[mask])), entry_labels),
          f"({names[0]} − {names[1]}) / max |M₀₀|, linear")
    axes[2].set_title(f"{names[0]} − {names[1]}, linear" + (f"\nper entry: {entry_what}" if entry_what else ""))
    g.title(f"{title}\nscale: max |M₀₀| of {names[1]} = {scale:.4g}; grey: pixels left out")
    return g.fig


# -------------------------------------------------------------- polarization

def polarization(s):
    """Per pixel of a Stokes image (..., 4): s0, the degree of polarization,
    the angle of linear polarization (degrees, [0, 180)), the signed degree
    of circular polarization s3/s0 and the type of polarization |2χ|/90°
    (0 linear, 1 circular)."""
    s0 = np.maximum(s[..., 0], 1e-30)
    lin = np.hypot(s[..., 1], s[..., 2])
    pol = np.hypot(lin, s[..., 3])
    chi = 0.5 * np.arcsin(np.clip(s[..., 3] / np.maximum(pol, 1e-30), -1, 1))
    return {"s0": s[..., 0], "dop": np.clip(pol / s0, 0, 1),
            "aolp": np.degrees(0.5 * np.arctan2(s[..., 2], s[..., 1])) % 180.0,
            "cop": np.clip(s[..., 3] / s0, -1, 1), "top": np.clip(np.abs(4 * chi / np.pi), 0, 1)}


def _hue_legend(ax) -> None:
    """An inset disc in the corner of ``ax`` coloured as the AoLP map colours
    each orientation, with the reference axes: 0° along +x (right), 90°
    along +y (up)."""
    from matplotlib import colors

    c = np.linspace(-1, 1, 48)
    x, y = np.meshgrid(c, c)
    hue = (np.degrees(np.arctan2(y, x)) % 180.0) / 180.0
    rgb = colors.hsv_to_rgb(np.stack([hue, np.ones_like(hue), np.ones_like(hue)], -1))
    inset = ax.inset_axes([0.02, 0.02, 0.3, 0.3])
    inset.imshow(np.concatenate([rgb, (np.hypot(x, y) <= 1)[..., None]], -1), extent=(-1, 1, -1, 1), origin="lower")
    inset.annotate("", (1.25, 0), (-1.1, 0), arrowprops={"arrowstyle": "->", "lw": 0.8})
    inset.annotate("", (0, 1.25), (0, -1.1), arrowprops={"arrowstyle": "->", "lw": 0.8})
    inset.text(1.3, 0, "0°", va="center", ha="left", fontsize=7)
    inset.text(0, 1.3, "90°", va="bottom", ha="center", fontsize=7)
    inset.set_xlim(-1.1, 2.0)
    inset.set_ylim(-1.1, 1.8)
    inset.set_axis_off()


TOP_COLOURS = ("#00e5ff", "#ffe600")  # cyan linear, yellow circular
POLARIZATION = ("s₀", "DoP", "AoLP, brightness ∝ DoP", "CoP s₃/s₀", "ToP, brightness ∝ DoP")


def polarization_rows(stokes, mask, names, title, extent, s0_label, extra=None):
    """Per Stokes image (H, W, 4) of ``stokes`` (rows named ``names``), maps
    under unpolarized light: s0, DoP, AoLP, CoP and ToP, each column on one
    scale for all rows with its colour bar below; AoLP and ToP are hues with
    brightness ∝ DoP, the first AoLP map carrying the hue legend. ``extra``:
    (a list of (image, title), a colour-bar label), one more row on one
    signed scale, symmetric about zero. Axes in sphere radii over the half
    width ``extent``; grey outside ``mask``."""
    from matplotlib import cm, colors

    q = [polarization(s) for s in stokes]
    g = Grid([len(q)] + ([1] if extra else []), 5, title_lines=title.count("\n") + 1)
    axes = g.blocks[0][0]
    box = _sphere_axes(axes, extent, names)
    dop_max, s0_max, cop_max = (max(_peak(p[k][mask]) for p in q) for k in ("dop", "s0", "cop"))
    norms = [colors.Normalize(0, s0_max), colors.Normalize(0, dop_max), colors.Normalize(0, 180),
             signed_norm(cop_max), colors.Normalize(0, 1)]
    cmaps = [colormap("gray"), colormap("magma"), colormap("hsv"), colormap(SIGNED),
             colors.LinearSegmentedColormap.from_list("top", TOP_COLOURS)]
    for row, p in zip(axes, q):
        for k, key in enumerate(("s0", "dop", "aolp", "cop", "top")):
            row[k].set_facecolor(LEFT_OUT)
            if key in ("aolp", "top"):  # dimmed by DoP, transparent (the axes' grey) outside the mask
                rgb = cmaps[k](norms[k](p[key]))[..., :3] * np.clip(p["dop"] / dop_max, 0, 1)[..., None]
                row[k].imshow(np.concatenate([rgb, mask[..., None]], -1), extent=box)
            else:
                row[k].imshow(np.where(mask, p[key], np.nan), cmap=cmaps[k], norm=norms[k], extent=box)
    _hue_legend(axes[0, 2])
    for ax, t in zip(axes[0], POLARIZATION):
        ax.set_title(t)
    labels = [(s0_label,), ("DoP",), ("AoLP (°) from +x (right) toward +y (up)", [0, 45, 90, 135, 180]),
              ("CoP s₃/s₀ (> 0: right-handed)",), ("ToP |2χ| / 90°", [0, 0.5, 1], ["0 linear", "0.5", "1 circular"])]
    for k, lab in enumerate(labels):
        g.bar(0, k, cm.ScalarMappable(norms[k], cmaps[k]), *lab)
    if extra:
        (panels, label), axes = extra, g.blocks[1][0]
        norm = signed_norm(max(_peak(d[mask]) for d, _ in panels))
        box = _sphere_axes(axes[:, : len(panels)], extent)
        for ax, (d, t) in zip(axes[0], panels):
            ax.imshow(np.where(mask, d, np.nan), cmap=colormap(SIGNED), norm=norm, extent=box)
            ax.set_title(t)
        for ax in axes[0, len(panels):]:
            ax.set_axis_off()
        g.bar(1, slice(0, len(panels)), cm.ScalarMappable(norm, colormap(SIGNED)), label)
    g.title(title)
    return g.fig


# --------------------------------------------------------- image comparisons

def image_comparison(a, b, mask, row_names, names, title, unit, extent):
    """Rows of (a | b | a − b) for image stacks (K, H, W) with rows named
    ``row_names``: a and b on one linear grey scale (``unit``), a − b on a
    signed linear scale symmetric about zero, grey outside ``mask``; axes in
    sphere radii over the half width ``extent``."""
    from matplotlib import cm, colors

    g = Grid([len(a)], 3, panel=2.6, title_lines=title.count("\n") + 1, panel_title=0.3, left=1.25)
    axes = g.blocks[0][0]
    box = _sphere_axes(axes, extent, row_names)
    grey = colors.Normalize(0, max(_peak(a), _peak(b)))
    d = a - b
    diff = signed_norm(_peak(d[:, mask]))
    for row, x, y, dx in zip(axes, a, b, d):
        for ax, img in zip(row, (x, y)):
            ax.imshow(img, cmap=colormap("gray"), norm=grey, extent=box)
        row[2].set_facecolor(LEFT_OUT)
        row[2].imshow(np.where(mask, dx, np.nan), cmap=colormap(SIGNED), norm=diff, extent=box)
    for ax, name in zip(axes[0], (*names, f"{names[0]} − {names[1]}")):
        ax.set_title(name)
    g.bar(0, slice(0, 2), cm.ScalarMappable(grey, colormap("gray")), unit)
    g.bar(0, 2, cm.ScalarMappable(diff, colormap(SIGNED)), f"{names[0]} − {names[1]}, linear\n(grey: left out of the errors)")
    g.title(title)
    return g.fig


# ------------------------------------------------- previews without matplotlib

# A 3 × 5 pixel font for labels of quick previews (no imaging library needed).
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


def to_uint8(img):
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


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
