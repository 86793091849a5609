"""A digital replica of the acquisition rig (paper §5, §7, Fig. 6).

A sphere with a measured pBRDF, a static camera, a point light on an arm at
longitude α in the camera's horizontal plane (0° = camera direction), light
optics (linear polarizer, then a quarter-wave plate) as Mitsuba sheets facing
the light, camera optics (QWP at θ' = 5θ, then a polarizer at 0°) facing the
sphere. Next-event estimation reaches the light through the optics with the
``volpath`` integrator (null transmission on shadow rays).

Conventions: a Stokes frame is (x, y, z) with z the propagation direction,
y the rig's up (+y) and x = y × z, horizontal. Optics angles are measured in
that frame as in paper Eq. 2. On a sheet facing the light, Mitsuba's
``polarizer`` measures its angle the same way and its ``retarder`` with the
opposite sign (both found by rendering, locked by tests); ``scene`` converts.

The "recording" is what the camera would see if the table were the truth,
computed per pixel from the geometry with the core's C ABI and Mueller
calculus, without Mitsuba's light transport.
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

from . import polarimetry as pm
from .core import Bsdf
from .reference import normalize, rotator, stokes_basis

UP = np.array([0.0, 1.0, 0.0])
# The paper's 147 arm positions.
PAPER_ANGLES = np.linspace(9.0, 173.0, 147)


def _frame_x(d):
    """x axis of the rig's Stokes frame for propagation directions d (3, n)."""
    return normalize(np.cross(UP[:, None], d, axis=0))


