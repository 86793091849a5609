"""The acquisition as a job: its settings, its independent chunks (θd nodes,
each needing only the photographs near its θd), the capture's identity, and
the parts each chunk writes atomically under ``OUT.parts/`` so that a run
resumes where a killed one stopped (``jobs.run_calls`` runs the chunks:
worker processes, Dask, or one shard of a job array).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib

import numpy as np

from .. import calibration, jobs
from .. import capture as cap
from .backward import tabulate_nodes
from .photos import Photos

PARTS_VERSION = 7


@dataclasses.dataclass(frozen=True)
class Settings:
    """What a tabulation's result depends on besides the capture."""

    grids: tuple  # (φd, θd, θh) node arrays in radians, as tuples
    bands: tuple
    jitter: int = 10  # lookups per entry; 1: the node itself
    seed: int = 0
    offsets: tuple = (0.0, 0.0, 0.0, 0.0)  # optics angle offsets, degrees (calibration)
    intensity: tuple = ()  # per band light intensity (calibration); () = the capture's
    center: tuple = ()  # sphere centre (calibration); () = the capture's
    lights: tuple = ()  # (id, position) pairs replacing the capture's (calibration)
    # (band, generator (20,), analyzer (20,), light polarizer, camera polarizer): the calibrated
    # polarimeter (in the camera's frames), used instead of the ideal elements and their offsets
    polarimeter: tuple = ()
    registration: tuple = ()  # (image file, homography's 9 floats) pairs replacing the capture's (calibration)

    @classmethod
    def optics_of(cls, model) -> dict:
        """The fields that hold ``calibration.optics_model``'s result."""
        if not isinstance(model, dict):
            return {"offsets": tuple(float(x) for x in model)}
        return {"polarimeter": tuple((b, tuple(p.generator.ravel()), tuple(p.analyzer.ravel()), p.light_polarizer_deg,
                                      p.camera_polarizer_deg) for b, p in model.items())}

    def optics(self):
        """What the design rows are made from (``photos.optics_rows``' ``optics``)."""
        from ..polarimetry import Polarimeter

        if not self.polarimeter:
            return self.offsets
        return {b: Polarimeter(np.reshape(g, (4, 5)), np.reshape(a, (4, 5)), pl, pc)
                for b, g, a, pl, pc in self.polarimeter}

    def ident(self) -> dict:
        return {k: (list(map(list, v)) if k in ("grids", "lights") else list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}


@dataclasses.dataclass(frozen=True)
class Chunk:
    capture: str
    settings: Settings
    theta_d: tuple  # node indices
    parts: str  # folder of the parts
    digest: str  # the capture's identity when the acquisition started (``capture_digest``)
    file_digest: str = ""  # capture.json's bytes' SHA-256 then: what a chunk checks (one read, no per-image stat)

    @property
    def key(self) -> str:
        return f"theta_d{self.theta_d[0]:03d}-{self.theta_d[-1]:03d}"

    @property
    def path(self) -> pathlib.Path:
        return pathlib.Path(self.parts) / f"{self.key}.npz"

    @property
    def ident(self) -> str:
        return json.dumps({"version": PARTS_VERSION, "capture": self.digest, "settings": self.settings.ident(),
                           "theta_d": list(self.theta_d)}, sort_keys=True)


def capture_digest(c: cap.Capture) -> str:
    """The capture's identity: its file's bytes and every image's and
    exclusion mask's size, modification and status-change times and inode. The status-change time
    moves with any write to a file and no tool can set it back, so an image
    rewritten in place (even with its size and modification time kept)
    changes the identity; a copied capture is a new one."""
    h = hashlib.sha256(c.path.read_bytes())
    masks = sorted({str(f) for f in c.exclude.values()} | {str(c.folder / im.exclude) for im in c.images if im.exclude})
    for f in [str(c.folder / im.file) for im in c.images] + masks:  # the photographs, then the exclusion masks
        st = os.stat(f)
        h.update(f"{f}:{st.st_size}:{st.st_mtime_ns}:{st.st_ctime_ns}:{st.st_ino}".encode())
    return h.hexdigest()


def part_done(chunk: Chunk) -> bool:
    try:
        with np.load(chunk.path) as z:
            return str(z["ident"]) == chunk.ident
    except (OSError, KeyError, ValueError, EOFError):
        return False


@dataclasses.dataclass(frozen=True)
class Light:
    """One light position's solve (every band's per-pixel Mueller matrices),
    stored under the parts for the chunks that ask for it (``Photos``)."""

    capture: str
    settings: Settings
    light: str
    parts: str
    digest: str
    file_digest: str = ""

    @property
    def key(self) -> str:
        return f"light {self.light}"


def solve_identity(digest: str, settings: Settings) -> str:
    """What a light's stored solve depends on: the capture and the settings but the grid's and the lookups'."""
    ident = {k: v for k, v in settings.ident().items() if k not in ("grids", "jitter", "seed")}
    return json.dumps({"version": PARTS_VERSION, "capture": digest, "settings": ident}, sort_keys=True)


_PHOTOS: dict = {}


def _photos(c: cap.Capture, job) -> Photos:
    """This process's Mueller images for the job's (a ``Chunk``'s or a
    ``Light``'s) capture, at its identity when the run started, and
    settings: each light's solved once and stored under the parts
    (``Photos``' store), shared by every worker and shard (two that ask for
    a light at once may both solve it; either's result serves). Another
    capture or settings start afresh."""
    identity = solve_identity(job.digest, job.settings)
    key = (identity, job.parts)
    if key not in _PHOTOS:
        _PHOTOS.clear()
        center = np.asarray(job.settings.center) if job.settings.center else c.sphere_center
        _PHOTOS[key] = Photos(c, job.settings, center, pathlib.Path(job.parts) / "lights", identity)
    return _PHOTOS[key]


def _capture(job) -> cap.Capture:
    """The job's capture as the run's start found it: capture.json's bytes
    checked (the run checked its images; one gone fails its read), the
    calibrated lights and registration applied."""
    c = cap.load(job.capture, check_files=False)
    if hashlib.sha256(c.path.read_bytes()).hexdigest() != job.file_digest:
        raise cap.CaptureError(f"{c.path}: the capture changed while it was being acquired; run again")
    c.lights.update({k: np.asarray(v, np.float64) for k, v in job.settings.lights})
    calibration.apply_registration(c, job.settings.registration)
    return c


def run_light(job: Light) -> str:
    """Solves and stores one light's Mueller images (none if stored already)."""
    _photos(_capture(job), job).get(job.light)
    return job.key


def run_chunk(chunk: Chunk) -> str:
    """Tabulates one chunk of θd nodes and writes its part (raw medians,
    their standard errors, counts, the entries the photographs see, stats)
    atomically; skips a part already written with the same identity."""
    if part_done(chunk):
        return str(chunk.path)
    c = _capture(chunk)
    m, se, count, seen, stats = tabulate_nodes(c, chunk.settings, chunk.theta_d, _photos(c, chunk))
    stats["peak_memory_bytes"] = jobs.peak_memory()  # this worker's, so far
    tmp = chunk.path.with_name(f".tmp-{chunk.path.stem}-{os.getpid()}.npz")
    np.savez(tmp, m=m, stderr=se, count=count, seen=seen, stats=np.array(json.dumps(stats)), ident=np.array(chunk.ident))
    os.replace(tmp, chunk.path)
    return str(chunk.path)


def light_solves(capture_path, settings: Settings, parts, digest: str, ids) -> list[Light]:
    """The acquisition's light solves, one per light position ``ids``."""
    path = pathlib.Path(capture_path).resolve()
    file_digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return [Light(str(path), settings, lid, str(pathlib.Path(parts).resolve()), digest, file_digest) for lid in ids]


def chunks(capture_path, settings: Settings, parts, per_chunk: int, digest: str) -> list[Chunk]:
    """The tabulation's independent chunks: ``per_chunk`` θd nodes each.
    The capture's identity is computed once per run (``digest``, passed
    in); a chunk checks only capture.json's bytes, and the run checks the
    whole identity again once its chunks are done (``acquire``)."""
    n = len(settings.grids[1])
    path = pathlib.Path(capture_path).resolve()
    file_digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return [Chunk(str(path), settings, tuple(range(i, min(i + per_chunk, n))), str(pathlib.Path(parts).resolve()),
                  digest, file_digest) for i in range(0, n, per_chunk)]


def assemble(all_chunks, settings: Settings):
    """From the chunks' parts: the raw table (Nφ, Nθd, Nθh, bands, 4, 4),
    its standard errors, its counts, the entries the photographs see, and
    the chunks' stats (``backward.tabulate_nodes``') combined."""
    shape = tuple(len(g) for g in settings.grids)
    m = np.full(shape + (len(settings.bands), 4, 4), np.nan, np.float32)
    se = np.full_like(m, np.nan)
    count = np.zeros(shape, np.uint16)
    seen = np.zeros(shape, bool)
    per_photo = ("saturated", "fit", "residual", "negative", "alike")
    stats = {"rejected": 0, "peak_memory_bytes": 0, **{k: {} for k in per_photo}}
    for ch in all_chunks:
        if not part_done(ch):
            raise RuntimeError(f"{ch.path}: missing or made from another capture or settings; run again")
        with np.load(ch.path) as z:
            m[:, list(ch.theta_d)] = z["m"]
            se[:, list(ch.theta_d)] = z["stderr"]
            count[:, list(ch.theta_d)] = z["count"]
            seen[:, list(ch.theta_d)] = z["seen"]
            part = json.loads(str(z["stats"]))
        stats["rejected"] += part["rejected"]
        stats["peak_memory_bytes"] = max(stats["peak_memory_bytes"], part["peak_memory_bytes"])
        for k in per_photo:  # a light's is the same in every chunk that uses it
            stats[k].update(part[k])
    for k in per_photo:
        stats[k] = dict(sorted(stats[k].items()))
    return m, se, count, seen, stats
