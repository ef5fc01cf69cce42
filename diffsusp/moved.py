"""The flat module names of earlier versions (``diffsusp.road``, ``diffsusp.config``, ``diffsusp.design``, ...),
each an alias of the module it is now, so that code written for them keeps working unchanged
(docs/architecture.md lists what moved where).

``import diffsusp.config`` or ``from diffsusp import design`` gives the module itself, not a copy: the same
object as ``diffsusp.setup.config`` and ``diffsusp.studies.design.study``. The physics core's names are
registered when diffsusp is imported (it imports the core anyway); the others load on first use, so importing
diffsusp still loads no study.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys

_CORE = ("params", "kinematics", "hydraulics", "vehicle", "road", "model", "integrate", "metrics", "simulate",
         "stepsize", "linear", "layout")
MOVED = {  # old name (under diffsusp) -> the module it is now
    **{name: f"core.{name}" for name in _CORE},
    "reference_numpy": "core.reference_numpy",
    "schema": "setup.schema", "config": "setup.config", "budget": "setup.budget",
    "files": "io.files", "store": "io.store", "batch": "io.batch", "report": "io.report", "plots": "io.plots",
    "layout_plots": "io.layout_plots",
    "paper": "studies.paper.study", "paper_plots": "studies.paper.plots",
    "design": "studies.design.study", "design_optimiser": "studies.design.optimiser",
    "design_report": "studies.design.report", "design_plots": "studies.design.plots",
    "montecarlo": "studies.montecarlo.study", "montecarlo_plots": "studies.montecarlo.plots",
    "estimators": "studies.montecarlo.estimators",
    "calibration": "studies.calibration.study",
    "linear_report": "studies.modes.study",
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds ``diffsusp.<old name>`` and loads it as the module it is now (the module object itself)."""

    def find_spec(self, fullname, path=None, target=None):
        package, _, name = fullname.rpartition(".")
        if package != __package__ or name not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        module = importlib.import_module(f"{__package__}.{MOVED[spec.name.rpartition('.')[2]]}")
        spec.loader_state = module.__spec__  # the import system puts the alias' spec on it next
        return module

    def exec_module(self, module):
        module.__spec__ = module.__spec__.loader_state


def install():
    """Register the core's old names now and the finder for the others (once per process)."""
    package = sys.modules[__package__]
    for name in _CORE:
        module = importlib.import_module(f"{__package__}.core.{name}")
        sys.modules.setdefault(f"{__package__}.{name}", module)
        if not hasattr(package, name):  # diffsusp.simulate stays the function
            setattr(package, name, module)
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.insert(0, _Alias())
