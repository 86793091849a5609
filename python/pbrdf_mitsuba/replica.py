"""The acquisition replica as a job: one task per (material, band, light
angle, mode), run in worker processes, on a Dask cluster, as one shard of a
plain job array, or in this process, resumable and safe against faults.

- A task's identity is everything its outputs depend on: the table's
  contents (SHA-256), band, light angle (exact), mode, resolution, samples,
  plugin, retardance, whether it makes figures and, in physical mode, the
  retarder angles. Its folder names the material's file name, band, mode
  and angle (exact decimals, so that 90.02° and 90.04° stay apart).
- A task writes its outputs (EXR images, figures) into a temporary folder
  next to its final one, then its ``manifest.json`` (identity, seed,
  versions, SHA-256 of every output, timings, errors), then renames the
  folder into place: a task folder exists only when complete. A run skips
  tasks whose folder holds a manifest of the same identity whose hashes
  match and redoes damaged ones; a folder holding anything else (another
  identity, files this job did not write) is refused unless
  ``redo_mismatched`` (a killed worker, a full disk or Ctrl-C leave at most
  a temporary folder, which is removed when the task runs again).
- Seeds derive from the task alone, so results do not depend on the backend,
  the number of workers or the order: equal to a serial run's up to the
  order of Dr.Jit's parallel float32 accumulation into the film (relative
  differences ~1e-6; tested at 1e-4).
- The tasks run on the job engine (``jobs.run_calls``: supervised worker
  processes that end with the job however it ends, Dask, or in this
  process); Ctrl-C also removes the running tasks' temporary folders.
- Workers set the Mitsuba variant once and keep their compiled kernels for
  all their tasks (a process pool's and a Dask worker's processes live for
  the whole run). Each renders with Dr.Jit's default thread count: fewer
  threads per worker (``dr.set_thread_count(1)``) deadlocked the rig's
  renders in drjit 1.5.
- ``report(out)`` rebuilds the aggregated report from the manifests alone.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import pathlib
import shutil
import time
import uuid

import numpy as np

from ._cli import Progress
from .jobs import run_calls
from .polarimetry import retarder_angles

MANIFEST = "manifest.json"
MANIFEST_VERSION = 3


def _decimal(x: float, trim: str) -> str:
    """The shortest decimal that reads back as x: names never round."""
    return np.format_float_positional(float(x), unique=True, trim=trim)


@dataclasses.dataclass(frozen=True)
class Task:
    material: str
    band: float
    angle: float
    mode: str
    table: str  # SHA-256 of the table's bytes

    @property
    def key(self) -> str:
        """The task's folder, relative to the output folder."""
        a = _decimal(self.angle, "0")
        return (f"{pathlib.Path(self.material).stem}/{_decimal(self.band, '-')}nm/{self.mode}/"
                f"alpha{a.zfill(len(a) - a.index('.') + 3)}")

    @property
    def seed(self) -> int:
        """A seed that depends on the task only (not on order or backend)."""
        return int.from_bytes(hashlib.sha256(self.key.encode()).digest()[:4], "little") & 0x7FFFFFFF


@dataclasses.dataclass(frozen=True)
class Settings:
    out: str
    res: int = 64
    spp: int = 256
    k: int = 36
    plugin: str = "pbrdf"
    retardance: dict = dataclasses.field(default_factory=dict)  # band → degrees (default 90)
    figures: bool = True  # the PNG figures besides the EXR images (needs matplotlib)


def identity(task: Task, settings: Settings) -> dict:
    """Everything the task's outputs depend on (JSON values, compared exactly)."""
    ident = {"table_sha256": task.table, "band": task.band, "angle": task.angle, "mode": task.mode,
             "res": settings.res, "spp": settings.spp, "plugin": settings.plugin,
             "retardance": float(settings.retardance.get(task.band, 90.0)), "figures": settings.figures}
    if task.mode == "physical":
        ident["retarder_angles_deg"] = [float(t) for t in np.degrees(retarder_angles(settings.k))]
    return ident


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


_DIGESTS = {}


def table_digest(path) -> str:
    """SHA-256 of a table, hashed once per process while its inode, size and
    modification time stay the same (a worker checks it before every task)."""
    st = os.stat(path)
    key = (os.path.abspath(path), st.st_ino, st.st_size, st.st_mtime_ns)
    if key not in _DIGESTS:
        _DIGESTS[key] = _sha256(path)
    return _DIGESTS[key]


