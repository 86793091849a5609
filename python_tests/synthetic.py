"""Synthetic data for the tests and the benchmarks (bench/ puts this folder
on its path): pBRDF tables from analytic Mueller matrices (a microfacet
specular lobe with the Fresnel Mueller matrix of a conductor: strong
diattenuation and retardance, so linear light turns circular; plus a
depolarizing diffuse term), and captures of the rig's geometry with flat
photographs, for what depends on geometry alone (coverage, the job)."""

from __future__ import annotations

import pathlib

import numpy as np

from pbrdf_mitsuba import tensor_file
from pbrdf_mitsuba.polarimetry import fresnel_mueller

BANDS = np.array([450, 500, 550, 600, 650], dtype=np.uint16)
# Complex index of refraction of gold at the five bands (n + i k).
GOLD_IOR = np.array([1.50 + 1.88j, 0.97 + 1.87j, 0.43 + 2.45j, 0.25 + 2.97j, 0.17 + 3.50j])


def specular_table(path, alpha: float = 0.15, kd: float = 0.05, shape=(24, 16, 32), ior=GOLD_IOR,
                   lobes=None, retro: float = 0.0, retro_width: float = 0.1) -> None:
    """Writes a table on the KAIST grids (explicit grid fields): GGX lobe of
    roughness ``alpha`` times the Fresnel matrix at θd, plus a diffuse term
    ``kd/π`` (depolarizing), with a weak φd-dependent polarizance so that the
    table is not bilaterally symmetric. ``lobes``, pairs (roughness, weight),
    replaces the one lobe by a weighted sum of GGX lobes; ``retro`` adds a
    depolarizing retro-reflective lobe ``retro·exp(−(θd/retro_width)²)``
    (peaked at wo = wi): shapes that no single GGX lobe follows."""
    phi_d, theta_d, theta_h = tensor_file.kaist_grids(*shape)
    P, TD, TH = np.meshgrid(phi_d.astype(float), theta_d.astype(float), theta_h.astype(float), indexing="ij")
    d = 0.0
    for a, w in lobes or [(alpha, 1.0)]:
        a2 = a * a
        d = d + w * a2 / (np.pi * (np.cos(TH) ** 2 * (a2 - 1) + 1) ** 2)
    spec = d / (4 * np.maximum(np.cos(TD), 0.05) ** 2)
    m = np.zeros(shape + (len(ior), 4, 4))
    for k, eta in enumerate(ior):
        m[..., k, :, :] = spec[..., None, None] * fresnel_mueller(TD, eta)
        m[..., k, 0, 0] += kd / np.pi + retro * np.exp(-((TD / retro_width) ** 2))
        m[..., k, 0, 1] += 0.2 * kd / np.pi * np.sin(P)
    tensor_file.write(path, {"phi_d": phi_d[None], "theta_d": theta_d[None], "theta_h": theta_h[None],
                             "wvls": BANDS.copy(), "M": m.astype(np.float32)})


def layered_table(path, shape=(24, 32, 48)) -> None:
    """A gold-like conductor whose reflection no GGX lobe follows: a sharp
    lobe (α 0.03, 60 %) over a broad one (α 0.3, 40 %), plus a
    retro-reflective lobe (θd width 0.1 rad) and a weak diffuse term."""
    specular_table(path, kd=0.02, shape=shape, lobes=[(0.03, 0.6), (0.3, 0.4)], retro=0.3)


def rough_gold(path) -> None:
    """Mitsuba's rough gold conductor (α 0.3) tabulated at 550 nm on a
    37 × 19 × 19 grid (θd nodes every 5°): glossy and strongly polarizing."""
    from pbrdf_mitsuba import table

    table.tabulate("roughconductor", path, shape=(37, 19, 19), bands=[550.0], params={"material": "Au", "alpha": 0.3},
                   progress=False)


