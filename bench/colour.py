"""The symbolic path in RGB and mono variants with the bands integrated into
the colour channels at load, against the per-band lookup, in the same run:
LLVM eval throughput (warm kernels, evaluated inputs, best of 5 calls on
2^20 pairs) and whole-render time against a diffuse sphere (Mitsuba's
analytic `pplastic` for scale). The per-band path is what a table gets when
integrating would not be exact: the same table with one M00 at a
below-horizon node set negative.

    .venv/bin/python bench/colour.py [--pairs N] [--res 256] [--spp 64]

writes section 3b of bench/results.md (replacing it if present)."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from run import full_resolution_table, probe, replace_section  # noqa: E402

LOWRES = ROOT / "scenes" / "data" / "spectralon_lowres.pbsdf"


def per_band_copy(src, dst) -> None:
    """``src`` with the M00 of one node below the horizon (φd = θd = 0,
    θh = 90°: never looked up at a valid direction pair) set to −1e-6."""
    from pbrdf_mitsuba import tensor_file

    f = tensor_file.read(src)
    m = f["M"].copy()
    m[0, 0, -1, 0, 0, 0] = -1e-6
    tensor_file.write(dst, {**f, "M": m})


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=1 << 20)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--skip-full", action="store_true")
    a = ap.parse_args()
    tables = {"low-res": LOWRES}
    if not a.skip_full:
        tables["full"] = full_resolution_table(ROOT / "bench" / "data" / "spectralon_full.pbsdf")
    lines = ["## 3b. RGB and mono variants: bands integrated into the channels at load", "",
             f"Symbolic path, {a.pairs} pairs, best of 5 warm calls (M/s); renders {a.res}², {a.spp} spp, "
             "stokes(path) or path, 2 threads, warm. Per band: the same table with one below-horizon M00 made "
             "negative, so that integrating is not exact and the view keeps the bands.", "",
             "| variant | table | eval integrated | eval per band | speed-up | render integrated s | render per band s "
             "| integrated vs diffuse | pplastic vs diffuse |", "|---|---|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for name, path in tables.items():
            band = pathlib.Path(tmp) / f"{name}-perband.pbsdf"
            per_band_copy(path, band)
            for variant in ("llvm_ad_rgb", "llvm_ad_mono_polarized", "llvm_ad_mono"):
                ev = {k: probe("throughput", "pbrdf", p, a.pairs, "{}", variant)["eval"]["per_second"]
                      for k, p in (("int", path), ("band", band))}
                row = f"| {variant} | {name} | {ev['int'] / 1e6:.2f} | {ev['band'] / 1e6:.2f} | {ev['int'] / ev['band']:.2f}× |"
                if name == "low-res":
                    r = {k: probe("render", variant, json.dumps(b), a.res, a.spp)["warm"] for k, b in (
                        ("int", {"type": "pbrdf", "filename": str(path)}),
                        ("band", {"type": "pbrdf", "filename": str(band)}),
                        ("diffuse", {"type": "diffuse"}), ("pplastic", {"type": "pplastic"}))}
                    row += (f" {r['int']:.2f} | {r['band']:.2f} | {r['int'] / r['diffuse']:.2f}× | "
                            f"{r['pplastic'] / r['diffuse']:.2f}× |")
                else:
                    row += " – | – | – | – |"
                lines.append(row)
                print(row, flush=True)
    lines.append("")
    section = "\n".join(lines)
    replace_section("## 3b. RGB and mono variants", section, before="## 4. Storage modes")
    print(section)


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
