"""The KAIST pBRDF dataset's MATLAB files (Baek et al. 2020), read and
written with numpy.

Each material is one MAT-file holding

- ``pbrdf_T``: the measured table, NaN where nothing was measured, and
  ``pbrdf_T_f``: the same with its holes filled; single or double, MATLAB
  dims [φd, θd, θh, bands, 4, 4] (Mueller row, then column): the index
  order of a ``.pbsdf`` table's ``M``;
- ``phi_d``, ``theta_d``, ``theta_h``: the grids, radians, [1, n] double;
- ``wvls``: the band centres, nm, [1, n] uint16 (or double).

Version 5 files are read and written by scipy.io; version 7.3 files are
HDF5 (h5py) behind a 512-byte MATLAB header, each array stored with its
dims reversed (MATLAB is column-major) and its class in a ``MATLAB_class``
attribute. A v5 file cannot hold a variable of 2 GiB or more: the full
361 × 91 × 91 × 5 table is 0.95 GB in single precision, 1.9 GB in double.
scipy and h5py are optional (``pip install 'pbrdf-mitsuba[matlab]'``)."""

from __future__ import annotations

import importlib
import os
import struct
import time

import numpy as np

INSTALL = "pip install 'pbrdf-mitsuba[matlab]'"
VARIABLES = {"raw": "pbrdf_T", "filled": "pbrdf_T_f"}
GRIDS = ("phi_d", "theta_d", "theta_h")
VERSIONS = ("5", "7.3")
#: The largest variable (its data, in bytes) a v5 MAT-file holds.
V5_LIMIT = 2 ** 31
_HDF5 = b"\x89HDF\r\n\x1a\n"


class MissingMatlabSupport(RuntimeError):
    """scipy or h5py is not installed; the message says how to install them."""


def _module(name: str):
    try:
        return importlib.import_module(name)
    except ImportError:
        raise MissingMatlabSupport(f"MATLAB files need scipy and h5py ({name.split('.')[0]} is not installed): "
                                   f"{INSTALL}") from None


def require(version: str | None = None) -> None:
    """Raises MissingMatlabSupport unless what MAT-files of ``version``
    need (scipy for "5", h5py for "7.3", both when None) imports."""
    for v, name in (("5", "scipy.io"), ("7.3", "h5py")):
        if version in (None, v):
            _module(name)


def version(path) -> str:
    """"5" or "7.3", from the 128-byte header; ValueError if ``path`` is not
    a MAT-file of either."""
    with open(path, "rb") as f:
        head = f.read(128)
        f.seek(512)
        hdf5 = f.read(8) == _HDF5
    if len(head) == 128 and head.startswith(b"MATLAB"):
        if head[124:128] in (b"\x00\x01IM", b"\x01\x00MI"):
            return "5"
        if head[124:128] in (b"\x00\x02IM", b"\x02\x00MI"):
            if not hdf5:
                raise ValueError(f"{path}: a MATLAB 7.3 header without HDF5 data behind it (truncated?)")
            return "7.3"
    raise ValueError(f"{path}: not a MATLAB MAT-file (version 5 or 7.3): no MAT-file header")


# ------------------------------------------------------------------ reading

def _catalog_v5(path):
    """The variables of a v5 file as {name: (MATLAB dims, class)}, and a loader of some of them."""
    sio = _module("scipy.io")
    try:
        present = {n: (tuple(s), c) for n, s, c in sio.whosmat(path)}
    except Exception as e:  # scipy raises many kinds for a damaged file
        raise ValueError(f"{path}: not a readable MAT-file: {e}") from None

    def get(names, dtype=None):
        try:
            # As stored: MATLAB may store a double array in a smaller integer type, and
            # mat_dtype would cast a complex one to real.
            return sio.loadmat(path, variable_names=list(names))
        except Exception as e:
            raise ValueError(f"{path}: not a readable MAT-file: {e}") from None

    return present, get, lambda: None


def _catalog_v73(path):
    h5py = _module("h5py")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise OSError(f"{path}: not a readable MAT-file (HDF5): {e}") from None
    present = {}
    for name, d in f.items():
        if name.startswith("#") or not isinstance(d, h5py.Dataset):
            continue
        cls = d.attrs.get("MATLAB_class", d.dtype.name)
        cls = cls.decode() if isinstance(cls, bytes) else str(cls)
        dims = (0,) if d.attrs.get("MATLAB_empty", 0) else tuple(reversed(d.shape))
        present[name] = (dims, cls)

    def get(names, dtype=None):
        # MATLAB is column-major: HDF5 holds its dims reversed. ``dtype``
        # converts as HDF5 reads (a double table never whole in memory).
        try:
            return {n: (f[n] if dtype is None else f[n].astype(dtype))[()].transpose() for n in names}
        except Exception as e:  # a damaged dataset, one of a type that does not convert
            raise ValueError(f"{path}: cannot read {', '.join(names)}: {e}") from None

    return present, get, f.close