def tasks(materials, bands_of, angles, mode) -> list[Task]:
    """Every (material, band, angle) task, in a fixed order."""
    return [Task(str(m), float(b), float(a), mode, table_digest(m)) for m in materials for b in bands_of(m)
            for a in angles]


def _manifest(folder) -> dict | None:
    try:
        man = json.loads((pathlib.Path(folder) / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return man if isinstance(man, dict) and man.get("version") == MANIFEST_VERSION else None


def complete(folder, ident: dict | None = None) -> dict | None:
    """The manifest of a complete task folder (every output present with its
    recorded hash; of the task ``ident`` if given), or None."""
    folder = pathlib.Path(folder)
    man = _manifest(folder)
    try:
        ok = man is not None and (ident is None or man["identity"] == ident) and all(
            _sha256(folder / name) == digest for name, digest in man["outputs"].items())
    except (OSError, KeyError, TypeError, AttributeError):
        return None
    return man if ok else None


def _show(v) -> str:
    if isinstance(v, list):
        return f"{len(v)} values"
    return f"{v[:12]}…" if isinstance(v, str) and len(v) > 16 else str(v)


def conflict(folder, ident: dict) -> str | None:
    """What ``folder`` holds if not a run of the task ``ident`` (complete or
    damaged, which is redone): other settings, named with their values, or
    files this job did not write. None where it is absent or holds that task."""
    folder = pathlib.Path(folder)
    if not folder.exists():
        return None
    man = _manifest(folder)
    if man is None or not isinstance(man.get("identity"), dict):
        return f"files this version did not write (no {MANIFEST} of version {MANIFEST_VERSION})"
    old = man["identity"]
    diff = [f"{k} {_show(old.get(k))} (asked {_show(v)})" for k, v in ident.items() if old.get(k) != v]
    return "another task: " + ", ".join(diff) if diff else None


class Mismatch(RuntimeError):
    """A task folder holds something other than this task: never reused,
    replaced only on request."""


def _refusal(folder, why: str, more: int = 0) -> Mismatch:
    return Mismatch(f"{folder} holds {why}" + (f" (and {more} more task folders)" if more else "")
                    + f"; rerun with --redo-mismatched to replace {'them' if more else 'it'}, or choose another --out")


_WORKER = {}


def _worker_setup() -> None:
    """Once per worker process: the rig's variant (kernels compiled by a
    worker's first task are reused by its later ones)."""
    if _WORKER.get("ready"):
        return
    from .rig import use_rig_variant

    use_rig_variant()
    _WORKER["ready"] = True


def _remove_temporaries(out, todo) -> None:
    """Removes the temporary folders of the tasks ``todo`` under ``out``:
    left by a killed worker, a full disk or Ctrl-C."""
    for t in todo:
        final = pathlib.Path(out) / t.key
        for stale in final.parent.glob(f".tmp-{final.name}-*"):
            shutil.rmtree(stale, ignore_errors=True)


def run_task(task: Task, settings: Settings, redo_mismatched: bool = False) -> dict:
    """Runs one task unless it is complete; returns its manifest. Raises
    Mismatch where its folder holds something else, unless ``redo_mismatched``."""
    ident = identity(task, settings)
    final = pathlib.Path(settings.out) / task.key
    done = complete(final, ident)
    if done:
        return done
    why = conflict(final, ident)
    if why and not redo_mismatched:
        raise _refusal(final, why)
    if table_digest(task.material) != task.table:
        raise RuntimeError(f"{task.material}: its contents changed since the job started; run it again")
    from . import __version__, rig as R

    _worker_setup()
    import drjit as dr
    import mitsuba as mi

    t0 = time.time()
    final.parent.mkdir(parents=True, exist_ok=True)
    _remove_temporaries(settings.out, [task])  # an earlier attempt's (a retry after its worker died)
    tmp = final.parent / f".tmp-{final.name}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        rig = R.Rig(task.material, plugin=settings.plugin, res=settings.res, band=task.band,
                    retardance_light=ident["retardance"], retardance_camera=ident["retardance"])
        thetas = np.array(ident.get("retarder_angles_deg", []))
        design = R.physical_design(thetas, (rig.retardance_light, rig.retardance_camera)) \
            if task.mode == "physical" else None  # refused before anything renders
        # Two independent halves of the samples (seeds 2s, 2s + 1): their mean
        # is the result, their difference measures its noise floor.
        half = max(1, settings.spp // 2)
        rec = R.record(rig, task.angle, thetas if design is not None else None)
        _, a = R.acquire_angle(rig, task.angle, task.mode, thetas, half, 2 * task.seed, rec)
        _, b = R.acquire_angle(rig, task.angle, task.mode, thetas, half, 2 * task.seed + 1, rec)
        arrays = {**a, **{k: (a[k] + b[k]) / 2 for k in ("m", "stack", "rendered")}}
        row = R.compare(arrays, task.angle, task.band, task.mode)
        inner = arrays["inner"]
        if inner.any():
            scale = float(np.abs(arrays["recorded_mueller"][inner][:, 0, 0]).mean())
            # The mean of two halves has a quarter of the variance of their difference.
            diff = (a["m"] - b["m"])[inner]
            row["mueller_noise_floor"] = float(np.mean(np.sqrt(np.mean(diff ** 2, axis=0)) / 2) / max(scale, 1e-30))
        files = R.write_outputs(str(tmp / "alpha"), arrays, row, {"material": pathlib.Path(task.material).name, **ident},
                                settings.figures)
        manifest = {
            "version": MANIFEST_VERSION, "task": dataclasses.asdict(task), "key": task.key, "seed": task.seed,
            "identity": ident,
            "design": None if design is None else {"k": len(thetas), "rank": design.rank,
                                                   "condition": design.condition},
            "versions": {"pbrdf_mitsuba": __version__, "mitsuba": mi.__version__, "drjit": dr.__version__},
            "outputs": {os.path.basename(f): _sha256(f) for f in files},
            "result": row, "seconds": time.time() - t0, "host": os.uname().nodename, "pid": os.getpid(),
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1))
        if final.exists():  # a damaged run of this task, or a mismatch the caller asked to replace
            shutil.rmtree(final)
        os.rename(tmp, final)
        return manifest
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def run_job(all_tasks, settings: Settings, workers: int = 0, scheduler: str | None = None,
            shard: tuple[int, int] = (0, 1), retries: int = 2, progress: bool = True,
            redo_mismatched: bool = False) -> list[dict]:
    """Runs this shard's tasks (``all_tasks[i::n]``) that are not complete:
    in this process (``workers`` 0), in that many worker processes
    supervised from this one, or on the Dask scheduler at ``scheduler``; a
    task whose worker dies is retried. Refuses, before running anything,
    tables that would share a folder (same file name, other contents) and
    task folders holding something else (Mismatch) unless
    ``redo_mismatched``. Returns the manifests of this shard's tasks; raises
    RuntimeError naming the tasks that failed."""
    if settings.figures:
        from .visualize import require_matplotlib

        require_matplotlib(" (or leave the figures out: --no-figures)")  # before any task renders
    # Absolute paths: workers elsewhere (Dask) resolve relative ones on their own working directory.
    settings = dataclasses.replace(settings, out=os.path.abspath(settings.out))
    unique = {}
    for t in all_tasks:
        t = dataclasses.replace(t, material=os.path.abspath(t.material))
        u = unique.setdefault(t.key, t)
        if u.table != t.table:
            raise ValueError(f"{u.material} and {t.material} have one file name and different contents: their "
                             f"tasks would share {pathlib.Path(settings.out) / t.key.split('/')[0]}; rename one")
    i, n = shard
    mine = list(unique.values())[i::n]
    _remove_temporaries(settings.out, mine)  # no one else runs this shard's tasks
    todo, conflicts = [], []
    for t in mine:
        final, ident = pathlib.Path(settings.out) / t.key, identity(t, settings)
        if not complete(final, ident):
            todo.append(t)
            why = conflict(final, ident)
            if why:
                conflicts.append((final, why))
    if conflicts and not redo_mismatched:
        raise _refusal(*conflicts[0], more=len(conflicts) - 1)
    bar = Progress(len(mine), "tasks", done=len(mine) - len(todo), always=True) if progress else None
    failed = {}
    call = functools.partial(run_task, settings=settings, redo_mismatched=redo_mismatched)
    run_calls(call, todo, workers, scheduler, retries, bar, failed,
              cleanup=lambda: _remove_temporaries(settings.out, todo))
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(mine)} tasks failed (run again to retry them): "
                           + "; ".join(f"{k}: {e}" for k, e in list(failed.items())[:5]))
    return [complete(pathlib.Path(settings.out) / t.key, identity(t, settings)) for t in mine]


