"""docs/CAPTURE.md is enough to write a capture that acquires correctly.

The capture writer here follows the page alone (not ``capture.write``, the
rig or Mitsuba's rendering): it synthesizes the photographs of a sphere of
known table T analytically. Per pixel, 3 × 3 sub-pixel rays through the
page's camera model (OpenCV pinhole with radial distortion) hit the sphere;
at each hit the float64 oracle (``reference.Table``) gives T at the
Rusinkiewicz angles about the normal; a Mueller rotation written here turns
it from the table's frames into the page's light-arm and camera-arm frames;
times cos θi·I/d², averaged over the pixel, seen through each image's optics
(Mueller matrices written here) and divided by the image's scale, that is
the pixel's value. The camera is not the rig's: 64 × 48 pixels, fx ≠ fy, the
principal point off-centre, radial distortion, aimed beside the sphere and
rolled by 4°; the sphere is off the origin; two lights are given by
position and two by arm angle and distance, at θd = 33.75°, 45°, 56.25° and
67.5° (grid nodes 3 to 6 of 9); one light is photographed with the direct
16-image scheme, the others with a jittered dual-rotating retarder; two
bands with their own retardances and light intensities; every image has its
own scale.

The bound. With ``jitter=1`` the acquisition looks an entry up at the sphere
point x whose normal sees the node's (θh, φd) between the light and the
camera (found here by the same fixed point, from the angles' definition),
interpolates the reconstructed per-pixel Mueller image bilinearly there and
turns it into the table's frames at x, divided by cos θi·I/d² at x (paper
Eq. 6): a linear map C(x). A pixel's Mueller matrix is the mean of its nine
samples' M(s) (the least squares recovers it exactly, up to rounding) and
bilinear weights are convex, so the value is a convex combination of C(x)·M(s)
over the 36 samples s of the 2 × 2 pixels around x (all of them lit: the
acquisition uses only pixels whose samples all are). Hence, per entry,

    |acquired − T(node)| ≤ max_s |C(x)·M(s) − T(node)| + 10⁻⁵·max_s (C(x)·M(s))₀₀.

The first term holds both named sources: bilinear interpolation of the pixel
images (T's, cos θi's and the frames' variation over about two pixels, 6° of
normal here) and the finite distances (x's θd is not the node's: up to 0.8°
here, the camera 80 and the lights 60 to 100 radii away). The second bounds
float32 rounding (EXR pixels, the float32 solve of condition ≤ 13, the
float32 table): about 10⁻⁶ of M₀₀, as |Mij| ≤ M₀₀. The test asserts it for
every entry the acquisition measured, the table's sign wherever the bound
excludes zero, and that every entry with θi, θo ≤ 60° at a photographed θd
node was measured. Measured (spectralon, gold): the largest error is 0.78
and 0.93 of its bound; the median error on M₀₀ is 2.2 % and 1.9 % of the
median |T₀₀|, the median bound 24 % and 22 % (the whole spread of the 36
samples: mostly cos θi across two pixels, which bilinear interpolation
follows to second order).

That spread hides small errors, so the test also asserts the value itself:
the bilinear interpolation of the pixels' Mueller matrices (the nine
samples' mean) at x, through C(x), to 10⁻⁵ of M₀₀ (float32 rounding;
measured 1.6·10⁻⁷). A 1 % error of intensity or scale, swapped retardances,
angles measured clockwise, the light arm's QWP before its polarizer or the
arm's angle of the wrong sign each fail it (or the bound) by far.
"""

from __future__ import annotations

import json
import pathlib
import re
import shutil
import warnings

import numpy as np
import pytest

import mitsuba as mi
from conftest import SPECTRALON
from pbrdf_mitsuba import table as T
from pbrdf_mitsuba import tensor_file
from pbrdf_mitsuba.acquire import acquire
from pbrdf_mitsuba.capture import CaptureError
import reference
from reference import Table

UP = np.array([0.0, 1.0, 0.0])
GRID = (22, 9, 9)
BANDS = (550.0, 650.0)
RETARDANCE = {"light": {"550": 90.0, "650": 86.0}, "camera": {"550": 91.0, "650": 88.0}}
INTENSITY = {"550": 2.0e4, "650": 1.6e4}
OPTICS = ("light_polarizer_deg", "light_qwp_deg", "camera_qwp_deg", "camera_polarizer_deg")
# Direct scheme: light states (polarizer, QWP) and analyzers (QWP, polarizer); None: not in the beam.
STATES = ((0.0, 0.0), (90.0, 90.0), (45.0, 45.0), (0.0, 45.0))
ANALYZERS = ((None, None), (None, 0.0), (None, 45.0), (45.0, 0.0))


