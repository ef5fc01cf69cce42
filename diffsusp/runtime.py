"""The process settings diffsusp runs best with, applied only when asked (:func:`configure`).

Importing diffsusp changes nothing in the process: a library user's JAX program keeps its own precision and
XLA options. The command line calls :func:`configure` at start; a library user opts in with
``diffsusp.configure()`` before the first computation (the command line also asks for
:func:`default_cpu_devices` CPU devices). It does three things:

- ``jax_enable_x64``: the model is specified in double precision (docs/model.md section 6). Without it JAX
  computes in float32, and :func:`diffsusp.simulate` says so in one warning.
- XLA:CPU's small-loop threshold (``xla_cpu_small_while_loop_byte_threshold``, :data:`SMALL_LOOP_BYTES`):
  a while loop that moves up to this many bytes an iteration is compiled as one kernel, so that a step of a
  block of trajectories runs as one function rather than hundreds of dispatched kernels.
- LLVM's loop-unrolling threshold (:data:`UNROLL_THRESHOLD`), only where JAX computes on the CPU: at LLVM's
  default the fused loops of a small block are unrolled whole, which compiles and runs slower.

The XLA options take effect only before JAX starts its backends (the first computation) and are left out
where ``XLA_FLAGS`` already sets ``xla_backend_extra_options``. Measured effects: docs/performance.md.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import re
import sys
from typing import Optional

# Above the step loop of a 128-trajectory block and below the checkpointed chunk around it, whose road lookup
# runs faster as separate kernels.
SMALL_LOOP_BYTES = 10_000_000
UNROLL_THRESHOLD = 150
_DEVICE_FLAG = "--xla_force_host_platform_device_count"
_DEVICE_ENV = "JAX_NUM_CPU_DEVICES"  # JAX's own setting of the CPU device count, which wins over the flag


def computes_on_cpu() -> bool:
    """Whether JAX will compute on the CPU: ``JAX_PLATFORMS`` names cpu first, or, unset, no accelerator
    plugin (JAX's ``jax_plugins`` modules and entry points) is installed."""
    platforms = os.environ.get("JAX_PLATFORMS", "").strip().lower()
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


def xla_cpu_option(small_loop_bytes: int = SMALL_LOOP_BYTES, unroll_threshold: Optional[int] = UNROLL_THRESHOLD):
    """The ``XLA_FLAGS`` entry of the backend options diffsusp sets (``unroll_threshold`` None: LLVM's own)."""
    options = [f"xla_cpu_small_while_loop_byte_threshold={small_loop_bytes}"]
    if unroll_threshold is not None:
        options.append(f"-unroll-threshold={unroll_threshold}")
    return "--xla_backend_extra_options=" + ",".join(options)


def default_xla_cpu_option() -> str:
    """:func:`xla_cpu_option` with LLVM's threshold only where JAX computes on the CPU."""
    return xla_cpu_option(unroll_threshold=UNROLL_THRESHOLD if computes_on_cpu() else None)


def backends_started() -> bool:
    """Whether JAX has started its backends (XLA_FLAGS are read then, and never again)."""
    try:
        from jax._src import xla_bridge  # no public query exists; a missing one reads as "not started"

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):
        return False


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the system reports one, else every core)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity on macOS and Windows
        return max(1, os.cpu_count() or 1)


def default_cpu_devices() -> int:
    """The CPU device count the command line asks for by default: one per usable core, so that the batch
    runner shards a batch over every core; 1 (ask for none) where JAX will not compute on the CPU
    (:func:`computes_on_cpu`) or where ``XLA_FLAGS`` or ``JAX_NUM_CPU_DEVICES`` already sets the count."""
    if _DEVICE_FLAG in os.environ.get("XLA_FLAGS", "") or os.environ.get(_DEVICE_ENV, "").strip():
        return 1
    return usable_cores() if computes_on_cpu() else 1


def with_devices(flags: str, n: int) -> str:
    """``flags`` (an XLA_FLAGS string) asking for ``n`` host-platform (CPU) devices instead of any earlier count."""
    rest = re.sub(rf"{_DEVICE_FLAG}=\S+", "", flags).split()
    return " ".join(rest + [f"{_DEVICE_FLAG}={n}"])


