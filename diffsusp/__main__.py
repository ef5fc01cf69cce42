"""``python -m diffsusp``: the command line, inside the environment of the Python that runs it."""

from .cli import entry

entry()