def unit(v):
    return v / np.linalg.norm(v, axis=0)


def dot(a, b):
    return (a * b).sum(0)


def cross(a, b):
    return np.cross(a, b, axis=0)


# ----------------------------------------------------------- the scene

RADIUS = 1.5  # cm
CENTER = np.array([0.4, -0.3, 1.2])
TO_CAMERA = unit(np.array([0.15, 0.08, 1.0]))
CAM_POS = CENTER + 80 * RADIUS * TO_CAMERA


def camera_rotation():
    """World to camera, rows x right, y down, z forward: aimed 0.3 radii beside the sphere's centre, rolled by 4°."""
    z = unit(CENTER + RADIUS * np.array([0.3, -0.2, 0.1]) - CAM_POS)
    x = unit(np.cross(z, UP))
    y = np.cross(z, x)
    r = np.radians(4.0)
    return np.stack([np.cos(r) * x + np.sin(r) * y, -np.sin(r) * x + np.cos(r) * y, z])


CAMERA = {"width": 64, "height": 48, "fx": 1500.0, "fy": 1450.0, "cx": 34.2, "cy": 21.7, "distortion": [-25.0, 3.0e4],
          "rotation": camera_rotation().tolist(), "position": CAM_POS.tolist()}


def turned(v, axis, angle_deg):
    """v turned by angle about axis (Rodrigues)."""
    k, a = unit(np.asarray(axis, float)), np.radians(angle_deg)
    return v * np.cos(a) + np.cross(k, v) * np.sin(a) + k * (k @ v) * (1 - np.cos(a))


def arm(theta_d_deg, sign, distance):
    """A light on the arm (the horizontal plane through the centre), at the
    longitude that puts it 2θd from the camera as seen from the centre."""
    elev = np.arcsin(TO_CAMERA @ UP)
    alpha = sign * np.degrees(np.arccos(np.cos(np.radians(2 * theta_d_deg)) / np.cos(elev)))
    base = unit(TO_CAMERA - (TO_CAMERA @ UP) * UP)
    side = np.cross(UP, base)  # α > 0: a right-handed turn about +y from the camera's side
    a = np.radians(alpha)
    pos = CENTER + distance * (np.cos(a) * base + np.sin(a) * side)
    return {"arm_deg": float(alpha), "distance": float(distance)}, pos


def lights():
    """id → (capture.json entry, position, scheme); θd at the centre = grid nodes 3, 4, 5, 6."""
    out = {}
    p = CENTER + 60 * RADIUS * turned(TO_CAMERA, np.cross(TO_CAMERA, [0.3, 1.0, 0.2]), 67.5)
    out["L34"] = ({"position": p.tolist()}, p, "direct")
    e, p = arm(45.0, +1, 90 * RADIUS)
    out["L45"] = (e, p, "dual")
    p = CENTER + 70 * RADIUS * turned(TO_CAMERA, np.cross(TO_CAMERA, [1.0, -0.4, 0.3]), 112.5)
    out["L56"] = ({"position": p.tolist()}, p, "dual")
    e, p = arm(67.5, -1, 100 * RADIUS)
    out["L68"] = (e, p, "dual")
    return out


MEASURED_NODES = {"L34": 3, "L45": 4, "L56": 5, "L68": 6}


# ------------------------------------------------------ camera model

def rays(u, v):
    """World unit directions (3, n) through pixel coordinates (u, v) (pixel centres at integers)."""
    c = CAMERA
    xd, yd = (u - c["cx"]) / c["fx"], (v - c["cy"]) / c["fy"]
    x, y = xd.copy(), yd.copy()
    k1, k2 = c["distortion"]
    for _ in range(30):  # undistort: x_d = x·(1 + k1 r² + k2 r⁴)
        r2 = x * x + y * y
        g = 1 + k1 * r2 + k2 * r2 * r2
        x, y = xd / g, yd / g
    return unit(np.asarray(c["rotation"]).T @ np.stack([x, y, np.ones_like(x)]))