# Physics sources whose change changes a run's numbers: chunks record their hash (stale-chunk check), and the
# step's pilot keys its kept answers with it.
MODEL_MODULES = ("params", "units", "road", "route", "operation", "kinematics", "hydraulics", "vehicle", "model",
                 "integrate", "simulate", "metrics", "stepsize")


@functools.lru_cache(maxsize=1)
def code_hash() -> str:
    """SHA-256 of the sources of the model modules (a chunk computed by other model code is stale).

    Read once per process, close to when those modules were imported: it describes the code that runs.
    """
    h = hashlib.sha256()
    package = os.path.dirname(os.path.abspath(__file__))  # diffsusp/
    for name in MODEL_MODULES:
        folder = package if name == "units" else os.path.join(package, "core")
        with open(os.path.join(folder, f"{name}.py"), "rb") as f:
            h.update(name.encode() + b"\0" + f.read() + b"\0")
    return h.hexdigest()


CACHE_ENV = "DIFFSUSP_COMPILATION_CACHE"  # a folder for the cache, or one of CACHE_OFF
CACHE_OFF = ("0", "off", "no", "false")


def default_cache_dir() -> str:
    """The user's cache folder for diffsusp's compiled programs: ``$XDG_CACHE_HOME/diffsusp/jax``, else
    ``~/.cache/diffsusp/jax``."""
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "diffsusp", "jax")


def cache_dir_from_env() -> Optional[str]:
    """The folder :func:`enable_compilation_cache` uses by default: ``DIFFSUSP_COMPILATION_CACHE`` where it names
    one, None where it turns the cache off (0, off, no, false), else :func:`default_cache_dir`."""
    value = os.environ.get(CACHE_ENV, "").strip()
    if value.lower() in CACHE_OFF:
        return None
    return value or default_cache_dir()


def enable_compilation_cache(path: Optional[str] = None, warn=None) -> Optional[str]:
    """Keep every compiled program in JAX's persistent compilation cache in ``path`` (default:
    :func:`cache_dir_from_env`), so that a second run of the same programs (another accumulator volume, the
    same study again) loads them instead of compiling; returns the folder, or None where the cache stays off
    (turned off by the environment, or the folder cannot be created). Programs of every compile time are
    kept: most of diffsusp's take seconds, and the small ones add up across a command. Call before the first
    computation; the command line calls it unless ``--no-compile-cache`` or the environment turns it off.
    A folder that cannot be created or written (read-only, full) leaves the cache off, said once through
    ``warn`` (a function of one line of text), rather than once per program by JAX."""
    import tempfile

    import jax

    path = cache_dir_from_env() if path is None else path
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-") as probe:  # removed on close
            probe.write(b"\0" * 4096)
            probe.flush()
            os.fsync(probe.fileno())
    except OSError as e:
        if warn is not None:
            warn(f"the compilation cache folder {path} cannot be written ({e.strerror or type(e).__name__}): "
                 "every program is compiled afresh (set DIFFSUSP_COMPILATION_CACHE to another folder, or 0)")
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


STEP_CACHE = "diffsusp-steps"  # the pilot's kept answers, a folder inside the compilation cache's


def step_cache_dir() -> Optional[str]:
    """Where the step's pilot keeps its answers (:func:`diffsusp.setup.build.step_choice`): a folder inside the
    compilation cache's while :func:`enable_compilation_cache` has turned that cache on, else None (a library
    user who keeps no compiled programs keeps no steps either)."""
    import jax

    path = jax.config.jax_compilation_cache_dir
    return os.path.join(path, STEP_CACHE) if path else None


