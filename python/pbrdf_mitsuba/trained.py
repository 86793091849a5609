"""Tables trained by inverse rendering: ``save_table`` writes what a
``pbrdf`` BSDF's ``data`` holds after an optimization as a ``.pbsdf`` that
any variant (and the built-in ``measured_polarized``) loads.

    params = mi.traverse(scene)          # … optimize params['ball.bsdf.data'] …
    pbrdf_mitsuba.save_table(params, "fitted.pbsdf")
"""

from __future__ import annotations

import pathlib
import re

import numpy as np

from . import tensor_file


def save_table(obj, path, key: str | None = None) -> pathlib.Path:
    """Writes the table a ``pbrdf`` BSDF's ``data`` holds now to ``path``:
    the loaded file's fields (grids, wavelengths, …) with ``M`` replaced
    and an entry appended to its ``history`` (the file it was loaded from,
    the variant, the values' range). ``obj``: the BSDF, or
    ``mi.SceneParameters`` (``key``: which ``….data`` where the scene has
    several). Only spectral polarized variants hold the table as stored:
    RGB and mono variants hold its bands integrated into their colour
    channels and unpolarized ones M00 alone, so saving from them is refused,
    saying so; the values must be finite (what ``update()`` accepts)."""
    import mitsuba as mi

    data, node, name = _data(obj, key)
    source = re.search(r'filename = "(.*)",', str(node))
    if source is None:
        raise ValueError(f"{name}: not the data of a pbrdf BSDF")
    source, out = pathlib.Path(source.group(1)), pathlib.Path(path)
    if out.exists() and out.resolve() == source.resolve():
        raise ValueError(f"{out}: the table {name} was loaded from: write the trained one elsewhere")
    variant = mi.variant()
    if not ("spectral" in variant and "polarized" in variant):
        held = "M00 alone" if "spectral" in variant else "its bands integrated into colour channels"
        raise ValueError(f"{name}: variant {variant} holds {source.name}'s table as {held}, not as stored: optimize "
                         "in a spectral polarized variant (e.g. llvm_ad_spectral_polarized) to save a table")
    values = np.array(data, np.float32)
    fields = tensor_file.read(source)
    shape = fields["M"].shape  # [φd, θd, θh, bands, 4, 4]
    if values.shape != (*shape[:4], 16):
        raise ValueError(f"{source}: its table is {list(shape)}, {name} holds {list(values.shape)}: the file changed "
                         "since the scene was loaded")
    if not np.isfinite(values).all():
        raise ValueError(f"{name}: {int((~np.isfinite(values)).sum())} values are not finite: nothing written")
    entry = {"step": "save_table", "source": str(source), "variant": variant,
             "m00_min": float(values[..., 0].min()), "m00_max": float(values[..., 0].max())}
    tensor_file.write(out, tensor_file.with_history({**fields, "M": values.reshape(shape)}, entry))
    return out


def _data(obj, key):
    """(the data, its BSDF, a name for errors) from a BSDF or scene parameters."""
    import mitsuba as mi

    params = obj if isinstance(obj, mi.SceneParameters) else mi.traverse(obj)
    keys = [k for k in params.keys() if k == "data" or k.endswith(".data")]
    if key is None:
        if len(keys) != 1:
            raise ValueError(f"{len(keys)} tables among the parameters ({', '.join(keys) or 'none'}): name one (key=)"
                             if keys else "no table among the parameters (a pbrdf BSDF in an AD variant, symbolic "
                                          "path, single precision, exposes 'data')")
        key = keys[0]
    elif key not in keys:
        raise ValueError(f"{key!r} is not a table among the parameters ({', '.join(keys) or 'none'})")
    return params[key], params.properties[key][2], key