def project(p):
    c = CAMERA
    q = np.asarray(c["rotation"]) @ (p - CAM_POS[:, None])
    x, y = q[0] / q[2], q[1] / q[2]
    r2 = x * x + y * y
    g = 1 + c["distortion"][0] * r2 + c["distortion"][1] * r2 * r2
    return c["fx"] * x * g + c["cx"], c["fy"] * y * g + c["cy"]


# ---------------------------------------------------- Stokes frames

# (n, 4, 4): Stokes vectors on frame x axis ``frm`` re-expressed on ``to``,
# both normal to the propagation ``fwd`` (the oracle's, from the definition).
rotation = reference.rotator


def light_x(d):
    """The light arm's frame x axis for propagation d: up × d, normalized."""
    return unit(cross(UP[:, None], d))


def camera_x(d):
    """The camera arm's frame x axis for propagation d (toward the camera): the image's +x axis normal to d."""
    xa = np.asarray(CAMERA["rotation"])[0][:, None]
    return unit(xa - dot(xa, d) * d)


def to_optics(a, b):
    """C_in (n, 4, 4), light frame → table's incident frame, and C_out, table's outgoing frame → camera frame,
    for light arriving along −a and leaving along b (the table's frames: x = a × b)."""
    tx = unit(cross(a, b))
    return rotation(-a, light_x(-a), tx), rotation(b, tx, camera_x(b))


# ------------------------------------------------------------ optics

def polarizer(deg):
    c, s = np.cos(2 * np.radians(deg)), np.sin(2 * np.radians(deg))
    return 0.5 * np.array([[1, c, s, 0], [c, c * c, c * s, 0], [s, c * s, s * s, 0], [0, 0, 0, 0]])


def retarder(deg, delta_deg):
    c, s = np.cos(2 * np.radians(deg)), np.sin(2 * np.radians(deg))
    cd, sd = np.cos(np.radians(delta_deg)), np.sin(np.radians(delta_deg))
    return np.array([[1, 0, 0, 0], [0, c * c + s * s * cd, c * s * (1 - cd), -s * sd],
                     [0, c * s * (1 - cd), s * s + c * c * cd, c * sd], [0, s * sd, -c * sd, cd]])


def setting_row(entry, band):
    """(4, 4) W with intensity = Σ W ∘ M: the analyzer's first row ⊗ the light's Stokes vector."""
    key = format(band, "g")
    pl, ql, qc, pc = (entry[k] for k in OPTICS)
    s = np.array([1.0, 0, 0, 0])  # light → polarizer → QWP → sample
    if pl is not None:
        s = polarizer(pl) @ s
    if ql is not None:
        s = retarder(ql, RETARDANCE["light"][key]) @ s
    a = np.array([1.0, 0, 0, 0])  # sample → QWP → polarizer → camera
    if pc is not None:
        a = a @ polarizer(pc)
    if qc is not None:
        a = a @ retarder(qc, RETARDANCE["camera"][key])
    return np.outer(a, s)


def settings(scheme, rng):
    if scheme == "direct":
        return [dict(zip(OPTICS, (p, q, qc, pc))) for p, q in STATES for qc, pc in ANALYZERS]
    thetas = 5.0 * np.arange(36) + rng.uniform(-1.0, 1.0, 36)  # jittered θ_k = 5°·k, camera QWP at 5θ_k
    return [dict(zip(OPTICS, (0.0, float(t), float(5 * t), 0.0))) for t in thetas]


# ------------------------------------------------------- the writer

def rusinkiewicz(a, b, n):
    """(φd, θd, θh) of light arriving along −a and leaving along b about the normal n."""
    h = unit(a + b)
    theta_h = np.arccos(np.clip(dot(h, n), -1, 1))
    theta_d = np.arccos(np.clip(dot(h, a), -1, 1))
    bb = unit(cross(n, h))
    tt = unit(cross(bb, h))
    ip = unit(a - dot(a, h) * h)
    return np.arctan2(dot(bb, ip), dot(tt, ip)), theta_d, theta_h