def configure(x64: bool = True, xla_options: bool = True, cpu_devices: Optional[int] = None) -> None:
    """Apply diffsusp's process settings (the command line calls this at start).

    x64: turn on ``jax_enable_x64``. xla_options: add :func:`default_xla_cpu_option` to ``XLA_FLAGS`` unless
    the user sets backend options there. cpu_devices: ask XLA for this many CPU devices (one per core lets
    the batch runner shard a batch over every core: :func:`default_cpu_devices`); None or 1 asks for none,
    leaving XLA's one device or the count ``XLA_FLAGS`` sets. The XLA settings need JAX's backends not yet
    started; after that they are left as they are.
    """
    import jax

    if x64:
        jax.config.update("jax_enable_x64", True)
    if backends_started():
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if xla_options and "xla_backend_extra_options" not in flags:
        flags = f"{flags} {default_xla_cpu_option()}".strip()
    if cpu_devices is not None and cpu_devices > 1:
        flags = with_devices(flags, int(cpu_devices))
    if flags != os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = flags


PROGRAM_CACHE = "diffsusp-programs"  # traced programs kept whole (:func:`kept_jit`), inside the cache's folder


def program_cache_dir() -> Optional[str]:
    """Where :func:`kept_jit` keeps its traced programs: a folder inside the compilation cache's while
    :func:`enable_compilation_cache` has turned that cache on, else None (nothing is kept)."""
    import jax

    path = jax.config.jax_compilation_cache_dir
    return os.path.join(path, PROGRAM_CACHE) if path else None


@functools.lru_cache(maxsize=1)
def package_hash() -> str:
    """SHA-256 of every source file of the package: a kept program is the code's that compiled it."""
    h = hashlib.sha256()
    package = os.path.dirname(os.path.abspath(__file__))
    for folder, dirs, names in sorted(os.walk(package)):
        dirs.sort()
        for name in sorted(n for n in names if n.endswith(".py")):
            path = os.path.join(folder, name)
            with open(path, "rb") as f:
                h.update(os.path.relpath(path, package).encode() + b"\0" + f.read() + b"\0")
    return h.hexdigest()


QUICK_BUILD = {"xla_backend_optimization_level": 0}  # LLVM's optimisation off: kept_jit's quick programs
_ONE_OFF = {"depth": 0}


@contextlib.contextmanager
def one_off_runs():
    """Within it, the process runs each short simulation once (the command line's ``diffsusp simulate``):
    :func:`diffsusp.simulate.simulate` of a short single trajectory is then a quick build. Outside, a library's
    repeated calls keep the optimised one (it runs several times faster)."""
    _ONE_OFF["depth"] += 1
    try:
        yield
    finally:
        _ONE_OFF["depth"] -= 1


def in_one_off_runs() -> bool:
    """Whether :func:`one_off_runs` is in effect."""
    return _ONE_OFF["depth"] > 0


