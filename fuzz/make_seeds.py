"""Writes the fuzzer's seed corpus (fuzz/seeds/table_open/): small valid
tables in each element type, with and without grids, and the malformed
cases the tests cover (truncated, offsets past the end, overflowing shapes,
bad magic and version, duplicate fields, non-monotonic and non-finite grids,
infinite entries). Run: python fuzz/make_seeds.py"""

import pathlib
import struct
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "python"))
from pbrdf_mitsuba import tensor_file  # noqa: E402

out = pathlib.Path(__file__).with_name("seeds") / "table_open"
out.mkdir(parents=True, exist_ok=True)
rng = np.random.default_rng(0)


def table(n=(3, 3, 2, 2), dtype=np.float32, grids=True):
    m = rng.uniform(-0.2, 1.0, size=n + (4, 4)).astype(dtype)
    f = {}
    if grids:
        f["phi_d"] = np.linspace(-np.pi, np.pi, n[0], dtype=np.float32)[None]
        f["theta_d"] = np.linspace(0, np.pi / 2, n[1], dtype=np.float32)[None]
        f["theta_h"] = (np.linspace(0, 1, n[2]) ** 2 * np.pi / 2).astype(np.float32)[None]
        f["wvls"] = np.linspace(450, 650, n[3]).astype(np.uint16)
    f["M"] = m
    return f


def write(name, fields):
    tensor_file.write(out / name, fields)
    return (out / name).read_bytes()


base = write("valid_f32.pbsdf", table())
write("valid_f16.pbsdf", table(dtype=np.float16))
write("valid_f64_gridless.pbsdf", table(dtype=np.float64, grids=False))
write("one_node_axes.pbsdf", table(n=(1, 1, 1, 1)))
t = table()
t["M"][1, 2, 1, 0, 0, 1] = np.inf
t["M"][0, 0, 0, 1, 2, 2] = np.nan
write("inf_and_nan.pbsdf", t)
t = table()
t["theta_h"] = t["theta_h"][:, ::-1].copy()
write("decreasing_grid.pbsdf", t)
t = table()
t["phi_d"][0, 1] = np.nan
write("nan_grid.pbsdf", t)
t = table()
t["wvls"] = np.array([450], np.uint16)
write("grid_length_mismatch.pbsdf", t)
t = table()
t["M"] = t["M"].reshape(3, 3, 2, 2, 16)
write("bad_shape.pbsdf", t)
write("no_m.pbsdf", {"x": np.zeros(4, np.float32)})
(out / "truncated.pbsdf").write_bytes(base[: len(base) // 2])
(out / "truncated_header.pbsdf").write_bytes(base[:20])
(out / "bad_magic.pbsdf").write_bytes(b"tensor_filx\0" + base[12:])
(out / "bad_version.pbsdf").write_bytes(base[:12] + b"\x02\x00" + base[14:])
# The first field's offset past the end, then its shape overflowing.
off = 12 + 2 + 4 + 2 + len("phi_d") + 2 + 1
b = bytearray(base)
b[off:off + 8] = struct.pack("<Q", 10**9)
(out / "offset_past_end.pbsdf").write_bytes(bytes(b))
b = bytearray(base)
b[off + 8:off + 16] = struct.pack("<Q", 2**63)
(out / "shape_overflow.pbsdf").write_bytes(bytes(b))
b = bytearray(base)
b[14:18] = struct.pack("<I", 2**31)
(out / "huge_field_count.pbsdf").write_bytes(bytes(b))
dup = tensor_file.write(out / "dup.pbsdf", {"M": table()["M"], "N": table()["M"]})
d = bytearray((out / "dup.pbsdf").read_bytes())
i = d.index(b"N", 18)
d[i:i + 1] = b"M"
(out / "dup.pbsdf").write_bytes(bytes(d))
print(f"{len(list(out.iterdir()))} seeds in {out}")