@dataclasses.dataclass
class Rig:
    material: str
    plugin: str = "pbrdf"
    # Scene units: only ratios matter. Mitsuba's retarder refers its fast axis
    # to the sheet's x axis without projecting it onto the plane normal to the
    # ray, an error of about the angle of incidence (found with this rig):
    # distances of 400 radii keep every ray within 0.15° of the sheets'
    # normals, so that error stays below the renders' noise.
    radius: float = 0.5
    camera_distance: float = 200.0
    light_distance: float = 200.0  # the calibrated virtual distance
    light_intensity: float = 40000.0  # radiance ≈ BSDF·cos
    res: int = 48
    band: float = 550.0
    retardance_light: float = 90.0  # degrees, per band for achromatic QWPs
    retardance_camera: float = 90.0

    @property
    def fov(self) -> float:
        return float(np.degrees(2 * np.arctan(1.08 * self.radius / self.camera_distance)))

    def light_position(self, alpha_deg: float) -> np.ndarray:
        a = np.radians(alpha_deg)
        return self.light_distance * np.array([np.sin(a), 0.0, np.cos(a)])

    # ---------------------------------------------------------------- scenes
    def _sheet(self, center, normal, bsdf):
        import mitsuba as mi

        d = -normal  # propagation direction through a sheet facing the light
        x = _frame_x(d[:, None])[:, 0]
        y = np.cross(normal, x)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, normal, center
        return {"type": "rectangle", "to_world": mi.ScalarTransform4f(m.tolist()), "bsdf": bsdf}

    @staticmethod
    def _optic(kind, angle_deg, retardance=90.0):
        sign = -1.0 if kind == "retarder" else 1.0
        b = {"type": kind, "theta": {"type": "uniform", "value": sign * float(angle_deg)}}
        if kind == "retarder":
            b["delta"] = {"type": "uniform", "value": float(retardance)}
        return b

    def scene(self, alpha_deg: float, light_optics=(), camera_optics=(), spp: int = 64, stokes: bool = True):
        """The rig as a Mitsuba scene. ``light_optics``/``camera_optics``:
        sequences of (kind, angle in degrees) in the order light meets them."""
        import mitsuba as mi

        L = self.light_position(alpha_deg)
        a = L / np.linalg.norm(L)
        integ = {"type": "volpath", "max_depth": 2 + len(light_optics) + len(camera_optics)}
        d = {"type": "scene",
             "integrator": {"type": "stokes", "integrator": integ} if stokes else integ,
             "sensor": {"type": "perspective", "fov": self.fov,
                        "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, self.camera_distance],
                                                                    target=[0, 0, 0], up=UP.tolist()),
                        "film": {"type": "hdrfilm", "width": self.res, "height": self.res,
                                 "rfilter": {"type": "box"}},
                        "sampler": {"type": "independent", "sample_count": spp}},
             "light": {"type": "point", "position": L.tolist(),
                       "intensity": {"type": "uniform", "value": self.light_intensity}},
             "sample": {"type": "sphere", "radius": self.radius,
                        "bsdf": {"type": self.plugin, "filename": str(self.material), "wavelength": self.band}}}
        # Optics 10 % of the way from the light and from the camera: there the
        # beams are narrower than the unit sheets, which stay out of each
        # other's way for arm angles ≥ 9°.
        for i, (kind, ang) in enumerate(light_optics):
            c = L * (0.9 - 0.002 * i)
            d[f"light_optic{i}"] = self._sheet(c, a, self._optic(kind, ang, self.retardance_light))
        zc = np.array([0.0, 0.0, 1.0])
        for i, (kind, ang) in enumerate(camera_optics):
            c = zc * self.camera_distance * (0.9 + 0.002 * i)
            d[f"camera_optic{i}"] = self._sheet(c, -zc, self._optic(kind, ang, self.retardance_camera))
        return mi.load_dict(d)

    # ------------------------------------------------------------- geometry
    def pixel_geometry(self, alpha_deg: float, supersample: int = 4):
        """Per pixel and sub-pixel sample: hit mask, position, normal, and the
        directions to the camera and the light. Rays come from Mitsuba's own
        camera model (sensor.sample_ray); the rest is computed here."""
        import mitsuba as mi

        sensor = mi.load_dict({"type": "perspective", "fov": self.fov,
                               "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, self.camera_distance],
                                                                           target=[0, 0, 0], up=UP.tolist()),
                               "film": {"type": "hdrfilm", "width": self.res, "height": self.res}})
        s = supersample
        offs = (np.arange(s) + 0.5) / s
        j, i, v, u = np.meshgrid(np.arange(self.res), np.arange(self.res), offs, offs, indexing="ij")
        pos = np.stack([((i + u) / self.res).ravel(), ((j + v) / self.res).ravel()])
        if mi.variant().startswith(("llvm", "cuda")):
            ray, _ = sensor.sample_ray(0, 0.5, mi.Point2f(pos), mi.Point2f(0.5, 0.5))
            d = np.array(ray.d)
        else:
            d = np.stack([np.array(sensor.sample_ray(0, 0.5, p, [0.5, 0.5])[0].d) for p in pos.T], axis=1)
        o = np.array([0.0, 0.0, self.camera_distance])[:, None]
        # Closest approach first: |o| ≫ r makes the textbook quadratic cancel.
        d = normalize(d.astype(np.float64))
        t_c = -(o * d).sum(0)
        p = o + t_c * d
        h2 = self.radius ** 2 - (p * p).sum(0)
        hit = h2 > 0
        x = o + (t_c - np.sqrt(np.maximum(h2, 0))) * d
        n = normalize(x)
        L = self.light_position(alpha_deg)[:, None]
        to_light = L - x
        dist2 = np.einsum("in,in->n", to_light, to_light)
        wi = to_light / np.sqrt(dist2)
        wo = -d
        lit = hit & (np.einsum("in,in->n", n, wi) > 0) & (np.einsum("in,in->n", n, wo) > 0)
        return dict(shape=(self.res, self.res, s, s), hit=hit, lit=lit, x=x, n=n, to_camera=wo, to_light=wi,
                    dist2=dist2)

    def camera_mueller(self, geom, bsdf: Bsdf):
        """Per sample, the Mueller matrix (n, 4, 4) from the light's Stokes
        frame to the camera's, including cosθ and the inverse-square falloff."""
        n, wo_w, wi_w = geom["n"], geom["to_camera"], geom["to_light"]
        # Any tangent frame: the result is expressed on world bases below.
        helper = np.where(np.abs(n[0:1]) < 0.9, np.array([[1.0], [0], [0]]), np.array([[0.0], [1], [0]]))
        s = normalize(np.cross(helper, n, axis=0))
        t = np.cross(n, s, axis=0)
        to_local = lambda v: np.stack([np.einsum("in,in->n", s, v), np.einsum("in,in->n", t, v),
                                       np.einsum("in,in->n", n, v)])
        to_world = lambda v: s * v[0] + t * v[1] + n * v[2]
        wi_l, wo_l = to_local(wo_w), to_local(wi_w)  # Mitsuba: si.wi toward the camera
        m = bsdf.eval(wi_l, wo_l)[..., 0].astype(np.float64)  # radiance mode
        m = np.nan_to_num(m)
        d_in, d_out = -wi_w, wo_w
        b_in, b_out = to_world(stokes_basis(-wo_l)), to_world(stokes_basis(wi_l))
        r_in = rotator(d_in, _frame_x(d_in), b_in)  # light frame → BSDF input basis
        r_out = rotator(d_out, b_out, _frame_x(d_out))  # BSDF output basis → camera frame
        m = r_out @ m @ r_in
        falloff = self.light_intensity / geom["dist2"]
        return m * (falloff * geom["lit"])[:, None, None]

    def table_frames(self, geom):
        """Eq. 6: rotations C_in (light frame → the table's incident frame)
        and C_out (table's outgoing frame → camera frame), per sample."""
        a, b = geom["to_light"], geom["to_camera"]
        diff = normalize(a - b)
        x1 = normalize(np.cross(diff, a, axis=0))
        x2 = normalize(np.cross(diff, b, axis=0))
        d_in, d_out = -a, b
        return rotator(d_in, _frame_x(d_in), x1), rotator(d_out, x2, _frame_x(d_out))