def samples(table: Table, light_pos):
    """Per sub-pixel sample (H, W, 9): lit, and the Mueller matrix per unit intensity from the light arm's
    frame to the camera arm's (H, W, 9, bands, 4, 4)."""
    h, w = CAMERA["height"], CAMERA["width"]
    offs = (np.arange(3) + 0.5) / 3 - 0.5
    j, i, sb, sa = np.meshgrid(np.arange(h), np.arange(w), offs, offs, indexing="ij")
    d = rays((i + sa).ravel(), (j + sb).ravel())
    oc = (CAM_POS - CENTER)[:, None]
    tc = -dot(oc, d)
    h2 = RADIUS ** 2 - dot(oc + tc * d, oc + tc * d)
    hit = h2 > 0
    x = CAM_POS[:, None] + (tc - np.sqrt(np.where(hit, h2, 0))) * d
    n = (x - CENTER[:, None]) / RADIUS
    to_l = light_pos[:, None] - x
    d2 = dot(to_l, to_l)
    a, b = unit(to_l), -d
    lit = hit & (dot(n, a) > 0) & (dot(n, b) > 0)
    m = np.zeros((d.shape[1], len(BANDS), 4, 4))
    a, b, n = a[:, lit], b[:, lit], n[:, lit]
    coords = rusinkiewicz(a, b, n)
    c_in, c_out = to_optics(a, b)
    falloff = (dot(n, a) / d2[lit])[:, None, None]
    for k, band in enumerate(BANDS):
        mt = table.interpolate([*coords, np.full(a.shape[1], band)])
        m[lit, k] = c_out @ mt @ c_in * falloff
    return lit.reshape(h, w, 9), m.reshape(h, w, 9, len(BANDS), 4, 4)


def write_exr(path, image):
    path.parent.mkdir(parents=True, exist_ok=True)
    mi.Bitmap(np.ascontiguousarray(image, np.float32)[..., None], mi.Bitmap.PixelFormat.Y).write(str(path))


def write_capture(folder, table_path, material, seed=0):
    """Writes the capture; returns the per-light samples (lit, M) for the bound."""
    rng = np.random.default_rng(seed)
    table = Table(table_path)
    entries, images, geometry = [], [], {}
    for lid, (entry, pos, scheme) in lights().items():
        entries.append({"id": lid, **entry})
        lit, m = samples(table, pos)
        geometry[lid] = (pos, lit, m)
        pix = m.mean(2)  # the pixel: the mean of its samples
        for k, band in enumerate(BANDS):
            for s, opt in enumerate(settings(scheme, rng)):
                scale = float(rng.choice([0.25, 0.5, 2.0]))
                e = {"file": f"{lid}/{band:g}nm/{s:02d}.exr", "light": lid, "band": band, **opt, "scale": scale}
                radiance = np.einsum("ij,hwij->hw", setting_row(e, band), pix[:, :, k]) * INTENSITY[format(band, "g")]
                write_exr(folder / e["file"], radiance / scale)
                images.append(e)
    doc = {"format": "pbrdf-capture", "version": 1, "material": material, "units": "cm", "camera": CAMERA,
           "sphere": {"radius": RADIUS, "center": CENTER.tolist()}, "bands": list(BANDS), "retardance": RETARDANCE,
           "light": {"intensity": INTENSITY}, "lights": entries, "images": images}
    (folder / "capture.json").write_text(json.dumps(doc, indent=1))
    return geometry


# -------------------------------------------------------- the bound

def node_directions(phi_d, theta_d, theta_h):
    """A node's (a, b) in the surface frame (normal +z, φh = 0)."""
    h = np.stack([np.sin(theta_h), 0 * theta_h, np.cos(theta_h)])
    bb = np.stack([0 * theta_h, np.ones_like(theta_h), 0 * theta_h])
    tt = cross(bb, h)
    a = np.cos(theta_d) * h + np.sin(theta_d) * (np.cos(phi_d) * tt + np.sin(phi_d) * bb)
    return a, 2 * dot(a, h) * h - a


def surface_points(phi_d, theta_h, light_pos):
    """The sphere's points whose normal sees (θh, φd) between the light and the camera: n = cos θh·h − sin θh·t
    with t the light's direction projected normal to h and turned by −φd about h; iterated for the point's own
    directions."""
    m = phi_d.size
    a = np.repeat(unit(light_pos - CENTER)[:, None], m, 1)
    b = np.repeat(TO_CAMERA[:, None], m, 1)
    for _ in range(12):
        h = unit(a + b)
        ip = unit(a - dot(a, h) * h)
        t = np.cos(phi_d) * ip - np.sin(phi_d) * cross(h, ip)
        n = np.cos(theta_h) * h - np.sin(theta_h) * t
        x = CENTER[:, None] + RADIUS * n
        a, b = unit(light_pos[:, None] - x), unit(CAM_POS[:, None] - x)
    return x, n, a, b


