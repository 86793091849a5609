"""Transitional: the names ``table/models.py`` still imports from here. The
Fresnel matrices are in ``pbrdf_mitsuba.polarimetry`` and the synthetic test
tables in python_tests/synthetic.py; delete this module once models.py
imports from polarimetry."""

from .polarimetry import fresnel_amplitudes, fresnel_mueller  # noqa: F401