def kept_jit(fun=None, *, static_argnames: tuple = (), quick=False):
    """``jax.jit(fun, static_argnames=...)`` whose traced programs are kept on disk (:func:`program_cache_dir`)
    as ``jax.export`` modules: called outside a trace, a later process with the same code, static arguments
    and argument shapes loads the module instead of tracing and lowering the function again, and JAX's
    compilation cache then loads its compiled program (that cache, keyed by the lowered program, saves only
    the compile; tracing and lowering a simulation take a second of a cached command). Inside a trace
    (``jax.grad``, ``jax.vmap``, another jit), without a cache folder, in float32 (whose warning is given at
    trace time) or for arguments on several devices it is the jitted function; ``.lower``, ``.trace`` and
    ``.eval_shape`` are its. A function that cannot be exported, or a file that cannot be read back, runs
    as the jitted function does.

    quick: True, or a function of the call's arguments (a dict by name) that says when: the program compiles
    with LLVM's optimisation off (:data:`QUICK_BUILD`, about 60 % of the compile time, the same HLO; it then
    runs several times slower), for programs that run once and briefly (the checks at rest, a short single
    trajectory: docs/performance.md). A level the user sets in ``XLA_FLAGS`` is kept."""
    import concurrent.futures
    import inspect
    import threading

    import jax

    if fun is None:
        return functools.partial(kept_jit, static_argnames=static_argnames, quick=quick)
    jitted = jax.jit(fun, static_argnames=static_argnames)
    jitted_quick = jax.jit(fun, static_argnames=static_argnames, compiler_options=QUICK_BUILD) if quick else jitted
    signature = inspect.signature(fun)
    name = f"{fun.__module__}.{fun.__qualname__}"
    loaded: dict = {}  # (key, quick) -> a future of (the exported program's caller, its output tree) or None
    lock = threading.Lock()

    def resolve(args, kwargs, compile_now=False):
        """(a call of the jitted function with the arguments bound, None, None), or (that call, the kept
        program's future, the leaves); with ``compile_now`` the program this call makes is compiled before its
        future is set. Bound, defaults applied, an argument given or left at its default is one call form: jit
        traces a call of 4 positional arguments and one of 5 as two programs."""
        bound = signature.bind(*args, **kwargs)
        bound.apply_defaults()
        plain_call = functools.partial(_call_bound, jitted, bound)
        static = {k: v for k, v in bound.arguments.items() if k in static_argnames}
        names = tuple(k for k in bound.arguments if k not in static_argnames)
        leaves, tree = jax.tree_util.tree_flatten(tuple(bound.arguments[k] for k in names))
        if not all(_on_one_device(x) for x in leaves):  # inside a trace (compiled with it), or sharded
            return plain_call, None, None
        fast = bool(quick(bound.arguments) if callable(quick) else quick)
        fast = fast and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", "")
        leaves, avals = _strongly_typed(leaves)  # a weak type and a strong one: one program, not two
        bound.arguments.update(zip(names, tree.unflatten(leaves)))
        plain = functools.partial(_call_bound, jitted_quick if fast else jitted, bound)
        folder = program_cache_dir()
        if folder is None or not jax.config.jax_enable_x64 or not _can_export():
            return plain, None, None
        key = hashlib.sha256(repr((name, sorted(static.items()), names, str(tree), [str(a) for a in avals],
                                   package_hash(), jax.__version__, sys.version_info[:2], jax.default_backend(),
                                   [getattr(jax.config, k, None) for k in _TRACING_OPTIONS])).encode()).hexdigest()
        with lock:
            mine = (key, fast) not in loaded
            if mine:
                loaded[key, fast] = concurrent.futures.Future()
            future = loaded[key, fast]
        if mine:
            try:
                kept = _kept_program(jitted, names, tree, avals, static, os.path.join(folder, key[:40] + ".jaxexp"))
                caller = kept and jax.jit(kept[0].call, compiler_options=QUICK_BUILD if fast else None)
                if caller and compile_now:
                    caller.lower(*_committed(leaves)).compile()  # a later call of the same arguments reuses it
            except BaseException:
                future.set_result(None)  # whoever waits runs the jitted function
                raise
            future.set_result(kept and (caller, kept[1]))
        return plain, future, leaves

    @functools.wraps(fun)
    def call(*args, **kwargs):
        plain, future, leaves = resolve(args, kwargs)
        program = future and future.result()  # waits for a compile that another thread started (precompile)
        if program is None:
            return plain()
        caller, out_tree = program
        return out_tree.unflatten(caller(*_committed(leaves)))

    def precompile(*args, **kwargs) -> None:
        """Compile the program ``call(*args, **kwargs)`` would run, without running it (on a thread, while the
        caller computes something else: a later call waits for it, then runs it). Nothing where no program is
        kept (the call then compiles as jit does) or where a call already made it."""
        resolve(args, kwargs, compile_now=True)

    call.lower, call.trace, call.eval_shape, call.jitted = jitted.lower, jitted.trace, jitted.eval_shape, jitted
    call.precompile = precompile
    return call


def precompile_in_background(kept, *args, name: str = "precompile", **kwargs) -> None:
    """Start ``kept.precompile(*args, **kwargs)`` (a :func:`kept_jit` function's) on a daemon thread, so that the
    caller computes something else meanwhile (a later call waits for it; the process's exit does not). A
    failure is left to that call, which compiles the program again and reports it."""
    import threading

    def compile_quietly():
        try:
            kept.precompile(*args, **kwargs)
        except Exception:  # noqa: BLE001 - the call that needs the program reports what goes wrong
            pass

    threading.Thread(target=compile_quietly, name=name, daemon=True).start()


