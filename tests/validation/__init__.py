"""Validation of diffsusp against things it did not compute itself: closed forms, independent solvers, orders.

Shared scenarios and reference solvers live in :mod:`._common`; each ``test_*.py`` states what it compares,
the tolerance and why in its docstrings.
"""
