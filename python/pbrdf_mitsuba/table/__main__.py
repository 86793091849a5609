"""``python -m pbrdf_mitsuba.table SUBCOMMAND``: the material workbench.

    info FILE                       fields, grids, bands, sizes, NaN/zero/negative counts, history
    validate FILE [--png MAP]       Givens–Kostinski validity, reciprocity, albedo
    repair FILE OUT                 Cloude filtering of the invalid matrices
    fill FILE OUT                   Poisson hole filling of missing (NaN) bins
    tabulate MODEL OUT --shape ...  an analytic or Mitsuba pBRDF written as a table
    fit FILE MODEL [--png FIG]      analytic model parameters fitted per band
    explicit-grids FILE OUT         implicit KAIST grids written into the grid fields
    from-matlab FILE.mat OUT [--raw]
                                    a KAIST pBRDF dataset MATLAB file (v5 or v7.3) as a table
    to-matlab RAW OUT.mat [--filled FILLED] [--mat-version 5|7.3]
                                    tables as a dataset MATLAB file (pbrdf_T, pbrdf_T_f)
    look FILE --light 118 --band 550 --out FIG [--filters]

Every subcommand prints a summary (``--json``: one JSON object on stdout)
and answers bad input with one line and exit status 2. Commands that write
a table never write in place, refuse to overwrite without ``--force``, and
record what they did in the output's history (``info`` shows it)."""

from __future__ import annotations

import json
import sys

from .._cli import Parser, grid_shape, percent, positive_int, run


def _number(s: str) -> float:
    try:
        return float(s)
    except ValueError:
        import argparse

        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None


