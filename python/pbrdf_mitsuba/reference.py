"""Transitional: the names ``table/models.py`` still imports from here. The
float64 oracle is python_tests/reference.py and the product's geometry
``pbrdf_mitsuba.geometry``; delete this module once models.py imports from
there."""

from .geometry import cross, dot, normalize, rotator, stokes_basis  # noqa: F401
