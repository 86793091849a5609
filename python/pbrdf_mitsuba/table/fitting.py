"""Fitting the analytic pBRDF models to a measured table (the paper's
Fig. 13): per band, Levenberg–Marquardt on all 16 entries of every measured
bin, weighted by cosθi·cosθo (what a render sees), from a few starting
roughnesses; parameters are kept in range by smooth transforms."""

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


def fit_band(model: str, t, band_index: int, fixed: dict | None = None, conductor: bool = False) -> dict:
    """Fits ``model`` to band ``band_index`` of table ``t``, holding
    ``fixed`` parameters; ``hyde2009`` is a dielectric (k = 0) unless
    ``conductor``."""
    fn, names = models.MODELS[model]
    fixed = {k: float(v) for k, v in (fixed or {}).items()}
    unknown = sorted(set(fixed) - set(names))
    if unknown:
        raise ValueError(f"{model}: unknown parameter(s) {', '.join(unknown)}; it has {', '.join(names)}")
    if model == "hyde2009" and not conductor:
        fixed.setdefault("k", 0.0)
    free = [n for n in names if n not in fixed]
    a, b = models.node_directions(*models.grid_nodes(t.grids))
    meas = t.m[..., band_index, :, :].reshape(-1, 4, 4).astype(np.float64)
    ok = np.isfinite(meas).all((1, 2)) & ~(meas == 0).all((1, 2)) & (a[2] > 0) & (b[2] > 0)
    a, b, meas = a[:, ok], b[:, ok], meas[ok]
    w = np.sqrt(a[2] * b[2])[:, None, None]
    scale = np.sqrt(np.mean(meas[:, 0, 0] ** 2))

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
    fitted = fn(a, b, **q)
    rmse = np.sqrt(np.mean((fitted - meas) ** 2, axis=0)) / scale
    return {"band": float(t.bands[band_index]), "parameters": {k: float(v) for k, v in q.items()},
            "fixed": sorted(fixed), "bins": int(ok.sum()),
            "relative_rmse_per_entry": rmse.round(6).tolist(),
            "relative_rmse": float(np.sqrt(np.mean((fitted - meas) ** 2)) / scale)}