def average_pixels(values, shape):
    """Average sub-pixel samples (n, ...) into pixels (res, res, ...)."""
    res, _, s, _ = shape
    return values.reshape((res, res, s * s) + values.shape[1:]).mean(axis=2)


def interior(geom):
    """Pixels whose every sub-pixel sample is lit (away from silhouette and terminator)."""
    res, _, s, _ = geom["shape"]
    return geom["lit"].reshape(res, res, s * s).all(axis=2)


# Illumination states of the direct mode: (polarizer, QWP) angles giving
# horizontal, vertical, +45° and circular light.
DIRECT_STATES = ((0.0, 0.0), (90.0, 90.0), (45.0, 45.0), (0.0, 45.0))


def render_stokes(scene, seed: int = 0) -> np.ndarray:
    """(res, res, 4) camera Stokes image of a rig scene (stokes integrator)."""
    import mitsuba as mi

    from . import render

    img = np.array(render(scene, seed=seed))
    first = 1 if mi.is_monochromatic else 3
    return img[..., first:first + 12].reshape(img.shape[:2] + (4, 3)).mean(-1)


def direct_light_states(retardance_deg: float = 90.0) -> np.ndarray:
    """The direct mode's light Stokes vectors as columns (4 × 4), unit
    unpolarized input, in the light's frame, through a retarder of the
    given retardance (the light arm's)."""
    return np.array([(pm.retarder(np.radians(q), np.radians(retardance_deg)) @ pm.linear_polarizer(np.radians(p)))[:, 0]
                     for p, q in DIRECT_STATES]).T


def acquire_direct(rig: Rig, alpha_deg: float, spp: int = 256, seed: int = 0):
    """Direct mode: four renders with linearly independent light states and
    the stokes integrator; M (res, res, 4, 4) from the light's frame to the
    camera's solves S_out = M·S_in exactly per pixel."""
    s_in = direct_light_states(rig.retardance_light)
    outs = np.stack([render_stokes(rig.scene(alpha_deg, [("polarizer", p), ("retarder", q)], spp=spp), seed + k)
                     for k, (p, q) in enumerate(DIRECT_STATES)], axis=-1)
    return outs @ np.linalg.inv(s_in), outs


def physical_settings(thetas_deg):
    """(light optics, camera optics) of each retarder setting θ: polarizer 0°
    → QWP θ, and QWP 5θ → polarizer 0°."""
    return [([("polarizer", 0.0), ("retarder", t)], [("retarder", 5 * t), ("polarizer", 0.0)]) for t in thetas_deg]


def physical_design(thetas_deg, retardance=(90.0, 90.0), rcond: float = 1e-6) -> pm.Design:
    """The least-squares design of retarder settings θ (degrees) with the
    (light, camera) QWP retardances; refuses one that does not determine all
    16 Mueller entries (a solve would report the missing ones as 0)."""
    design = pm.Design(np.radians(thetas_deg), 5.0, *np.radians(retardance), warn=False, rcond=rcond)
    if design.rank < 16:
        raise ValueError(f"rank {design.rank} of 16: these {len(design.thetas)} retarder settings (retardance "
                         f"{retardance[0]:g}°/{retardance[1]:g}°) leave Mueller entries undetermined")
    return design