def flat_capture(folder, angles, res: int = 24, radius=None, extra_lights=None, camera_radii: float | None = None,
                 light_radii: float | None = None):
    """A capture of the rig's geometry with flat images (the direct scheme):
    lights on the arm at ``angles`` (degrees), the camera and the arm at
    ``camera_radii`` and ``light_radii`` sphere radii (default the rig's
    400), ``extra_lights`` (id → position) besides."""
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import rig as R

    rig = R.Rig("", res=res)  # its geometry only: nothing is rendered
    if camera_radii:
        rig.camera_distance = camera_radii * rig.radius
    if light_radii:
        rig.light_distance = light_radii * rig.radius
    lights = {f"a{a:g}": rig.light_position(a) for a in angles}
    lights.update(extra_lights or {})
    images = [({"file": f"{lid}/{k}{j}.exr", "light": lid, "band": 550.0, "light_polarizer_deg": p, "light_qwp_deg": q,
                "camera_qwp_deg": qc, "camera_polarizer_deg": pc}, np.full((res, res), 0.1))
              for lid in lights for k, (p, q) in enumerate(R.DIRECT_STATES)
              for j, (qc, pc) in enumerate(R.DIRECT_ANALYZERS)]
    # A light bright enough for flat photographs (0.1) to be of a passive material.
    return cap.write(folder, R.capture_camera(rig), {"center": [0.0, 0.0, 0.0], "radius": radius or rig.radius},
                     [550.0], lights, images, intensity={550.0: 1e6})


def lab_capture(folder, radii: float, res: int = 64):
    """A lab's geometry with flat images: the camera at ``radii`` sphere
    radii, the light's arm at 0.8 of that, a light every 1° of arm angle
    from 80° to 100° (a photograph every ~0.5° of θd)."""
    return flat_capture(folder, np.arange(80.0, 100.5, 1.0), res, camera_radii=radii, light_radii=0.8 * radii)


def expected_photographs(src) -> dict:
    """Per image file of capture ``src``, the radiance its optics setting
    gives with the per-pixel Mueller matrices solved from all of them and
    made physically valid (Cloude-filtered): the same photographs made
    exactly consistent (no residual) with valid matrices, to draw camera
    noise around."""
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import table
    from pbrdf_mitsuba.acquire import photos
    from pbrdf_mitsuba.polarimetry import optics_row

    c = cap.load(src)
    out = {}
    for (lid, b), ims in c.groups().items():
        m, _, _ = photos.mueller_image(c, lid, b, intensity=1.0)
        m = table.cloude_repair(np.nan_to_num(m))[0]
        m = m.reshape(m.shape[:2] + (16,)).astype(np.float64)
        for im in ims:
            out[im.file] = np.maximum(m @ optics_row(im.optics, c.retardance[b]), 0.0)
    return out


def consistent_capture(src, dst) -> None:
    """``src`` rewritten with ``expected_photographs``: the noise-free reference."""
    import json
    import pathlib

    from pbrdf_mitsuba import capture as cap

    f = expected_photographs(src)
    doc = json.loads((pathlib.Path(src) / "capture.json").read_text())
    for entry in doc["images"]:
        cap.write_exr(pathlib.Path(dst) / entry["file"], f[entry["file"]])
    (pathlib.Path(dst) / "capture.json").write_text(json.dumps(doc))


def camera_capture(src, dst, exposures=(1.0, 0.25, 1 / 16), peak_electrons: float = 2e5, gain: float = 0.5,
                   read_noise: float = 3.0, black: float = 64.0, saturation=None, seed: int = 0, stated: bool = True,
                   integer: bool = True) -> dict:
    """``src``'s ``expected_photographs`` as a machine-vision camera records
    them: each setting bracketed at ``exposures`` (relative; ``scale``
    converts back), the brightest pixel of the longest exposure collecting
    ``peak_electrons``; counts = gain·Poisson(electrons) + N(0, read noise)
    + black, rounded to 16-bit TIFF and clipped at ``saturation`` (counts;
    default the type's 65535), or with ``integer`` False a float EXR of
    gain·Poisson + black (no read noise). With ``stated``, the capture
    states the noise model (gain, read noise). Returns the saturation level
    and how many pixel values reached it."""
    import json
    import pathlib

    import tifffile

    from pbrdf_mitsuba import capture as cap

    f = expected_photographs(src)
    doc = json.loads((pathlib.Path(src) / "capture.json").read_text())
    dst = pathlib.Path(dst)
    per_radiance = peak_electrons / (max(v.max() for v in f.values()) * max(exposures))
    sat = 65535.0 if saturation is None else float(saturation)
    rng = np.random.default_rng(seed)
    images, clipped = [], 0
    for entry in doc["images"]:
        for k, e in enumerate(exposures):
            v = gain * rng.poisson(f[entry["file"]] * per_radiance * e) + black
            name = f"{entry['file'][:-4]}_e{k}" + (".tif" if integer else ".exr")
            (dst / name).parent.mkdir(parents=True, exist_ok=True)
            if integer:
                v = np.clip(np.round(v + rng.normal(0.0, read_noise, v.shape)), 0, sat)
                tifffile.imwrite(dst / name, v.astype(np.uint16))
            else:
                v = np.minimum(v, sat)
                cap.write_exr(dst / name, v)
            clipped += int((v >= sat).sum())
            images.append({**entry, "file": name, "scale": 1.0 / (gain * per_radiance * e)})
    doc["images"] = images
    doc["camera"].update(saturation=sat, black_level=black)
    if stated:
        doc["camera"]["noise"] = {"gain": gain, "read_noise": read_noise if integer else 0.0}
    (dst / "capture.json").write_text(json.dumps(doc))
    return {"saturation": sat, "clipped": clipped}