def expected(geometry, lid, grids, truth):
    """Per (φd, θh) node at the light's θd node (Nφ, Nθh, bands, 4, 4): the
    bound on |acquired − T(node)|, the bilinear interpolation of the pixels'
    Mueller matrices at x turned into the table's frames (what a correct
    acquisition gives, up to rounding), and x's θd − the node's (Nφ, Nθh)."""
    pos, lit, m = geometry[lid]
    jd = MEASURED_NODES[lid]
    P, H = np.meshgrid(grids[0], grids[2], indexing="ij")
    x, n, a, b = surface_points(P.ravel(), H.ravel(), pos)
    with np.errstate(invalid="ignore"):  # φd is undefined where θh = 0
        phi, td, th = rusinkiewicz(a, b, n)
    ok = H.ravel() > 0.01
    assert np.allclose(th, H.ravel(), atol=1e-7) and np.allclose(np.angle(np.exp(1j * (phi - P.ravel())))[ok], 0, atol=1e-7)
    c_in, c_out = to_optics(a, b)
    to_l = pos[:, None] - x
    w = dot(to_l, to_l) / dot(n, a)

    def conv(mc):  # C(x): camera-frame matrices per unit intensity at the nodes' points → the table's
        return np.transpose(c_out, (0, 2, 1))[:, None] @ mc @ np.transpose(c_in, (0, 2, 1))[:, None] * w[:, None, None, None]

    u, v = project(x)
    wd, ht = CAMERA["width"], CAMERA["height"]
    samples_near, interp = [], 0
    for di in range(3):
        for dj in range(3):
            # The pixels bilinear interpolation at (u, v) uses: floor and floor + 1 (both neighbours at an integer).
            i = np.floor(u - 1e-6).astype(int) + di
            j = np.floor(v - 1e-6).astype(int) + dj
            use = (i <= np.floor(u + 1e-6) + 1) & (j <= np.floor(v + 1e-6) + 1) & (i >= 0) & (j >= 0) & (i < wd) & (j < ht)
            ic, jc = np.clip(i, 0, wd - 1), np.clip(j, 0, ht - 1)
            for s in range(9):
                ms = conv(m[jc, ic, s])
                ms[~(use & lit[jc, ic, s])] = np.nan
                samples_near.append(ms)
            weight = np.clip(1 - np.abs(u - i), 0, 1) * np.clip(1 - np.abs(v - j), 0, 1) * use
            interp = interp + weight[:, None, None, None] * conv(m[jc, ic].mean(1))
    near = np.stack(samples_near)  # (samples, nodes, bands, 4, 4)
    t = truth[:, jd].reshape(-1, len(BANDS), 4, 4)
    with warnings.catch_warnings():  # nodes that no lit sample surrounds: NaN (the acquisition must not measure them)
        warnings.simplefilter("ignore", RuntimeWarning)
        bound = np.nanmax(np.abs(near - t), axis=0) + 1e-5 * np.nanmax(np.abs(near[..., :1, :1]), axis=0)
    shape = (len(grids[0]), len(grids[2]))
    return (bound.reshape(shape + (len(BANDS), 4, 4)), interp.reshape(shape + (len(BANDS), 4, 4)),
            (td - grids[1][jd]).reshape(shape))


# ------------------------------------------------------------ tables

@pytest.fixture(scope="module")
def gold(tmp_path_factory):
    """A gold conductor (hyde2009 with gold's index at 550 nm) with its frames
    turned, R(−10°)·M·R(15°): still a Mueller matrix, but with M02, M20, M12,
    … nonzero, so that the sign of every entry is checked."""
    d = tmp_path_factory.mktemp("gold")
    T.tabulate("hyde2009", d / "au.pbsdf", shape=GRID, bands=list(BANDS),
               params={"ks": 1.0, "alpha": 0.3, "n": 0.43, "k": 2.45, "rho_d": 0.1, "rho_v": 0.0}, progress=False)
    f = tensor_file.read(d / "au.pbsdf")
    fields = {k: np.asarray(f[k]) for k in ("phi_d", "theta_d", "theta_h", "wvls")}

    def rot(deg):
        c, s = np.cos(np.radians(2 * deg)), np.sin(np.radians(2 * deg))
        return np.array([[1, 0, 0, 0], [0, c, s, 0], [0, -s, c, 0], [0, 0, 0, 1]])

    m = rot(-10.0) @ np.asarray(f["M"], np.float64) @ rot(15.0)
    tensor_file.write(d / "au_turned.pbsdf", {**fields, "M": m.astype(np.float32)})
    return d / "au_turned.pbsdf"