def _bands(s: str):
    import argparse

    try:
        v = [float(x) for x in s.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated wavelengths in nm, got {s!r}") from None
    if not all(360 <= x <= 830 for x in v) or sorted(v) != v or len(set(v)) != len(v):
        raise argparse.ArgumentTypeError(f"wavelengths must increase within 360–830 nm, got {s!r}")
    return v


def _param(s: str):
    import argparse

    if "=" not in s:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {s!r}")
    k, v = s.split("=", 1)
    try:
        return k.strip(), float(v)
    except ValueError:
        return k.strip(), v.strip()


def _parameters(fit: bool) -> str:
    """A table of the analytic models' parameters: meaning, range (closed;
    the box a fit searches) and, for ``tabulate``, default."""
    from .models import CONDUCTOR_N, DEFAULTS, MEANINGS, MODELS, ranges

    lines = ["parameters (NAME=VALUE) and the ranges (closed) the fit searches:" if fit else
             "the analytic models' parameters (NAME=VALUE), ranges (closed) and defaults:"]
    for model, (_, names) in MODELS.items():
        for i, name in enumerate(names):
            lo, hi = ranges(model, False)[name]
            row = f"  {model if i == 0 else '':9s} {name:6s} {MEANINGS[name]:23s} [{lo:g}, {hi:g}]"
            lines.append(row if fit else f"{row:58s} default {DEFAULTS[model][name]:g}")
            if name == "n" and "k" in names:
                lines.append(f"  {'':9s} {'':6s} {'a conductor (k > 0):':23s} [{CONDUCTOR_N[0]:g}, {CONDUCTOR_N[1]:g}]")
    return "\n".join(lines)


def _print_info(r):
    print(f"{r['file']}: {r['size_on_disk']:,} bytes, φd × θd × θh × bands = {' × '.join(map(str, r['shape']))}")
    print("fields: " + ", ".join(f"{f['name']} {f['dtype']} {tuple(f['shape'])}" for f in r["fields"]))
    for g in r["grids"]:
        unit = "nm" if g["field"] == "wvls" else "°"
        kind = "implicit KAIST grid (empty field)" if g["implicit"] else "explicit"
        print(f"  {g['field']:8s} {g['nodes']:4d} nodes, {g['min']:.4g}–{g['max']:.4g} {unit}, {g['spacing']}, {kind}")
    print("bytes in memory per layout: " + ", ".join(f"{k} {v:,}" for k, v in r["bytes_in_memory"].items()))
    for b in r["per_band"]:
        print(f"  {b['band']:.0f} nm: {b['nan_bins']} NaN, {b['zero_bins']} all-zero, {b['negative_m00_bins']} "
              f"negative-M00 bins of {b['bins']}")
    for h in r["history"]:
        print(f"history: {h.get('time')} {h.get('command')} {json.dumps(h.get('parameters'))} -> {json.dumps(h.get('result'))}")


def _print_validate(r):
    print(f"{r['file']}: {percent(r['valid_all_bins'])} of bins physically valid (Givens–Kostinski, tolerance "
          f"{r['tolerance']:g}); {percent(r['valid_measured_bins'])} of the {r['measured_bins']} measured bins; "
          f"{r['missing_bins']} missing, "
          + (f"{r['filled_bins']} filled (not counted as measured), " if r["filled_bins"] is not None else "")
          + f"{r['below_horizon_bins']} below the horizon")
    if r["valid_within_noise_measured_bins"] is not None:
        print(f"  weighed by the entries' standard errors: {percent(r['valid_within_noise_measured_bins'])} of the "
              f"measured bins valid or within {r['noise_sigmas']:g}σ of a valid matrix; {r['invalid_beyond_noise_bins']} "
              "invalid beyond their noise")
    for b in r["per_band"]:
        fails = ", ".join(f"{v} {k}" for k, v in b["failures"].items() if v)
        print(f"  {b['band']:.0f} nm: {percent(b['valid_all_bins'])} (measured {percent(b['valid_measured_bins'])}); {fails}")
    for w in r["worst"]:
        print(f"  worst: φd {w['phi_d']:.1f}°, θd {w['theta_d']:.1f}°, θh {w['theta_h']:.1f}°, {w['band']:.0f} nm: "
              f"{w['failure']} (margin {w['margin']:.3g})")
    rec = r["reciprocity"]
    how = " (φd + π between nodes: includes interpolation error)" if rec.get("interpolated") else ""
    for b in rec.get("per_band", []):
        print(f"  reciprocity of M00 at {b['band']:.0f} nm: relative L2 {b['relative_l2']:.3g}, median "
              f"{b['median']:.3g}, 95th percentile {b['p95']:.3g}{how}")
    alb = r["albedo"]
    for b in alb["per_band"]:
        print(f"  directional albedo at {b['band']:.0f} nm: max {b['max']:.4f} (θi {b['at_theta_i']:g}°)")
    print(f"  passive (albedo ≤ 1 everywhere): {'yes' if alb['passive'] else 'NO'}")
    if "png" in r:
        print(f"  map of invalid bins: {r['png']}")


def parser() -> Parser:
    ap = Parser(prog="python -m pbrdf_mitsuba.table", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)

    def add(name, help_, epilog=None):
        p = sub.add_parser(name, help=help_, description=help_, epilog=epilog)
        p.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
        return p

    table, out = "the table (.pbsdf)", "the table to write (never the input; see --force)"
    p = add("info", "fields, grids, bands, sizes and counts of a table")
    p.add_argument("file", help=table)
    p = add("validate", "physical validity (Givens–Kostinski), reciprocity and albedo")
    p.add_argument("file", help=table)
    p.add_argument("--tol", type=_number, default=1e-6, help="tolerance, relative to M00")
    p.add_argument("--worst", type=positive_int, default=10, help="how many of the worst offenders to list")
    p.add_argument("--png", help="write a map of invalid bins over (θh, θd) per band (needs matplotlib)")
    p = add("repair", "replace invalid matrices by their Cloude filtering")
    p.add_argument("file", help=table)
    p.add_argument("out", help=out)
    p.add_argument("--tol", type=_number, default=1e-6, help="validity tolerance, relative to M00")
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    p = add("fill", "fill missing (NaN) bins by the Poisson problem (multigrid-preconditioned BiCGSTAB)")
    p.add_argument("file", help=table)
    p.add_argument("out", help=out)
    p.add_argument("--tol", type=_number, default=1e-7, help="stop when the largest update, relative to M00, is below")
    p.add_argument("--max-iterations", "--max-sweeps", dest="max_sweeps", type=positive_int, default=20000,
                   help="solver iterations at most (an error if the fill has not converged by then)")
    p.add_argument("--remove-theta-d", type=_number, metavar="DEG",
                   help="first mark every bin with θd ≤ DEG as missing (the retro-reflection holes)")
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    p = add("tabulate", "write an analytic or Mitsuba pBRDF as a table", _parameters(fit=False))
    p.add_argument("model", help="hyde2009, baek2018 (parameters: see --param), or a Mitsuba BSDF plugin "
                   "(roughconductor, roughdielectric, pplastic, ...)")
    p.add_argument("out", help=out)
    p.add_argument("--shape", type=grid_shape, default=(91, 46, 46), help="φd,θd,θh node counts of the KAIST grids")
    p.add_argument("--bands", type=_bands, default=[450.0, 500.0, 550.0, 600.0, 650.0], help="band centres, nm")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="a model or plugin parameter (repeatable), e.g. alpha=0.2, material=Au: a Mitsuba plugin's "
                        "own, or an analytic model's (below)")
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    p = add("fit", "fit an analytic model's parameters per band (paper Fig. 13)", _parameters(fit=True))
    p.add_argument("file", help=table)
    p.add_argument("model", help="hyde2009 or baek2018 (parameters: see --fix)")
    p.add_argument("--bands", type=_bands, help="the bands to fit, comma-separated nm (default: all the table's)")
    p.add_argument("--fix", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="hold a parameter fixed (repeatable), e.g. n=1.5; the parameters are below")
    p.add_argument("--conductor", action="store_true",
                   help="hyde2009: fit the extinction coefficient k too (default: a dielectric, k = 0)")
    p.add_argument("--png", help="write fitted against measured Mueller images on a sphere (needs matplotlib)")
    p.add_argument("--light", type=_number, default=118.0, help="the figure's light angle, degrees")
    p = add("explicit-grids", "write the implicit KAIST grids into the grid fields")
    p.add_argument("file", help=table)
    p.add_argument("out", help=out)
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    p = add("from-matlab", "a KAIST pBRDF dataset MATLAB file (v5 or v7.3) as a table (needs scipy and h5py)")
    p.add_argument("file", help="the MATLAB file (.mat): pbrdf_T, pbrdf_T_f, phi_d, theta_d, theta_h, wvls")
    p.add_argument("out", help=out)
    p.add_argument("--raw", action="store_true",
                   help="convert the measured pbrdf_T, NaN holes kept (default: the holes-filled pbrdf_T_f)")
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    p = add("to-matlab", "tables as a KAIST pBRDF dataset MATLAB file: pbrdf_T, pbrdf_T_f, grids and bands "
            "(needs scipy and h5py)")
    p.add_argument("file", metavar="raw", help="the table (.pbsdf) for pbrdf_T, NaN where unmeasured")
    p.add_argument("out", help="the MATLAB file (.mat) to write (never an input; see --force)")
    p.add_argument("--filled", metavar="FILLED", help="the table for pbrdf_T_f, on the same grids and bands "
                   "(default: the raw table's NaN holes filled by the Poisson problem, as fill does)")
    p.add_argument("--mat-version", choices=("5", "7.3"), default="5",
                   help="MAT-file version: 5 holds variables below 2 GiB, 7.3 (HDF5) any size")
    p.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    p = add("look", "the table on a sphere under unpolarized light: intensity, DoP, AoLP, CoP, ToP (needs matplotlib)")
    p.add_argument("file", help=table)
    p.add_argument("--out", required=True, help="the PNG to write")
    p.add_argument("--light", type=_number, default=118.0, help="light longitude, degrees from the camera")
    p.add_argument("--band", type=_number, default=550.0, help="wavelength, nm")
    p.add_argument("--res", type=positive_int, default=160, help="the sphere's image width and height in pixels")
    p.add_argument("--filters", action="store_true",
                   help="add the paper's Fig. 8: horizontal, vertical and right circular polarizers minus ND, signed")
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)

    def body():
        from . import explicit_grids, fill, fit, from_matlab, info, repair, tabulate, to_matlab, validate
        from .look import look

        c = a.command
        if c == "info":
            r = info(a.file)
        elif c == "validate":
            r = validate(a.file, a.tol, a.worst, a.png)
        elif c == "repair":
            r = repair(a.file, a.out, a.tol, a.force)
        elif c == "fill":
            r = fill(a.file, a.out, a.tol, a.max_sweeps, a.remove_theta_d, a.force)
        elif c == "tabulate":
            r = tabulate(a.model, a.out, a.shape, a.bands, dict(a.param), a.force)
        elif c == "fit":
            r = fit(a.file, a.model, a.bands, a.png, a.light, fixed=dict(a.fix), conductor=a.conductor)
        elif c == "explicit-grids":
            r = explicit_grids(a.file, a.out, a.force)
        elif c == "from-matlab":
            r = from_matlab(a.file, a.out, a.raw, a.force)
        elif c == "to-matlab":
            r = to_matlab(a.file, a.out, a.filled, a.mat_version, a.force)
        else:
            if not 0 <= a.light <= 180:
                raise ValueError(f"--light must be within 0–180 degrees, got {a.light:g}")
            r = look(a.file, a.out, a.light, a.band, a.res, a.filters)
        if a.json:
            print(json.dumps(r))
        elif c == "info":
            _print_info(r)
        elif c == "validate":
            _print_validate(r)
        else:
            _print_summary(c, r)
        return 0

    return run(ap.prog, body)


