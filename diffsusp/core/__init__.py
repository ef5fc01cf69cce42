"""The physics and the solver: one module per subsystem, the model's right-hand side, the integrators, the
online metrics, ``simulate``, the step chooser and the linear analysis (docs/model.md).

The core imports nothing of diffsusp above it: it knows nothing of config files, folders or studies."""