@pytest.mark.parametrize("which", ["spectralon", "gold"])
def test_a_capture_written_from_the_page_acquires_the_table(which, gold, tmp_path):
    table_path = SPECTRALON if which == "spectralon" else gold
    geometry = write_capture(tmp_path / "cap", table_path, which)
    out = tmp_path / "t.pbsdf"
    report = acquire(tmp_path / "cap", out, grid_shape=GRID, jitter=1, figures=which == "gold", progress=False)
    raw = tensor_file.read(tmp_path / "t_raw.pbsdf")
    acq, count = np.asarray(raw["M"], np.float64), np.asarray(raw["count"])
    ref = Table(table_path)
    bands = [int(np.flatnonzero(ref.grids[3] == b)[0]) for b in BANDS]
    truth = ref.m[:, :, :, bands]
    grids = [np.asarray(g, np.float64).ravel() for g in ref.grids[:3]]
    assert acq.shape == GRID + (len(BANDS), 4, 4) and report["bands"] == list(BANDS)

    P, D, H = np.meshgrid(*grids, indexing="ij")
    a, b = node_directions(P.ravel(), D.ravel(), H.ravel())
    above = ((a[2] > 1e-9) & (b[2] > 1e-9)).reshape(GRID)
    gentle = ((a[2] >= 0.5) & (b[2] >= 0.5)).reshape(GRID)  # θi, θo ≤ 60°
    photographed = np.zeros(GRID, bool)
    photographed[:, list(MEASURED_NODES.values())] = True
    finite = np.isfinite(acq).all((-3, -2, -1))

    # Holes exactly where no photograph is; zero below the horizon; one lookup per measured entry.
    assert (acq[~above] == 0).all() and (count[~above] == 0).all()
    assert not finite[above & ~photographed].any() and (count[above & ~photographed] == 0).all()
    assert finite[gentle & photographed].all(), f"{(~finite[gentle & photographed]).sum()} gentle entries unmeasured"
    assert (count[finite & above] == 1).all() and (finite | np.isnan(acq).all((-3, -2, -1))).all()
    filled = np.asarray(tensor_file.read(out)["M"])
    assert np.isfinite(filled).all() and np.array_equal(filled[finite], raw["M"][finite])
    assert (tmp_path / "t_acquisition.json").is_file() and (which == "spectralon" or (tmp_path / "t_coverage.png").is_file())

    ratios, exact, rel, err_rel, n_signed, d_theta = [], [], [], [], np.zeros((4, 4), int), 0.0
    for lid, jd in MEASURED_NODES.items():
        bound, interp, dtd = expected(geometry, lid, grids, truth)
        got, want, ok = acq[:, jd], truth[:, jd], finite[:, jd] & above[:, jd]
        got, want, bound, interp = got[ok], want[ok], bound[ok], interp[ok]
        err = np.abs(got - want)
        assert (err <= bound).all(), (
            f"{which}, light {lid}: {(err > bound).sum()} entries beyond their bound; worst error/bound "
            f"{np.max(err / bound):.3g} at entry {np.unravel_index(np.argmax(err / bound), err.shape)}")
        # What the photographs say at x, to rounding: scale, intensity, retardance, optics and frames all exact.
        off = np.abs(got - interp) / np.abs(interp[..., :1, :1])
        assert off.max() < 1e-5, f"{which}, light {lid}: the acquired value is {off.max():.3g} M00 off the photographs'"
        # Signs: an entry the bound keeps away from zero has the table's sign (a sign error would flip it).
        sure = np.abs(want) > bound
        assert (np.sign(got)[sure] == np.sign(want)[sure]).all()
        n_signed += sure.sum((0, 1))
        ratios.append(np.max(err / bound))
        exact.append(off.max())
        m00 = np.abs(want[..., 0, 0])
        rel.append(bound[..., 0, 0][m00 > 0] / np.median(m00[m00 > 0]))
        err_rel.append(err[..., 0, 0][m00 > 0] / np.median(m00[m00 > 0]))
        d_theta = max(d_theta, np.degrees(np.abs(dtd[ok]).max()))
    print(f"{which}: worst error/bound {max(ratios):.3f}; median bound, error on M00 / median |T00| "
          f"{np.median(np.concatenate(rel)):.4f}, {np.median(np.concatenate(err_rel)):.4f}; off the photographs "
          f"{max(exact):.2g} M00; max |θd(x) − node| {d_theta:.3f}°; signed entries {n_signed.tolist()}")
    assert d_theta < 0.8
    if which == "gold":  # every entry but M03 and M30 (0 here), M01, M10, M02, M20 included, is checked with its sign
        assert (np.delete(n_signed.ravel(), [3, 12]) >= 40).all(), n_signed