def acquire_physical(rig: Rig, alpha_deg: float, thetas_deg, spp: int = 256, seed: int = 0, rcond: float = 1e-6):
    """Physical mode: one render through both optics arms per retarder
    setting, then the per-pixel least-squares reconstruction (paper Eq. 4)."""
    design = physical_design(thetas_deg, (rig.retardance_light, rig.retardance_camera), rcond)
    f = np.stack([render_stokes(rig.scene(alpha_deg, lo, co, spp=spp), seed + k)[..., 0]
                  for k, (lo, co) in enumerate(physical_settings(thetas_deg))], axis=-1)
    return design.solve(f), f, design


def record(rig: Rig, alpha_deg: float, thetas_deg=None, supersample: int = 3):
    """The "recording": per pixel, the camera-frame Mueller matrix (res, res,
    4, 4) that the table predicts, and, for retarder settings, the
    intensities (res, res, K) the camera records; plus the geometry."""
    geom = rig.pixel_geometry(alpha_deg, supersample)
    m = rig.camera_mueller(geom, Bsdf(rig.material, wavelength=rig.band))
    out = {"geometry": geom, "mueller": average_pixels(m, geom["shape"]), "interior": interior(geom)}
    if thetas_deg is not None:
        rows = [np.outer(a, p) for p, a in pm.settings(np.radians(thetas_deg), 5.0, np.radians(rig.retardance_light),
                                                        np.radians(rig.retardance_camera))]
        out["intensities"] = np.stack([np.einsum("ij,pij->p", r, out["mueller"].reshape(-1, 4, 4))
                                       .reshape(rig.res, rig.res) for r in rows], axis=-1)
    return out


def _write_png(path, img):
    import mitsuba as mi

    mi.Bitmap(np.ascontiguousarray(img)).write(str(path))


def _write_exr(path, stack):
    import mitsuba as mi

    mi.Bitmap(np.ascontiguousarray(stack, dtype=np.float32)).write(str(path))


def use_rig_variant() -> None:
    """Sets llvm_ad_mono_polarized, the rig's variant (with a clear error
    where libLLVM is missing)."""
    from . import set_variant

    set_variant("llvm_ad_mono_polarized")


def acquire_angle(rig: Rig, alpha: float, mode: str, thetas=None, spp: int = 256, seed: int = 0, rec=None):
    """One light angle: renders (direct or physical mode), reconstructs, and
    compares with the recording (``rec`` from ``record``, made here if not
    given). Returns the report row and the arrays the figures are made of."""
    rec = rec or record(rig, alpha, thetas if mode == "physical" else None)
    inner = rec["interior"]
    if mode == "direct":
        m, outs = acquire_direct(rig, alpha, spp, seed)
        stack = outs.reshape(rig.res, rig.res, 16)
        rendered = np.moveaxis(outs[..., 0, :], -1, 0)
        recorded = np.moveaxis((rec["mueller"] @ direct_light_states(rig.retardance_light))[..., 0, :], -1, 0)
    else:
        m, f, _ = acquire_physical(rig, alpha, thetas, spp, seed)
        stack = f
        rendered, recorded = np.moveaxis(f, -1, 0)[:6], np.moveaxis(rec["intensities"], -1, 0)[:6]
    arrays = {"m": m, "inner": inner, "stack": stack, "rendered": rendered, "recorded": recorded,
              "recorded_mueller": rec["mueller"]}
    return compare(arrays, alpha, rig.band, mode), arrays


def compare(arrays, alpha: float, band: float, mode: str) -> dict:
    """The report row of one light angle: rendered vs recorded images and
    reconstructed vs recorded Mueller matrices, over fully lit pixels."""
    inner, m, rec = arrays["inner"], arrays["m"], arrays["recorded_mueller"]
    rendered, recorded = arrays["rendered"], arrays["recorded"]
    row = {"alpha": float(alpha), "band": float(band), "mode": mode, "pixels": int(inner.sum()),
           "image_rel_rmse": None, "mueller_rmse_over_m00": None, "worst_entry": None}
    if inner.any():  # errors over pixels whose whole footprint is lit
        scale = float(np.abs(rec[inner][:, 0, 0]).mean())
        row["image_rel_rmse"] = float(np.sqrt(np.mean((rendered - recorded)[:, inner] ** 2))
                                      / np.abs(recorded[:, inner]).mean())
        entry = np.sqrt(np.mean((m - rec)[inner] ** 2, axis=0)) / scale
        row["mueller_rmse_over_m00"] = float(entry.mean())
        row["worst_entry"] = [int(v) for v in np.unravel_index(np.argmax(entry), (4, 4))]
    return row


