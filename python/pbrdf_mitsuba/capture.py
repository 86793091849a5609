"""Captures: the photographs of a polarimetric sphere capture and what the
acquisition needs to know about them (docs/CAPTURE.md is the contract).

A capture is a folder holding ``capture.json`` and single-channel linear EXR
images. This module reads and checks it (``load``), reads its images
(``Capture.image``), models its pinhole camera (``Camera``) and writes one
(``write``, used by the rig replica). Every error names the file and the
entry at fault.

Conventions (all in the capture's world frame, lengths in its ``units``):
+y is up; a beam's Stokes frame has z along the propagation, and x
horizontal, ``up × z`` normalized, for the light's optics
(``geometry.horizontal_frame_x``), or the camera's image +x axis projected
onto the plane normal to the ray for the camera's (``Camera.stokes_x``: the
two differ by the camera's roll); y = z × x. Optics angles are measured
from x toward y (counter-clockwise for an observer looking back along the
beam), as in paper Eq. 2.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from . import registration
from .geometry import UP
from .geometry import normalize as _normalize

FORMAT = "pbrdf-capture"
VERSION = 1
#: The retardances (degrees) a capture may state: near 0° or 180° a
#: retarder barely converts linear to circular polarization, and the design
#: cannot tell M's circular entries apart (a value in radians lands there).
RETARDANCE_RANGE = (10.0, 170.0)
OPTICS = ("light_polarizer_deg", "light_qwp_deg", "camera_qwp_deg", "camera_polarizer_deg")


class CaptureError(ValueError):
    """A capture that cannot be acquired; the message names the file and the problem."""


@dataclasses.dataclass
class Camera:
    """A pinhole camera in OpenCV's conventions: ``rotation`` maps world to
    camera coordinates (x right, y down, z forward), ``position`` is the
    centre of projection in the world, pixel (column i, row j)'s centre is at
    (u, v) = (i, j), and ``distortion`` (k1, k2) is radial on normalized
    coordinates: x_d = x·(1 + k1 r² + k2 r⁴)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    rotation: np.ndarray
    position: np.ndarray
    distortion: tuple = (0.0, 0.0)

    @classmethod
    def look_at(cls, width, height, fov_x_deg, position, target, up=UP) -> Camera:
        """A camera at ``position`` looking at ``target`` with ``up`` up and
        a horizontal field of view, principal point at the image centre."""
        position = np.asarray(position, np.float64)
        z = _normalize(np.asarray(target, np.float64) - position)
        x = _normalize(np.cross(z, up))
        y = np.cross(z, x)
        f = 0.5 * width / np.tan(np.radians(fov_x_deg) / 2)
        return cls(int(width), int(height), f, f, (width - 1) / 2, (height - 1) / 2, np.stack([x, y, z]), position)

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        r = np.asarray(d["rotation"], np.float64)
        if r.shape != (3, 3) or not np.abs(r @ r.T - np.eye(3)).max() <= 1e-6 or np.linalg.det(r) < 0:
            raise ValueError("camera.rotation must be a 3 × 3 rotation matrix (world to camera, rows x, y, z)")
        p = np.asarray(d["position"], np.float64)
        if p.shape != (3,):
            raise ValueError("camera.position must be 3 numbers")
        k = tuple(float(x) for x in d.get("distortion", (0.0, 0.0)))
        if len(k) != 2:
            raise ValueError("camera.distortion must be [k1, k2]")
        cam = cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                  r, p, k)
        if cam.width < 1 or cam.height < 1 or not (cam.fx > 0 and cam.fy > 0):
            raise ValueError("camera: width, height, fx and fy must be positive")
        if not np.isfinite([cam.fx, cam.fy, cam.cx, cam.cy, *k, *p, *r.ravel()]).all():
            raise ValueError("camera: every value must be finite")
        return cam

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx,
                "cy": self.cy, "distortion": list(self.distortion), "rotation": self.rotation.tolist(),
                "position": self.position.tolist()}

    @property
    def x_axis(self) -> np.ndarray:
        """The image's +x axis in the world (3,)."""
        return self.rotation[0]

    def project(self, points):
        """Pixel coordinates (u, v) of world points (3, n), and their depth."""
        c = self.rotation @ (np.asarray(points, np.float64) - self.position[:, None])
        x, y = c[0] / c[2], c[1] / c[2]
        r2 = x * x + y * y
        g = 1 + self.distortion[0] * r2 + self.distortion[1] * r2 * r2
        return self.fx * x * g + self.cx, self.fy * y * g + self.cy, c[2]

    def rays(self, u, v):
        """Unit world directions (3, n) of the rays through pixel coordinates (u, v)."""
        xd = (np.asarray(u, np.float64).ravel() - self.cx) / self.fx
        yd = (np.asarray(v, np.float64).ravel() - self.cy) / self.fy
        x, y = xd, yd
        if any(self.distortion):
            for _ in range(50):  # undistort by fixed point (converges for the mild distortion of measurement lenses)
                r2 = x * x + y * y
                g = 1 + self.distortion[0] * r2 + self.distortion[1] * r2 * r2
                nx, ny = xd / g, yd / g
                moved = np.max(np.abs(nx - x) + np.abs(ny - y), initial=0.0)
                x, y = nx, ny
                if moved < 1e-15:
                    break
        return _normalize(self.rotation.T @ np.stack([x, y, np.ones_like(x)]))

    def pixel_rays(self, supersample: int = 1):
        """Rays through every pixel's sub-pixel centres, (3, height·width·s²),
        pixel-major (rows, then columns, then sub-pixel rows and columns)."""
        s = supersample
        offs = (np.arange(s) + 0.5) / s - 0.5
        j, i, b, a = np.meshgrid(np.arange(self.height), np.arange(self.width), offs, offs, indexing="ij")
        return self.rays((i + a).ravel(), (j + b).ravel())

    def stokes_x(self, to_camera):
        """x axes (3, n) of the camera optics' Stokes frames for light arriving along ``to_camera``."""
        xa = self.x_axis[:, None]
        return _normalize(xa - (xa * to_camera).sum(0) * to_camera)


