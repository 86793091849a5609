"""Per-photograph registration from a checkerboard in view (the paper's
"refraction calibration", §6): the retarders' thickness shifts the image
with their angles, so each photograph is registered to the one whose pixels
the camera model describes (``reference``) by the checkerboard's corners.

The corners are found with OpenCV (``findChessboardCorners``, then
``cornerSubPix`` on the linear values) in the region given, matched to the reference's by proximity (a shift is a
fraction of a square), and the model — translation (default), affine or a
full homography — is fitted to them by least squares. A plate between the
lens and the sphere, parallel or wedged, shifts the image as a whole: a
translation, which averages the corners' sub-pixel errors best; a small
board determines an affine map's and a homography's further terms poorly
away from it (use them with a board that spans the sphere)."""

from __future__ import annotations

import numpy as np

from .. import capture as cap

MODELS = ("translation", "affine", "homography")
#: A fit whose corners miss by more than this (pixels, rms) is a warning: the board moved, or is blurred.
RMS_WARN_PX = 0.25
UP = 4


def _cv2(where):
    try:
        import cv2
    except ImportError:
        raise cap.CaptureError(f"{where}: registration needs OpenCV (pip install opencv-python-headless, or "
                               "pbrdf-mitsuba[registration])") from None
    return cv2


def corners(values: np.ndarray, board: tuple, region, where) -> np.ndarray:
    """The board's inner corners (n, 2; x, y in the image's pixels, centres
    at integers) in ``region`` (x, y, width, height) of a photograph."""
    cv2 = _cv2(where)
    x, y, w, h = region
    a = values[y:y + h, x:x + w].astype(np.float64)
    if a.shape != (h, w):
        raise cap.CaptureError(f"{where}: the board's region {region} lies outside the image")
    lo, hi = np.percentile(a, (1, 99))
    norm = ((a - lo) / max(hi - lo, 1e-30)).astype(np.float32)
    # Found on the region enlarged 4× (the detector wants squares of tens of pixels), refined on its own pixels.
    gray = cv2.resize(np.clip(norm * 255.0, 0, 255).astype(np.uint8), None, fx=UP, fy=UP, interpolation=cv2.INTER_CUBIC)
    found, pts = cv2.findChessboardCorners(gray, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH)
    if not found:
        raise cap.CaptureError(f"{where}: no {board[0]} × {board[1]} checkerboard (inner corners) found in the "
                               f"region {region}")
    pts = ((pts + 0.5) / UP - 0.5).astype(np.float32)
    # Sub-pixel on the linear values (not the 8-bit codes), within a third of a square.
    square = np.median(np.linalg.norm(np.diff(pts.reshape(board[1], board[0], 2), axis=1), axis=-1))
    win = int(np.clip(square / 3, 2, 5))
    pts = cv2.cornerSubPix(norm, pts, (win, win), (-1, -1),
                           (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6))
    return pts.reshape(-1, 2).astype(np.float64) + (x, y)


def fit(ref: np.ndarray, pts: np.ndarray, model: str) -> tuple:
    """The homography (3 × 3) of ``model`` mapping the reference's corners
    to a photograph's by least squares, and its rms misfit in pixels."""
    n = len(ref)
    if model == "translation":
        h = np.eye(3)
        h[:2, 2] = (pts - ref).mean(0)
    elif model == "affine":
        a = np.hstack([ref, np.ones((n, 1))])
        h = np.vstack([np.linalg.lstsq(a, pts, rcond=None)[0].T, [0.0, 0.0, 1.0]])
    else:
        import cv2

        h, _ = cv2.findHomography(ref, pts, 0)
    q = np.hstack([ref, np.ones((n, 1))]) @ h.T
    rms = float(np.sqrt(((q[:, :2] / q[:, 2:] - pts) ** 2).sum(1).mean()))
    return h / h[2, 2], rms


def registration(c: cap.Capture, board: tuple, region=None, reference: str | None = None,
                 model: str = "translation") -> dict:
    """Every photograph's homography (file → 3 × 3) to the reference's
    pixels, each fit's rms misfit, and each shift (and the largest) at the
    camera's principal point; warnings where a fit misses."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}")
    region = tuple(int(v) for v in region) if region is not None else (0, 0, c.camera.width, c.camera.height)
    files = [im.file for im in c.images]
    reference = reference or files[0]
    if reference not in files:
        raise cap.CaptureError(f"{c.path}: the reference {reference!r} is not one of the capture's images")

    def found(file):
        raw = cap.read_image(c.folder / file, (c.camera.height, c.camera.width), c.path)
        return corners(raw.values, board, region, f"{c.folder / file} (listed in {c.path})")

    ref = found(reference)
    square = np.median(np.linalg.norm(np.diff(ref.reshape(board[1], board[0], 2), axis=1), axis=-1))
    centre = np.array([c.camera.cx, c.camera.cy, 1.0])
    out, misfit, shift, warnings = {}, {}, {}, []
    for file in dict.fromkeys(files):
        pts = found(file)
        d = np.linalg.norm(pts[None, :, :] - ref[:, None, :], axis=-1)
        match = d.argmin(1)
        if len(set(match.tolist())) != len(ref) or d[np.arange(len(ref)), match].max() > square / 2:
            raise cap.CaptureError(f"{c.folder / file} (listed in {c.path}): the board's corners moved by more than "
                                   "half a square from the reference's: not the same board, or the camera moved")
        h, rms = fit(ref, pts[match], model)
        q = h @ centre
        out[file] = h.tolist()
        misfit[file] = rms
        shift[file] = float(np.linalg.norm(q[:2] / q[2] - centre[:2]))
        if rms > RMS_WARN_PX:
            warnings.append(f"{file}: the board's corners miss the {model} fit by {rms:.2f} px rms")
    return {"registration": out, "reference": reference, "model": model, "misfit_px": misfit,
            "shift_px": shift, "max_shift_px": max(shift.values()), "warnings": warnings}
