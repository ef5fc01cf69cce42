"""``diffsusp optimize``."""

from ..design import register  # noqa: F401