@dataclasses.dataclass(frozen=True)
class Image:
    file: str
    light: str
    band: float
    optics: tuple  # degrees, in the order of OPTICS; None: the element is not in the beam
    scale: float = 1.0
    exclude: str | None = None  # an exclusion mask of this image (relative file), or None
    saturation: float | None = None  # this image's saturation level (pixel value), or None: the camera's
    black_level: float | None = None  # this image's black level, or None: the camera's
    homography: tuple | None = None  # 9 floats: camera model's pixel → this photograph's (registration), or None


@dataclasses.dataclass(frozen=True)
class Noise:
    """The camera's noise in its own counts: a pixel's value v (black level
    b subtracted) has variance gain·(v − b) + read_noise² (shot noise of
    gain counts per photoelectron, read noise in counts rms), plus 1/12 for
    an integer image's rounding. ``gain`` None: not stated, the shot noise's
    scale is estimated from the least squares' residuals."""

    gain: float | None = None
    read_noise: float = 0.0

    @property
    def stated(self) -> bool:
        return self.gain is not None


@dataclasses.dataclass(frozen=True)
class Exposure:
    """One photograph read: radiance (value − black level) × scale, float64
    (height, width); where it is not saturated (below the saturation
    level, the image's or the camera's; an integer image's largest value
    always counts as saturated); its rounding variance in counts²
    (1/12 for an integer image, 0 for a float one); and, for a registered
    image (resampled on the camera model's pixels), the factor its pixels'
    variance is reduced by (``registration.warp``)."""

    radiance: np.ndarray
    ok: np.ndarray
    rounding: float
    spread: np.ndarray | float = 1.0