# -------------------------------------------------------- bad captures

def test_the_pages_example_is_a_valid_capture(tmp_path):
    """The page's minimal capture.json loads, its sphere is in view, its sixteen settings have rank 16 and its
    light is at θd = 45°."""
    from pbrdf_mitsuba import capture
    from pbrdf_mitsuba import polarimetry as pm
    from pbrdf_mitsuba.acquire import photos

    page = (pathlib.Path(__file__).resolve().parent.parent / "docs" / "CAPTURE.md").read_text()
    text = next(b for b in re.findall(r"```json\n(.*?)```", page, re.S) if "\"pbrdf-capture\"" in b)
    (tmp_path / "capture.json").write_text(text)
    doc = json.loads(text)
    for im in doc["images"]:  # the photographs themselves: any of the camera's size
        write_exr(tmp_path / im["file"], np.full((doc["camera"]["height"], doc["camera"]["width"]), 0.5))
    c = capture.load(tmp_path)
    photos.check_in_view(c, c.sphere_center)
    (ims,) = c.groups().values()
    assert pm.optics_design([im.optics for im in ims], c.retardance[550.0]).rank == 16 and len(ims) == 16
    assert np.degrees(photos.photo_theta_d(c, c.sphere_center)["L090"]) == pytest.approx(45.0)


def test_the_pages_bracketed_example_is_a_valid_capture(tmp_path):
    """The page's lab camera (levels, noise model) and bracketed setting, in
    the minimal capture in place of its first setting: it loads, the three
    exposures are one setting of the sixteen, and its 16-bit TIFFs read
    with the stated saturation."""
    import tifffile

    from pbrdf_mitsuba import capture
    from pbrdf_mitsuba.acquire import photos

    page = (pathlib.Path(__file__).resolve().parent.parent / "docs" / "CAPTURE.md").read_text()
    blocks = re.findall(r"```json\n(.*?)```", page, re.S)
    doc = json.loads(next(b for b in blocks if "\"pbrdf-capture\"" in b))
    lab = json.loads(next(b for b in blocks if "\"noise\"" in b))
    first = lab["images"][0]
    same = lambda im: all(im[k] == first[k] for k in capture.OPTICS)
    doc["camera"] = {**doc["camera"], **lab["camera"]}
    doc["images"] = lab["images"] + [im for im in doc["images"] if not same(im)]
    (tmp_path / "capture.json").write_text(json.dumps(doc))
    shape = (doc["camera"]["height"], doc["camera"]["width"])
    for im in doc["images"]:
        if im["file"].endswith(".tif"):
            (tmp_path / im["file"]).parent.mkdir(parents=True, exist_ok=True)
            tifffile.imwrite(tmp_path / im["file"], np.full(shape, 65520, np.uint16))
        else:
            write_exr(tmp_path / im["file"], np.full(shape, 0.5))
    c = capture.load(tmp_path)
    assert c.noise == capture.Noise(0.37, 9.5) and c.saturation == 65520 and c.black_level == 1024
    sets = photos.settings(c, "L090", 550.0)
    assert len(sets) == 16 and [len(ims) for _, ims in sets].count(3) == 1
    (optics, ims), = [s for s in sets if len(s[1]) == 3]
    e = c.exposure(ims[0])
    assert not e.ok.any() and e.rounding == 1 / 12 and e.radiance[0, 0] == (65520 - 1024) * 100


