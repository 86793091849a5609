"""Synthetic pBRDF tables from analytic Mueller matrices, for the tests and
the benchmarks (bench/ puts this folder on its path): a microfacet specular
lobe with the Fresnel Mueller matrix of a conductor (strong diattenuation
and retardance, so linear light turns circular), plus a depolarizing
diffuse term."""

from __future__ import annotations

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
