"""Every test runs with diffsusp's process settings (float64, the XLA:CPU options), as the command line does."""

import diffsusp

diffsusp.configure()
