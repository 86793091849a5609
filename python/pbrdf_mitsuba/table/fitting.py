"""Fitting the analytic pBRDF models to a measured table (the paper's
Fig. 13): per band, Levenberg–Marquardt on all 16 entries of every measured
bin, weighted by the solid angle it stands for and cosθi·cosθo (what a
render sees), from a few starting roughnesses, inside each parameter's range
(``models.ranges``): steps are clipped to it, so the model is never
evaluated where its numerics fail, and a parameter the range stops is held
at its bound and reported there. The errors reported are root-mean-square
per entry with the same weights, relative to the weighted RMS of the
measured M00. The standard errors are least squares' at the solution
(``_standard_errors``): they treat the misfit as independent noise, so
where the model cannot follow the table they are a lower bound; they say
which parameters the data pin down."""

from __future__ import annotations

import numpy as np

from ..geometry import rusinkiewicz_directions
from . import models


def _jacobian(residual, p, r, hi):
    """Forward differences, stepping backward from an upper bound so that
    every evaluation stays in range."""
    jac = np.empty((r.size, p.size))
    for i in range(p.size):
        h = 1e-6 * max(1.0, abs(p[i]))
        h = -h if p[i] + h > hi[i] else h
        q = p.copy()
        q[i] += h
        jac[:, i] = (residual(q) - r) / h
    return jac


def _lm(residual, p0, lo, hi, iterations: int = 100):
    """Levenberg–Marquardt in the box [lo, hi]: each step is clipped to it,
    and a parameter at a bound that the gradient pushes outward is held
    there for the step, so that the others still move. Returns the
    parameters, the cost, whether it converged (no step lowers the cost, or
    the last lowered it by less than 1e-10 of itself) and the iterations."""
    p = np.clip(np.asarray(p0, float), lo, hi)
    r = residual(p)
    cost, lam = r @ r, 1e-3
    for it in range(1, iterations + 1):
        jac = _jacobian(residual, p, r, hi)
        g, a = jac.T @ r, jac.T @ jac
        free = ~(((p <= lo) & (g > 0)) | ((p >= hi) & (g < 0)))
        af = a[np.ix_(free, free)]
        while lam < 1e10:
            step = np.zeros_like(p)
            step[free] = np.linalg.solve(af + lam * np.diag(np.diag(af) + 1e-12), -g[free])
            p_new = np.clip(p + step, lo, hi)
            r_new = residual(p_new)
            c_new = r_new @ r_new
            if np.isfinite(c_new) and c_new < cost:
                break
            lam *= 10
        else:
            return p, cost, True, it
        rel = (cost - c_new) / cost
        p, r, cost, lam = p_new, r_new, c_new, max(lam / 10, 1e-9)
        if rel < 1e-10:
            return p, cost, True, it
    return p, cost, False, iterations


def _standard_errors(jac, r, free):
    """Standard errors of the ``free`` parameters by least squares' sandwich
    estimate, A⁻¹·(Σ rᵢ²·jᵢ·jᵢᵀ)·A⁻¹ with A = JᵀJ, which lets each residual
    have its own variance (the weights are not the noise's); None for one the
    residuals do not depend on, or for all when their combinations are not
    determined (A singular on the correlation scale)."""
    j = jac[:, free]
    d = np.sqrt((j * j).sum(0))
    out = np.full(j.shape[1], np.nan)
    ok = d > 0
    js = j[:, ok] / d[ok]
    a = js.T @ js
    if ok.any() and np.linalg.cond(a) < 1e12:
        ai = np.linalg.inv(a)
        b = (js * r[:, None] ** 2).T @ js
        n = len(r)
        out[ok] = np.sqrt(np.diag(ai @ b @ ai) * n / max(n - js.shape[1], 1)) / d[ok]
    return [None if np.isnan(x) else float(x) for x in out]


