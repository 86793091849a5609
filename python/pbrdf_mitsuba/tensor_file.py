"""Reading and writing Mitsuba TensorFiles (``.pbsdf``) with numpy
(format: docs/ARCHITECTURE.md, "Conventions")."""

from __future__ import annotations

import json
import os
import struct

import numpy as np

_MAGIC = b"tensor_file\0"
_DTYPES = {1: np.uint8, 2: np.int8, 3: np.uint16, 4: np.int16, 5: np.uint32, 6: np.int32,
           7: np.uint64, 8: np.int64, 9: np.float16, 10: np.float32, 11: np.float64}
_CODES = {np.dtype(v): k for k, v in _DTYPES.items()}


def header(path) -> list[dict]:
    """The fields of a TensorFile without their data: name, dtype, shape,
    offset (bytes from the file start)."""
    size = 1 << 16
    with open(path, "rb") as f:
        while True:
            f.seek(0)
            head = f.read(size)
            if not head.startswith(_MAGIC):
                raise ValueError(f"{path}: not a TensorFile")
            try:
                return _fields(path, head)
            except struct.error:
                if len(head) < size or size >= 1 << 24:
                    raise ValueError(f"{path}: the header is truncated") from None
                size *= 4


def _fields(path, head: bytes) -> list[dict]:
    pos = len(_MAGIC) + 2
    (count,) = struct.unpack_from("<I", head, pos)
    pos += 4
    fields = []
    for _ in range(count):
        (nlen,) = struct.unpack_from("<H", head, pos)
        pos += 2
        name = head[pos:pos + nlen].decode()
        pos += nlen
        ndim, code, offset = struct.unpack_from("<HBQ", head, pos)
        pos += 11
        shape = struct.unpack_from(f"<{ndim}Q", head, pos)
        pos += 8 * ndim
        if code not in _DTYPES:
            raise ValueError(f"{path}: field '{name}' has unknown dtype code {code}")
        fields.append({"name": name, "dtype": np.dtype(_DTYPES[code]).newbyteorder("<"), "shape": tuple(shape),
                       "offset": offset})
    return fields


def read(path, mmap: bool = False) -> dict[str, np.ndarray]:
    """All fields of a TensorFile as arrays of their shapes (an empty field
    keeps its shape, such as the KAIST files' (0, N) grids, so that writing
    it back keeps the format); with ``mmap``, read-only views of the file."""
    size = os.path.getsize(path)
    out = {}
    for fld in header(path):
        dt, shape = fld["dtype"], fld["shape"]
        n = int(np.prod(shape))
        if n and fld["offset"] + n * dt.itemsize > size:
            raise ValueError(f"{path}: field '{fld['name']}' runs past the end of the file")
        if not n:
            out[fld["name"]] = np.zeros(shape, dt)
        elif mmap:
            out[fld["name"]] = np.memmap(path, dt, "r", fld["offset"], shape)
        else:
            with open(path, "rb") as f:
                f.seek(fld["offset"])
                out[fld["name"]] = np.fromfile(f, dt, n).reshape(shape)
    return out


def write(path, fields: dict[str, np.ndarray]) -> None:
    """Writes arrays as a TensorFile, each field 8-byte aligned, atomically
    (a temporary file in the same folder, renamed over ``path`` when complete)."""
    items = [(k, np.ascontiguousarray(v)) for k, v in fields.items()]
    header = bytearray(_MAGIC + bytes([1, 0]) + struct.pack("<I", len(items)))
    size = len(header) + sum(2 + len(k.encode()) + 11 + 8 * v.ndim for k, v in items)
    offset = (size + 7) // 8 * 8
    offsets = []
    for k, v in items:
        name = k.encode()
        header += struct.pack("<H", len(name)) + name
        header += struct.pack("<HBQ", v.ndim, _CODES[v.dtype.newbyteorder("=")], offset)
        header += struct.pack(f"<{v.ndim}Q", *v.shape)
        offsets.append(offset)
        offset = (offset + v.nbytes + 7) // 8 * 8
    path = os.fspath(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(header)
            for (_, v), off in zip(items, offsets):
                f.write(bytes(off - f.tell()))
                if v.size:  # a view with a zero in its shape cannot be cast to bytes
                    f.write(memoryview(v.astype(v.dtype.newbyteorder("<"), copy=False)).cast("B"))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def history(fields: dict[str, np.ndarray]) -> list[dict]:
    """The processing history recorded in a table's ``history`` field (one
    JSON object per line), oldest first."""
    h = fields.get("history")
    if h is None or not h.size:
        return []
    return [json.loads(line) for line in bytes(np.asarray(h, np.uint8)).decode().splitlines() if line.strip()]


def with_history(fields: dict[str, np.ndarray], entry: dict) -> dict[str, np.ndarray]:
    """``fields`` with ``entry`` appended to their ``history`` field."""
    text = "".join(json.dumps(e, sort_keys=True) + "\n" for e in history(fields) + [entry])
    return {**fields, "history": np.frombuffer(text.encode(), np.uint8).copy()}


def kaist_grids(n_phi: int, n_theta_d: int, n_theta_h: int):
    """The implicit KAIST grids (φd, θd, θh) (docs/ARCHITECTURE.md), as float32."""
    phi_d = np.linspace(-np.pi, np.pi, n_phi)
    theta_d = np.linspace(0, np.pi / 2, n_theta_d)
    theta_h = np.linspace(0, 1, n_theta_h) ** 2 * (np.pi / 2)
    return tuple(g.astype(np.float32) for g in (phi_d, theta_d, theta_h))
