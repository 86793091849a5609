"""The geometry the package's tools share (the rig, the captures and their
acquisition and calibration, the workbench's models and ``look``): Stokes
frames and the Mueller rotations between them, table nodes as direction
pairs, and a sphere seen by camera rays under a light. Vectors are (3, n)
arrays.

Three kinds of Stokes frame meet here (docs/ARCHITECTURE.md, "Conventions"):

- Mitsuba's implicit basis of a propagation direction (``stokes_basis``),
  on which a BSDF's ``eval`` returns its Mueller matrix;
- the horizontal frames: y the rig's up (+y), x = y × z horizontal
  (``horizontal_frame_x``), in which a light's optics measure their angles
  (paper Eq. 2) and in which the rig's camera (never rolled) and ``look``'s
  images are expressed. A capture's camera may be rolled: its optics'
  frames follow the image's x axis (``capture.Camera.stokes_x``) instead;
- the table's frames (paper §4, Eq. 6), whose x axis is perpendicular to the
  plane of the two directions (``table_frame_x``, ``table_rotations``).

The float64 oracle the tests hold all this to (python_tests/reference.py) is
written separately, so that it stays independent of this module.
"""

from __future__ import annotations

import numpy as np

UP = np.array([0.0, 1.0, 0.0])


def normalize(v):
    return v / np.linalg.norm(v, axis=0)


def dot(a, b):
    return (a * b).sum(0)


def cross(a, b):
    return np.cross(a, b, axis=0)


