"""Reading and writing Mitsuba TensorFiles (``.pbsdf``) with numpy
(format: docs/ARCHITECTURE.md, "Conventions")."""

from __future__ import annotations

import struct

import numpy as np

_MAGIC = b"tensor_file\0"
_DTYPES = {1: np.uint8, 2: np.int8, 3: np.uint16, 4: np.int16, 5: np.uint32, 6: np.int32,
           7: np.uint64, 8: np.int64, 9: np.float16, 10: np.float32, 11: np.float64}
_CODES = {np.dtype(v): k for k, v in _DTYPES.items()}


def read(path) -> dict[str, np.ndarray]:
    """All fields of a TensorFile as arrays (fields with zero elements are empty arrays)."""
    data = open(path, "rb").read()
    if not data.startswith(_MAGIC):
        raise ValueError(f"{path}: not a TensorFile")
    pos = len(_MAGIC) + 2
    (count,) = struct.unpack_from("<I", data, pos)
    pos += 4
    fields = {}
    for _ in range(count):
        (nlen,) = struct.unpack_from("<H", data, pos)
        pos += 2
        name = data[pos:pos + nlen].decode()
        pos += nlen
        ndim, code, offset = struct.unpack_from("<HBQ", data, pos)
        pos += 11
        shape = struct.unpack_from(f"<{ndim}Q", data, pos)
        pos += 8 * ndim
        dt = np.dtype(_DTYPES[code]).newbyteorder("<")
        n = int(np.prod(shape))
        if n and offset + n * dt.itemsize > len(data):
            raise ValueError(f"{path}: field '{name}' runs past the end of the file")
        arr = np.frombuffer(data, dt, n, offset) if n else np.zeros(0, dt)
        fields[name] = arr.reshape(shape)
    return fields


def write(path, fields: dict[str, np.ndarray]) -> None:
    """Writes arrays as a TensorFile, each field 8-byte aligned."""
    items = [(k, np.ascontiguousarray(v)) for k, v in fields.items()]
    header = bytearray(_MAGIC + bytes([1, 0]) + struct.pack("<I", len(items)))
    size = len(header) + sum(2 + len(k.encode()) + 11 + 8 * v.ndim for k, v in items)
    offset = (size + 7) // 8 * 8
    blobs = []
    for k, v in items:
        name = k.encode()
        header += struct.pack("<H", len(name)) + name
        header += struct.pack("<HBQ", v.ndim, _CODES[v.dtype.newbyteorder("=")], offset)
        header += struct.pack(f"<{v.ndim}Q", *v.shape)
        blob = v.astype(v.dtype.newbyteorder("<")).tobytes()
        blobs.append((offset, blob))
        offset = (offset + len(blob) + 7) // 8 * 8
    out = bytearray(header)
    for off, blob in blobs:
        out += bytes(off - len(out)) + blob
    with open(path, "wb") as f:
        f.write(out)


def kaist_grids(n_phi: int, n_theta_d: int, n_theta_h: int):
    """The implicit KAIST grids (φd, θd, θh) (docs/ARCHITECTURE.md), as float32."""
    phi_d = np.linspace(-np.pi, np.pi, n_phi)
    theta_d = np.linspace(0, np.pi / 2, n_theta_d)
    theta_h = np.linspace(0, 1, n_theta_h) ** 2 * (np.pi / 2)
    return tuple(g.astype(np.float32) for g in (phi_d, theta_d, theta_h))


def with_explicit_grids(src, dst) -> None:
    """Copies a table, writing the implicit KAIST grids into its grid fields
    (the form that Mitsuba's built-in measured_polarized reads correctly)."""
    f = read(src)
    m = f["M"]
    grids = kaist_grids(*m.shape[:3])
    write(dst, {"phi_d": grids[0][None], "theta_d": grids[1][None], "theta_h": grids[2][None],
                "wvls": f["wvls"].astype(np.uint16), "M": m.astype(np.float32)})
