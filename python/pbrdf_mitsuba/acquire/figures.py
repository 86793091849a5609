"""The acquisition's figure: which table entries the photographs measured."""

from __future__ import annotations

import numpy as np

from .. import visualize as vz
from .._cli import percent
from ..visualize import cell_edges


def coverage_map(path, s, count, ok, material: str) -> None:
    """Over (θh, θd): the fraction of the feasible φd entries measured, and
    the median number of valid lookups of the measured ones; nodes without
    a feasible entry (below the horizon) white, and in the lookups' panel
    nodes with feasible entries but none measured (holes) grey; ``ok``: the
    feasible entries."""
    from matplotlib import cm, colors

    vz.require_matplotlib()
    measured = (count > 0) & ok
    n_ok = ok.sum(0)
    frac = np.where(n_ok > 0, measured.sum(0) / np.maximum(n_ok, 1), np.nan)
    med = np.full(frac.shape, np.nan)
    some = measured.any(0)
    med[some] = [np.median(count[:, i, j][measured[:, i, j]]) for i, j in zip(*np.nonzero(some))]
    g = vz.Grid([1], 2, panel=3.2, title_lines=3, gap=0.9, panel_title=0.1)
    axes = g.blocks[0][0][0]
    x, y = cell_edges(np.degrees(np.asarray(s.grids[2]))), cell_edges(np.degrees(np.asarray(s.grids[1])))
    holes = np.where(n_ok > 0, 1.0, np.nan)  # grey under the nodes that have feasible entries
    panels = ((frac, "fraction of the feasible φd entries measured", colors.Normalize(0, 1), vz.colormap("viridis")),
              (med, f"median valid lookups of the measured ones (of {s.jitter})", colors.Normalize(0, s.jitter),
               vz.colormap("magma")))
    for k, (v, label, norm, cmap) in enumerate(panels):
        ax = axes[k]
        ax.set_facecolor("white")
        ax.pcolormesh(x, y, np.ma.masked_invalid(holes), cmap=colors.ListedColormap([vz.LEFT_OUT]))
        ax.pcolormesh(x, y, np.ma.masked_invalid(v), cmap=cmap.with_extremes(bad=(0, 0, 0, 0)), norm=norm)
        ax.set_xlabel("θh (°)")
        ax.set_ylabel("θd (°)")
        ax.set_aspect("auto")
        g.bar(0, k, cm.ScalarMappable(norm, cmap), label)
    g.title(f"{material}: coverage of the acquired table\n{measured.sum()} of {ok.sum()} feasible entries measured "
            f"({percent(measured.sum() / max(ok.sum(), 1))}); left, 0: holes (filled in the filled table)\n"
            "white: no feasible entry (below the horizon); right, grey: no entry measured (a hole)")
    vz.save(g.fig, path)