def rig_optics(retardance=(90.0, 90.0), diattenuation: float = 0.0, offsets=(0.0, 0.0, 0.0, 0.0),
               extinction: float = 0.0):
    """A rotating-retarder rig's real optics: (p, a), the light's Stokes
    vector p(θ) behind its polarizer (at 0°) and QWP (at θ), and the camera
    optics' first row a(θ′) (QWP at θ′, polarizer at 0°), in the light's
    optics frame, with QWPs of ``retardance`` (light, camera; degrees) and
    ``diattenuation``, polarizers leaking ``extinction`` of the crossed
    intensity, and ``offsets`` (degrees, ``capture.OPTICS``' order) on
    every angle."""
    from pbrdf_mitsuba import polarimetry as pm

    cos2psi = (1 - extinction) / (1 + extinction)
    pol = lambda t: pm.diattenuating_retarder(np.radians(t), 0.5 * (1 + extinction), cos2psi, 0.0)
    qwp = lambda t, d: pm.diattenuating_retarder(np.radians(t), 1.0, diattenuation, np.radians(d))
    p = lambda t: (qwp(t + offsets[1], retardance[0]) @ pol(offsets[0]))[:, 0]
    a = lambda t: (pol(offsets[3]) @ qwp(t + offsets[2], retardance[1]))[0]
    return p, a


#: The classic reference samples of the eigenvalue calibration, as a lab
#: records them (id, kind, recorded angle) and as they are (Mueller matrix).
def reference_samples():
    from pbrdf_mitsuba import polarimetry as pm

    return [("air", "air", None, np.eye(4)),
            ("p0", "polarizer", 0.0, pm.diattenuating_retarder(0.0, 0.45, 0.998, 0.0)),
            ("p90", "polarizer", 90.0, pm.diattenuating_retarder(np.radians(91.2), 0.45, 0.998, 0.0)),
            ("r30", "retarder", 30.0, pm.diattenuating_retarder(np.radians(31.5), 0.97, 0.01, np.radians(87.0)))]


def reference_capture(folder, optics: dict, thetas, noise: float = 1e-4, seed: int = 0, size: int = 16,
                      samples=None):
    """Straight-through photographs of the light through each reference
    sample at each retarder setting θ (camera QWP at 5θ), band → (p, a) of
    ``optics`` (``rig_optics``), as 16-bit TIFF counts with shot noise:
    each pixel's relative noise ``noise`` × √(size²), so the region's mean
    has ``noise``. Writes ``reference.json``; returns its path."""
    import json
    import pathlib

    import tifffile

    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    images = []
    samples = reference_samples() if samples is None else samples
    for band, (p, a) in optics.items():
        for sid, _, _, m in samples:
            for k, t in enumerate(thetas):
                f = a(5 * t) @ m @ p(t)
                counts = 4e4 * f * (1 + noise * size * rng.normal(size=(size, size))) + 100.0
                name = f"{sid}/{band:g}_{k:02d}.tif"
                (folder / sid).mkdir(exist_ok=True)
                tifffile.imwrite(folder / name, np.clip(np.round(counts), 0, 65535).astype(np.uint16))
                images.append({"file": name, "sample": sid, "band": band, "light_polarizer_deg": 0.0,
                               "light_qwp_deg": float(t), "camera_qwp_deg": float(5 * t) % 180.0,
                               "camera_polarizer_deg": 0.0, "scale": 1.0})
    doc = {"format": "pbrdf-polarimeter-reference", "version": 1, "camera": {"black_level": 100.0},
           "samples": [{"id": sid, "kind": kind, **({} if ang is None else {"angle_deg": ang})}
                       for sid, kind, ang, _ in samples],
           "images": images}
    (folder / "reference.json").write_text(json.dumps(doc, indent=1))
    return folder / "reference.json"


