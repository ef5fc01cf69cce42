"""``diffsusp paper``."""

from ..paper import register  # noqa: F401
