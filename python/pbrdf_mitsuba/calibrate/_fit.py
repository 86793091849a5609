"""Levenberg–Marquardt for the calibration steps' small fits."""

from __future__ import annotations

import numpy as np


def least_squares(residuals, p0, iterations: int = 50):
    """Levenberg–Marquardt on ``residuals(p)`` with a forward-difference
    Jacobian: the parameters and the residuals at them."""
    p = np.asarray(p0, np.float64)
    r = residuals(p)
    lam = 1e-3
    for _ in range(iterations):
        h = 1e-6 * np.maximum(np.abs(p), 1.0)
        jac = np.stack([(residuals(p + h[k] * np.eye(len(p))[k]) - r) / h[k] for k in range(len(p))], 1)
        a, g = jac.T @ jac, jac.T @ r
        while True:
            step = np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-12), -g)
            r_new = residuals(p + step)
            if (r_new ** 2).sum() < (r ** 2).sum():
                p, r, lam = p + step, r_new, lam / 3
                break
            lam *= 4
            if lam > 1e12:
                return p, r
        if np.abs(step).max() < 1e-9 * max(np.abs(p).max(), 1.0):
            break
    return p, r