def photographs_through(src, dst, optics: dict) -> None:
    """``src`` photographed again through real optics (band → (p, a) of
    ``rig_optics``), the capture still recording the nominal angles: each
    pixel's Mueller matrix that ``expected_photographs`` draws around, seen
    through p(θ) and a(θ′) at each image's recorded QWP angles."""
    import json
    import pathlib

    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import table
    from pbrdf_mitsuba.acquire import photos

    c = cap.load(src)
    doc = json.loads((pathlib.Path(src) / "capture.json").read_text())
    files = {}
    for (lid, b), ims in c.groups().items():
        m, _, _ = photos.mueller_image(c, lid, b, intensity=1.0)
        m = table.cloude_repair(np.nan_to_num(m))[0].reshape(m.shape[:2] + (16,)).astype(np.float64)
        p, a = optics[b]
        for im in ims:
            files[im.file] = np.maximum(m @ np.outer(a(im.optics[2]), p(im.optics[1])).ravel(), 0.0)
    for entry in doc["images"]:
        cap.write_exr(pathlib.Path(dst) / entry["file"], files[entry["file"]])
    (pathlib.Path(dst) / "capture.json").write_text(json.dumps(doc))


def board_image(height: int, width: int, origin, square: float, squares=(7, 6), low: float = 0.05,
                high: float = 0.5, supersample: int = 16) -> np.ndarray:
    """A checkerboard of ``squares`` (columns, rows) with its top-left
    corner at ``origin`` (x, y; pixel centres at integers), area-sampled,
    on a ``high`` background (its top-left square ``low``)."""
    o = (np.arange(supersample) + 0.5) / supersample - 0.5
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    dark = np.zeros((height, width))
    for a in o:
        for b in o:
            x, y = (u + a - origin[0]) / square, (v + b - origin[1]) / square
            inside = (x >= 0) & (x < squares[0]) & (y >= 0) & (y < squares[1])
            dark += inside & ((np.floor(x) + np.floor(y)) % 2 == 0)
    return high - (high - low) * dark / supersample ** 2


def shifted_capture(src, dst, shift, square: float = 5.6, squares=(7, 6), blur: float = 0.5) -> dict:
    """``src``'s ``expected_photographs`` (noise-free) widened by a strip
    on the right that holds a checkerboard, each photograph (board
    included) moved by ``shift(optics)`` pixels (x, y), as the retarders'
    refraction moves it, the board seen through a lens's blur (Gaussian,
    ``blur`` px; its squares not whole pixels, as a real board's are not);
    the camera model unchanged (its principal point
    and focal length kept). Returns the region the board is in (x, y,
    width, height) and each file's shift."""
    import json
    import pathlib

    from scipy import ndimage

    from pbrdf_mitsuba import capture as cap

    f = expected_photographs(src)
    doc = json.loads((pathlib.Path(src) / "capture.json").read_text())
    h, w = doc["camera"]["height"], doc["camera"]["width"]
    strip = int(squares[0] * square) + 12
    doc["camera"]["width"] = w + strip
    peak = max(v.max() for v in f.values())
    shifts = {}
    for entry in doc["images"]:
        d = shifts[entry["file"]] = tuple(float(x) for x in shift(entry))
        photo = np.zeros((h, w + strip))
        photo[:, :w] = ndimage.shift(f[entry["file"]], (d[1], d[0]), order=3, mode="constant", cval=0.0)
        photo[:, w:] = peak * ndimage.gaussian_filter(board_image(h, strip, (6 + d[0], 6 + d[1]), square, squares),
                                                      blur, mode="nearest")
        cap.write_exr(pathlib.Path(dst) / entry["file"], np.maximum(photo, 0.0))
    (pathlib.Path(dst) / "capture.json").write_text(json.dumps(doc))
    return {"region": (w, 0, strip, h), "shifts": shifts}


#: The width (in tan θh) of the polarizing materials' lobes of ``paper_capture``.
LOBES = {"gold": 0.3, "chrome": 0.01}