def _call_bound(jitted, bound):
    """``jitted`` called with bound arguments, as they are bound (positional, keyword-only by name)."""
    return jitted(*bound.args, **bound.kwargs)


@functools.lru_cache(maxsize=1)
def _can_export() -> bool:
    """Whether this JAX can export and serialise a program (``jax.export`` with its flatbuffers)."""
    import importlib.util

    import jax

    return hasattr(jax, "typeof") and hasattr(jax, "export") and importlib.util.find_spec("flatbuffers") is not None


# JAX's settings that change what a trace produces (a program traced under others is not the same program).
_TRACING_OPTIONS = ("jax_default_matmul_precision", "jax_numpy_dtype_promotion", "jax_numpy_rank_promotion",
                    "jax_debug_nans", "jax_debug_infs", "jax_enable_checks")


def _on_one_device(x) -> bool:
    """A concrete argument on the host or on one device (not a tracer, not an array sharded over several)."""
    import jax
    import numpy as np

    if isinstance(x, (np.ndarray, np.generic, bool, int, float, complex)):
        return True
    return isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) and len(x.sharding.device_set) == 1


def _committed(leaves: list) -> list:
    """The leaves on one device, committed to it (the device of those already committed, else the process's
    default: its first local one in a run of several processes): a program is compiled for how its arguments
    are placed, so that host arrays (uncommitted) and another program's outputs (committed) would each compile
    the same kept program once."""
    import jax

    device = next((next(iter(x.sharding.device_set)) for x in leaves if isinstance(x, jax.Array) and x.committed),
                  None)
    if device is None:
        default = jax.config.jax_default_device
        device = default if isinstance(default, jax.Device) else jax.local_devices()[0]
    return jax.device_put(leaves, device)


def _strongly_typed(leaves: list) -> tuple:
    """(leaves, their avals): the leaves with each weakly typed float (a Python float, ``jnp.asarray(0.5)``) made a strongly typed
    array of its dtype, so that ``replace(p, x=jnp.asarray(0.5))`` and a default's float64 array run one kept
    program, not two compiled alike. Where every float is float64 (as in x64 with float64 inputs) a weak type
    changes no result (its only effect is to yield to a narrower float); with a narrower float present the
    leaves are left as they are."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    avals = [jax.typeof(x) for x in leaves]
    inexact = [jnp.issubdtype(a.dtype, jnp.inexact) for a in avals]
    weak = [f and a.weak_type for a, f in zip(avals, inexact)]
    if not any(weak) or any(a.dtype not in (np.float64, np.complex128) for a, f in zip(avals, inexact) if f):
        return leaves, avals
    return ([jnp.asarray(x, dtype=a.dtype) if w else x for x, a, w in zip(leaves, avals, weak)],
            [a.update(weak_type=False) if w else a for a, w in zip(avals, weak)])


def _kept_program(jitted, names: tuple, tree, avals, static: dict, path: str):
    """(the exported module, the tree of its outputs) of ``jitted`` at these arguments: read from ``path``, else
    exported and written there (atomically; a folder that cannot be written keeps nothing); None where the
    function cannot be exported (a host callback, flatbuffers missing)."""
    import pickle

    import jax

    if os.path.exists(path):
        try:
            with open(path, "rb") as f:
                blob, out_tree = pickle.load(f)
            return jax.export.deserialize(bytearray(blob)), out_tree
        except Exception:  # noqa: BLE001 - a stale or damaged file: exported again and rewritten
            pass
    box = {}

    def flat(*xs):
        out = jitted(**dict(zip(names, tree.unflatten(xs))), **static)
        leaves, box["tree"] = jax.tree_util.tree_flatten(out)
        return leaves

    try:
        specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]
        blob = bytes(jax.export.export(jax.jit(flat))(*specs).serialize())
        data = pickle.dumps((blob, box["tree"]))
        program = jax.export.deserialize(bytearray(blob))  # as a later process reads it: the same program to compile
    except Exception:  # noqa: BLE001 - not exportable here: the jitted function runs instead
        return None
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)  # whole or not at all: a reader never sees half a file
    except OSError:
        if os.path.exists(tmp):
            os.remove(tmp)
    return program, box["tree"]
