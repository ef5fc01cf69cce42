"""``python -m diffsusp``: the command line, inside the environment of the Python that runs it."""

import sys

from .cli import main

sys.exit(main())