def _uncertainty(b, name):
    """What is known of a fitted parameter: ± its standard error, or why there is none."""
    if name in b["fixed"]:
        return " (fixed)"
    if name in b["at_bound"]:
        return f" (at its {b['at_bound'][name]} bound)"
    se = b["standard_errors"][name]
    return " (undetermined)" if se is None else f" ± {se:.2g}"


def _print_summary(c, r):
    if c == "repair":
        rc = r["relative_change"]
        print(f"repair: wrote {r['out']}: {r['changed']} of {r['finite_bins']} matrices replaced "
              f"({percent(r['changed_fraction'])}); change ‖ΔM‖/M00 mean {rc['mean']:.3g}, median {rc['median']:.3g}, "
              f"max {rc['max']:.3g}")
    elif c == "fill":
        print(f"fill: wrote {r['out']}: {r['filled']} of {r['missing']} missing bins filled ({r['unreachable']} with no "
              f"measured neighbour left missing) in {r['iterations']} iterations; largest distance from the neighbours' mean "
              f"{r['last_update']:.2g}, residual {r['residual']:.2g} (relative to M00)")
    elif c == "tabulate":
        print(f"tabulate: wrote {r['out']}: {r['model']} {json.dumps(r['parameters'])} on {' × '.join(map(str, r['shape']))} "
              f"nodes at {', '.join(f'{b:g}' for b in r['bands'])} nm")
    elif c == "fit":
        for b in r["per_band"]:
            ps = ", ".join(f"{k} {v:.4g}{_uncertainty(b, k)}" for k, v in b["parameters"].items())
            how = (f"converged in {b['iterations']} iterations" if b["converged"] else
                   f"NOT converged in {b['iterations']} iterations (the best parameters found)")
            print(f"fit {r['model']} at {b['band']:.0f} nm: {ps}; {how}; relative RMSE {b['relative_rmse']:.4f} over "
                  f"{b['bins']} bins")
            print("  per entry: " + " | ".join(" ".join(f"{x:.3f}" for x in row) for row in b["relative_rmse_per_entry"]))
        if "png" in r:
            print(f"  figure: {r['png']}")
    elif c == "explicit-grids":
        print(f"explicit-grids: wrote {r['out']} (grids written: {', '.join(r['grids_written']) or 'none, all were explicit'})")
    elif c == "from-matlab":
        what = "the measured table, NaN holes kept" if r["variable"] == "pbrdf_T" else "holes filled"
        print(f"from-matlab: wrote {r['out']}: {r['variable']} ({what}) of {r['file']} (MAT-file v{r['mat_version']}, "
              f"{r['class']}), φd × θd × θh × bands = {' × '.join(map(str, r['shape']))}, bands "
              f"{', '.join(f'{b:g}' for b in r['bands'])} nm")
        for b, n in zip(r["bands"], r["nan_bins"]):
            print(f"  {b:g} nm: {n} NaN (hole) bins of {r['bins']}")
    elif c == "to-matlab":
        if r["fill"] is None:
            how = f"pbrdf_T_f from {r['filled']}"
        else:
            f = r["fill"]
            how = (f"pbrdf_T_f is its NaN holes filled by the Poisson problem ({f['filled']} of {f['missing']} missing "
                   f"bins filled, {f['unreachable']} unreachable, in {f['iterations']} iterations)")
        print(f"to-matlab: wrote {r['out']} (MAT-file v{r['mat_version']}, {r['size_on_disk']:,} bytes): pbrdf_T from "
              f"{r['file']}, {how}")
        print(f"  pbrdf_T, pbrdf_T_f: φd × θd × θh × bands × 4 × 4 = {' × '.join(map(str, r['shape']))} × 4 × 4 single; "
              f"bands {', '.join(f'{b:g}' for b in r['bands'])} nm")
        for b, n, m in zip(r["bands"], r["raw_nan_bins"], r["filled_nan_bins"]):
            print(f"  {b:g} nm: NaN (hole) bins of {r['bins']}: pbrdf_T {n}, pbrdf_T_f {m}")
    else:
        print(f"look: wrote {r['png']}: {r['lit_pixels']} lit pixels, s0 up to {r['s0_max']:.4g}, DoP mean "
              f"{r['dop_mean']:.3f}, max {r['dop_max']:.3f}")
        for k, v in r.get("filters", {}).items():
            print(f"  {k}: mean transmission {v['transmission']:.3f}, mean |difference| {v['mean_abs_difference']:.3g}")
        for w in r["warnings"]:
            print(f"  warning: {w}")


if __name__ == "__main__":
    sys.exit(main())
