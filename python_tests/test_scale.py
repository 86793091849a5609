"""The paper's image size on CI's machine: 2448 × 2048 captures (the
sphere 1 680 px across, two lights, the paper's 36 settings, one band)
through ``calibrate sphere``, ``radiometric`` and ``optics`` and through
``acquire``, each in its own process as a lab runs them. The sphere's
centre, the light's intensity and the optics' offsets (of a gold sphere
photographed through turned optics, in two worker processes) come back, the
measured entries are the Lambertian reference's (M00 = ρ/π, no
polarization), and each step's peak memory, as its result reports it,
stays under 4 GiB per process: the paper's capture (147 lights, 5 bands)
needs no more per worker, since a worker holds the photographs of one
light at a time (bench/results.md §10f measures it at three sizes against
the version before)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from pbrdf_mitsuba import tensor_file
from synthetic import paper_capture

GIB = 2 ** 30
ALBEDO = 0.9


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    d = tmp_path_factory.mktemp("paper")
    _, intensity = paper_capture(d / "capture", (2448, 2048), 0.82 * 2048, (70.0, 110.0), albedo=ALBEDO,
                                 silhouette=True)
    return d, intensity


def _run(*args) -> dict:
    r = subprocess.run([sys.executable, "-m", *args, "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(next(line for line in r.stdout.splitlines() if line.startswith("{")))


def test_the_paper_image_size_calibrates_and_acquires_in_bounded_memory(paper):
    d, intensity = paper
    cal = d / "cal.json"
    # From the silhouette: the centre within a binary edge's precision (at 40 radii, 0.1 px of the apparent
    # radius is 0.005 radii in depth); the steps below take the capture's own centre.
    r = _run("pbrdf_mitsuba.calibrate", "sphere", str(d / "capture"), "--out", str(d / "sphere.json"))
    assert np.abs(r["sphere_center"]).max() < 0.01 and r["peak_memory_bytes"] < 4 * GIB, r
    r = _run("pbrdf_mitsuba.calibrate", "radiometric", str(d / "capture"), "--albedo", str(ALBEDO), "--out", str(cal))
    assert abs(r["intensity"]["550"] / intensity - 1) < 1e-3, r
    assert r["peak_memory_bytes"] < 4 * GIB, r["peak_memory_bytes"] / GIB
    rep = _run("pbrdf_mitsuba.acquire", str(d / "capture"), "--out", str(d / "t.pbsdf"), "--calibration", str(cal),
               "--no-fill")
    assert rep["peak_memory_bytes"] < 4 * GIB, rep["peak_memory_bytes"] / GIB
    t = tensor_file.read(d / "t_raw.pbsdf")
    m, count = t["M"][..., 0, :, :], t["count"]
    ok = (count > 0) & np.isfinite(m).all((-1, -2))
    assert ok.sum() > 20000, ok.sum()
    # Bilinear lookups in the photographs: a Lambertian image is not linear in the pixels, least near the
    # terminator, where it goes to zero (measured: 0.18 % at the 99.9th percentile, 1.5 % at most).
    err = np.abs(m[ok][:, 0, 0] / (ALBEDO / np.pi) - 1)
    assert np.percentile(err, 99.9) < 5e-3 and err.max() < 0.03, (np.percentile(err, 99.9), err.max())
    assert np.abs(m[ok].reshape(-1, 16)[:, 1:]).max() < 2e-3 * ALBEDO / np.pi



def test_the_optics_calibrate_at_the_paper_image_size_in_workers(tmp_path):
    """A gold sphere photographed through optics turned by OFFSETS, at
    2448 × 2048: ``calibrate optics`` in two worker processes recovers each
    offset within 0.2°, each worker under 4 GiB."""
    offsets = (1.5, -1.0, 1.5, 0.5)
    paper_capture(tmp_path / "gold", (2448, 2048), 0.82 * 2048, (86.0, 90.0), material="gold", offsets=offsets)
    r = _run("pbrdf_mitsuba.calibrate", "optics", str(tmp_path / "gold"), "--workers", "2", "--out",
             str(tmp_path / "cal.json"))
    assert np.abs(np.subtract(r["offsets_deg"], offsets)).max() < 0.2, r["offsets_deg"]
    assert 0 < r["peak_memory_bytes"] < 4 * GIB, r["peak_memory_bytes"] / GIB
