"""diffsusp: a differentiable simulator of the hydraulic suspension of heavy transport vehicles.

Importing diffsusp switches JAX to float64 (``jax_enable_x64``): the model is specified in double precision
(model spec section 6); float32 arrays can still be passed explicitly.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import hydraulics as hydraulics  # noqa: E402
from . import kinematics as kinematics  # noqa: E402
from . import road as road  # noqa: E402
from . import units as units  # noqa: E402
from . import vehicle as vehicle  # noqa: E402
from .errors import ConfigError as ConfigError  # noqa: E402
from .model import linearise as linearise  # noqa: E402
from .model import static_pressure as static_pressure  # noqa: E402
from .params import FOUR_POINT as FOUR_POINT  # noqa: E402
from .params import THREE_POINT as THREE_POINT  # noqa: E402
from .params import Options as Options  # noqa: E402
from .params import Params as Params  # noqa: E402
from .params import default_params as default_params  # noqa: E402
from .params import replace as replace  # noqa: E402
from .simulate import Result as Result  # noqa: E402
from .simulate import SimulationError as SimulationError  # noqa: E402
from .simulate import check as check  # noqa: E402
from .simulate import simulate as simulate  # noqa: E402

__version__ = "0.1.0"