def fit_band(model: str, t, band_index: int, fixed: dict | None = None, conductor: bool = False,
             max_bins: int = 50_000) -> dict:
    """Fits ``model`` to band ``band_index`` of table ``t``, holding
    ``fixed`` parameters; ``hyde2009`` is a dielectric (k = 0) unless
    ``conductor``. Tables with more measured bins than ``max_bins`` are fitted
    on a fixed random subset of that many (the error is reported on all).
    Besides the parameters: those left at a bound of their range, the
    standard errors of the others, and whether the best start converged."""
    fn, names = models.MODELS[model]
    if conductor and model != "hyde2009":
        raise ValueError(f"--conductor: {model} is a dielectric model; only hyde2009 has a k to fit")
    fixed = dict(fixed or {})
    if model == "hyde2009" and not conductor:
        fixed.setdefault("k", 0.0)
    fixed = models.check_parameters(model, fixed, f"{t.path}: --fix", True if conductor else None)
    box = models.ranges(model, conductor or fixed.get("k", 0.0) > 0)
    free = [n for n in names if n not in fixed]
    lo, hi = np.array([box[n][0] for n in free]), np.array([box[n][1] for n in free])
    phi_d, theta_d, theta_h = models.grid_nodes(t.grids)
    a, b = rusinkiewicz_directions(phi_d, theta_d, theta_h)
    meas = t.m[..., band_index, :, :].reshape(-1, 4, 4).astype(np.float64)
    # Each bin weighs the solid angle of direction pairs it stands for
    # (dωi·dωo ∝ sinθh·sinθd·cosθd·dθh·dθd·dφd, with the node's cell widths),
    # so the fit does not depend on the grid's resolution or its θh mapping,
    # times cosθi·cosθo (what a render sees).
    widths = np.meshgrid(*[np.gradient(np.asarray(g, np.float64)) for g in t.grids[:3]], indexing="ij")
    measure = np.prod([w.ravel() for w in widths], axis=0) * np.sin(theta_h) * np.sin(theta_d) * np.cos(theta_d)
    ok = np.isfinite(meas).all((1, 2)) & ~(meas == 0).all((1, 2)) & (a[2] > 0) & (b[2] > 0)
    ok &= measure > 0
    if not ok.any():
        raise ValueError(f"{t.path}: no measured bin at {t.bands[band_index]:g} nm to fit")
    a_all, b_all, meas_all = a[:, ok], b[:, ok], meas[ok]
    pick = np.sort(np.random.default_rng(0).choice(ok.sum(), max_bins, replace=False)) if ok.sum() > max_bins else slice(None)
    a, b, meas = a_all[:, pick], b_all[:, pick], meas_all[pick]
    w_all = a_all[2] * b_all[2] * measure[ok]  # squared weights
    w_all = w_all / w_all.mean()
    w = np.sqrt(w_all[pick])[:, None, None]
    scale = np.sqrt(np.sum(w_all * meas_all[:, 0, 0] ** 2) / w_all.sum())

    def params(p):
        return {**fixed, **dict(zip(free, map(float, p)))}

    def residual(p):
        return ((fn(a, b, **params(p)) - meas) * w / scale).ravel()

    best = None
    for alpha0 in (0.05, 0.15, 0.4):
        start = {**models.DEFAULTS[model], "ks": 0.2, "alpha": alpha0, "k": 0.5, "rho_v": 0.05,
                 "rho_d": np.pi * float(np.median(meas[:, 0, 0]))}
        run = _lm(residual, [start[n] for n in free], lo, hi)
        if best is None or run[1] < best[1]:
            best = run
    p, _, converged, iterations = best
    at_bound = {n: "lower" if x <= lo[i] else "upper" for i, (n, x) in enumerate(zip(free, p)) if x <= lo[i] or x >= hi[i]}
    inside = [n for n in free if n not in at_bound]
    r = residual(p)
    errors = dict(zip(inside, _standard_errors(_jacobian(residual, p, r, hi), r, np.isin(free, inside))))
    q = params(p)
    sq = np.zeros((4, 4))
    step = 1 << 18
    for c in range(0, meas_all.shape[0], step):  # the error on every measured bin, weighted as fitted
        e = fn(a_all[:, c:c + step], b_all[:, c:c + step], **q) - meas_all[c:c + step]
        sq += (w_all[c:c + step, None, None] * e ** 2).sum(0)
    sq /= w_all.sum()
    rmse = np.sqrt(sq) / scale
    return {"band": float(t.bands[band_index]), "parameters": q, "fixed": sorted(fixed),
            "ranges": {n: list(box[n]) for n in free}, "at_bound": at_bound,
            "standard_errors": {n: errors.get(n) for n in free},
            "converged": bool(converged), "iterations": int(iterations),
            "bins": int(ok.sum()), "bins_fitted": int(a.shape[1]),
            "relative_rmse_per_entry": rmse.round(6).tolist(),
            "relative_rmse": float(np.sqrt(sq.mean()) / scale)}
