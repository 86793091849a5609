"""Fitting the analytic pBRDF models to a measured table (the paper's
Fig. 13): per band, Levenberg–Marquardt on all 16 entries of every measured
bin, weighted by the solid angle it stands for and cosθi·cosθo (what a
render sees), from a few starting
roughnesses; parameters are kept in range by smooth transforms. The errors
reported are root-mean-square per entry with the same weights, relative to
the weighted RMS of the measured M00."""

from __future__ import annotations

import numpy as np

from . import models

# Each parameter: (to the unconstrained space, back).
_LOG = (np.log, np.exp)
_TRANSFORMS = {
    "ks": _LOG, "rho_d": _LOG, "rho_v": _LOG, "k": _LOG,
    "alpha": (lambda a: np.log((a - 0.005) / (1.0 - a)), lambda p: 0.005 + 0.995 / (1 + np.exp(-p))),
    "n": (lambda n: np.log(n - 1.0), lambda p: 1.0 + np.exp(p)),
}


def _lm(residual, p0, iterations: int = 60):
    """Levenberg–Marquardt with a forward-difference Jacobian."""
    p = np.array(p0, float)
    r = residual(p)
    cost, lam = r @ r, 1e-3
    for _ in range(iterations):
        jac = np.empty((r.size, p.size))
        for i in range(p.size):
            dp = np.zeros_like(p)
            dp[i] = 1e-6 * max(1.0, abs(p[i]))
            jac[:, i] = (residual(p + dp) - r) / dp[i]
        g, a = jac.T @ r, jac.T @ jac
        improved = False
        while lam < 1e10:
            step = np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-12), -g)
            r_new = residual(p + step)
            c_new = r_new @ r_new
            if np.isfinite(c_new) and c_new < cost:
                p, r, improved = p + step, r_new, True
                rel = (cost - c_new) / cost
                cost, lam = c_new, max(lam / 10, 1e-9)
                break
            lam *= 10
        if not improved or rel < 1e-10:
            break
    return p, cost


def fit_band(model: str, t, band_index: int, fixed: dict | None = None, conductor: bool = False,
             max_bins: int = 50_000) -> dict:
    """Fits ``model`` to band ``band_index`` of table ``t``, holding
    ``fixed`` parameters; ``hyde2009`` is a dielectric (k = 0) unless
    ``conductor``. Tables with more measured bins than ``max_bins`` are fitted
    on a fixed random subset of that many (the error is reported on all)."""
    fn, names = models.MODELS[model]
    fixed = {k: float(v) for k, v in (fixed or {}).items()}
    unknown = sorted(set(fixed) - set(names))
    if unknown:
        raise ValueError(f"{model}: unknown parameter(s) {', '.join(unknown)}; it has {', '.join(names)}")
    if model == "hyde2009" and not conductor:
        fixed.setdefault("k", 0.0)
    free = [n for n in names if n not in fixed]
    phi_d, theta_d, theta_h = models.grid_nodes(t.grids)
    a, b = models.node_directions(phi_d, theta_d, theta_h)
    meas = t.m[..., band_index, :, :].reshape(-1, 4, 4).astype(np.float64)
    # Each bin weighs the solid angle of direction pairs it stands for
    # (dωi·dωo ∝ sinθh·sinθd·cosθd·dθh·dθd·dφd, with the node's cell widths),
    # so the fit does not depend on the grid's resolution or its θh mapping,
    # times cosθi·cosθo (what a render sees).
    widths = np.meshgrid(*[np.gradient(np.asarray(g, np.float64)) for g in t.grids[:3]], indexing="ij")
    measure = np.prod([w.ravel() for w in widths], axis=0) * np.sin(theta_h) * np.sin(theta_d) * np.cos(theta_d)
    ok = np.isfinite(meas).all((1, 2)) & ~(meas == 0).all((1, 2)) & (a[2] > 0) & (b[2] > 0)
    ok &= measure > 0
    a_all, b_all, meas_all = a[:, ok], b[:, ok], meas[ok]
    pick = np.sort(np.random.default_rng(0).choice(ok.sum(), max_bins, replace=False)) if ok.sum() > max_bins else slice(None)
    a, b, meas = a_all[:, pick], b_all[:, pick], meas_all[pick]
    w_all = a_all[2] * b_all[2] * measure[ok]  # squared weights
    w_all = w_all / w_all.mean()
    w = np.sqrt(w_all[pick])[:, None, None]
    scale = np.sqrt(np.sum(w_all * meas_all[:, 0, 0] ** 2) / w_all.sum())

    def params(p):
        q = dict(fixed)
        q.update({n: _TRANSFORMS[n][1](x) for n, x in zip(free, p)})
        return q

    def residual(p):
        return ((fn(a, b, **params(p)) - meas) * w / scale).ravel()

    best = None
    for alpha0 in (0.05, 0.15, 0.4):
        # Inside every transform's domain: no parameter starts at its bound.
        start = {**models.DEFAULTS[model], "ks": 0.2, "alpha": alpha0, "k": 0.5, "rho_v": 0.05,
                 "rho_d": max(np.pi * float(np.median(meas[:, 0, 0])), 1e-3)}
        p0 = [_TRANSFORMS[n][0](start[n]) for n in free]
        p, cost = _lm(residual, p0)
        if best is None or cost < best[1]:
            best = (p, cost)
    q = params(best[0])
    sq = np.zeros((4, 4))
    step = 1 << 18
    for c in range(0, meas_all.shape[0], step):  # the error on every measured bin, weighted as fitted
        e = fn(a_all[:, c:c + step], b_all[:, c:c + step], **q) - meas_all[c:c + step]
        sq += (w_all[c:c + step, None, None] * e ** 2).sum(0)
    sq /= w_all.sum()
    rmse = np.sqrt(sq) / scale
    return {"band": float(t.bands[band_index]), "parameters": {k: float(v) for k, v in q.items()},
            "fixed": sorted(fixed), "bins": int(ok.sum()), "bins_fitted": int(a.shape[1]),
            "relative_rmse_per_entry": rmse.round(6).tolist(),
            "relative_rmse": float(np.sqrt(sq.mean()) / scale)}
