"""diffsusp: a differentiable simulator of the hydraulic suspension of heavy transport vehicles.

Importing diffsusp has no side effects on the process: JAX's precision and ``XLA_FLAGS`` stay as they are.
Call :func:`configure` once, before the first computation, to run in float64 (the model is specified in
double precision, model spec section 6) with the XLA:CPU options diffsusp is tuned for
(:mod:`diffsusp.runtime`); the command line does this at start. :func:`enable_compilation_cache` keeps the
compiled programs on disk, so that the next process loads them instead of compiling (the command line turns it
on unless told not to).

Array shapes are part of the signatures (``help(diffsusp.simulate)``, ``help(diffsusp.Result)``):
:mod:`diffsusp.shapes` names the dimensions (B, n_cyl, G, n_states, ...) and gives the rule for batch axes.
"""

from . import hydraulics as hydraulics
from . import kinematics as kinematics
from . import linear as linear
from . import model as model
from . import road as road
from . import shapes as shapes
from . import units as units
from . import vehicle as vehicle
from .errors import ConfigError as ConfigError
from .model import linearise as linearise
from .model import static_pressure as static_pressure
from .params import FOUR_POINT as FOUR_POINT
from .params import THREE_POINT as THREE_POINT
from .params import Options as Options
from .params import Params as Params
from .params import cylinder_labels as cylinder_labels
from .params import four_point as four_point
from .params import three_point as three_point
from .params import default_params as default_params
from .params import replace as replace
from .runtime import configure as configure
from .runtime import enable_compilation_cache as enable_compilation_cache
from .simulate import Result as Result
from .simulate import SimulationError as SimulationError
from .simulate import check as check
from .simulate import simulate as simulate
from .simulate import simulate_at as simulate_at
from .stepsize import StepChoice as StepChoice
from .stepsize import choose_step as choose_step

__version__ = "0.1.0"