def small_capture(folder):
    """A valid capture: one arm light, one band, the direct scheme, flat images."""
    entries = [{"file": f"im{k:02d}.exr", "light": "L", "band": 550.0, **opt, "scale": 1.0}
               for k, opt in enumerate(settings("direct", None))]
    for e in entries:
        write_exr(folder / e["file"], np.full((48, 64), 0.5))
    doc = {"format": "pbrdf-capture", "version": 1, "material": "flat", "units": "cm", "camera": dict(CAMERA),
           "sphere": {"radius": RADIUS, "center": CENTER.tolist()}, "bands": [550.0],
           "lights": [{"id": "L", "arm_deg": 90.0, "distance": 90 * RADIUS}], "images": entries}
    return doc


def save(folder, doc):
    (folder / "capture.json").write_text(json.dumps(doc))
    return folder / "capture.json"


def test_the_small_capture_is_valid(tmp_path):
    save(tmp_path, small_capture(tmp_path))
    r = acquire(tmp_path, tmp_path / "out" / "t.pbsdf", grid_shape=GRID, jitter=1, figures=False, progress=False)
    assert r["measured"] > 0


def bad(tmp_path, change):
    doc = small_capture(tmp_path)
    change(tmp_path, doc)
    return save(tmp_path, doc)


def go(capture):
    out = capture.parent / "out"
    shutil.rmtree(out, ignore_errors=True)
    acquire(capture, out / "t.pbsdf", grid_shape=GRID, jitter=1, figures=False, progress=False)


def test_a_missing_image_is_named(tmp_path):
    c = bad(tmp_path, lambda f, d: (f / "im05.exr").unlink())
    with pytest.raises(CaptureError, match=re.escape(str((tmp_path / "im05.exr").resolve())) + ".*no such image"):
        go(c)


def test_an_image_of_the_wrong_size_is_named(tmp_path):
    c = bad(tmp_path, lambda f, d: write_exr(f / "im03.exr", np.ones((24, 32))))
    with pytest.raises(CaptureError, match=r"im03\.exr.*32 × 24 pixels, the camera has 64 × 48"):
        go(c)


def test_a_rank_deficient_setting_list_is_refused(tmp_path):
    def change(f, d):
        d["images"] = d["images"][:8]

    with pytest.raises(CaptureError, match=r"capture\.json: light 'L', 550 nm: the 8 optics settings determine only"):
        go(bad(tmp_path, change))


def test_an_image_in_a_band_not_listed_is_refused(tmp_path):
    def change(f, d):
        d["images"][2]["band"] = 600.0

    with pytest.raises(CaptureError, match=r"capture\.json: images\[2\] \(im02\.exr\): band 600 nm is not in bands"):
        go(bad(tmp_path, change))


def test_an_unknown_light_is_refused(tmp_path):
    def change(f, d):
        d["images"][7]["light"] = "L2"

    with pytest.raises(CaptureError, match=r"capture\.json: images\[7\] \(im07\.exr\): unknown light 'L2'"):
        go(bad(tmp_path, change))


def test_a_sphere_outside_the_image_is_refused(tmp_path):
    def change(f, d):
        d["sphere"]["center"] = (CENTER + 1.5 * RADIUS * camera_rotation()[0]).tolist()

    with pytest.raises(CaptureError, match=r"capture\.json: the sphere .* is not entirely inside the image"):
        go(bad(tmp_path, change))


def test_a_capture_file_that_is_not_json_is_refused(tmp_path):
    small_capture(tmp_path)
    (tmp_path / "capture.json").write_text('{"format": "pbrdf-capture", "version": 1,')
    with pytest.raises(CaptureError, match=r"capture\.json: not JSON"):
        go(tmp_path / "capture.json")


def test_a_retardance_in_radians_is_refused(tmp_path):
    """π/2 written for a quarter-wave plate (radians): the capture is
    refused, saying so, and no table is written (it used to warn of a poor
    condition and write a table whose circular entries are noise)."""
    def change(f, d):
        d["retardance"] = {"light": 1.5708, "camera": 90.0}

    with pytest.raises(CaptureError, match=r"capture\.json: retardance: light at 550 nm is 1\.5708°.*in radians\? "
                                           r"1\.5708 rad is 90°"):
        go(bad(tmp_path, change))
    assert not list(tmp_path.glob("out/*.pbsdf"))


def test_a_saturation_level_at_or_below_the_black_level_is_refused(tmp_path):
    def change(f, d):
        d["camera"].update(saturation=0.01, black_level=0.02)

    with pytest.raises(CaptureError, match=r"capture\.json: camera: saturation \(0\.01\) must be finite and above the "
                                           r"black level \(0\.02\)"):
        go(bad(tmp_path, change))
