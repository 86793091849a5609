"""A digital replica of the acquisition rig (paper §5, §7, Fig. 6).

A sphere with a measured pBRDF, a static camera, a point light on an arm at
longitude α in the camera's horizontal plane (0° = camera direction), light
optics (linear polarizer, then a quarter-wave plate) as Mitsuba sheets facing
the light, camera optics (QWP at θ' = 5θ, then a polarizer at 0°) facing the
sphere. Next-event estimation reaches the light through the optics with the
``volpath`` integrator (null transmission on shadow rays).

Conventions: Stokes frames are ``geometry``'s horizontal frames, (x, y, z) with
z the propagation direction, y the rig's up (+y) and x = y × z, horizontal.
Optics angles are measured in them as in paper Eq. 2. On a sheet facing the
light, Mitsuba's ``polarizer`` measures its angle the same way and its
``retarder`` with the opposite sign (both found by rendering, locked by
tests); ``scene`` converts.

The "recording" is what the camera would see if the table were the truth,
computed per pixel from the geometry with the core's C ABI and Mueller
calculus, without Mitsuba's light transport. The command line
(``python -m pbrdf_mitsuba.rig``, ``pbrdf-rig``) runs the rig as a job
(``replica``) and lives in ``rig/__main__.py``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from .. import geometry as geo
from .. import polarimetry as pm
from ..core import Bsdf

# The paper's 147 arm positions.
PAPER_ANGLES = np.linspace(9.0, 173.0, 147)
# The image's half width at the sphere, in sphere radii: the sphere fills the frame.
FRAME = 1.08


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
    # Where the sphere really is (the arm turns about the origin, the camera
    # aims at it): off the origin, a misplaced sample to calibrate.
    center: tuple = (0.0, 0.0, 0.0)
    frame: float = FRAME  # the image's half width at the sphere, in radii
    retardance_light: float = 90.0  # degrees, per band for achromatic QWPs
    retardance_camera: float = 90.0
    # "volpath", or "polarized_prb" (differentiable, memory independent of the AD graph)
    integrator: str = "volpath"

    @property
    def fov(self) -> float:
        return float(np.degrees(2 * np.arctan(self.frame * self.radius / self.camera_distance)))

    def light_position(self, alpha_deg: float) -> np.ndarray:
        return self.light_distance * geo.arm_direction(alpha_deg)

    def _sensor(self, **film) -> dict:
        """The camera on +z looking at the sphere, y up (Mitsuba's perspective sensor)."""
        import mitsuba as mi

        # A mono variant's film is luminance: asked for RGB, it says so once per scene.
        pixels = "luminance" if mi.is_monochromatic else "rgb"
        return {"type": "perspective", "fov": self.fov,
                "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, self.camera_distance], target=[0, 0, 0],
                                                           up=geo.UP.tolist()),
                "film": {"type": "hdrfilm", "width": self.res, "height": self.res, "pixel_format": pixels, **film}}

    # ---------------------------------------------------------------- scenes
    def _sheet(self, center, normal, bsdf):
        import mitsuba as mi

        d = -normal  # propagation direction through a sheet facing the light
        x = geo.horizontal_frame_x(d[:, None])[:, 0]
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
        a = geo.arm_direction(alpha_deg)
        integ = {"type": self.integrator, "max_depth": 2 + len(light_optics) + len(camera_optics)}
        if self.integrator == "polarized_prb":  # writes the Stokes channels itself
            integ["stokes"] = stokes
        elif stokes:
            integ = {"type": "stokes", "integrator": integ}
        d = {"type": "scene",
             "integrator": integ,
             "sensor": {**self._sensor(rfilter={"type": "box"}),
                        "sampler": {"type": "independent", "sample_count": spp}},
             "light": {"type": "point", "position": L.tolist(),
                       "intensity": {"type": "uniform", "value": self.light_intensity}},
             "sample": {"type": "sphere", "radius": self.radius, "center": list(map(float, self.center)),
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
        """Per pixel and sub-pixel sample, what ``geometry.sphere_pixels``
        gives (hit and lit masks, position, normal, directions to the camera
        and the light, squared distance to the light) and the samples'
        ``shape`` (res, res, s, s). Rays come from Mitsuba's own camera model
        (sensor.sample_ray)."""
        import mitsuba as mi

        sensor = mi.load_dict(self._sensor())
        s = supersample
        offs = (np.arange(s) + 0.5) / s
        j, i, v, u = np.meshgrid(np.arange(self.res), np.arange(self.res), offs, offs, indexing="ij")
        pos = np.stack([((i + u) / self.res).ravel(), ((j + v) / self.res).ravel()])
        if mi.variant().startswith(("llvm", "cuda")):
            ray, _ = sensor.sample_ray(0, 0.5, mi.Point2f(pos), mi.Point2f(0.5, 0.5))
            d = np.array(ray.d)
        else:
            d = np.stack([np.array(sensor.sample_ray(0, 0.5, p, [0.5, 0.5])[0].d) for p in pos.T], axis=1)
        c = np.asarray(self.center, np.float64)
        geom = geo.sphere_pixels(np.array([0.0, 0.0, self.camera_distance]) - c, d, self.radius,
                                 self.light_position(alpha_deg) - c)
        geom["x"] = geom["x"] + c[:, None]
        return dict(shape=(self.res, self.res, s, s), **geom)

    def silhouette(self, spp: int = 64, seed: int = 0) -> np.ndarray:
        """The sphere's coverage of each pixel (res, res): a black sphere
        before a uniformly bright background, 1 − the rendered radiance."""
        import mitsuba as mi

        from .. import render

        scene = mi.load_dict({"type": "scene", "integrator": {"type": "path", "max_depth": 2},
                              "sensor": {**self._sensor(rfilter={"type": "box"}),
                                         "sampler": {"type": "independent", "sample_count": spp}},
                              "background": {"type": "constant", "radiance": {"type": "uniform", "value": 1.0}},
                              "sample": {"type": "sphere", "radius": self.radius, "center": list(map(float, self.center)),
                                         "bsdf": {"type": "diffuse", "reflectance": {"type": "uniform", "value": 0.0}}}})
        img = np.array(render(scene, seed=seed), dtype=np.float64)
        return 1.0 - (img[..., 0] if img.ndim == 3 else img)

    def camera_mueller(self, geom, bsdf: Bsdf):
        """Per sample, the Mueller matrix (n, 4, 4) from the light's Stokes
        frame to the camera's, including cosθ and the inverse-square falloff."""
        return geo.camera_mueller(geom, bsdf, self.light_intensity)

    def table_frames(self, geom):
        """Eq. 6: rotations C_in (light frame → the table's incident frame)
        and C_out (table's outgoing frame → camera frame), per sample."""
        a, b = geom["to_light"], geom["to_camera"]
        return geo.table_rotations(a, b, geo.horizontal_frame_x(-a), geo.horizontal_frame_x(b))


def average_pixels(values, shape):
    """Average sub-pixel samples (n, ...) into pixels (res, res, ...)."""
    res, _, s, _ = shape
    return values.reshape((res, res, s * s) + values.shape[1:]).mean(axis=2)


def interior(geom):
    """Pixels whose every sub-pixel sample is lit (away from silhouette and terminator)."""
    res, _, s, _ = geom["shape"]
    return geom["lit"].reshape(res, res, s * s).all(axis=2)


# Illumination states of the direct mode: (polarizer, QWP) angles giving
# horizontal, vertical, +45° and circular light, and their names.
DIRECT_STATES = ((0.0, 0.0), (90.0, 90.0), (45.0, 45.0), (0.0, 45.0))
STATE_NAMES = ("horizontal", "vertical", "diagonal", "circular")


def render_stokes(scene, seed: int = 0) -> np.ndarray:
    """(res, res, 4) camera Stokes image of a rig scene (stokes integrator)."""
    import mitsuba as mi

    from .. import render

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


def physical_settings(thetas_deg, offsets=(0.0, 0.0, 0.0, 0.0)):
    """(light optics, camera optics) of each retarder setting θ: polarizer 0°
    → QWP θ, and QWP 5θ → polarizer 0°; ``offsets`` (degrees) are added to
    the light polarizer, light QWP, camera QWP and camera polarizer (a
    misaligned rig)."""
    pl, ql, qc, pc = offsets
    return [([("polarizer", pl), ("retarder", t + ql)], [("retarder", 5 * t + qc), ("polarizer", pc)])
            for t in thetas_deg]


def physical_design(thetas_deg, retardance=(90.0, 90.0), rcond: float = 1e-6) -> pm.Design:
    """The least-squares design of retarder settings θ (degrees) with the
    (light, camera) QWP retardances, refused where rank-deficient."""
    design = pm.Design(np.radians(thetas_deg), 5.0, *np.radians(retardance), warn=False, rcond=rcond)
    return pm.require_full_rank(design, f"retarder settings with retardance {retardance[0]:g}°/{retardance[1]:g}°")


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


def _write_png(path, fig):
    from .. import visualize

    visualize.save(fig, path)


def _write_exr(path, image, channels, header: dict):
    """An EXR of ``image`` (H, W, C) with its channels named and ``header``
    (strings and numbers) as attributes."""
    import mitsuba as mi

    bmp = mi.Bitmap(np.ascontiguousarray(image, dtype=np.float32), mi.Bitmap.PixelFormat.MultiChannel, list(channels))
    for k, v in header.items():
        bmp.metadata()[k] = v
    bmp.write(str(path))


def use_rig_variant() -> None:
    """Sets llvm_ad_mono_polarized, the rig's variant (with a clear error
    where libLLVM is missing)."""
    from .. import set_variant

    set_variant("llvm_ad_mono_polarized")


def stack_channels(mode: str, thetas=None) -> list[str]:
    """The names of the channels of a light angle's stack: per Stokes
    component and light state in direct mode (``horizontal.S0``: EXR's
    layer.channel), per retarder setting in physical mode (``k01_theta12p5``:
    the angle to 0.01°, with 'p' for its point, which EXR readers would take
    for a layer separator; the header has the exact angles)."""
    if mode == "direct":
        return [f"{state}.S{c}" for c in range(4) for state in STATE_NAMES]  # component major, as the stack
    return [f"k{k:02d}_theta" + f"{t:.2f}".rstrip("0").rstrip(".").replace(".", "p") for k, t in enumerate(thetas)]


def image_names(mode: str, thetas=None) -> list[str]:
    """The names of the images compared with the recording (``acquire_angle``'s rendered and recorded)."""
    if mode == "direct":
        return [f"{state} light: s₀" for state in STATE_NAMES]
    return [f"k = {k}: θ = {t:.4g}°" for k, t in enumerate(thetas[:6])]


def acquire_angle(rig: Rig, alpha: float, mode: str, thetas=None, spp: int = 256, seed: int = 0, rec=None):
    """One light angle: renders (direct or physical mode), reconstructs, and
    compares with the recording (``rec`` from ``record``, made here if not
    given). Returns the report row and the arrays the figures are made of,
    with the names of the stack's channels and of the compared images."""
    rec = rec or record(rig, alpha, thetas if mode == "physical" else None)
    inner = rec["interior"]
    if mode == "direct":
        m, outs = acquire_direct(rig, alpha, spp, seed)
        stack = outs.reshape(rig.res, rig.res, 16)  # outs is (…, component, state)
        rendered = np.moveaxis(outs[..., 0, :], -1, 0)
        recorded = np.moveaxis((rec["mueller"] @ direct_light_states(rig.retardance_light))[..., 0, :], -1, 0)
    else:
        m, f, _ = acquire_physical(rig, alpha, thetas, spp, seed)
        stack = f
        rendered, recorded = np.moveaxis(f, -1, 0)[:6], np.moveaxis(rec["intensities"], -1, 0)[:6]
    arrays = {"m": m, "inner": inner, "stack": stack, "rendered": rendered, "recorded": recorded,
              "recorded_mueller": rec["mueller"], "stack_channels": stack_channels(mode, thetas),
              "image_names": image_names(mode, thetas)}
    return compare(arrays, alpha, rig.band, mode), arrays


def entry_errors(m, rec, inner) -> np.ndarray:
    """Per Mueller entry (4 × 4), the RMSE of ``m`` against the recording
    ``rec`` over the pixels ``inner``, relative to the recording's mean M00 there."""
    return np.sqrt(np.mean((m - rec)[inner] ** 2, axis=0)) / float(np.abs(rec[inner][:, 0, 0]).mean())


def compare(arrays, alpha: float, band: float, mode: str) -> dict:
    """The report row of one light angle: rendered vs recorded images and
    reconstructed vs recorded Mueller matrices, over fully lit pixels."""
    inner, m, rec = arrays["inner"], arrays["m"], arrays["recorded_mueller"]
    rendered, recorded = arrays["rendered"], arrays["recorded"]
    row = {"alpha": float(alpha), "band": float(band), "mode": mode, "pixels": int(inner.sum()),
           "image_rel_rmse": None, "mueller_rmse_over_m00": None, "worst_entry": None}
    if inner.any():  # errors over pixels whose whole footprint is lit
        row["image_rel_rmse"] = float(np.sqrt(np.mean((rendered - recorded)[:, inner] ** 2))
                                      / np.abs(recorded[:, inner]).mean())
        entry = entry_errors(m, rec, inner)
        row["mueller_rmse_over_m00"] = float(entry.mean())
        row["worst_entry"] = [int(v) for v in np.unravel_index(np.argmax(entry), (4, 4))]
    return row


# How the report and the figures write a row's errors (the same numbers in both).
ERROR_FORMATS = {"image_rel_rmse": ".3%", "mueller_rmse_over_m00": ".4f", "mueller_noise_floor": ".4f"}


def error_text(row, key) -> str:
    """Error ``key`` of a report row, formatted ("–" where there is none)."""
    v = row.get(key)
    return "–" if v is None else format(v, ERROR_FORMATS[key])


ENTRIES = [f"M{i}{j}" for i in range(4) for j in range(4)]


def write_outputs(prefix: str, arrays, row, settings: dict, figures: bool = True) -> list[str]:
    """Writes one light angle (file names ``prefix`` + suffix) and returns
    the paths: the reconstructed and recorded Mueller images and the
    rendered stack as EXR with named channels (M00…M33; per light state
    ``horizontal.S0``…; per retarder setting ``k00_theta0``…), each with the
    light angle, band, mode and ``settings`` (JSON) in its header; and, with
    ``figures``, the figures, titled with the angle, band and mode and
    ``row``'s errors as the report writes them."""
    header = {"light_angle_deg": row["alpha"], "band_nm": row["band"], "mode": row["mode"],
              "settings": json.dumps(settings)}
    frames = "per pixel, from the light's Stokes frame to the camera's (x horizontal, y up, z toward the camera)"
    res = arrays["m"].shape[0]
    exrs = {"_mueller.exr": (arrays["m"].reshape(res, res, 16), ENTRIES, f"reconstructed Mueller image, {frames}"),
            "_mueller_recorded.exr": (arrays["recorded_mueller"].reshape(res, res, 16), ENTRIES,
                                      f"recorded Mueller image (the table's prediction), {frames}"),
            "_stack.exr": (arrays["stack"], arrays["stack_channels"],
                           "rendered Stokes images per light state" if row["mode"] == "direct" else
                           "rendered intensities per retarder setting")}
    out = []
    for suffix, (image, channels, content) in exrs.items():
        _write_exr(prefix + suffix, image, channels, {"content": content, **header})
        out.append(prefix + suffix)
    if figures:
        for suffix, fig in _figures(arrays, row, settings).items():
            _write_png(prefix + suffix, fig)
            out.append(prefix + suffix)
    return out


def _figures(arrays, row, settings) -> dict:
    """The figures of one light angle, by file suffix."""
    from .. import visualize as vz

    m, rec, inner = arrays["m"], arrays["recorded_mueller"], arrays["inner"]
    what = f"{settings['material']}: light at {row['alpha']:g}°, {row['band']:g} nm, {row['mode']} mode"
    entries = None
    if inner.any():
        entries = [[format(e, ERROR_FORMATS["mueller_rmse_over_m00"]) for e in r] for r in entry_errors(m, rec, inner)]
    unit = "radiance (≈ BSDF·cos θᵢ)"
    return {
        "_mueller.png": vz.mueller_comparison(
            m, rec, inner, ("reconstructed", "recorded"),
            f"{what}\nMueller RMSE / mean M₀₀ {error_text(row, 'mueller_rmse_over_m00')}, noise floor "
            f"{error_text(row, 'mueller_noise_floor')} (over the {row['pixels']} fully lit pixels)",
            entries, "RMSE / mean M₀₀ of the recording"),
        "_polarization.png": vz.polarization_rows(
            [m[..., :, 0], rec[..., :, 0]], inner, ("reconstructed", "recorded"),
            f"{what}: under unpolarized light, reconstructed (top) and recorded (bottom)", FRAME, f"s₀, {unit}"),
        "_rendered_vs_recorded.png": vz.image_comparison(
            arrays["rendered"], arrays["recorded"], inner, arrays["image_names"], ("rendered", "recorded"),
            f"{what}\nimages rel. RMSE {error_text(row, 'image_rel_rmse')} (over the {row['pixels']} fully lit pixels)",
            unit, FRAME)}


# ------------------------------------------------------------------ captures
# The direct mode's camera analyzers: (QWP, polarizer) angles, None where
# absent, giving s0, (s0 + s1)/2, (s0 + s2)/2 and (s0 − s3)/2 from a Stokes image.
DIRECT_ANALYZERS = ((None, None), (None, 0.0), (None, 45.0), (45.0, 0.0))


def capture_camera(rig: Rig):
    """The rig's camera as a capture describes it (the same rays as Mitsuba's sensor)."""
    from .. import capture as cap

    return cap.Camera.look_at(rig.res, rig.res, rig.fov, [0.0, 0.0, rig.camera_distance], [0.0, 0.0, 0.0])


def write_capture(rig: Rig, folder, angles, mode: str = "physical", thetas_deg=None, bands=None, spp: int = 64,
                  seed: int = 0, offsets=(0.0, 0.0, 0.0, 0.0), retardance=None, progress: bool = False,
                  silhouette: bool = False, recorded_center=(0.0, 0.0, 0.0), recorded_intensity=None):
    """Renders the rig and writes what it photographs as a capture
    (docs/CAPTURE.md) in ``folder``: per light angle, band and optics
    setting one EXR. Physical mode: the K retarder settings (``thetas_deg``)
    through both arms, rendered with ``offsets`` added to the optics' angles
    while the capture records the nominal ones (a misaligned rig); direct
    mode: the four light states, each seen through four analyzers computed
    from the stokes integrator's image. ``thetas_deg``: default the K = 36
    design (``polarimetry.retarder_angles``). ``retardance``: band → QWP
    retardance (degrees; default the rig's). The capture records
    ``recorded_center`` as the sphere's centre (None: none, to be estimated)
    wherever ``rig.center`` really puts it, and ``recorded_intensity`` as
    the light's intensity (default: the rig's, which it renders with);
    ``silhouette`` adds the silhouette image (``Rig.silhouette``)."""
    import dataclasses as dc

    from .. import capture as cap
    from .._cli import Progress

    use_rig_variant()  # the rig's renders are monochromatic polarized, whatever ran before
    if mode == "physical" and thetas_deg is None:
        thetas_deg = np.degrees(pm.retarder_angles(36))
    bands = [float(b) for b in (bands or [rig.band])]
    retardance = {b: float((retardance or {}).get(b, rig.retardance_light)) for b in bands}
    lights = {f"alpha{a:g}": rig.light_position(a) for a in angles}
    if len(lights) != len(angles):
        raise ValueError(f"light angles appear twice: {sorted(angles)}")
    images, k_total = [], 0
    bar = Progress(len(angles) * len(bands), "light angles × bands", label="rig capture") if progress else None
    for b in bands:
        r = dc.replace(rig, band=b, retardance_light=retardance[b], retardance_camera=retardance[b])
        for a, lid in zip(angles, lights):
            sub = f"{lid}/{b:g}nm"
            if mode == "physical":
                for k, (t, (lo, co)) in enumerate(zip(thetas_deg, physical_settings(thetas_deg, offsets))):
                    f = render_stokes(r.scene(a, lo, co, spp=spp), seed + k_total)[..., 0]
                    k_total += 1
                    images.append(({"file": f"{sub}/k{k:02d}.exr", "light": lid, "band": b, "light_polarizer_deg": 0.0,
                                    "light_qwp_deg": float(t), "camera_qwp_deg": float(5 * t),
                                    "camera_polarizer_deg": 0.0}, f))
            else:
                for k, (p, q) in enumerate(DIRECT_STATES):
                    st = render_stokes(r.scene(a, [("polarizer", p), ("retarder", q)], spp=spp), seed + k_total)
                    k_total += 1
                    for j, (qc, pc) in enumerate(DIRECT_ANALYZERS):
                        an = np.array([1.0, 0, 0, 0])
                        if pc is not None:
                            an = an @ pm.linear_polarizer(np.radians(pc))
                        if qc is not None:
                            an = an @ pm.retarder(np.radians(qc), np.radians(retardance[b]))
                        images.append(({"file": f"{sub}/{STATE_NAMES[k]}_a{j}.exr", "light": lid, "band": b,
                                        "light_polarizer_deg": p, "light_qwp_deg": q, "camera_qwp_deg": qc,
                                        "camera_polarizer_deg": pc}, st @ an))
            if bar:
                bar.step()
    sphere = {"radius": rig.radius}
    if recorded_center is not None:
        sphere["center"] = [float(x) for x in recorded_center]
    if silhouette:
        cap.write_exr(pathlib.Path(folder) / "silhouette.exr", rig.silhouette(spp, seed))
        sphere["silhouette"] = "silhouette.exr"
    return cap.write(folder, capture_camera(rig), sphere, bands, lights,
                     images, {b: (retardance[b], retardance[b]) for b in bands},
                     {b: rig.light_intensity if recorded_intensity is None else recorded_intensity for b in bands},
                     material=pathlib.Path(rig.material).stem, units="scene units",
                     extra={"rendered_by": {"rig": "pbrdf_mitsuba.rig", "mode": mode, "spp": spp, "seed": seed,
                                            "optics_offsets_deg": list(offsets)}})
