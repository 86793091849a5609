"""Calibration of a capture (paper §6): the geometric quantities the
acquisition needs beyond the camera's own calibration, estimated from the
capture's photographs, such as the sample sphere's centre from its
silhouette and caliper-measured radius (``center_from_silhouette``).
"""

from .sphere import center_from_silhouette  # noqa: F401 (the package's public name)
