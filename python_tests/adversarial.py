"""Queries for the numerical stress suite: random direction pairs mixed with
the configurations where lookups break — near θh = 0, θd = 0 and φd = ±π,
grazing, denormal, non-normalized, NaN and ±Inf — and the checks every
output must pass. One generator for all variant families (the scalar C++
harness reads the same queries from a file)."""

from __future__ import annotations

import numpy as np

KINDS = ("random", "mirror", "retro", "phi_seam", "grazing", "denormal", "scaled", "nan", "inf", "exact")


def _unit(v):
    return v / np.linalg.norm(v, axis=0)


def _hemi(rng, n):
    v = rng.normal(size=(3, n))
    v[2] = np.abs(v[2])
    return _unit(v)


def _rotate(v, axis, angle):
    """Rodrigues rotation of the columns of v about unit axes by angles."""
    c, s = np.cos(angle), np.sin(angle)
    return v * c + np.cross(axis.T, v.T).T * s + axis * np.sum(axis * v, axis=0) * (1 - c)


def _perpendicular(rng, w):
    a = np.cross(w.T, rng.normal(size=w.shape).T).T
    return _unit(a)


def _tiny(rng, n):
    """Angles from 1e-9 to 1e-3 rad, log-uniform, either sign."""
    return rng.choice([-1, 1], n) * 10 ** rng.uniform(-9, -3, n)


def queries(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """n queries: wi, wo (3, n), sample1 (n), sample2 (2, n), wavelengths (4, n),
    float32; ``kind`` (n) indexes KINDS."""
    rng = np.random.default_rng(seed)
    kind = np.arange(n) % len(KINDS)
    wi, wo = rng.normal(size=(3, n)), rng.normal(size=(3, n))  # "random": the whole sphere

    def pick(k):
        return np.flatnonzero(kind == KINDS.index(k))

    i = pick("mirror")  # h within a tiny angle of the normal
    wi[:, i] = _hemi(rng, len(i))
    m = wi[:, i] * np.array([[-1], [-1], [1]])
    wo[:, i] = _rotate(m, _perpendicular(rng, m), _tiny(rng, len(i)))
    i = pick("retro")  # wi within a tiny angle of wo (θd ≈ 0)
    wi[:, i] = _hemi(rng, len(i))
    wo[:, i] = _rotate(wi[:, i], _perpendicular(rng, wi[:, i]), _tiny(rng, len(i)))
    i = pick("phi_seam")  # the plane of wi and wo contains the normal (φd ≈ ±π or 0)
    wi[:, i] = _hemi(rng, len(i))
    az = np.arctan2(wi[1, i], wi[0, i]) + np.pi + _tiny(rng, len(i))
    th = rng.uniform(0, np.pi / 2, len(i))
    wo[:, i] = np.stack([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)])
    i = pick("grazing")
    wi[:, i], wo[:, i] = _hemi(rng, len(i)), _hemi(rng, len(i))
    z = rng.choice([0.0, 1e-7, -1e-7, 1e-30, 1e-4, 1e-45], size=(2, len(i)))
    wi[2, i], wo[2, i] = z
    i = pick("denormal")  # components below the normal float range
    wi[:, i], wo[:, i] = _hemi(rng, len(i)), _hemi(rng, len(i))
    scale = rng.choice([1e-39, 1e-42, 1e-45, 1.0], size=(2, 3, len(i)))
    wi[:, i] *= scale[0]
    wo[:, i] *= scale[1]
    i = pick("scaled")  # not normalized
    wi[:, i] = _hemi(rng, len(i)) * 10 ** rng.uniform(-30, 30, len(i))
    wo[:, i] = _hemi(rng, len(i)) * 10 ** rng.uniform(-30, 30, len(i))
    i = pick("nan")
    wi[:, i], wo[:, i] = _hemi(rng, len(i)), _hemi(rng, len(i))
    wi[rng.integers(0, 3, len(i)), i] = np.nan
    wo[rng.integers(0, 3, len(i))[::2], i[::2]] = np.nan
    i = pick("inf")
    wi[:, i], wo[:, i] = _hemi(rng, len(i)), _hemi(rng, len(i))
    wi[rng.integers(0, 3, len(i)), i] = rng.choice([np.inf, -np.inf], len(i))
    wo[rng.integers(0, 3, len(i))[1::2], i[1::2]] = np.inf
    i = pick("exact")  # h = n, wi = wo and the normal itself, exactly
    choice = rng.integers(0, 3, len(i))
    w = _hemi(rng, len(i))
    wi[:, i] = np.where(choice == 2, np.array([[0.0], [0.0], [1.0]]), w)
    wo[:, i] = np.where(choice == 0, w * np.array([[-1], [-1], [1]]), wi[:, i])

    s1 = rng.uniform(size=n)
    s2 = rng.uniform(size=(2, n))
    edge = rng.uniform(size=n) < 0.05
    s1[edge] = rng.choice([0.0, 0.1, np.nextafter(np.float32(1), np.float32(0)), np.nan], edge.sum())
    s2[:, edge] = rng.choice([0.0, 0.5, np.nextafter(np.float32(1), np.float32(0)), 1.0], (2, edge.sum()))
    wl = rng.uniform(380, 720, size=(4, n))
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    return {"wi": f32(wi), "wo": f32(wo), "sample1": f32(s1), "sample2": f32(s2), "wavelengths": f32(wl),
            "kind": kind}


