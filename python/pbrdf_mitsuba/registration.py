"""Registration of a capture's photographs to its camera model.

The retarders' thickness shifts the image with their angles (the paper's
"refraction calibration", §6): a photograph's pixel ``(u, v)`` is not the
camera model's. An image's ``homography`` H (3 × 3) maps the camera
model's pixel coordinates (pixel centres at integers) to the
photograph's: the camera model's pixel ``p`` reads the photograph at
``H·p``, interpolated bilinearly. ``calibrate registration`` estimates H
per image from a checkerboard in view.
"""

from __future__ import annotations

import numpy as np


def parse(h) -> tuple:
    """A homography from a capture or calibration file (3 × 3 nested lists)
    as 9 floats, normalized so that H[2][2] = 1; ValueError where it is not
    one."""
    a = np.asarray(h, np.float64)
    if a.shape != (3, 3) or not np.isfinite(a).all():
        raise ValueError("homography must be a 3 × 3 matrix of finite numbers")
    if abs(a[2, 2]) < 1e-12 or abs(np.linalg.det(a / a[2, 2])) < 1e-6:
        raise ValueError("homography must be invertible, with H[2][2] ≠ 0")
    return tuple((a / a[2, 2]).ravel().tolist())


def warp(values: np.ndarray, ok: np.ndarray, h: tuple, window=None):
    """A photograph (height, width) resampled on the camera model's pixels
    (those of ``window``, rows and columns, if given): its values at H·p
    (bilinear), where they are usable (all four neighbours inside the
    photograph and usable), and the interpolation's variance factor Σ wᵢ²
    per pixel (the noise of an interpolated pixel is that much smaller; 1
    at an unmoved one)."""
    hgt, wid = values.shape
    rows, cols = window or (slice(None), slice(None))
    rows, cols = slice(*rows.indices(hgt)[:2]), slice(*cols.indices(wid)[:2])
    m = np.reshape(h, (3, 3))
    v, u = np.mgrid[rows, cols].astype(np.float64)
    q = m @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    x, y = (q[0] / q[2]).reshape(u.shape), (q[1] / q[2]).reshape(u.shape)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    out = np.zeros(u.shape)
    good = (x0 >= 0) & (y0 >= 0) & (x0 <= wid - 1) & (y0 <= hgt - 1)
    spread = np.zeros(u.shape)
    for dy, dx, w in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        xi = np.clip(x0 + dx, 0, wid - 1).astype(np.intp)
        yi = np.clip(y0 + dy, 0, hgt - 1).astype(np.intp)
        inside = (x0 + dx <= wid - 1) & (y0 + dy <= hgt - 1)
        used = w > 0
        good &= ~used | (inside & ok[yi, xi])
        out += np.where(used & inside, w * values[yi, xi], 0.0)
        spread += w * w
    return np.where(good, out, 0.0), good, spread
