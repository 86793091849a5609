"""The workbench's figures: maps of invalid bins, the table seen on a
sphere (paper Figs. 8–12), measured against fitted Mueller images (Fig. 13)."""

from __future__ import annotations

import numpy as np

from .. import visualize as vz
from .._cli import percent


def invalid_map(path, t, ok, kinds, summary) -> None:
    """Per band, the fraction of the measured φd bins that are invalid at
    each (θh, θd) node; where a node has no measured bin, what its bins are
    instead (``table.bin_kinds``): filled by a fill, holes, or below the
    horizon, each its own shade. Titled with the valid percentages of
    ``summary`` (``validate``'s result), the numbers the summary prints."""
    from matplotlib import cm, colors

    g = vz.Grid([1], len(t.bands), panel=max(2.6, 4.2 / len(t.bands)), title_lines=3, gap=0.25, panel_title=0.55)
    axes = g.blocks[0][0][0]
    x, y = vz.cell_edges(np.degrees(t.grids[2])), vz.cell_edges(np.degrees(t.grids[1]))
    norm, cmap = colors.Normalize(0, 1), vz.colormap("magma").with_extremes(bad=(0, 0, 0, 0))
    shades = colors.ListedColormap(["white", vz.LEFT_OUT, "#5e8fb8"])  # below the horizon, hole, filled
    for k, (ax, band) in enumerate(zip(axes, summary["per_band"])):
        measured = kinds["measured"][..., k]
        meas = measured.sum(0)
        frac = np.where(meas > 0, (~ok[..., k] & measured).sum(0) / np.maximum(meas, 1), np.nan)
        # What a node without measured bins holds, the most telling first: filled, else holes, else below.
        kind = np.where(kinds["filled"][..., k].any(0), 2, np.where(kinds["missing"][..., k].any(0), 1, 0))
        ax.pcolormesh(x, y, kind, cmap=shades, norm=colors.Normalize(-0.5, 2.5))
        ax.pcolormesh(x, y, np.ma.masked_invalid(frac), cmap=cmap, norm=norm)
        ax.set_title(f"{band['band']:g} nm: valid {percent(band['valid_all_bins'])} of bins,\n"
                     f"{percent(band['valid_measured_bins'])} of the measured ones", fontsize=9)
        ax.set_xlabel("θh (°)")
        ax.set_aspect("auto")
    axes[0].set_ylabel("θd (°)")
    for ax in axes[1:]:
        ax.tick_params(labelleft=False)
    g.bar(0, slice(0, len(axes)), cm.ScalarMappable(norm, cmap), "fraction of the measured φd bins at the node that are "
          "invalid")
    filled = (f"{summary['filled_bins']} filled bins (blue)" if summary.get("filled_bins") is not None
              else "filled bins not recorded: they count as measured")
    g.title(f"{t.path.name}: physical validity (Givens–Kostinski, tolerance {summary['tolerance']:g})\n"
            f"valid: {percent(summary['valid_all_bins'])} of all bins, {percent(summary['valid_measured_bins'])} "
            f"of the {summary['measured_bins']} measured bins\n"
            f"no measured bin at a node: {filled}, holes grey, below the horizon white")
    vz.save(g.fig, path)


def look_figure(path, s, mask, name, light_deg, band, diffs=None) -> None:
    """Intensity, DoP, AoLP, CoP and ToP of a Stokes image (and the signed
    filter differences of Fig. 8 below)."""
    extra = None
    if diffs:
        extra = ([(d, f"{f} polarizer − ND (T = {tr:.3f})") for f, (d, tr) in diffs.items()],
                 "seen through the filter − T·s₀ (T: the filter's mean transmission), linear")
    fig = vz.polarization_rows([s], mask, ["table"], f"{name}: a sphere under unpolarized light at {light_deg:g}° from "
                               f"the camera, {band:g} nm (the table's lookup, no light transport)", 1.0,
                               "s₀ (BSDF·cos θᵢ, unit irradiance)", extra)
    vz.save(fig, path)


def fit_figure(path, measured, fitted, mask, title, per_entry) -> None:
    """Fitted and measured Mueller images on one scale, and their difference
    with each entry's relative RMSE over the table (Fig. 13)."""
    labels = [[f"{v:.3f}" for v in row] for row in per_entry]
    vz.save(vz.mueller_comparison(fitted, measured, mask, ("fitted", "measured"), title, labels,
                                  "relative RMSE over the table's bins"), path)