def _mode(m) -> str:
    d = m.get("design")
    return m["task"]["mode"] + ("" if d is None else f" (K = {d['k']}, rank {d['rank']}, condition {d['condition']:.1f})")


def report(out, log: bool = False) -> pathlib.Path:
    """Rebuilds ``out/report.md`` and ``out/errors.svg`` (``log``: its error
    axis logarithmic) from the complete tasks' manifests under ``out``
    (partial tasks never count), one table per set of settings and versions."""
    from .rig import error_text

    out = pathlib.Path(out)
    mans = [m for m in (complete(p.parent) for p in sorted(out.glob(f"**/{MANIFEST}"))) if m]
    lines = [f"# Rig replica: {len(mans)} complete tasks", ""]
    if mans:
        lines += ["Each task renders two independent halves of its samples; the result is their mean, and its noise "
                  "floor the RMSE of their difference / 2 (relative to the recording's mean M00). Physical mode "
                  "states its design: K retarder settings, the rank (16 determines every Mueller entry) and the "
                  "condition number (the noise amplification).", ""]
    groups = {}
    for m in mans:
        i = m["identity"]
        groups.setdefault(f"{i['res']}² px, {i['spp']} spp, plugin {i['plugin']}; versions {m['versions']}",
                          []).append(m)
    for setup, group in sorted(groups.items()):
        lines += [f"{setup}:", "", "| material | band (nm) | mode | α (°) | pixels | images rel. RMSE | "
                  "Mueller RMSE / M00 | noise floor | worst entry | s |", "|---|---|---|---|---|---|---|---|---|---|"]
        for m in sorted(group, key=lambda m: (m["task"]["material"], m["task"]["band"], m["task"]["mode"],
                                              m["task"]["angle"])):
            r, t = m["result"], m["task"]
            worst = "–" if r["worst_entry"] is None else f"M{r['worst_entry'][0]}{r['worst_entry'][1]}"
            lines.append(f"| {pathlib.Path(t['material']).stem} | {t['band']:g} | {_mode(m)} | {t['angle']:g} | "
                         f"{r['pixels']} | {error_text(r, 'image_rel_rmse')} | {error_text(r, 'mueller_rmse_over_m00')} | "
                         f"{error_text(r, 'mueller_noise_floor')} | {worst} | {m['seconds']:.1f} |")
        lines.append("")
    ranked = sorted((m for m in mans if m["result"]["mueller_rmse_over_m00"] is not None),
                    key=lambda m: -m["result"]["mueller_rmse_over_m00"] / max(m["result"].get("mueller_noise_floor")
                                                                               or 1e-30, 1e-30))
    if ranked:
        lines += ["Worst tasks (Mueller error over noise floor):", ""]
        for m in ranked[:5]:
            r = m["result"]
            lines.append(f"- `{m['key']}`: {error_text(r, 'mueller_rmse_over_m00')} "
                         f"({r['mueller_rmse_over_m00'] / max(r.get('mueller_noise_floor') or 1e-30, 1e-30):.1f}× "
                         "the noise floor)")
    (out / "report.md").write_text("\n".join(lines).rstrip("\n") + "\n")
    _error_plot(mans, out / "errors.svg", log)
    return out / "report.md"