def paper_capture(folder, size=(2448, 2048), diameter: float = 2000.0, angles=(70.0, 110.0), bands=(550.0,),
                  k: int = 36, albedo: float = 0.9, radii: float = 40.0, material: str = "lambert",
                  offsets=(0.0, 0.0, 0.0, 0.0), silhouette: bool = False, exposures=(1.0,)):
    """A capture of the paper's geometry at full size: a ``size`` (width,
    height) camera at ``radii`` sphere radii that sees the sphere
    ``diameter`` pixels across, the light's arm at 0.8 of that at
    ``angles``, ``k`` retarder settings per light and band (the paper's
    36), each photograph written as it is made (a whole capture is never in
    memory). The sphere is a Lambertian reference of ``albedo`` (each
    photograph ρ/π·cos θi·I/d² through the setting's optics, so that
    ``calibrate radiometric`` and the acquisition both apply) or, with
    ``material="gold"``, polarizing: gold's Fresnel reflection in Eq. 6's
    frames with a lobe in θh, over a dim diffuse part (``"chrome"``: the
    same with a lobe narrow enough for a highlight a few pixels across, what
    ``calibrate lights`` locates), photographed through
    optics turned by ``offsets`` (degrees, unrecorded: what ``calibrate
    optics`` recovers). With ``silhouette``, the sphere's silhouette image
    too (``calibrate sphere``); each setting photographed at every one of
    ``exposures`` (a bracket: values × exposure, scale 1/exposure). Returns
    the path of capture.json and the light's intensity."""
    from pbrdf_mitsuba import capture as cap
    from pbrdf_mitsuba import geometry as geo
    from pbrdf_mitsuba import polarimetry as pm
    from pbrdf_mitsuba import rig as R

    width, height = size
    r, dist = 1.0, radii
    f = (diameter / 2) / np.tan(np.arcsin(r / dist))
    fov = float(np.degrees(2 * np.arctan(width / 2 / f)))
    camera = cap.Camera.look_at(width, height, fov, [0.0, 0.0, dist], [0.0, 0.0, 0.0])
    lights = {f"a{a:g}": 0.8 * dist * geo.arm_direction(a) for a in angles}
    intensity = float((0.8 * dist) ** 2)  # a radiance of about ρ/π on the lit side
    thetas = np.degrees(pm.retarder_angles(k))

    def mueller(pos):
        """Per pixel (height, width, 16), the camera-frame Mueller matrix × cos θi·I/d² (0 where unlit)."""
        out = np.zeros((height, width, 16), np.float32)
        for j0 in range(0, height, 128):  # in blocks of rows
            j, i = np.meshgrid(np.arange(j0, min(height, j0 + 128)), np.arange(width), indexing="ij")
            x, hit = geo.sphere_hit(camera.position, camera.rays(i.ravel(), j.ravel()), np.zeros(3), r)
            to_l = pos[:, None] - x
            d2 = (to_l ** 2).sum(0)
            a, b = to_l / np.sqrt(d2), geo.normalize(camera.position[:, None] - x)
            cos = geo.dot(x / r, a)
            lit = hit & (cos > 0) & (geo.dot(x / r, b) > 0)
            t = np.zeros((hit.size, 4, 4))
            t[:, 0, 0] = albedo / np.pi if material == "lambert" else 0.05 / np.pi
            if material in LOBES:
                _, theta_d, theta_h = geo.rusinkiewicz_angles(x / r, a, b)
                lobe = np.exp(-(np.tan(theta_h) / LOBES[material]) ** 2) / np.cos(theta_h) ** 4
                t += lobe[:, None, None] * pm.fresnel_mueller(theta_d, GOLD_IOR[1])
                c_in, c_out = geo.table_rotations(a, b, geo.horizontal_frame_x(-a), camera.stokes_x(b))
                t = c_out @ t @ c_in  # Eq. 6: the table's matrix as the optics see it
            t *= np.where(lit, cos * intensity / d2, 0.0)[:, None, None]
            out[j0:j0 + j.shape[0]] = t.reshape(j.shape + (16,))
        return out

    def images():
        for lid, pos in lights.items():
            m = mueller(pos)
            for b in bands:
                for n, (light, cam) in enumerate(R.physical_settings(thetas)):
                    optics = (light[0][1], light[1][1], cam[0][1], cam[1][1])
                    value = m @ pm.optics_row(optics, (90.0, 90.0), offsets).astype(np.float32)
                    for x, e in enumerate(exposures):
                        entry = {"file": f"{lid}/{b:g}/k{n:02d}" + (f"e{x}" if len(exposures) > 1 else "") + ".exr",
                                 "light": lid, "band": b, "scale": 1.0 / e, **dict(zip(cap.OPTICS, optics))}
                        yield entry, value * np.float32(e)

    sphere = {"center": [0.0, 0.0, 0.0], "radius": r}
    if silhouette:
        j, i = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
        _, hit = geo.sphere_hit(camera.position, camera.rays(i.ravel(), j.ravel()), np.zeros(3), r)
        pathlib.Path(folder).mkdir(parents=True, exist_ok=True)
        cap.write_exr(pathlib.Path(folder) / "silhouette.exr", hit.reshape(height, width).astype(np.float32))
        sphere["silhouette"] = "silhouette.exr"
    path = cap.write(folder, camera, sphere, bands, lights, images(), intensity={b: intensity for b in bands})
    return path, intensity
