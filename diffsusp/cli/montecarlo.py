"""``diffsusp montecarlo``."""

from ..montecarlo import register  # noqa: F401
