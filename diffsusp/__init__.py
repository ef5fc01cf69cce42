"""diffsusp: a differentiable simulator of the hydraulic suspension of heavy transport vehicles.

Importing diffsusp switches JAX to float64 (``jax_enable_x64``): the model is specified in double precision
(model spec section 6); float32 arrays can still be passed explicitly.

It also asks XLA's CPU backend to compile a while loop that moves up to 10 MB an iteration as one kernel
(``XLA_FLAGS=--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=10000000``; XLA's default is
1 KB), so that a simulation step of a block of 128 trajectories runs as one function rather than 320-360
kernels dispatched one by one (1.1-1.3x faster at batch 1024, up to 1.75x at batch 64; docs/performance.md,
"The step loop as one kernel"). This takes effect only if diffsusp is imported before JAX starts its CPU
backend (before the first computation), and is left out where ``XLA_FLAGS`` already sets
``xla_backend_extra_options``.
"""

import os as _os

import jax as _jax

_jax.config.update("jax_enable_x64", True)

# Bytes an iteration below which XLA:CPU compiles a loop as one kernel: above the step loop of a 128-trajectory
# block (4-6 MB by XLA's estimate, 20 s run) and below the checkpointed chunk around it (10-30 MB), whose road
# lookup runs faster as separate kernels (docs/performance.md, "The step loop as one kernel").
SMALL_LOOP_BYTES = 10_000_000
XLA_CPU_OPTION = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}"


def _ask_xla_for_small_loops():
    """Add :data:`XLA_CPU_OPTION` to ``XLA_FLAGS`` unless the user sets backend options or JAX has started."""
    flags = _os.environ.get("XLA_FLAGS", "")
    if "xla_backend_extra_options" in flags:
        return
    try:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return
    except (ImportError, AttributeError):
        pass
    _os.environ["XLA_FLAGS"] = f"{flags} {XLA_CPU_OPTION}".strip()


_ask_xla_for_small_loops()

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