def write_figures(prefix: str, arrays) -> list[str]:
    """Writes the image stack and the labelled figures of one light angle
    (file names ``prefix`` + suffix); returns the paths."""
    from . import visualize

    m, inner = arrays["m"], arrays["inner"]
    files = {"_stack.exr": None, "_mueller.png": visualize.mueller_grid(m, inner),
             "_rendered_vs_recorded.png": visualize.side_by_side(arrays["rendered"], arrays["recorded"])}
    files.update({f"_{k}.png": v for k, v in visualize.stokes_maps(m[..., :, 0], inner).items()})
    out = []
    for suffix, img in files.items():
        path = prefix + suffix
        _write_exr(path, arrays["stack"]) if img is None else _write_png(path, img)
        out.append(path)
    return out


def run(material, angles, band=550.0, mode="direct", out="out/rig", res=64, spp=256, k=36, plugin="pbrdf",
        retardance=90.0, log=print):
    """Acquires, reconstructs and writes the figures for each light angle
    into ``out`` (one process, in order); returns the report rows. The
    command line runs the same per-angle work as a resumable job
    (``pbrdf_mitsuba.replica``)."""
    import os
    import time

    use_rig_variant()
    os.makedirs(out, exist_ok=True)
    rig = Rig(str(material), plugin=plugin, res=res, band=band, retardance_light=retardance,
              retardance_camera=retardance)
    thetas = np.degrees(pm.retarder_angles(k))
    report = []
    for n, alpha in enumerate(angles):
        t0 = time.time()
        row, arrays = acquire_angle(rig, alpha, mode, thetas, spp)
        write_figures(f"{out}/alpha{alpha:05.1f}_{band:.0f}nm", arrays)
        row["seconds"] = time.time() - t0
        report.append(row)
        log(f"[{n + 1}/{len(angles)}] α = {alpha:g}°: {row['pixels']} fully lit pixels, images rel. RMSE "
            f"{row['image_rel_rmse'] or float('nan'):.3%}, Mueller RMSE/M00 "
            f"{row['mueller_rmse_over_m00'] or float('nan'):.4f} ({row['seconds']:.1f} s)", flush=True)
    return report


def table_bands(material) -> list[float]:
    """The band centres (nm) of a table, as the core reads them."""
    return Bsdf(material).band_centres  # reads the header and grids only