@dataclasses.dataclass
class Capture:
    """A loaded capture: paths are absolute; ``lights`` maps a light's id to
    its position (3,); ``retardance`` maps a band to the (light, camera)
    QWP retardances in degrees; ``intensity`` a band to the light's
    radiant intensity (image units × length²); ``exclude`` holds the
    exclusion masks (absolute paths): ``None`` → the whole capture's, a
    light's id → that light's (an image's own is on the image)."""

    path: pathlib.Path
    material: str
    units: str
    camera: Camera
    sphere_radius: float
    sphere_center: np.ndarray | None
    silhouette: pathlib.Path | None
    bands: list
    retardance: dict
    intensity: dict
    lights: dict
    images: list
    meta: dict
    exclude: dict = dataclasses.field(default_factory=dict)
    saturation: float | None = None  # the camera's saturation level (pixel value); None: never saturates
    black_level: float = 0.0  # the camera's black level (pixel value), subtracted before the scale
    noise: Noise = Noise()

    @property
    def folder(self) -> pathlib.Path:
        return self.path.parent

    def groups(self) -> dict:
        """Images by (light id, band), in the file's order."""
        out = {}
        for im in self.images:
            out.setdefault((im.light, im.band), []).append(im)
        return out

    def exposure(self, im: Image, window=None) -> Exposure:
        """An image read (the rows and columns ``window`` of it, if given):
        its radiance, where it is not saturated, its rounding variance."""
        raw = read_image(self.folder / im.file, (self.camera.height, self.camera.width), self.path)
        black = self.black_level if im.black_level is None else im.black_level
        sat = self.saturation if im.saturation is None else im.saturation
        if raw.full_scale is not None:
            sat = raw.full_scale if sat is None else min(sat, raw.full_scale)
        values, spread = raw.values, 1.0
        if im.homography is None and window is not None:  # cropped first: the rest of the frame is never looked at
            values = values[window]
        # Saturation compared in single precision, as an EXR stores the values.
        ok = np.ones(values.shape, bool) if sat is None else values < np.float32(sat)
        values = values.astype(np.float64)
        if im.homography is not None:
            values, ok, spread = registration.warp(values, ok, im.homography, window)
        return Exposure((values - black) * im.scale, ok, 0.0 if raw.full_scale is None else 1.0 / 12.0, spread)

    def excluded(self, light: str, images=()) -> np.ndarray:
        """The pixels (bool, height × width) never to be used for ``light``:
        excluded by the capture's mask, the light's, or that of any of
        ``images`` (one setting's pixel missing leaves the pixel's least
        squares without it, so the pixel is not used at all)."""
        out = np.zeros((self.camera.height, self.camera.width), bool)
        files = [self.exclude.get(None), self.exclude.get(light)] + [self.folder / im.exclude for im in images
                                                                       if im.exclude]
        for f in files:
            if f is not None:
                out |= read_mask(f, out.shape, self.path)
        return out


