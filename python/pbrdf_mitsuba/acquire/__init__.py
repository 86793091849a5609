"""Acquisition: from a capture's photographs to a pBRDF table (paper §5.4–5.5).

1. Per light position and band, the per-pixel Mueller matrices by least
   squares over the images' optics settings (paper Eq. 4), weighted by the
   camera's noise model, with each entry's variance, per unit light
   intensity (``photos``).
2. The backward mapping (``backward``): for each table entry, jittered
   points of its cell looked up in the photographs that see them, turned
   into the table's frames (Eq. 6); per entry the median of the valid
   lookups, NaN where no photograph sees it, zero below the horizon, and
   its standard error.
3. The raw table written (with ``count`` and ``stderr`` fields), then the Poisson fill of its holes
   (``table.fill_missing``).

The work splits into independent, resumable jobs (``job``), run by the job
engine (``jobs.run_calls``): first each light position's solve (step 1,
stored under the parts), then chunks of θd nodes (step 2). ``acquire`` is the whole of it;
``python -m pbrdf_mitsuba.acquire`` its command line.
"""

from __future__ import annotations

import json
import pathlib
import shutil
import time

import numpy as np

from .. import calibration as calib
from .. import capture as cap
from . import checks
from ..geometry import above_horizon
from .backward import kaist_grids
from .job import Settings, assemble, capture_digest, chunks, light_solves, part_done, run_chunk, run_light
from .photos import check_in_view, check_lights, design, photo_theta_d, require_center, settings

__all__ = ["Settings", "acquire", "assemble", "capture_digest", "chunks", "kaist_grids", "run_chunk", "summary"]


