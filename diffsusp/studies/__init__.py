"""The studies, one subpackage each, each in the same parts: ``section`` (its config section or its
definition), ``study`` (the computation), ``report`` (its files and tables) and ``plots`` (its figures)."""