def write(path, q) -> None:
    """The harness's query file: uint64 n, then the float32 columns."""
    n = q["wi"].shape[1]
    with open(path, "wb") as f:
        f.write(np.uint64(n).tobytes())
        for k in ("wi", "wo", "sample1", "sample2", "wavelengths"):
            f.write(np.ascontiguousarray(q[k], np.float32).tobytes())


def _upper(w):
    """Directions strictly above the horizon once normalized (what the BSDF may
    reflect into); NaN, ±Inf and zero vectors are not."""
    with np.errstate(invalid="ignore", over="ignore"):
        w64 = w.astype(np.float64)
        finite = np.isfinite(w64).all(axis=0) & (np.abs(w64).max(axis=0) > 0)
        return finite & (w64[2] > 0)


def failures(q, eval_sum, pdf, sample_pdf, sample_weight_sum, sample_wo_norm) -> dict[str, np.ndarray]:
    """Indices of queries that break a rule: every output finite, pdf ≥ 0,
    eval and pdf zero unless both directions lie above the horizon, sampling
    from an invalid wi fails (pdf 0, weight 0), a sample with pdf 0 has weight
    0, and a sampled direction with pdf > 0 is a unit vector above the
    horizon (its weight is then value/pdf, checked by the parity tests)."""
    valid = _upper(q["wi"]) & _upper(q["wo"])
    wi_ok = _upper(q["wi"])
    bad = {
        "eval not finite": ~np.isfinite(eval_sum),
        "pdf not finite or negative": ~(np.isfinite(pdf) & (pdf >= 0)),
        "eval nonzero below the horizon or for invalid input": ~valid & (eval_sum != 0),
        "pdf nonzero below the horizon or for invalid input": ~valid & (pdf != 0),
        "sampled pdf not finite or negative": ~(np.isfinite(sample_pdf) & (sample_pdf >= 0)),
        "sample weight not finite": ~np.isfinite(sample_weight_sum),
        "sample from an invalid wi did not fail": ~wi_ok & ((sample_pdf != 0) | (sample_weight_sum != 0)),
        "failed sample with nonzero weight": (sample_pdf == 0) & (sample_weight_sum != 0),
        "sampled direction not unit": (sample_pdf > 0) & ~(np.abs(sample_wo_norm - 1) < 1e-5),
    }
    return {k: np.flatnonzero(v) for k, v in bad.items() if v.any()}