def read(path, which: str = "filled") -> dict:
    """The table of a dataset file: ``grids`` (φd, θd, θh: float64, radians),
    ``bands`` (float64, nm) and ``m`` (float32, (φd, θd, θh, bands, 4, 4))
    of ``pbrdf_T_f`` (``which="filled"``) or ``pbrdf_T`` (``"raw"``, NaN
    holes), with the file's ``version``, the ``variable`` read and its
    ``class``. A file that is not one raises ValueError or OSError naming it."""
    if which not in VARIABLES:
        raise ValueError(f"which must be one of {', '.join(VARIABLES)}, got {which!r}")
    path = os.fspath(path)
    ver = version(path)
    present, get, close = (_catalog_v5 if ver == "5" else _catalog_v73)(path)
    try:
        var = VARIABLES[which]
        want = [var, *GRIDS, "wvls"]
        missing = [n for n in want if n not in present]
        if missing:
            raise ValueError(f"{path}: no variable {', '.join(missing)} (it holds {', '.join(sorted(present)) or 'none'}); "
                             f"a pBRDF dataset file holds pbrdf_T, pbrdf_T_f, phi_d, theta_d, theta_h and wvls")
        dims, cls = present[var]
        if len(dims) != 6 or tuple(dims[4:]) != (4, 4) or min(dims) < 1:
            raise ValueError(f"{path}: {var} is {_dims(dims)}; expected phi_d × theta_d × theta_h × wvls × 4 × 4")
        if cls not in ("single", "double", "float32", "float64"):
            raise ValueError(f"{path}: {var} is of class {cls}; expected single or double")
        small = get(want[1:])
        grids = [_vector(path, n, small[n], dims[i], present[n], var) for i, n in enumerate(GRIDS)]
        for n, g, (lo, hi, what) in zip(GRIDS, grids, RANGES):
            if g[0] < lo - 1e-4 or g[-1] > hi + 1e-4:
                raise ValueError(f"{path}: {n} spans {g[0]:g} to {g[-1]:g}, outside {what} (radians): "
                                 + ("in degrees?" if g[-1] > 2 * np.pi + 1e-4 else "not a pBRDF grid"))
        bands = _vector(path, "wvls", small["wvls"], dims[3], present["wvls"], var)
        if not (bands > 0).all():
            raise ValueError(f"{path}: wvls must be positive (nm), got {', '.join(f'{b:g}' for b in bands)}")
        m = get([var], np.float32)[var]
        if m.dtype.kind not in "uif":
            raise ValueError(f"{path}: {var} holds {m.dtype} values; expected real single or double")
        m = np.ascontiguousarray(m, np.float32)
    finally:
        close()
    return {"grids": grids, "bands": bands, "m": m, "version": ver, "variable": var, "class": cls}


#: The grids' ranges in radians: φd on [−π, π], θd and θh on [0, π/2].
RANGES = ((-np.pi, np.pi, "[-π, π]"), (0.0, np.pi / 2, "[0, π/2]"), (0.0, np.pi / 2, "[0, π/2]"))


def _dims(dims) -> str:
    return " × ".join(map(str, dims)) or "empty"


def _vector(path, name, a, n, info, table) -> np.ndarray:
    """Variable ``name`` as a float64 grid of ``n`` finite, increasing nodes
    (the length of ``table`` along its axis)."""
    a = np.asarray(a)
    dims, cls = info
    if a.dtype.kind not in "uif" or a.ndim > 2 or sum(d != 1 for d in a.shape) > 1:
        raise ValueError(f"{path}: {name} is {_dims(dims)} of class {cls}; expected a numeric [1, n] vector")
    v = a.astype(np.float64).ravel()
    if len(v) != n:
        raise ValueError(f"{path}: {name} has {len(v)} nodes, but {table} has {n} along its axis")
    if not np.isfinite(v).all():
        raise ValueError(f"{path}: {name} holds a value that is not finite")
    if (np.diff(v) <= 0).any():
        i = int(np.argmax(np.diff(v) <= 0))
        raise ValueError(f"{path}: {name} is not increasing (node {i} = {v[i]:g} is followed by {v[i + 1]:g})")
    return v


# ------------------------------------------------------------------ writing