SVG_FONT = 12  # px
SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def text_width(text: str, size: float = SVG_FONT) -> float:
    """A bound on the width of ``text`` in a sans-serif font (0.6 em per
    character: more than the average of wide and narrow glyphs)."""
    return 0.6 * size * len(text)


def _nice(x: float) -> float:
    """The smallest 1, 2, 2.5 or 5 × 10ᵏ at least ``x``."""
    e = 10.0 ** np.floor(np.log10(x))
    return next(f * e for f in (1, 2, 2.5, 5, 10) if f * e >= x * (1 - 1e-12))


def _error_plot(mans, path, log: bool = False) -> None:
    """The Mueller error (solid, with dots) and its noise floor (dashed)
    against the light angle, one colour per (material, band, mode), as SVG
    written by hand (the report needs no plotting library). Margins are
    sized from the labels (``text_width``), so that none is clipped;
    ``log``: a logarithmic error axis (for errors that span decades)."""
    from xml.sax.saxutils import escape

    series = {}
    for m in mans:
        r = m["result"]
        if r["mueller_rmse_over_m00"] is not None:
            key = (pathlib.Path(m["task"]["material"]).stem, m["task"]["band"], m["task"]["mode"])
            series.setdefault(key, []).append((m["task"]["angle"], r["mueller_rmse_over_m00"],
                                               r.get("mueller_noise_floor")))
    values = [v for pts in series.values() for p in pts for v in p[1:] if v is not None and v > 0]
    log = log and bool(values)
    shown = lambda v: v is not None and (v > 0 or not log)  # noqa: E731
    if log:
        lo, hi = int(np.floor(np.log10(min(values)))), int(np.ceil(np.log10(max(values))))
        hi += hi == lo
        ticks = [(10.0 ** k, f"10{str(k).translate(SUPERSCRIPT)}") for k in range(lo, hi + 1)]
        frac = lambda v: (np.log10(v) - lo) / (hi - lo)  # noqa: E731
    else:
        step = _nice(max(values + [1e-6]) / 4)
        ticks = [(k * step, f"{k * step:.3g}") for k in range(int(np.ceil(max(values + [1e-6]) / step - 1e-9)) + 1)]
        frac = lambda v: v / ticks[-1][0]  # noqa: E731
    labels = {key: f"{key[0]}, {key[1]:g} nm, {key[2]} mode" for key in series}
    title = "Rig replica: reconstructed against recorded Mueller images"
    subtitle = "dots, solid: Mueller RMSE / mean M₀₀ over fully lit pixels; dashed: its noise floor"
    ylabel = "Mueller RMSE / mean M₀₀" + (" (log scale)" if log else "")
    plot_w, plot_h, f = 540, 300, SVG_FONT
    left = round(12 + f + 10 + max(text_width(t) for _, t in ticks) + 8, 1)
    legend = max([text_width(t) for t in labels.values()] + [0]) + 40
    top, bottom = 12 + 16 + 8 + f + 16, f + 12 + f + 14
    w = max(left + plot_w + 16 + legend, text_width(title, 15) + 24, text_width(subtitle) + 24)
    h = top + plot_h + bottom
    x = lambda a: left + plot_w * a / 180  # noqa: E731
    y = lambda v: top + plot_h * (1 - frac(v))  # noqa: E731
    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0f}" height="{h:.0f}" font-family="sans-serif" '
           f'font-size="{f}">', f'<rect width="{w:.0f}" height="{h:.0f}" fill="white"/>',
           f'<text x="{w / 2:.1f}" y="{12 + 15}" text-anchor="middle" font-size="15">{title}</text>',
           f'<text x="{w / 2:.1f}" y="{12 + 16 + 8 + f}" text-anchor="middle">{subtitle}</text>']
    for v, t in ticks:
        svg += [f'<line x1="{left}" y1="{y(v):.1f}" x2="{left + plot_w}" y2="{y(v):.1f}" stroke="#ddd"/>',
                f'<text x="{left - 6:.1f}" y="{y(v) + f / 3:.1f}" text-anchor="end">{t}</text>']
    for a in range(0, 181, 30):
        svg.append(f'<text x="{x(a):.1f}" y="{top + plot_h + 4 + f}" text-anchor="middle">{a}</text>')
    svg += [f'<rect x="{left}" y="{top}" width="{plot_w}" height="{plot_h}" fill="none" stroke="black"/>',
            f'<text x="{left + plot_w / 2:.1f}" y="{h - 10:.1f}" text-anchor="middle">light angle α (°) from the '
            'camera</text>',
            f'<text x="{12 + f:.1f}" y="{top + plot_h / 2:.1f}" transform="rotate(-90 {12 + f:.1f} '
            f'{top + plot_h / 2:.1f})" text-anchor="middle">{ylabel}</text>']
    if not series:
        svg.append(f'<text x="{left + plot_w / 2:.1f}" y="{top + plot_h / 2:.1f}" text-anchor="middle">no complete '
                   'task with fully lit pixels</text>')
    colours = ["#1f77b4", "#2ca02c", "#d4a000", "#d62728", "#9467bd", "#8c564b", "#17becf"]
    for c, (key, pts) in enumerate(sorted(series.items())):
        pts.sort()
        col = colours[c % len(colours)]
        for k, dash in ((1, ""), (2, ' stroke-dasharray="5 3"')):
            d = " ".join(f"{x(p[0]):.1f},{y(p[k]):.1f}" for p in pts if shown(p[k]))
            svg.append(f'<polyline points="{d}" fill="none" stroke="{col}"{dash}/>')
        svg += [f'<circle cx="{x(p[0]):.1f}" cy="{y(p[1]):.1f}" r="2.5" fill="{col}"/>' for p in pts if shown(p[1])]
        ly = top + 8 + 18 * c
        lx = left + plot_w + 16
        svg += [f'<line x1="{lx}" y1="{ly}" x2="{lx + 24}" y2="{ly}" stroke="{col}"/>',
                f'<circle cx="{lx + 12}" cy="{ly}" r="2.5" fill="{col}"/>',
                f'<text x="{lx + 30}" y="{ly + f / 3:.1f}" fill="{col}">{escape(labels[key])}</text>']
    path.write_text("\n".join(svg + ["</svg>"]) + "\n")
