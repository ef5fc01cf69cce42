"""diffsusp: a differentiable simulator of the hydraulic suspension of heavy transport vehicles.

Importing diffsusp has no side effects on the process: JAX's precision and ``XLA_FLAGS`` stay as they are.
Call :func:`configure` once, before the first computation, to run in float64 (the model is specified in
double precision, docs/model.md section 6) with the XLA:CPU options diffsusp is tuned for
(:mod:`diffsusp.runtime`); the command line does this at start. :func:`enable_compilation_cache` keeps the
compiled programs on disk, so that the next process loads them instead of compiling (the command line turns it
on unless told not to).

Array shapes are part of the signatures (``help(diffsusp.simulate)``, ``help(diffsusp.Result)``):
:mod:`diffsusp.shapes` names the dimensions (B, n_cyl, G, n_states, ...) and gives the rule for batch axes.
"""

from . import moved as _moved
from . import shapes as shapes
from . import units as units
from .core import hydraulics as hydraulics
from .core import kinematics as kinematics
from .core import linear as linear
from .core import model as model
from .core import road as road
from .core import vehicle as vehicle
from .core.model import linearise as linearise
from .core.model import static_pressure as static_pressure
from .core.params import FOUR_POINT as FOUR_POINT
from .core.params import THREE_POINT as THREE_POINT
from .core.params import Options as Options
from .core.params import Params as Params
from .core.params import cylinder_labels as cylinder_labels
from .core.params import default_params as default_params
from .core.params import four_point as four_point
from .core.params import replace as replace
from .core.params import three_point as three_point
from .core.simulate import Result as Result
from .core.simulate import SimulationError as SimulationError
from .core.simulate import check as check
from .core.simulate import simulate as simulate
from .core.simulate import simulate_at as simulate_at
from .core.stepsize import StepChoice as StepChoice
from .core.stepsize import choose_step as choose_step
from .errors import ConfigError as ConfigError
from .runtime import configure as configure
from .runtime import enable_compilation_cache as enable_compilation_cache

_moved.install()  # diffsusp.road, diffsusp.setup.config, ...: the flat names of earlier versions still import

__version__ = "0.1.0"