def acquire(capture_path, out, grid_shape=(361, 91, 91), bands=None, jitter: int = 10, seed: int = 0,
            calibration=None, workers: int = 0, scheduler: str | None = None, shard=(0, 1), per_chunk: int = 1,
            figures: bool = True, force: bool = False, progress: bool = True, fill: bool = True) -> dict:
    """Acquires a table from a capture: writes ``out``'s ``_raw`` sibling
    (NaN holes, with the per-entry lookup counts as a ``count`` field), then
    (with ``fill``) ``out`` (holes filled), ``_acquisition.json`` (the
    report) and, with ``figures``, ``_coverage.png``. With ``shard`` other
    than (0, 1), runs that shard's chunks only (their parts kept under
    ``out.parts``) and returns; a run without ``shard`` then assembles the
    table."""
    from .. import jobs, tensor_file
    from .. import table as tb
    from .._cli import Progress

    t0 = time.time()
    c = cap.load(capture_path)
    out = pathlib.Path(out)
    raw_path = out.with_name(out.stem + "_raw" + out.suffix)
    i, nsh = shard
    if not force and nsh == 1:
        for p in (out, raw_path) if fill else (raw_path,):
            if p.exists():
                raise FileExistsError(f"{p}: exists (--force replaces it)")
    if not (isinstance(seed, (int, np.integer)) and seed >= 0 and int(jitter) >= 1):
        raise ValueError(f"seed must be a non-negative integer and jitter at least 1 (got {seed!r}, {jitter!r})")
    bands = tuple(float(b) for b in (bands or c.bands))
    missing = [b for b in bands if b not in c.bands]
    if missing:
        raise cap.CaptureError(f"{c.path}: no images at {', '.join(f'{b:g}' for b in missing)} nm (bands: "
                               f"{', '.join(f'{b:g}' for b in c.bands)})")
    odd = [b for b in bands if b != round(b) or not 0 < b < 65536]
    if odd:  # the table stores its bands as whole nanometres
        raise cap.CaptureError(f"{c.path}: band {odd[0]:g} nm is not a whole number of nanometres, which a table's "
                               "wvls field (uint16) cannot hold")
    cal = calib.load(calibration, bands) if calibration else {}
    calib.apply_lights(c, cal, calibration)
    registration = calib.registered(cal, c, calibration)
    calib.apply_registration(c, registration)
    center = require_center(c, cal.get("sphere_center"))
    check_in_view(c, center)
    check_lights(c, center)
    checks.geometry(c, center)
    groups = c.groups()
    for lid in c.lights:
        for b in bands:
            if (lid, b) not in groups:
                raise cap.CaptureError(f"{c.path}: light {lid!r} has no images at {b:g} nm")
    optics = calib.optics_model(c, cal, bands)
    conditions, firsts = [], []
    for (lid, b), ims in groups.items():  # refuse a rank-deficient group, or a first image of the wrong size, before any work
        if b in bands:
            conditions.append(design(c, lid, b, optics, settings(c, lid, b, ims)).condition)
            firsts.append(ims[0])
    level_warnings = checks.levels(c, firsts)
    highlights = checks.highlights(c, center, bands[0])
    grids = kaist_grids(grid_shape)
    intensity = tuple(cal["intensity"][format(b, "g")] for b in bands) if "intensity" in cal else ()
    lights = tuple((k, tuple(float(x) for x in v)) for k, v in sorted(cal.get("light_positions", {}).items()))
    s = Settings(grids, bands, int(jitter), int(seed), intensity=intensity, center=tuple(float(x) for x in center),
                 lights=lights, registration=registration, **Settings.optics_of(optics))
    parts = out.with_name(out.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    digest = capture_digest(c)
    all_chunks = chunks(c.path, s, parts, per_chunk, digest)
    mine = all_chunks[i::nsh]
    todo = [ch for ch in mine if not part_done(ch)]
    # First each light's photographs solved once (stored under the parts), then the chunks that look them up;
    # a shard solves its share of the lights, and a chunk solves (and stores) one no shard has yet.
    solves = light_solves(c.path, s, parts, digest, list(c.lights)[i::nsh]) if todo else []
    for what, call, items in (("lights", run_light, solves), ("θd chunks", run_chunk, todo)):
        done = len(mine) - len(todo) if call is run_chunk else 0
        bar = Progress(len(items) + done, what, done=done, label="acquire") if progress else None
        failed = jobs.run_calls(call, items, workers, scheduler, bar=bar)
        bad = [e for e in failed.values() if isinstance(e, cap.CaptureError)]
        if bad:  # the capture's fault (an image read during the work): running again will not help
            raise bad[0]
        if failed:
            raise RuntimeError(f"{len(failed)} of {len(items)} {what} failed (run again to retry them): "
                               + "; ".join(f"{k}: {e}" for k, e in list(failed.items())[:3]))
    if capture_digest(c) != digest:  # once per run: an image rewritten while the chunks read it
        raise cap.CaptureError(f"{c.path}: the capture changed while it was being acquired; run again")
    if nsh > 1:
        return {"shard": list(shard), "chunks": len(mine), "parts": str(parts)}
    raw, stderr, count, seen, stats = assemble(all_chunks, s)
    ok = above_horizon(s.grids)
    if not (count[ok] > 0).any():
        raise cap.CaptureError(f"{c.path}: no photograph measures any entry of the table: check the sphere's radius "
                               f"({c.sphere_radius:g} {c.units}), its centre and the lights against the images")
    report = summary(c, s, raw, count, time.time() - t0, seen, stats["rejected"], stderr)
    report["saturated_pixels"] = {k: v for k, v in stats["saturated"].items() if v}
    report["noise"] = {"model": "stated" if c.noise.stated else "shot noise, scale from the residuals",
                       "gain": c.noise.gain, "read_noise": c.noise.read_noise, "fit": stats["fit"],
                       "residual": stats["residual"], "negative": stats["negative"], "alike": stats["alike"]}
    report["highlights"] = highlights
    report["chunks"] = {"total": len(all_chunks), "resumed": len(mine) - len(todo)}
    report["design"] = {"settings_per_light_and_band": sorted({len(v) for v in groups.values()}),
                        "condition_max": float(max(conditions)), "condition_median": float(np.median(conditions))}
    report["warnings"] = level_warnings
    if max(conditions) > 100:  # the paper's uniform K = 36 design: 13
        report["warnings"].append(f"optics settings with condition number up to {max(conditions):.0f}: noise in the "
                                  "photographs is amplified as much in the matrices")
    if report["coverage"] < 0.05:
        report["warnings"].append(f"only {report['coverage']:.1%} of the feasible entries measured: check the sphere's "
                                  "radius and units, its centre and the lights against the images")
    short = [r for r in report["per_theta_d"] if (r["seen"] or 0) >= 0.01 and r["seen_unmeasured"] > SHORT]
    for r in short:
        report["warnings"].append(f"θd {r['theta_d']:g}°: the photographs see {r['seen']:.1%} of the feasible entries, "
                                  f"{r['seen_unmeasured']:.1%} of those not measured: the fill supplies them")
    report["warnings"] += checks.photo_warnings(c, stats)
    if stats["rejected"]:
        report["warnings"].append(f"{stats['rejected']} lookups rejected: the sphere point seeing their (φd, θh) did not "
                                  "converge (a light or the camera close to the sphere)")
    measured = (count > 0)[..., None] & np.isfinite(raw[..., 0, 0])
    verdict, _ = tb.givens_kostinski(raw)
    report["valid_measured"] = {format(b, "g"): float((verdict[..., k] == 0)[measured[..., k]].mean())
                                if measured[..., k].any() else None for k, b in enumerate(bands)}
    params = {"capture": str(c.path), "capture_identity": digest, **s.ident(), "grids": list(grid_shape),
              "calibration": str(pathlib.Path(calibration).resolve()) if calibration else None}
    params.pop("center")
    entry = tb.history_entry("acquire", c.path, params, {k: report[k] for k in ("coverage", "entries", "measured")})
    fields = {name: np.asarray(g, np.float32)[None] for name, g in zip(tb.GRID_FIELDS, grids)}
    fields["wvls"] = np.asarray(bands).astype(np.uint16)
    # The raw table first: what was measured is kept even if the fill fails or is stopped.
    tensor_file.write(raw_path, tensor_file.with_history({**fields, "M": raw, "count": count, "stderr": stderr}, entry))
    report.update(raw=str(raw_path), out=None, fill=None)
    if "intensity" in cal or "intensity" in (c.meta.get("light") or {}):  # the table's scale is radiometric
        report["albedo_measured"], warn = checks.passivity(raw_path)
        report["warnings"] += warn
    png = out.with_name(out.stem + "_coverage.png")
    if figures:
        from .figures import coverage_map

        coverage_map(png, s, count, ok, c.material)
        report["coverage_png"] = str(png)
    else:
        png.unlink(missing_ok=True)  # an earlier run's figure would describe another table
    report_path = out.with_name(out.stem + "_acquisition.json")
    if not fill and out.exists():
        report["warnings"].append(f"{out} is from an earlier run (--no-fill wrote the raw table only)")
    lost = [r for r in short if r["seen"] >= 0.25 and r["seen_unmeasured"] > 0.5]
    if fill and lost:  # the photographs cover these nodes, and the fill would make most of it up
        report_path.write_text(json.dumps({**report, "seconds": time.time() - t0}, indent=1))
        shutil.rmtree(parts, ignore_errors=True)
        nodes = ", ".join(format(r["theta_d"], "g") + "°" for r in lost[:5])
        raise RuntimeError(f"{c.path}: at θd {nodes} the photographs see {lost[0]['seen']:.0%} of the feasible "
                           "entries but most of those were not measured, and the fill would make them up: a fault "
                           f"of the acquisition (please report it); the raw table {raw_path} and the report "
                           f"{report_path} are written, the filled table is not")
    if fill:
        report_path.write_text(json.dumps({**report, "seconds": time.time() - t0}, indent=1))  # in case the fill is stopped
        # Below the horizon the table is zero, and the fill takes it as data
        # (left out, the full grid's fill does not converge).
        filled = np.ascontiguousarray(raw).copy()
        r = tb.fill_missing(filled, bands, True, c.path, progress=progress,
                            advice=f"the raw table {raw_path} holds what was measured; fill it with "
                                   "python -m pbrdf_mitsuba.table fill and a higher --max-iterations")
        report["fill"] = {k: (v if isinstance(v, (bool, str)) else float(v)) for k, v in r.items()}
        entry_f = tb.history_entry("fill", raw_path, {"method": tb.FILL_METHOD}, report["fill"])
        mask = tb.filled_mask(np.isnan(raw).any((-1, -2)), filled)
        tensor_file.write(out, tensor_file.with_history(tensor_file.with_history(
            {**fields, "M": filled, "filled": mask}, entry), entry_f))
        report["out"] = str(out)
    report["seconds"] = time.time() - t0
    report["peak_memory_bytes"] = max(jobs.peak_memory(), stats["peak_memory_bytes"])  # this process's, a worker's
    report_path.write_text(json.dumps(report, indent=1))
    shutil.rmtree(parts, ignore_errors=True)
    return report


#: The fraction of the entries the photographs see that may go unmeasured
#: before the report warns of a θd node (the 2 × 2 pixels a lookup needs
#: lose a rim of the lit crescent that pixel centres still see).
SHORT = 0.2


def summary(c: cap.Capture, s: Settings, raw, count, seconds, seen=None, rejected: int = 0, stderr=None) -> dict:
    """Coverage and conditioning of an acquisition; per θd node, the
    fraction of the feasible entries measured, of those the photographs'
    usable pixels see (``seen``, found forward, pixel → entry), of the
    seen ones not measured (which the fill makes up), and the measured
    entries' standard errors relative to M00 (median and 90th percentile
    over entries and bands, of M00's and of the largest of the 16)."""
    ok = above_horizon(s.grids)
    measured = count > 0
    seen = np.zeros_like(measured) if seen is None else seen & ok
    td = np.degrees(np.asarray(s.grids[1]))
    per_td = []
    for j in range(len(td)):
        n = ok[:, j].sum()
        row = {"theta_d": float(td[j]), "coverage": float(measured[:, j][ok[:, j]].mean()) if n else None,
               "seen": float(seen[:, j].sum() / n) if n else None, "seen_unmeasured": None}
        if seen[:, j].any():
            row["seen_unmeasured"] = float((seen[:, j] & ~measured[:, j]).sum() / seen[:, j].sum())
        if stderr is not None:
            row.update(_stderr_row(raw[:, j], stderr[:, j], measured[:, j]))
        per_td.append(row)
    measured_td = [r["theta_d"] for r in per_td if r["coverage"]]
    ptd = list(photo_theta_d(c, np.asarray(s.center)).values())
    return {"capture": str(c.path), "material": c.material, "bands": list(s.bands), "grid": [len(g) for g in s.grids],
            "jitter": s.jitter, "entries": int(ok.sum()), "measured": int((measured & ok).sum()),
            "coverage": float((measured & ok).sum() / max(ok.sum(), 1)),
            "seen": int(seen.sum()), "seen_unmeasured": int((seen & ~measured).sum()), "rejected_lookups": rejected,
            "theta_d_seen_deg": [min(measured_td), max(measured_td)] if measured_td else None,
            "photographs_theta_d_deg": [float(np.degrees(min(ptd))), float(np.degrees(max(ptd)))],
            "median_lookups": float(np.median(count[measured])) if measured.any() else 0.0,
            "per_theta_d": per_td, "lights": len(c.lights), "images": len(c.images), "compute_seconds": seconds}


def _stderr_row(m, se, measured) -> dict:
    """A θd node's standard errors relative to M00 (median and 90th
    percentile): of M00, and of the largest of the 16 entries."""
    m00 = m[..., 0, 0][measured]
    e = se[measured]
    ok = np.isfinite(e).all((-1, -2)) & (m00 > 0)
    if not ok.any():
        return {"stderr_m00": None, "stderr_max": None}
    r00 = e[ok][:, 0, 0] / m00[ok]
    rmax = e[ok].max((-1, -2)) / m00[ok]
    q = lambda x: [float(np.median(x)), float(np.quantile(x, 0.9))]
    return {"stderr_m00": q(r00), "stderr_max": q(rmax)}
