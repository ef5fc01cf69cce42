"""``diffsusp calibrate``."""

from ..calibration import register  # noqa: F401
