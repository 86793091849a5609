"""The sample sphere's centre from a silhouette image and its known radius.

A pinhole camera sees a sphere of radius R and centre c from its centre of
projection o as the set of rays tangent to it. These form a circular cone
about the direction v = (c − o)/|c − o| with half-angle β, sin β = R/|c − o|:
every silhouette ray r satisfies r · v = cos β, i.e. r · w = 1 with
w = v / cos β. So the silhouette's edge points, undistorted into world rays
r_i, give w by linear least squares, and then v = w/|w|, β = arccos(1/|w|),
|c − o| = R / sin β and c = o + |c − o| v. This is exact for a pinhole camera
at any distance and anywhere in the field (the image of the cone is an
ellipse off the optical axis, which a circle fit in the image would get
wrong), and the lens's radial distortion is removed ray by ray. The paper's
§6 ("sample-specific calibration steps") does the same "by trigonometry".

Edge points are where the coverage crosses 0.5, located to a fraction of a
pixel by linear interpolation between horizontally and vertically adjacent
pixel centres that straddle it. For a box-filtered (anti-aliased) image the
coverage across a straight edge is the area of the pixel on the sphere's
side, so an edge along a pixel axis crossing at a fraction x ≤ ½ of the way
between two pixel centres is found at x + x(½ − x)/(x + ½), and mirrored
above ½: an error of at most 0.086 px (RMS 0.06 px, less for oblique edges)
that is odd about the midpoint, so that it averages out over the contour's
many phases. The contour's curvature (ρ pixels of apparent radius) biases
the level set inward by about 1/(24ρ) px. A binary mask's edge points are
pixel midpoints, off by up to ½ px, also zero-mean over phases (RMS 0.29 px).
With N ≈ 8ρ edge points of RMS error s the centre's image is found to about
s √(2/N) px per axis, a lateral error of s √(2/N) / ρ sphere radii, and the
distance to a relative (s/√N + 1/(24ρ)) / ρ: for ρ = 30 px, 2e-4 radii and
2e-4 of the distance in an anti-aliased image (s ≈ 0.05 px), 1e-3 in a
binary mask. Noise σ on the coverage adds about σ px to s.
"""

from __future__ import annotations

import numpy as np

#: The fewest edge points fitted: below this the sphere is a few pixels across
#: and the edge localisation no longer averages out.
MIN_POINTS = 20


def _edge_points(c):
    """Sub-pixel (u, v) where the coverage crosses 0.5 between horizontally
    and vertically adjacent pixel centres."""
    u, v = [], []
    for axis in (1, 0):
        a, b = (c[:, :-1], c[:, 1:]) if axis == 1 else (c[:-1], c[1:])
        m = (a >= 0.5) != (b >= 0.5)
        t = (0.5 - a[m]) / (b[m] - a[m])  # b ≠ a where they straddle 0.5
        j, i = np.nonzero(m)
        u.append(i + t if axis == 1 else i.astype(np.float64))
        v.append(j.astype(np.float64) if axis == 1 else j + t)
    return np.concatenate(u), np.concatenate(v)


def _cone(r):
    """The cone's axis and half-angle from the least-squares w of r · w = 1,
    or None where no cone fits (|w| ≤ 1)."""
    w = np.linalg.lstsq(r.T, np.ones(r.shape[1]), rcond=None)[0]
    n = np.linalg.norm(w)
    return (w / n, np.arccos(1 / n)) if n > 1 else None


def _residual(r, axis, beta):
    """The rays' angles from the cone (radians, positive outside)."""
    # atan2 rather than arccos(r · axis): exact for the narrow cones of distant spheres.
    return np.arctan2(np.linalg.norm(np.cross(r, axis[:, None], axis=0), axis=0), axis @ r) - beta


def center_from_silhouette(coverage, camera, radius, where="silhouette") -> dict:
    """The centre (world) of a sphere of known ``radius`` from a ``camera``'s
    silhouette image of it: ``coverage`` (height, width) is the fraction of
    each pixel the sphere covers (1 inside, 0 outside; an anti-aliased render,
    1 − I/I_background of a backlit photograph, or a binary mask), possibly
    noisy. Returns {"center": (3,), "rms_px": RMS distance in pixels of the
    edge points to the fitted silhouette, "edge_points": how many were fitted,
    "rejected": how many were not, "distance": |centre − camera position|}.
    Errors raise ValueError starting with ``where``."""
    c = np.asarray(coverage, np.float64)
    if c.shape != (camera.height, camera.width):
        size = " × ".join(map(str, c.shape[::-1]))
        raise ValueError(f"{where}: the image is {size} pixels, the camera has {camera.width} × {camera.height}")
    if not np.isfinite(c).all():
        raise ValueError(f"{where}: {int((~np.isfinite(c)).sum())} pixels are not finite")
    u, v = _edge_points(c)
    if not len(u):
        what = "empty" if (c < 0.5).all() else "full"
        raise ValueError(f"{where}: no edge found: the image is {what} (no coverage crosses 0.5)")
    if max(c[0].max(), c[-1].max(), c[:, 0].max(), c[:, -1].max()) >= 0.5:
        raise ValueError(f"{where}: the silhouette touches the image border: the sphere is not entirely in the image, "
                         "and a fit to its cut contour would be biased")
    if len(u) < MIN_POINTS:
        raise ValueError(f"{where}: only {len(u)} edge points, at least {MIN_POINTS} are needed (the sphere is too small "
                         "in the image)")

    r = camera.rays(u, v)
    keep = np.ones(len(u), bool)
    for rejection in range(3):  # a fit, then twice: reject beyond 3× the median residual and refit
        fit = _cone(r[:, keep]) if keep.sum() >= MIN_POINTS else None
        if fit is None:
            raise ValueError(f"{where}: the edge points do not outline a sphere (no cone of rays fits them)")
        axis, beta = fit
        if rejection < 2:
            ang = np.abs(_residual(r, axis, beta))
            # The floor keeps an exact silhouette's rounding-level residuals from rejecting points.
            keep = ang <= max(3 * np.median(ang[keep]), 1e-12)

    distance = radius / np.sin(beta)
    # Each inlier's nearest silhouette ray in its plane through the axis, projected (with distortion): the
    # residual along the contour's normal for a circular image, and close to it for the ellipses off the axis.
    ri = r[:, keep]
    e = ri - (axis @ ri) * axis[:, None]
    tangent = np.cos(beta) * axis[:, None] + np.sin(beta) * e / np.linalg.norm(e, axis=0)
    pu, pv, _ = camera.project(camera.position[:, None] + tangent)
    rms = float(np.sqrt(np.mean((pu - u[keep]) ** 2 + (pv - v[keep]) ** 2)))
    return {"center": camera.position + distance * axis, "rms_px": rms, "edge_points": int(keep.sum()),
            "rejected": int((~keep).sum()), "distance": float(distance)}