#: Magic numbers of the image formats a capture may use.
_EXR, _PNG, _TIFF = b"\x76\x2f\x31\x01", b"\x89PNG", (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")


@dataclasses.dataclass(frozen=True)
class Raw:
    """An image as the camera wrote it: its values (height × width, as
    stored: float32 from an EXR, the counts from an integer TIFF or PNG)
    and, for an integer image, the largest value its type holds (None: a
    float image)."""

    values: np.ndarray
    full_scale: int | None = None


def _magic(path, capture=None):
    """An image file's path, where it is (for errors) and its first four bytes; refused where missing."""
    path = pathlib.Path(path)
    where = f"{path}" + (f" (listed in {capture})" if capture else "")
    if not path.is_file():
        raise CaptureError(f"{where}: no such image")
    with open(path, "rb") as f:
        return path, where, f.read(4)


def _decode(path, capture=None):
    """An image file's pixels as stored (EXR as float32: no EXR holds more), and where it is (for errors)."""
    path, where, magic = _magic(path, capture)
    if magic == _EXR:
        return read_exr(path, None, capture, np.float32), where
    if magic == _PNG:
        a = _read_png(path, where)
    elif magic in _TIFF:
        a = _read_tiff(path, where)
    else:
        raise CaptureError(f"{where}: not an OpenEXR, TIFF or PNG file (a capture's images are linear EXR, or "
                           "16-bit TIFF or PNG)")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2:
        raise CaptureError(f"{where}: expected one channel, found an array of shape {a.shape}")
    return a, where


def _check_shape(a, shape, where) -> None:
    if shape is not None and a.shape != tuple(shape):
        raise CaptureError(f"{where}: {a.shape[1]} × {a.shape[0]} pixels, the camera has {shape[1]} × {shape[0]}")


def read_image(path, shape=None, capture=None) -> Raw:
    """A single-channel photograph: linear float EXR, or 16-bit integer
    TIFF or PNG as machine-vision cameras write them (the camera's counts).
    8-bit images are refused: they are gamma-encoded as a rule, and too
    coarse for polarimetry. Errors name the file."""
    a, where = _decode(path, capture)
    if a.dtype == np.uint8:
        raise CaptureError(f"{where}: an 8-bit image: 8-bit images are gamma-encoded as a rule and too coarse for "
                           "polarimetry; write the camera's raw counts as 16-bit TIFF or PNG, or linear EXR")
    if a.dtype.kind == "f":
        full = None
    elif a.dtype == np.uint16:
        full = 65535
    else:
        raise CaptureError(f"{where}: pixel type {a.dtype} (a capture's integer images are 16-bit unsigned)")
    _check_shape(a, shape, where)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise CaptureError(f"{where}: {int((~np.isfinite(a)).sum())} pixels are not finite")
    return Raw(a, full)


def read_mask(path, shape=None, capture=None) -> np.ndarray:
    """A mask (EXR, or 8- or 16-bit PNG or TIFF) as bool: where its value is
    at least half its full scale (1 for a float image)."""
    a, where = _decode(path, capture)
    _check_shape(a, shape, where)
    if a.dtype.kind == "u":
        return a >= (int(np.iinfo(a.dtype).max) + 1) // 2
    if a.dtype.kind != "f":
        raise CaptureError(f"{where}: pixel type {a.dtype} (a mask is float, or 8- or 16-bit unsigned)")
    return a >= 0.5


def _read_png(path, where) -> np.ndarray:
    import mitsuba as mi

    try:
        return np.array(mi.Bitmap(str(path)))
    except Exception as e:  # noqa: BLE001 (Mitsuba raises RuntimeError with its own text)
        raise CaptureError(f"{where}: not a readable PNG image ({str(e).splitlines()[0]})") from None


def _read_tiff(path, where) -> np.ndarray:
    try:
        import tifffile
    except ImportError:
        raise CaptureError(f"{where}: reading TIFF needs the tifffile package (pip install tifffile)") from None
    try:
        with tifffile.TiffFile(path) as t:
            if len(t.series) != 1 or len(t.series[0].shape) > 3:
                raise CaptureError(f"{where}: {len(t.series)} image series, a capture's TIFF holds one image")
            return t.series[0].asarray()
    except CaptureError:
        raise
    except Exception as e:  # noqa: BLE001 (tifffile raises many kinds, e.g. a codec it lacks)
        hint = " (a compressed TIFF may need the imagecodecs package)" if "codec" in str(e).lower() else ""
        raise CaptureError(f"{where}: not a readable TIFF image ({str(e).splitlines()[0] if str(e) else type(e).__name__})"
                           f"{hint}") from None


def read_exr(path, shape=None, capture=None, dtype=np.float64) -> np.ndarray:
    """A single-channel EXR as ``dtype`` (height, width); errors name the file."""
    import mitsuba as mi

    path, where, magic = _magic(path, capture)
    if magic != _EXR:
        raise CaptureError(f"{where}: not an OpenEXR file")
    try:
        a = np.array(mi.Bitmap(str(path)), dtype=dtype)
    except Exception as e:  # noqa: BLE001 (Mitsuba raises RuntimeError with its own text)
        raise CaptureError(f"{where}: not a readable EXR image ({str(e).splitlines()[0]})") from None
    if a.ndim == 3:
        if a.shape[2] != 1:
            raise CaptureError(f"{where}: expected one channel, found {a.shape[2]}")
        a = a[..., 0]
    if shape is not None and a.shape != tuple(shape):
        raise CaptureError(f"{where}: {a.shape[1]} × {a.shape[0]} pixels, the camera has {shape[1]} × {shape[0]}")
    if not np.isfinite(a).all():
        raise CaptureError(f"{where}: {int((~np.isfinite(a)).sum())} pixels are not finite")
    return a


def write_exr(path, image) -> None:
    """A single-channel float32 EXR (its folder made)."""
    import mitsuba as mi

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mi.Bitmap(np.ascontiguousarray(image, np.float32)[..., None], mi.Bitmap.PixelFormat.Y).write(str(path))


def _band_map(d, bands, what, where, default=None) -> dict:
    out = {}
    for b in bands:
        v = d.get(_band_key(b), default) if isinstance(d, dict) else d
        if v is None:
            raise CaptureError(f"{where}: {what} has no value for band {_band_key(b)} nm")
        out[b] = v
    return out


def _band_key(b: float) -> str:
    return format(float(b), "g")


def load(path, check_files: bool = True) -> Capture:
    """Reads and checks a capture (its folder or its ``capture.json``);
    without ``check_files``, that its images exist is left to their reads
    (a job's worker: one metadata call per image saved, tens of thousands
    per capture)."""
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / "capture.json"
    path = path.resolve()
    if not path.is_file():
        raise CaptureError(f"{path}: no such capture file")
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"{path}: not JSON ({e})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise CaptureError(f"{path}: not a capture (expected \"format\": \"{FORMAT}\")")
    if d.get("version") != VERSION:
        raise CaptureError(f"{path}: capture version {d.get('version')!r}, this tool reads version {VERSION}")
    try:
        return _parse(path, d, check_files)
    except CaptureError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        what = f"missing field {e}" if isinstance(e, KeyError) else str(e)
        raise CaptureError(f"{path}: {what}") from None


class _Section:
    """``with _Section("camera"):`` prefixes a missing field or a bad value with where it is."""

    def __init__(self, where: str):
        self.where = where

    def __enter__(self):
        return self

    def __exit__(self, kind, e, tb):
        if kind in (KeyError, TypeError, ValueError) and not isinstance(e, CaptureError):
            what = f"missing field {e}" if kind is KeyError else str(e)
            raise ValueError(f"{self.where}: {what}") from None
        return False


def _parse(path, d, check_files: bool = True) -> Capture:
    with _Section("camera"):
        camera = Camera.from_dict(d["camera"])
        saturation = d["camera"].get("saturation")
        black = float(d["camera"].get("black_level", 0.0))
        saturation = _levels(saturation, black)
        noise = _noise(d["camera"].get("noise"))
    with _Section("sphere"):
        sph = d["sphere"]
        radius = float(sph["radius"])
        if not radius > 0:
            raise ValueError("radius must be positive")
        center = None if sph.get("center") is None else np.asarray(sph["center"], np.float64)
        if center is not None and (center.shape != (3,) or not np.isfinite(center).all()):
            raise ValueError("center must be 3 finite numbers")
        silhouette = None if sph.get("silhouette") is None else path.parent / sph["silhouette"]
        if center is None and silhouette is None:
            raise ValueError("needs a center or a silhouette image to estimate it from")
    with _Section("bands"):
        bands = [float(b) for b in d["bands"]]
        if not bands or len(set(bands)) != len(bands):
            raise ValueError("must be a non-empty list of distinct wavelengths (nm)")
    with _Section("retardance"):
        ret = d.get("retardance", {})
        retardance = {b: (float(_band_map(ret.get("light", 90.0), [b], "retardance.light", path)[b]),
                          float(_band_map(ret.get("camera", 90.0), [b], "retardance.camera", path)[b])) for b in bands}
        for b, pair in retardance.items():
            for arm, v in zip(("light", "camera"), pair):
                if not RETARDANCE_RANGE[0] <= v <= RETARDANCE_RANGE[1]:
                    hint = f" (in radians? {v:g} rad is {np.degrees(v):.4g}°)" if 0 < v <= np.pi else ""
                    raise ValueError(f"{arm} at {_band_key(b)} nm is {v:g}°, outside the "
                                     f"{RETARDANCE_RANGE[0]:g}°–{RETARDANCE_RANGE[1]:g}° of a retarder that "
                                     f"polarimetry can use (a quarter-wave plate's is near 90°){hint}")
    with _Section("light.intensity"):
        light = d.get("light", {})
        intensity = {b: float(v) for b, v in _band_map(light.get("intensity", 1.0), bands, "light.intensity",
                                                       path).items()}
        if not all(v > 0 and np.isfinite(v) for v in intensity.values()):
            raise ValueError("must be positive")
    exclude = {}
    with _Section("exclude"):
        if d.get("exclude") is not None:
            exclude[None] = _mask_file(path, d["exclude"])
    lights = {}
    for k, lt in enumerate(d["lights"]):
        with _Section(f"lights[{k}]"):
            lid = str(lt["id"])
            if lid in lights:
                raise ValueError(f"id {lid!r} appears twice")
            if "position" in lt:
                pos = np.asarray(lt["position"], np.float64)
            else:  # an arm at longitude α about the sphere's vertical axis, 0° toward the camera
                if center is None:
                    raise ValueError("an arm angle needs sphere.center (give positions instead)")
                to_cam = camera.position - center
                base = _normalize(to_cam - (to_cam @ UP) * UP)
                side = np.cross(UP, base)
                a = np.radians(float(lt["arm_deg"]))
                pos = center + float(lt["distance"]) * (np.cos(a) * base + np.sin(a) * side)
            if pos.shape != (3,) or not np.isfinite(pos).all():
                raise ValueError("position must be 3 finite numbers")
            lights[lid] = pos
            if lt.get("exclude") is not None:
                exclude[lid] = _mask_file(path, lt["exclude"])
    images = []
    for k, im in enumerate(d["images"]):
        with _Section(f"images[{k}] ({im.get('file') if isinstance(im, dict) else repr(im)})"):
            if str(im["light"]) not in lights:
                raise ValueError(f"unknown light {im['light']!r}")
            band = float(im["band"])
            if band not in bands:
                raise ValueError(f"band {band:g} nm is not in bands")
            missing = [name for name in OPTICS if name not in im]
            if missing:
                raise ValueError(f"no {', '.join(missing)} (null: not in the beam)")
            optics = tuple(None if im[name] is None else float(im[name]) for name in OPTICS)
            scale = float(im.get("scale", 1.0))
            if not (np.isfinite([x for x in optics if x is not None]).all() and scale > 0 and np.isfinite(scale)):
                raise ValueError("optics angles must be finite and scale positive")
            if check_files and not (path.parent / str(im["file"])).is_file():
                raise CaptureError(f"{path.parent / str(im['file'])} (listed in {path}, images[{k}]): no such image")
            mask = None if im.get("exclude") is None else str(im["exclude"])
            if mask is not None:
                _mask_file(path, mask)
            im_black = None if im.get("black_level") is None else float(im["black_level"])
            im_sat = _levels(im.get("saturation", saturation), black if im_black is None else im_black)
            hom = None if im.get("homography") is None else registration.parse(im["homography"])
            images.append(Image(str(im["file"]), str(im["light"]), band, optics, scale, mask,
                                None if im.get("saturation") is None else im_sat, im_black, hom))
    if not images:
        raise ValueError("no images")
    return Capture(path, str(d.get("material", path.parent.name)), str(d.get("units", "")), camera, radius, center,
                   silhouette, bands, retardance, intensity, lights, images, d, exclude, saturation, black, noise)


def _noise(d) -> Noise:
    """camera.noise: ``{"gain": counts per photoelectron, "read_noise": counts rms}``, or absent."""
    if d is None:
        return Noise()
    if not isinstance(d, dict) or set(d) - {"gain", "read_noise"}:
        raise ValueError('noise must be {"gain": counts per photoelectron, "read_noise": counts rms}')
    gain = None if d.get("gain") is None else float(d["gain"])
    read = float(d.get("read_noise", 0.0))
    if gain is not None and not (np.isfinite(gain) and gain > 0):
        raise ValueError(f"noise.gain ({gain:g}) must be positive: counts per photoelectron")
    if not (np.isfinite(read) and read >= 0):
        raise ValueError(f"noise.read_noise ({read:g}) must be non-negative: counts rms")
    if gain is None and read > 0:
        raise ValueError("noise.read_noise needs noise.gain (without it the shot noise's scale is estimated, and a "
                         "read noise in counts cannot be set against it)")
    return Noise(gain, read)


def _levels(saturation, black: float):
    """A saturation level (or None) checked against its black level."""
    if not np.isfinite(black):
        raise ValueError("black_level must be finite")
    if saturation is None:
        return None
    saturation = float(saturation)
    if not (np.isfinite(saturation) and saturation > black):
        raise ValueError(f"saturation ({saturation:g}) must be finite and above the black level ({black:g})")
    return saturation


def _mask_file(path, name) -> pathlib.Path:
    """An exclusion mask's file (relative to the capture's folder), which must exist."""
    f = path.parent / str(name)
    if not f.is_file():
        raise CaptureError(f"{f} (listed in {path}): no such exclusion mask")
    return f


def write(folder, camera: Camera, sphere: dict, bands, lights: dict, images: list, retardance: dict | None = None,
          intensity: dict | None = None, material: str = "", units: str = "", extra: dict | None = None) -> pathlib.Path:
    """Writes a capture: ``images`` are (entry, array) pairs, each entry a
    dict with ``file`` (relative), ``light``, ``band`` and the optics angles;
    ``lights`` maps ids to positions; ``retardance`` a band to (light,
    camera) degrees; ``intensity`` a band to the light's intensity."""
    folder = pathlib.Path(folder)
    entries = []
    for entry, arr in images:
        write_exr(folder / entry["file"], arr)
        entries.append(entry)
    bands = [float(b) for b in bands]
    d = {"format": FORMAT, "version": VERSION, "material": material, "units": units, "camera": camera.to_dict(),
         "sphere": sphere, "bands": bands,
         "retardance": {"light": {_band_key(b): (retardance or {}).get(b, (90.0, 90.0))[0] for b in bands},
                        "camera": {_band_key(b): (retardance or {}).get(b, (90.0, 90.0))[1] for b in bands}},
         "light": {"intensity": {_band_key(b): (intensity or {}).get(b, 1.0) for b in bands}},
         "lights": [{"id": k, "position": np.asarray(v, np.float64).tolist()} for k, v in lights.items()],
         "images": entries, **(extra or {})}
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / "capture.json"
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(d, indent=1))
    tmp.replace(out)
    return out
