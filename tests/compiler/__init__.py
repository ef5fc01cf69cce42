"""Tests that read what JAX and XLA make of the model: jaxprs, HLO text, compiled programs, XLA and LLVM flags.

They check how the program is built, not what it computes, so a JAX upgrade can break them without any change
in behaviour; every test here carries the ``compiler`` marker (``pytest -m 'not compiler'`` leaves them out).
"""