def _shard(s: str) -> tuple[int, int]:
    import argparse

    try:
        i, n = (int(v) for v in s.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n (e.g. 0/8), got {s!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"shard {s}: needs 0 ≤ i < n")
    return i, n


def main(argv=None):
    """``python -m pbrdf_mitsuba.rig [report OUT | options]``: the replica job, or its report."""
    import os

    from . import replica
    from ._cli import Parser, float_list, positive_int
    from ._cli import run as run_cli

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["report"]:
        rp = Parser(prog="python -m pbrdf_mitsuba.rig report",
                    description="Rebuilds report.md and errors.svg of a replica's output folder from its manifests.")
        rp.add_argument("out", help="the replica's output folder")
        a = rp.parse_args(argv[1:])
        if not os.path.isdir(a.out):
            rp.error(f"{a.out}: no such folder")
        return run_cli(rp.prog, lambda: print(replica.report(a.out)) or 0)

    ap = Parser(prog="python -m pbrdf_mitsuba.rig", description=__doc__.split("\n\n")[0] + " Runs the "
                "acquisition as a resumable job of one task per (material, band, light angle, mode); "
                "'report OUT' rebuilds the report from the manifests.")
    ap.add_argument("--material", required=True, nargs="+", help="one or more .pbsdf tables")
    ap.add_argument("--angles", default="paper",
                    help="light arm longitudes in degrees, comma-separated, each strictly between 0 (the camera) "
                         "and 180; 'paper': the paper's 147 positions, 9 to 173")
    ap.add_argument("--band", "--bands", dest="band", default="550",
                    help="band centre(s) in nm, comma-separated, each one of the table's bands; or 'all'")
    ap.add_argument("--mode", choices=["direct", "physical"], default="direct",
                    help="direct: 4 illumination states and the stokes integrator; physical: K retarder "
                         "settings and least squares (paper Eq. 4)")
    ap.add_argument("--out", default="out/rig", help="output folder: <material>/<band>nm/<mode>/alpha<angle>/ per task, "
                    "report.md and errors.svg")
    ap.add_argument("--res", type=positive_int, default=64, help="image width and height in pixels")
    ap.add_argument("--spp", type=positive_int, default=256, help="samples per pixel")
    ap.add_argument("--k", type=positive_int, default=36,
                    help="retarder settings in physical mode (at least 16: M has 16 entries)")
    ap.add_argument("--plugin", choices=["pbrdf", "measured_polarized"], default="pbrdf",
                    help="the BSDF plugin rendering the material")
    ap.add_argument("--retardance", type=float_list(0, 180, "--retardance"), default=[90.0],
                    help="QWP retardance in degrees, one value or one per band (achromatic plates deviate)")
    ap.add_argument("--workers", type=positive_int, default=1,
                    help="local worker processes (this process only supervises them, so that one Ctrl-C stops "
                         "the job at once)")
    ap.add_argument("--scheduler", default=None, help="a Dask scheduler's address (e.g. tcp://host:8786): run there")
    ap.add_argument("--shard", type=_shard, default=(0, 1), metavar="I/N",
                    help="run only tasks I, I+N, I+2N, … (a job array's element I of N; no engine needed)")
    ap.add_argument("--redo-mismatched", action="store_true",
                    help="replace task folders that hold other settings, another table or files the job did not "
                         "write (refused otherwise)")
    a = ap.parse_args(argv)
    for mat in a.material:
        if not os.path.isfile(mat):
            ap.error(f"{mat}: no such file")
    if a.mode == "physical" and a.k < 16:
        ap.error(f"--k {a.k}: physical mode needs at least 16 retarder settings to determine the 16 Mueller entries")
    if a.angles.strip() == "paper":
        angles = [float(x) for x in PAPER_ANGLES]
    else:
        try:
            angles = float_list(0, 180, "--angles")(a.angles)
        except Exception as e:  # noqa: BLE001 (argparse's type error, reported as one line)
            ap.error(str(e))

    def body():
        bands = {}
        for mat in a.material:
            have = table_bands(mat)
            if a.band.strip() == "all":
                bands[mat] = have
                continue
            try:
                want = [float(b) for b in a.band.split(",")]
            except ValueError:
                ap.error(f"--band {a.band}: expected numbers in nm or 'all'")
            missing = [b for b in want if not any(abs(b - h) < 1e-3 for h in have)]
            if missing:
                ap.error(f"--band {missing[0]:g}: not one of the table's bands ({', '.join(f'{h:g}' for h in have)} nm); "
                         "the rig renders the table's bands, it does not extrapolate")
            bands[mat] = want
        all_bands = sorted({b for bs in bands.values() for b in bs})
        ret = a.retardance
        if len(ret) not in (1, len(all_bands)):
            ap.error("--retardance needs one value or one per band")
        retardance = dict(zip(all_bands, ret * len(all_bands) if len(ret) == 1 else ret))
        if a.mode == "physical":
            for r in sorted(set(retardance.values())):
                try:
                    physical_design(np.degrees(pm.retarder_angles(a.k)), (r, r))
                except ValueError as e:
                    ap.error(f"--k {a.k}, --retardance {r:g}: {e}")
        settings = replica.Settings(out=a.out, res=a.res, spp=a.spp, k=a.k, plugin=a.plugin, retardance=retardance)
        todo = replica.tasks(a.material, bands.get, angles, a.mode)
        replica.run_job(todo, settings, workers=a.workers, scheduler=a.scheduler, shard=a.shard,
                        redo_mismatched=a.redo_mismatched)
        print(f"{replica.report(a.out)}: {len(todo)} tasks"
              + (f" (shard {a.shard[0]}/{a.shard[1]})" if a.shard != (0, 1) else ""), flush=True)
        return 0

    try:
        return run_cli(ap.prog, body)
    except KeyboardInterrupt:
        print(f"\n{ap.prog}: interrupted: complete tasks are kept, no partial one; run again to resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