def stokes_basis(w):
    """Mitsuba's implicit Stokes basis of propagation direction w: Duff et al.'s first tangent."""
    sign = np.where(w[2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + w[2])
    b = w[0] * w[1] * a
    return np.stack([1 + sign * w[0] ** 2 * a, sign * b, -sign * w[0]])


def rotator(fwd, cur, tgt):
    """Mueller rotation (n, 4, 4) taking Stokes vectors on basis ``cur`` to
    basis ``tgt``, both perpendicular to the propagation direction ``fwd``."""
    theta = np.arctan2(dot(fwd, cross(cur, tgt)), dot(cur, tgt))
    c, s = np.cos(2 * theta), np.sin(2 * theta)
    r = np.zeros(theta.shape + (4, 4))
    r[:, 0, 0] = r[:, 3, 3] = 1
    r[:, 1, 1] = r[:, 2, 2] = c
    r[:, 1, 2], r[:, 2, 1] = s, -s
    return r


def horizontal_frame_x(d):
    """x axis (3, n) of the horizontal Stokes frames of propagation directions d: UP × d."""
    return normalize(cross(UP[:, None], d))


def table_frame_x(a, b):
    """x axis of both of the table's frames of the pair (light arriving along
    −a, leaving along b): a × b, perpendicular to their plane (the
    microfacet's s axis). Where a = b any axis perpendicular to a is right
    (isotropy)."""
    x = cross(a, b)
    same = np.linalg.norm(x, axis=0) < 1e-9
    return normalize(np.where(same, cross(np.array([[1.0], [0.0], [0.0]]), a), x))


def table_rotations(a, b, in_x, out_x):
    """Eq. 6's rotations for light arriving along −a and leaving along b:
    C_in from the incident beam's frame (x axis ``in_x``) to the table's
    incident frame, and C_out from the table's outgoing frame to the
    outgoing beam's frame (x axis ``out_x``); each (n, 4, 4). A measured
    matrix M (in frame → out frame) is C_out·T·C_in for the table's T."""
    tx = table_frame_x(a, b)
    return rotator(-a, in_x, tx), rotator(b, tx, out_x)


def rusinkiewicz_directions(phi_d, theta_d, theta_h):
    """The direction pair (a toward the light, b toward the viewer), each
    (3, n), of Rusinkiewicz angles with φh = 0 in the surface frame (normal
    +z): h = (sin θh, 0, cos θh), b̂ = n × h, t = b̂ × h, and a at θd from h
    and φd about it from t (the inverse of the lookup's coordinates)."""
    phi_d, theta_d, theta_h = (np.asarray(x, np.float64).ravel() for x in (phi_d, theta_d, theta_h))
    h = np.stack([np.sin(theta_h), 0 * theta_h, np.cos(theta_h)])
    bb = np.stack([0 * theta_h, np.ones_like(theta_h), 0 * theta_h])
    t = cross(bb, h)
    a = np.cos(theta_d) * h + np.sin(theta_d) * (np.cos(phi_d) * t + np.sin(phi_d) * bb)
    return a, 2 * dot(a, h) * h - a


def rusinkiewicz_angles(n, a, b):
    """(φd, θd, θh), each (n,), of the pair (a toward the light, b toward
    the viewer) about the normal n, in ``rusinkiewicz_directions``'
    convention (its inverse): h the half vector, θh its angle from n, θd
    a's from h, φd a's azimuth about h from t = b̂ × h, b̂ = n × h."""
    h = normalize(a + b)
    cos_h = np.clip(dot(n, h), -1, 1)
    bb = cross(n, h)
    s = np.linalg.norm(bb, axis=0)
    # At θh = 0 any b̂ ⊥ h serves (isotropy): take one perpendicular to h.
    alt = cross(np.where(np.abs(h[0:1]) < 0.9, np.array([[1.0], [0], [0]]), np.array([[0.0], [1], [0]])), h)
    bb = np.where(s > 1e-12, bb / np.maximum(s, 1e-300), normalize(alt))
    t = cross(bb, h)
    theta_d = np.arctan2(np.linalg.norm(cross(a, h), axis=0), dot(a, h))
    return np.arctan2(dot(a, bb), dot(a, t)), theta_d, np.arctan2(s, cos_h)


def above_horizon(grids, margin: float = 1e-9) -> np.ndarray:
    """(φd, θd, θh) nodes (boolean, the grids' shape) whose light and view
    directions both have a cosine above ``margin`` to the normal: the
    entries a measurement can hold (the others are zero). A negative
    margin keeps the nodes exactly on the horizon."""
    p, d, h = np.meshgrid(*[np.asarray(g) for g in grids], indexing="ij")
    a, b = rusinkiewicz_directions(p, d, h)
    return ((a[2] > margin) & (b[2] > margin)).reshape(p.shape)


def arm_direction(alpha_deg: float) -> np.ndarray:
    """Unit direction (3,) of a light arm at longitude α in the camera's
    horizontal plane, 0° toward the camera on +z."""
    a = np.radians(alpha_deg)
    return np.array([np.sin(a), 0.0, np.cos(a)])


def orthographic_rays(res: int):
    """Rays through the pixel centres of an orthographic camera on +z looking
    down −z that frames the unit sphere ([−1, 1]², rows top to bottom):
    origins and directions, (3, res²)."""
    c = (np.arange(res) + 0.5) / res * 2 - 1
    x, y = np.meshgrid(c, -c)
    o = np.stack([x.ravel(), y.ravel(), np.full(x.size, 2.0)])
    return o, np.repeat(np.array([[0.0], [0.0], [-1.0]]), x.size, 1)


def sphere_hit(origins, directions, center, radius: float):
    """First intersections x (3, n) of rays (origins (3,) or (3, n), unit
    directions (3, n)) with the sphere, and whether they hit; where a ray
    misses, x is its point of closest approach to the centre."""
    d = np.asarray(directions, np.float64)
    oc = np.broadcast_to(np.asarray(origins, np.float64).reshape(3, -1), d.shape) \
        - np.asarray(center, np.float64).reshape(3, 1)
    # Closest approach first: a distant camera (|o| ≫ r) makes the textbook quadratic cancel.
    t_c = -dot(oc, d)
    p = oc + t_c * d
    h2 = radius ** 2 - dot(p, p)
    hit = h2 > 0
    return np.asarray(center, np.float64).reshape(3, 1) + oc + (t_c - np.sqrt(np.maximum(h2, 0))) * d, hit


def sphere_pixels(origins, directions, radius: float, light, distant: bool = False) -> dict:
    """What camera rays (origins and unit directions, (3, n)) see of a sphere
    of ``radius`` at the origin: ``hit``; the point ``x`` and normal ``n``
    (at the ray's closest approach where it misses); unit directions
    ``to_camera`` and ``to_light``; the squared distance to the light
    ``dist2``; and ``lit``: hit, facing the light and the camera. ``light``
    is a point light's position (3,) or, with ``distant``, the direction
    toward a distant light (unit irradiance: dist2 = 1)."""
    d = normalize(np.asarray(directions, np.float64))
    x, hit = sphere_hit(origins, d, np.zeros(3), radius)
    n = normalize(x)
    light = np.asarray(light, np.float64)[:, None]
    if distant:
        to_light, dist2 = np.repeat(normalize(light), d.shape[1], 1), np.ones(d.shape[1])
    else:
        to_light = light - x
        dist2 = dot(to_light, to_light)
        to_light = to_light / np.sqrt(dist2)
    to_camera = -d
    lit = hit & (dot(n, to_light) > 0) & (dot(n, to_camera) > 0)
    return dict(hit=hit, lit=lit, x=x, n=n, to_camera=to_camera, to_light=to_light, dist2=dist2)


def camera_mueller(geom, bsdf, intensity: float = 1.0):
    """Per sample of ``geom`` (``sphere_pixels``' keys n, to_camera,
    to_light, dist2, lit), the Mueller matrix (n, 4, 4) from the incident
    light's camera frame to the reflected light's: the BSDF's ``eval``
    (radiance mode, cosθ included) rotated off Mitsuba's bases, times
    ``intensity``/dist2; zero where not lit. ``bsdf``: a
    ``pbrdf_mitsuba.core.Bsdf``."""
    n, wo_w, wi_w = geom["n"], geom["to_camera"], geom["to_light"]
    # Any tangent frame: the result is expressed on world bases below.
    helper = np.where(np.abs(n[0:1]) < 0.9, np.array([[1.0], [0], [0]]), np.array([[0.0], [1], [0]]))
    s = normalize(cross(helper, n))
    t = cross(n, s)
    to_local = lambda v: np.stack([dot(s, v), dot(t, v), dot(n, v)])
    to_world = lambda v: s * v[0] + t * v[1] + n * v[2]
    wi_l, wo_l = to_local(wo_w), to_local(wi_w)  # Mitsuba: si.wi toward the camera
    m = np.nan_to_num(bsdf.eval(wi_l, wo_l)[..., 0].astype(np.float64))
    d_in, d_out = -wi_w, wo_w
    b_in, b_out = to_world(stokes_basis(-wo_l)), to_world(stokes_basis(wi_l))
    r_in = rotator(d_in, horizontal_frame_x(d_in), b_in)  # light frame → BSDF input basis
    r_out = rotator(d_out, b_out, horizontal_frame_x(d_out))  # BSDF output basis → camera frame
    return r_out @ m @ r_in * (intensity / geom["dist2"] * geom["lit"])[:, None, None]
