"""diffsusp: a differentiable simulator of the hydraulic suspension of heavy transport vehicles.

Importing diffsusp switches JAX to float64 (``jax_enable_x64``): the model is specified in double precision
(model spec section 6); float32 arrays can still be passed explicitly.

It also sets two options of XLA's CPU backend (``XLA_FLAGS=--xla_backend_extra_options=...``, see
:data:`XLA_CPU_OPTION`), with measured effects in docs/performance.md:

- ``xla_cpu_small_while_loop_byte_threshold=10000000``: a while loop that moves up to 10 MB an iteration is
  compiled as one kernel (XLA's default is 1 KB), so that a simulation step of a block of 128 trajectories
  runs as one function rather than 320-360 kernels dispatched one by one (1.1-1.3x faster at batch 1024, up
  to 1.75x at batch 64; "The step loop as one kernel").
- ``-unroll-threshold=150``: LLVM's loop-unrolling threshold (an LLVM option, which XLA passes on). At LLVM's
  default the fused loops of a small block of trajectories are unrolled whole: the step of a block of 32
  compiled 1.3-1.7 s slower than with 150 and ran 1.16-1.21x longer; a block of 128 runs as fast either way,
  and the numbers are the same ("LLVM's loop unrolling"). LLVM's options are the process's, and an
  accelerator's compiler uses LLVM too, so this one is set only where JAX computes on the CPU
  (``JAX_PLATFORMS`` names cpu first, or no accelerator plugin is installed).

They take effect only if diffsusp is imported before JAX starts its backends (before the first computation),
and are left out where ``XLA_FLAGS`` already sets ``xla_backend_extra_options``.
"""

import os as _os

import jax as _jax

_jax.config.update("jax_enable_x64", True)

# Bytes an iteration below which XLA:CPU compiles a loop as one kernel: above the step loop of a 128-trajectory
# block (4-6 MB by XLA's estimate, 20 s run) and below the checkpointed chunk around it (10-30 MB), whose road
# lookup runs faster as separate kernels (docs/performance.md, "The step loop as one kernel").
SMALL_LOOP_BYTES = 10_000_000
# LLVM's cost threshold for unrolling a loop (docs/performance.md, "LLVM's loop unrolling"): 100 and 150 read
# alike; 50 slowed batch 1024 by about 15 %.
UNROLL_THRESHOLD = 150


def _computes_on_cpu():
    """Whether JAX will compute on the CPU: ``JAX_PLATFORMS`` names cpu first, or, unset, no accelerator
    plugin (JAX's ``jax_plugins`` modules and entry points) is installed."""
    platforms = _os.environ.get("JAX_PLATFORMS", "").strip().lower()
    if platforms:
        return platforms.split(",")[0].strip() == "cpu"
    import importlib.metadata
    import importlib.util
    import pkgutil

    try:
        if importlib.metadata.entry_points(group="jax_plugins"):
            return False
        spec = importlib.util.find_spec("jax_plugins")
    except (ImportError, ValueError):
        return True
    return spec is None or next(pkgutil.iter_modules(spec.submodule_search_locations or []), None) is None


def xla_cpu_option(small_loop_bytes=SMALL_LOOP_BYTES, unroll_threshold=UNROLL_THRESHOLD):
    """The ``XLA_FLAGS`` entry of the backend options diffsusp sets (``unroll_threshold`` None: LLVM's own)."""
    options = [f"xla_cpu_small_while_loop_byte_threshold={small_loop_bytes}"]
    if unroll_threshold is not None:
        options.append(f"-unroll-threshold={unroll_threshold}")
    return "--xla_backend_extra_options=" + ",".join(options)


XLA_CPU_OPTION = xla_cpu_option(unroll_threshold=UNROLL_THRESHOLD if _computes_on_cpu() else None)


def _set_xla_cpu_options():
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


_set_xla_cpu_options()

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