def write(path, raw, filled, grids, bands, version: str = "5", extra: dict | None = None) -> None:
    """Writes a dataset file: ``raw`` as ``pbrdf_T`` and ``filled`` as
    ``pbrdf_T_f`` (single precision, (φd, θd, θh, bands, 4, 4)), ``grids``
    (φd, θd, θh, radians) as [1, n] double and ``bands`` (whole nm) as
    [1, n] uint16, and ``extra`` variables (uint8, uint16, single or double
    arrays, such as an acquisition's ``count`` and a table's ``history``),
    as MAT-file ``version`` "5" or "7.3"; atomically (a temporary file
    beside ``path``, renamed over it when complete)."""
    path = os.fspath(path)
    if version not in VERSIONS:
        raise ValueError(f"{path}: MAT-file version must be 5 or 7.3, got {version!r}")
    raw, filled = (np.ascontiguousarray(a, np.float32) for a in (raw, filled))
    shape = raw.shape
    if raw.ndim != 6 or shape[4:] != (4, 4) or filled.shape != shape:
        raise ValueError(f"{path}: raw and filled must both be (phi_d, theta_d, theta_h, bands, 4, 4), got "
                         f"{raw.shape} and {filled.shape}")
    vectors = {n: _vector(path, n, g, shape[i], ((1, np.size(g)), "double"), "pbrdf_T")
               for i, (n, g) in enumerate(zip(GRIDS, grids))}
    b = _vector(path, "wvls", bands, shape[3], ((1, np.size(bands)), "double"), "pbrdf_T")
    if (np.abs(b - np.rint(b)) > 1e-6).any() or b[0] < 1 or b[-1] > 65535:
        raise ValueError(f"{path}: wvls is stored as uint16: band centres must be whole nm, got {', '.join(f'{x:g}' for x in b)}")
    vectors = {n: v[None] for n, v in vectors.items()}
    vectors["wvls"] = np.rint(b).astype(np.uint16)[None]
    for name, a in (extra or {}).items():
        if name in vectors or name in ("pbrdf_T", "pbrdf_T_f") or np.asarray(a).dtype not in _CLASSES:
            raise ValueError(f"{path}: cannot write the extra variable {name!r} ({np.asarray(a).dtype})")
        vectors[name] = np.ascontiguousarray(a)
    if version == "5" and raw.nbytes >= V5_LIMIT:
        raise ValueError(f"{path}: pbrdf_T is {raw.nbytes / 2 ** 30:.2f} GiB in single precision; a version 5 MAT-file "
                         "holds variables below 2 GiB: write version 7.3")
    require(version)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        if version == "5":
            sio = _module("scipy.io")
            with open(tmp, "wb") as f:
                sio.savemat(f, {"pbrdf_T": raw, "pbrdf_T_f": filled, **vectors}, format="5", oned_as="row")
        else:
            _write_v73(tmp, {"pbrdf_T": raw, "pbrdf_T_f": filled, **vectors})
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


_CLASSES = {np.dtype(np.float64): "double", np.dtype(np.float32): "single", np.dtype(np.uint16): "uint16",
            np.dtype(np.uint8): "uint8"}


def _write_v73(path, arrays: dict) -> None:
    h5py = _module("h5py")
    with h5py.File(path, "w", userblock_size=512, libver="earliest") as f:
        for name, a in arrays.items():
            ds = f.create_dataset(name, data=np.ascontiguousarray(a.transpose()))
            # As MATLAB writes it: a scalar fixed-length ASCII string, null-terminated.
            cls = _CLASSES[a.dtype].encode()
            t = h5py.h5t.C_S1.copy()
            t.set_size(len(cls))
            t.set_strpad(h5py.h5t.STR_NULLTERM)
            attr = h5py.h5a.create(ds.id, b"MATLAB_class", t, h5py.h5s.create(h5py.h5s.SCALAR))
            attr.write(np.array(cls, f"S{len(cls)}"), mtype=t)
    with open(path, "r+b") as f:
        f.write(_userblock())


def _userblock() -> bytes:
    """MATLAB's 512-byte header of a v7.3 file: 116 bytes of text, 8 of
    subsystem data offset (none), the version 0x0200 and the endian
    indicator "IM" (little-endian), then zeros."""
    text = f"MATLAB 7.3 MAT-file, Platform: {os.name}, Created on: {time.asctime()} HDF5 schema 1.00 ."
    head = text.encode("ascii").ljust(116, b" ")[:116] + bytes(8) + struct.pack("<H", 0x0200) + b"IM"
    return head.ljust(512, b"\0")
