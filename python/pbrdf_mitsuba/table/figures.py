"""The workbench's figures: maps of invalid bins, the table seen on a
sphere (paper Figs. 8–12), measured against fitted Mueller images (Fig. 13)."""

from __future__ import annotations

import numpy as np

from .. import visualize as vz


def invalid_map(path, t, ok, measured) -> None:
    """Per band, the fraction of measured φd bins that are invalid at each
    (θd, θh) node (black 0 → white 1); grey where nothing was measured."""
    panels = []
    nd, nh = t.m.shape[1:3]
    k = max(2, 160 // max(nd, nh))
    for b, band in enumerate(t.bands):
        meas = measured[..., b].sum(0)
        frac = np.where(meas > 0, (~ok[..., b] & measured[..., b]).sum(0) / np.maximum(meas, 1), 0)
        img = vz.heat(frac)
        img[meas == 0] = 0.35
        img = np.repeat(np.repeat(img, k, 0), k, 1)
        panels.append(vz.labelled(img, [f"{band:.0f} NM", f"INVALID {frac[meas > 0].mean() * 100:.1f}%"],
                                  min_width=img.shape[1]))
    h = max(p.shape[0] for p in panels)
    row = np.concatenate([np.pad(p, ((0, h - p.shape[0]), (0, 4), (0, 0)), constant_values=255) for p in panels], 1)
    bar = vz.to_uint8(np.repeat(vz.heat(np.linspace(0, 1, row.shape[1]))[None], 8, 0))
    out = vz.labelled(np.concatenate([row, bar]), [
        "INVALID (GIVENS-KOSTINSKI): FRACTION OF PHI D BINS",
        "ROWS THETA D (0 AT TOP), COLUMNS THETA H (0 LEFT)",
        "GREY: NOT MEASURED. BAR: 0 BLACK TO 1 WHITE"], min_width=row.shape[1])
    vz.write_png(path, out)


def _row(panels, gap=4):
    h = max(p.shape[0] for p in panels)
    return np.concatenate([np.pad(p, ((0, h - p.shape[0]), (0, gap), (0, 0)), constant_values=255) for p in panels], 1)


def look_figure(path, s, mask, light_deg, band, diffs=None) -> float:
    """Intensity, AoLP, DoP, CoP and ToP of a Stokes image side by side
    (and the filter differences of Fig. 8 below); returns the intensity scale."""
    s0 = s[..., 0] * mask
    scale = max(float(s0[mask].max()) if mask.any() else 0.0, 1e-30)
    inten = vz.labelled(vz.to_uint8(np.repeat(vz.tonemap(s0, scale)[..., None], 3, -1)),
                        ["INTENSITY S0", f"SRGB, WHITE = {scale:.3g}"])
    maps = vz.stokes_maps(s, mask)
    rows = [_row([inten, maps["aolp"], maps["dop"], maps["cop"], maps["top"]])]
    if diffs:
        top = max(max(float(d.max()) for d, _ in diffs.values()), 1e-30)
        panels = [vz.labelled(vz.to_uint8(np.repeat(vz.tonemap(d, top)[..., None], 3, -1)),
                              [f"|{name.upper()} - ND|", f"T = {t:.3f}, WHITE = {top:.3g}"]) for name, (d, t) in diffs.items()]
        rows.append(_row(panels))
    w = max(r.shape[1] for r in rows)
    body = np.concatenate([np.pad(r, ((0, 4), (0, w - r.shape[1]), (0, 0)), constant_values=255) for r in rows])
    vz.write_png(path, vz.labelled(body, [f"SPHERE UNDER UNPOLARIZED LIGHT AT {light_deg:g} DEG, {band:g} NM",
                                          "FILTERS: SEEN THROUGH EACH, MINUS ND OF EQUAL MEAN T" if diffs else ""],
                                   min_width=w))
    return scale


def fit_figure(path, measured, fitted, mask, title) -> None:
    """Measured and fitted Mueller images side by side on one scale (Fig. 13)."""
    gap = np.zeros((measured.shape[0], max(2, measured.shape[1] // 16), 4, 4))
    both = np.concatenate([measured * mask[..., None, None], gap, fitted * mask[..., None, None]], axis=1)
    vz.write_png(path, vz.labelled(vz.mueller_grid(both), [title, "EACH TILE: MEASURED (LEFT) | FITTED (RIGHT)"],
                                   min_width=512))
