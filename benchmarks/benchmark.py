"""Speed and memory benchmark: diffsusp side by side with scipy and diffrax, and the targets it must show.

One process, one run: the default vehicle on ISO 8608 class B roads at 10 km/h for 20 s (dt = 1 ms), every
time a median of ``repeats`` (>= 5) calls after one warm-up call, compilation timed apart (tracing and
lowering, then XLA compilation). Sections (``docs/performance.md`` says what each measures):

1. ``reference``: the accuracy reference, diffrax Tsit5 at rtol = atol = 1e-10 (scaled state, O(1) units)
   on the first few roads, stepping onto every knot of the road interpolant and restarting at the
   impact's edges; its own uncertainty is its distance to the same solve at rtol = 1e-9.
2. ``forward``: ``simulate`` with road generation inside one jitted, vmapped function over road keys, for
   each method ("rosenbrock", the default, and "rk4"), batch size and device count (the batch sharded
   over a one-axis ``jax.sharding.Mesh`` of 1 and of all devices): trajectories per second and simulated
   seconds per wall second.
3. ``scipy``: the same equations (the independent NumPy right-hand side of
   :mod:`diffsusp.reference_numpy`) through ``scipy.integrate.solve_ivp`` (LSODA, rtol = atol = 1e-6 on the
   scaled state), one trajectory at a time.
4. ``diffrax``: the same JAX right-hand side (``model.scaled_rhs``) through ``diffrax.diffeqsolve``, Tsit5
   with a PID controller over a sweep of tolerances (rtol = atol = 1e-4 ... 1e-8, the issue's 1e-6 among
   them) and Tsit5 at a constant 1 ms step, both stepping over the impact's edges (:func:`jump_times`),
   vmapped over the batch, saving the corner pressures every 1 ms; diffsusp's speed is compared with
   diffrax's at diffsusp's accuracy (:func:`diffrax_at_equal_accuracy`).
5. ``gradient``: value and gradient of the mean smooth pressure band over a batch w.r.t. accumulator
   volume and precharge (:data:`GRADIENT_MODES`): reverse mode (``jax.value_and_grad``) checkpointed
   (default) and not (``checkpoint_every=-1``), forward mode (both parameters as tangents of one pass) with
   the W-matrix held constant (``Options.sensitivity = "w-method"``) and exact; each in a fresh process so
   that its peak RSS is its own: time against the forward pass of the same objective (called alternately),
   derivatives against the exact reverse-mode ones, memory from the compiled executable's memory analysis
   and from ``resource.getrusage``; and the compiled memory against the number of steps (durations of the
   scaling section).
6. ``scaling``: wall time against duration (fixed batch) and against batch (forward rows), log-log
   exponents.
7. ``roads``: road generation alone, ``vmap`` of ``road.iso8608_tracks`` over keys, each device its share.
8. ``float32``: params and road arrays cast to float32 (x64 stays on): speed, band error, and where the
   computation is promoted to float64 (from the jaxpr).

Accuracy everywhere is the max over the reference roads and corners of |band - band_reference| (bar),
bands taken like ``simulate``'s metric: max - min of the node pressure at t_k = k dt, t_k >= 5 s.

Command line: ``diffsusp bench [--out DIR] [--quick] [--repeats N] [--batches B ...] [--devices N]
[--sections S ...]`` or ``python studies/benchmark.py`` (same options). Several CPU devices need
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` before JAX starts: ``diffsusp bench`` therefore
runs the benchmark in a child process (``python -m diffsusp.bench``) with that flag set.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import resource
import statistics
import subprocess
import sys
import time

import numpy as np

from .errors import ConfigError

SPEED_MPS = 10.0 / 3.6
ROAD_CLASS = "B"
ROAD_DS_M = 0.05  # the road's sample spacing (diffsusp's default)
DT_S = 1.0e-3
BAR = 1.0e5
SECTIONS = ("reference", "forward", "scipy", "diffrax", "gradient", "scaling", "roads", "float32")
METHODS = ("rosenbrock", "rk4")
_DEVICE_FLAG = "--xla_force_host_platform_device_count"
_CHILD_ENV = "DIFFSUSP_BENCH_CHILD"
_RESULT_TAG = "BENCH-RESULT "
GB = 1.0e9


@dataclasses.dataclass(frozen=True)
class Settings:
    """Sizes of one benchmark run (the defaults are the issue's; :data:`QUICK` is a small smoke run)."""

    duration_s: float = 20.0
    batches: tuple = (1, 64, 256, 1024)
    repeats: int = 5
    compile_repeats: int = 3  # compilations of each forward row (from cleared caches); median reported
    devices: int = 1  # largest mesh; rows are run on 1 and on this many devices
    methods: tuple = METHODS
    reference_roads: int = 4
    diffrax_batch: int = 256
    diffrax_rtols: tuple = (1e-4, 1e-5, 1e-6, 1e-7, 1e-8)  # the PID sweep, run loose to tight
    gradient_batch: int = 64
    scaling_batch: int = 64
    scaling_durations_s: tuple = (5.0, 10.0, 20.0, 40.0)
    road_batch: int = 1024
    float32_batch: int = 256
    scipy_duration_s: float = 0.0  # 0: the full duration
    sections: tuple = SECTIONS
    seed: int = 0
    quick: bool = False


QUICK = Settings(duration_s=2.0, batches=(1, 8), repeats=2, compile_repeats=1, reference_roads=1, diffrax_batch=8,
                 gradient_batch=8, scaling_batch=8, scaling_durations_s=(1.0, 2.0), road_batch=64, float32_batch=8,
                 quick=True)


# ------------------------------------------------------------------------------------------------ scenario
def impact_time_s(duration_s):
    """The seed's impact at 10 s, moved to the middle of runs shorter than 20 s."""
    return min(10.0, 0.5 * duration_s)


def window_from_s(duration_s):
    """Start of the pressure-band window: the seed's 5 s, a quarter of runs shorter than 20 s."""
    return min(5.0, 0.25 * duration_s)


def scenario_params(duration_s):
    import jax.numpy as jnp

    import diffsusp

    return diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(impact_time_s(duration_s)))


def scenario_options(duration_s, method="rosenbrock", **kw):
    import diffsusp

    return diffsusp.Options(duration_s=duration_s, dt_s=DT_S, method=method, save_every=0,
                            metrics_from_s=window_from_s(duration_s), **kw)


def road_length_m(duration_s):
    from . import road

    return road.road_length_m(duration_s, SPEED_MPS)


def make_road(key, duration_s):
    from . import road

    return road.iso8608_road(key, ROAD_CLASS, length_m=road_length_m(duration_s), speed_mps=SPEED_MPS, ds_m=ROAD_DS_M)


def road_keys(n, seed=0):
    """Key of road i = fold_in(PRNGKey(seed), i): road i is the same road in every batch size."""
    import jax
    import jax.numpy as jnp

    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))


def window_times(duration_s):
    """The instants t_k = k dt (k < n_steps) of the band window, as simulate's online metrics see them."""
    n = int(round(duration_s / DT_S))
    k = np.arange(n)
    return DT_S * k[DT_S * k >= window_from_s(duration_s) - 1e-9 * DT_S]


def knot_times(duration_s, n_grid, step_m, wheelbase_m):
    """Times in (0, duration) at which a front or rear wheel passes a knot of the road's cubic interpolant."""
    s = step_m * np.arange(n_grid)
    t = np.sort(np.concatenate([s / SPEED_MPS, (s + wheelbase_m) / SPEED_MPS]))
    t = t[(t > 0) & (t < duration_s)]
    # a wheelbase of a whole number of grid steps puts rear and front knots at the same instants (to rounding):
    # keep one of each, the controller would otherwise take steps of 1e-16 s between them
    return t[np.concatenate([[True], np.diff(t) > 1e-9])] if t.size else t


EDGE_MARGIN_S = 1.0e-9  # the solvers step over the impact's edges between edge - margin and edge + margin


def jump_times(params):
    """Restart times of the adaptive solvers: each edge of the impact pulse, EDGE_MARGIN_S before and after.

    The rectangular pulse (``rise_s`` = 0) ramps over 1e-12 s (``vehicle.impact_force`` floors the rise
    there), some 560 ulps at 10 s, so a restart at the float just after the edge (diffrax's ``jump_ts``)
    would still read the pulse almost off in its first stage. Restarting 1 ns past each edge puts every
    stage on one side; the 2 ns step across the edge carries an impulse error of force x 1 ns."""
    edges = impact_edges(params)
    return np.sort(np.concatenate([edges - EDGE_MARGIN_S, edges + EDGE_MARGIN_S]))


def impact_edges(params):
    """The two instants at which the impact pulse switches on and off, s."""
    t0, dur = float(params.impact.time_s), float(params.impact.duration_s)
    return np.array([t0, t0 + dur])


def constant_step_times(duration_s, params):
    """The 1 ms grid 0, dt, ..., duration with each impact edge replaced by edge -/+ EDGE_MARGIN_S.

    A constant-step Runge-Kutta method reads the pulse at its stage times; with an edge on a step boundary
    the first (or last) stage of the adjacent step reads the other side of the edge, a first-order error
    (diffsusp's fixed-step methods read a rectangular pulse at the step's midpoint instead, model.frame)."""
    n = int(round(duration_s / DT_S))
    grid = DT_S * np.arange(n + 1)
    on_edge = np.any(np.abs(grid[:, None] - impact_edges(params)[None, :]) <= EDGE_MARGIN_S, axis=1)
    jumps = jump_times(params)
    return np.sort(np.concatenate([grid[~on_edge], jumps[(jumps > 0) & (jumps < duration_s)]]))


# ------------------------------------------------------------------------------------------------- helpers
def fit_exponent(x, y):
    """Least-squares slope of log y against log x (the exponent a of y ~ x^a)."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    return float(np.polyfit(lx, ly, 1)[0])


def _block(tree):
    import jax

    return jax.block_until_ready(tree)


def speeds(batch, duration_s, wall_s):
    """Trajectories per second, simulated seconds per wall second and ms per trajectory of a batch of
    ``batch`` trajectories of ``duration_s`` simulated in ``wall_s``."""
    return {"trajectories_per_s": batch / wall_s, "sim_s_per_wall_s": batch * duration_s / wall_s,
            "ms_per_trajectory": 1e3 * wall_s / batch}


def time_program(jitted, args, repeats, log=None, label="", compile_repeats=1, compiled=None):
    """Compile ``jitted`` for ``args`` (timed: trace + lower, then compile; ``compile_repeats`` times from
    cleared caches, the median reported), one warm-up call, then the median of ``repeats`` timed calls
    (``repeats`` = 0: the warm-up call only, ``wall_s`` None). With ``compiled`` (an executable of
    ``jitted`` for arguments of these shapes) nothing is compiled and the compile times read 0. Returns
    (timing dict, last output, compiled)."""
    import jax

    traces, compiles = [], []
    reused = compiled is not None
    for _ in range(0 if reused else max(1, compile_repeats)):
        if compile_repeats > 1:
            jax.clear_caches()  # every compilation from scratch: no trace of an earlier one is reused
        t0 = time.perf_counter()
        lowered = jitted.lower(*args)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        traces.append(t1 - t0)
        compiles.append(t2 - t1)
    if not traces:
        traces, compiles = [0.0], [0.0]
    t2 = time.perf_counter()
    out = _block(compiled(*args))
    t3 = time.perf_counter()
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = _block(compiled(*args))
        walls.append(time.perf_counter() - t)
    totals = [a + b for a, b in zip(traces, compiles)]
    pick = totals.index(statistics.median_low(totals))
    timing = {"trace_lower_s": traces[pick], "compile_s": compiles[pick], "compile_totals_s": totals,
              "warmup_s": t3 - t2, "wall_s": statistics.median(walls) if walls else None, "walls_s": walls}
    timing["compile_total_s"] = timing["trace_lower_s"] + timing["compile_s"]
    timing["first_call_s"] = timing["compile_total_s"] + timing["warmup_s"]
    if log:
        of = f" (median of {len(totals)}: {', '.join(f'{x:.1f}' for x in totals)} s)" if len(totals) > 1 else ""
        built = ("compiled before" if reused else f"compile {timing['compile_total_s']:.1f} s (trace "
                 f"{timing['trace_lower_s']:.1f} + XLA {timing['compile_s']:.1f}){of}")
        timed = f", median of {repeats}: {timing['wall_s']:.3f} s" if walls else ""
        log(f"      {label}: {built}, warm-up {timing['warmup_s']:.2f} s{timed}")
    return timing, out, compiled


def memory_stats(compiled):
    """The compiled executable's memory analysis (bytes) and its peak estimate temp + arguments + outputs."""
    ma = compiled.memory_analysis()
    if ma is None:
        return None
    fields = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
              "generated_code_size_in_bytes")
    out = {f: int(getattr(ma, f, 0) or 0) for f in fields}
    out["peak_bytes"] = (out["temp_size_in_bytes"] + out["argument_size_in_bytes"] + out["output_size_in_bytes"]
                         - out["alias_size_in_bytes"])
    return out


def peak_rss_bytes():
    """Peak resident set size of this process so far (ru_maxrss is in KiB on Linux, bytes on macOS)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) if sys.platform == "darwin" else int(r) * 1024


def available_memory_bytes():
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def band_error(bands, reference):
    """Max over roads and corners of |band - reference| (bar) for the roads both have; None if none."""
    if reference is None or bands is None:
        return None
    n = min(len(bands), len(reference))
    if n == 0:
        return None
    return float(np.max(np.abs(np.asarray(bands)[:n] - np.asarray(reference)[:n])))


def _mesh(n_devices):
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:n_devices], dtype=object), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())


def _short_path(path):
    """A source location relative to the package (no machine paths in the outputs)."""
    m = re.search(r"(diffsusp[\\/].*)$", path or "")
    return m.group(1).replace("\\", "/") if m else os.path.basename(path or "?")


# ------------------------------------------------------------------------------------------------ programs
def forward_program(duration_s, method, n_devices, dtype=None):
    """jit(shard_map(keys -> roads -> simulate(batch) -> (band, diverged_step))) over n_devices.

    Each device generates its share of the roads (vmapped) and simulates them as one native batch
    (``simulate`` with a batch of wheel inputs keeps the batch on the trailing axis of the state)."""
    import jax

    from .simulate import simulate

    opts = scenario_options(duration_s, method)

    def local(keys, params):
        wheels = jax.vmap(lambda k: make_road(k, duration_s))(keys)
        if dtype is not None:
            wheels = jax.tree.map(lambda a: a.astype(dtype), wheels)
        res = simulate(params, wheels, opts)
        return res.metrics["pressure_band_bar"], res.diverged_step

    batch, rep = _mesh(n_devices)
    spec_b, spec_r = batch.spec, rep.spec
    # check_vma off, as in diffsusp.montecarlo: the scans start from constants that the type check would call
    # replicated while their updates vary along the batch axis; nothing is communicated.
    fn = jax.shard_map(local, mesh=batch.mesh, in_specs=(spec_b, spec_r), out_specs=(spec_b, spec_b), check_vma=False)
    return jax.jit(fn, in_shardings=(batch, rep), out_shardings=(batch, batch)), batch, rep


def diffrax_program(duration_s, adaptive, step_onto_knots=False):
    """jit(vmap(key -> road -> diffeqsolve(Tsit5) -> (band, steps))) on model.scaled_rhs; rtol is an argument."""
    import diffrax
    import jax
    import jax.numpy as jnp

    from . import model

    opts = scenario_options(duration_s)
    lay = model.layout(opts)
    cg = np.asarray(opts.corner_group)
    ts = jnp.asarray(window_times(duration_s))
    n_steps = opts.n_steps
    params0 = scenario_params(duration_s)
    jumps = jump_times(params0)
    shape = jax.eval_shape(lambda k: make_road(k, duration_s), jax.random.PRNGKey(0))
    knots = knot_times(duration_s, shape.h.shape[-1], ROAD_DS_M, float(params0.vehicle.wheelbase_m))
    grid = constant_step_times(duration_s, params0)

    def one(key, params, tol):
        wheel = make_road(key, duration_s)
        f, to_si = model.scaled_rhs(params, wheel, opts)
        if adaptive:
            clip = {"jump_ts": jnp.asarray(jumps)}
            if step_onto_knots:
                clip["step_ts"] = jnp.asarray(knots)
            ctrl = diffrax.ClipStepSizeController(diffrax.PIDController(rtol=tol, atol=tol), **clip)
            dt0, max_steps = 1e-5, 50 * n_steps
        else:
            ctrl, dt0, max_steps = diffrax.StepTo(jnp.asarray(grid)), None, len(grid)
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: f(t, y)), diffrax.Tsit5(), 0.0, duration_s, dt0, jnp.zeros(lay.size),
            saveat=diffrax.SaveAt(ts=ts, fn=lambda t, y, args: to_si(y)[lay.pressure][cg] / BAR),
            stepsize_controller=ctrl, max_steps=max_steps)
        p = sol.ys
        return jnp.max(p, axis=0) - jnp.min(p, axis=0), sol.stats["num_steps"]

    return jax.jit(jax.vmap(one, in_axes=(0, None, None)))


def road_program(duration_s, n_devices):
    """jit(shard_map(vmap(road.iso8608_tracks))) over n_devices: each device generates its share of the roads.

    shard_map, not a sharded jit: XLA's partitioner does not split an FFT along its batch axis, and under a
    sharded jit every device gathered all the spectra and transformed every road (2 devices took 0.82 s
    where 1 took 0.57)."""
    import jax

    from . import road

    def local(keys):
        return jax.vmap(lambda k: road.iso8608_tracks(k, ROAD_CLASS, length_m=road_length_m(duration_s),
                                                      ds_m=ROAD_DS_M))(keys)

    batch, _ = _mesh(n_devices)
    fn = jax.shard_map(local, mesh=batch.mesh, in_specs=(batch.spec,), out_specs=(batch.spec, batch.spec))
    return jax.jit(fn, in_shardings=(batch,), out_shardings=(batch, batch)), batch


def objective(duration_s, checkpoint, sensitivity="exact"):
    """J(volume_m3, precharge_Pa, keys): mean over the batch (and corners) of the smooth pressure band, bar,
    the batch of roads simulated as one native batch."""
    import jax
    import jax.numpy as jnp

    import diffsusp

    from .simulate import simulate

    opts = scenario_options(duration_s, checkpoint_every=0 if checkpoint else -1, sensitivity=sensitivity)
    base = scenario_params(duration_s)

    def J(volume_m3, precharge_Pa, keys):
        p = diffsusp.replace(base, accumulator__volume_m3=volume_m3, accumulator__precharge_Pa=precharge_Pa)
        wheels = jax.vmap(lambda k: make_road(k, duration_s))(keys)
        return jnp.mean(simulate(p, wheels, opts).smooth["pressure_band_bar"])

    return J, opts


# The gradient configurations of the gradient section: (label, mode, checkpointed, sensitivity).
GRADIENT_MODES = (
    ("reverse, checkpointed", "reverse", True, "exact"),
    ("reverse, not checkpointed", "reverse", False, "exact"),
    ("forward, W held", "forward", True, "w-method"),
    ("forward, exact", "forward", True, "exact"),
)


def value_and_gradient(J, mode):
    """``(volume, precharge, keys) -> (J, (dJ/dvolume, dJ/dprecharge))``: ``jax.value_and_grad`` (reverse
    mode) or, for ``mode == "forward"``, ``jax.jacfwd``: one forward-mode pass with both parameters as
    tangents, whose memory does not grow with the duration."""
    import jax

    if mode == "reverse":
        return jax.value_and_grad(J, argnums=(0, 1))

    def both(volume_m3, precharge_Pa, keys):
        def with_value(v, p):
            j = J(v, p, keys)
            return j, j

        grads, value = jax.jacfwd(with_value, argnums=(0, 1), has_aux=True)(volume_m3, precharge_Pa)
        return value, grads

    return both


# ------------------------------------------------------------------------------------------------ the run
class Run:
    """State of one benchmark run: settings, results (written after every section), cached forward rows."""

    def __init__(self, settings: Settings, out_dir, log=print):
        self.s = settings
        self.out_dir = out_dir
        self.log = log
        self.results = {"settings": dataclasses.asdict(settings), "sections": {}, "targets": []}
        self._forward = {}
        self.reference = None  # (n_roads, 4) reference bands, bar
        self.reference_by_duration = {}

    # --- output ---
    def save(self):
        os.makedirs(self.out_dir, exist_ok=True)
        self.results["targets"] = evaluate_targets(self.results, self.s)
        path = os.path.join(self.out_dir, "benchmark.json")
        tmp = path + f".{os.getpid()}.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(_clean(self.results), f, indent=1, default=_json_default, allow_nan=False)
            f.write("\n")
        os.replace(tmp, path)
        return path

    def section(self, name, doc):
        doc["load_average_end"] = _loadavg()
        self.results["sections"][name] = doc
        self.save()

    # --- shared pieces ---
    def forward_row(self, method, n_devices, batch, duration_s=None, dtype=None, tag="forward"):
        """Compile and time the forward program (cached on its arguments): one row of the forward table."""
        import jax

        D = self.s.duration_s if duration_s is None else duration_s
        key = (method, n_devices, batch, D, str(dtype))
        if key in self._forward:
            return self._forward[key]
        fn, bsh, rep = forward_program(D, method, n_devices, dtype)
        params = scenario_params(D)
        if dtype is not None:
            params = jax.tree.map(lambda a: a.astype(dtype), params)
        keys = jax.device_put(road_keys(batch, self.s.seed), bsh)
        params = jax.device_put(params, rep)
        label = (f"{tag} {method:<10} {n_devices} device(s) batch {batch:5d} {D:g} s"
                 + (f" {np.dtype(dtype).name}" if dtype is not None else ""))
        timing, (bands, diverged), compiled = time_program(fn, (keys, params), self.s.repeats, self.log, label,
                                                           self.s.compile_repeats)
        bands = np.asarray(bands, dtype=float)
        row = {"method": method, "devices": n_devices, "batch": batch, "duration_s": D,
               "dtype": "float64" if dtype is None else str(np.dtype(dtype)), **timing,
               **speeds(batch, D, timing["wall_s"]),
               "diverged": int(np.sum(np.asarray(diverged) >= 0)),
               "band_error_bar": band_error(bands, self.reference_by_duration.get(D)),
               "band_FL_first_road_bar": float(bands[0, 0]),
               "_bands": bands, "_call": (compiled, (keys, params))}
        self._forward[key] = row
        return row

    def device_counts(self):
        import jax

        n = min(self.s.devices, len(jax.devices()))
        return (1,) if n <= 1 else (1, n)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _clean(o):
    """Non-finite floats as None (strict JSON), recursively."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    return o


def _public(row):
    return {k: v for k, v in row.items() if not k.startswith("_")}


def _loadavg():
    try:
        return list(os.getloadavg())
    except OSError:
        return None


# ------------------------------------------------------------------------------------------------ sections
def section_reference(run: Run):
    """diffrax Tsit5 at rtol 1e-10 (and 1e-9, its uncertainty) on the first roads, for every duration used."""
    import jax
    import jax.numpy as jnp

    s = run.s
    n = s.reference_roads
    rows = []
    for D in (s.duration_s,):
        fn = diffrax_program(D, adaptive=True, step_onto_knots=True)
        keys, params = road_keys(n, s.seed), scenario_params(D)
        t0 = time.perf_counter()
        compiled = fn.lower(keys, params, jnp.asarray(1e-10)).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        bands, steps = jax.block_until_ready(compiled(keys, params, jnp.asarray(1e-10)))
        wall = time.perf_counter() - t0
        loose, _ = jax.block_until_ready(compiled(keys, params, jnp.asarray(1e-9)))
        bands, loose = np.asarray(bands, float), np.asarray(loose, float)
        run.reference_by_duration[D] = bands
        if D == s.duration_s:
            run.reference = bands
        row = {"duration_s": D, "roads": n, "solver": "diffrax Tsit5, PID rtol = atol = 1e-10 (scaled state), "
               f"steps onto the road knots, restarts {EDGE_MARGIN_S * 1e9:g} ns past the impact edges", "compile_total_s": compile_s, "wall_s": wall,
               "steps_per_road": np.asarray(steps).tolist(), "bands_bar": bands.tolist(),
               "uncertainty_bar": float(np.max(np.abs(bands - loose)))}
        rows.append(row)
        run.log(f"      reference {D:g} s, {n} road(s): compile {compile_s:.1f} s, run {wall:.1f} s, "
                f"{int(np.mean(steps))} steps per road, band FL of road 0 {bands[0, 0]:.4f} bar, "
                f"|rtol 1e-10 - rtol 1e-9| = {row['uncertainty_bar']:.2e} bar")
    run.section("reference", {"rows": rows})


def section_forward(run: Run):
    rows = []
    for method in run.s.methods:
        for nd in run.device_counts():
            for b in run.s.batches:
                if b % nd:
                    run.log(f"      skip {method} batch {b} on {nd} devices (not divisible)")
                    continue
                rows.append(_public(run.forward_row(method, nd, b)))
                r = rows[-1]
                run.log(f"        -> {r['trajectories_per_s']:.2f} trajectories/s, {r['sim_s_per_wall_s']:.1f} simulated "
                        f"s per wall s, band error {_err(r['band_error_bar'])}, {r['diverged']} diverged")
        run.section("forward", {"rows": rows})


def section_scipy(run: Run):
    import jax

    from . import reference_numpy as RN

    try:
        from scipy.integrate import solve_ivp
    except ImportError:
        run.section("scipy", {"skipped": "scipy is not installed"})
        return
    D = run.s.scipy_duration_s or run.s.duration_s
    params = scenario_params(D)
    opts = scenario_options(D)
    wheel = make_road(jax.random.fold_in(jax.random.PRNGKey(run.s.seed), 0), D)
    f = RN.ScaledRHS(params, wheel, opts.groups)
    t_eval = window_times(D)
    walls, sol = [], None
    for i in range(run.s.repeats):
        t0 = time.perf_counter()
        sol = solve_ivp(f, (0.0, D), np.zeros(f.size), method="LSODA", rtol=1e-6, atol=1e-6, t_eval=t_eval)
        walls.append(time.perf_counter() - t0)
        run.log(f"      scipy LSODA {D:g} s trajectory {i + 1}/{run.s.repeats}: {walls[-1]:.2f} s, {sol.nfev} "
                f"right-hand sides, {sol.njev} Jacobians, status {sol.status}")
    p = f.corner_pressure_bar(sol.y.T)
    band = p.max(axis=0) - p.min(axis=0)
    wall = statistics.median(walls)
    scale = run.s.duration_s / D
    ref = run.reference_by_duration.get(D)
    row = {"method": "scipy solve_ivp LSODA, rtol = atol = 1e-6 (scaled state), NumPy right-hand side",
           "duration_s": D, "wall_s": wall, "walls_s": walls, "scaled_to_duration_s": run.s.duration_s,
           "wall_per_trajectory_s": wall * scale, "sim_s_per_wall_s": D / wall, "rhs_evaluations": int(sol.nfev),
           "jacobians": int(sol.njev), "success": bool(sol.success), "band_bar": band.tolist(),
           "band_error_bar": band_error(band[None], ref), "note": "no compilation: no warm-up call"}
    run.log(f"        -> {wall:.2f} s per {D:g} s trajectory ({D / wall:.2f} simulated s per wall s), band error "
            f"{_err(row['band_error_bar'])}")
    run.section("scipy", {"rows": [row]})


def section_diffrax(run: Run):
    """diffrax's Tsit5 on the same right-hand side: the PID controller over a sweep of tolerances (loose to
    tight, stopping at the first as accurate as the most accurate diffsusp method, since tighter ones are
    only slower) and the constant 1 ms step; diffsusp's methods at the same batch on one device beside
    them. :func:`diffrax_at_equal_accuracy` reads diffrax's speed at each diffsusp method's accuracy."""
    import jax
    import jax.numpy as jnp

    try:
        import diffrax  # noqa: F401
    except ImportError:
        run.section("diffrax", {"skipped": "diffrax is not installed"})
        return
    s = run.s
    D, b = s.duration_s, s.diffrax_batch
    keys, params = road_keys(b, s.seed), scenario_params(D)
    ds_full = [run.forward_row(m, 1, b) for m in s.methods]
    goal = min((r["band_error_bar"] for r in ds_full if r["band_error_bar"] is not None), default=None)
    rows = []

    def add_row(name, rtol, timing, bands, steps, call):
        rows.append({"method": "diffrax " + name, "rtol": rtol, "devices": 1, "batch": b, "duration_s": D, **timing,
                     "mean_steps": float(np.mean(steps)), "max_steps": int(np.max(steps)),
                     "band_error_bar": band_error(np.asarray(bands, float), run.reference), "_call": call})
        r = rows[-1]
        run.log(f"        -> {r['mean_steps']:.0f} steps (at most {r['max_steps']}), band error "
                f"{_err(r['band_error_bar'])}")
        return r

    adaptive = diffrax_program(D, True)
    compiled, first = None, None
    for rtol in sorted(s.diffrax_rtols, reverse=True):
        name = f"Tsit5 PID rtol {rtol:.0e} (jump_ts)"
        args = (keys, params, jnp.asarray(rtol))
        timing, (bands, steps), compiled = time_program(adaptive, args, 0, run.log, f"diffrax {name}, batch {b}",
                                                        compiled=compiled)
        if first is None:
            first = timing
        else:  # one program for every tolerance (rtol is an argument): its compilation is the first row's
            timing.update({k: first[k] for k in ("trace_lower_s", "compile_s", "compile_totals_s", "compile_total_s")})
        r = add_row(name, rtol, timing, bands, steps, (compiled, args))
        if goal is not None and r["band_error_bar"] is not None and r["band_error_bar"] <= goal:
            break
    fixed = diffrax_program(D, False)
    jitted = jax.jit(lambda k, p: fixed(k, p, jnp.asarray(0.0)))
    name = "Tsit5 constant step 1 ms (edges)"
    timing, (bands, steps), compiled = time_program(jitted, (keys, params), 0, run.log, f"diffrax {name}, batch {b}")
    add_row(name, None, timing, bands, steps, (compiled, (keys, params)))
    # The speeds compared are timed only in rotation (each program once a round, diffsusp's among them,
    # after the warm-up calls above): this machine's speed drifts by up to 1.7x within minutes, which a
    # row timed on its own would carry.
    ds_rows = [dict(r) for r in ds_full]
    run.log(f"      {s.repeats} rounds of the {len(rows)} diffrax and {len(ds_rows)} diffsusp programs in rotation")
    walls = _rotated_calls([r["_call"] for r in rows + ds_rows], s.repeats)
    for r, w in zip(rows + ds_rows, walls):
        wall = statistics.median(w)
        r.update({"wall_s": wall, "walls_s": w, "timed": "in rotation", **speeds(b, D, wall)})
    for name, r in [(r["method"], r) for r in rows] + [("diffsusp " + r["method"], r) for r in ds_rows]:
        run.log(f"        {name}: {r['sim_s_per_wall_s']:.1f} simulated s per wall s in rotation")
    run.section("diffrax", {"rows": [_public(r) for r in rows], "diffsusp_same_batch": [_public(r) for r in ds_rows]})


def diffrax_at_equal_accuracy(error_bar, rows):
    """diffrax's best speed (simulated s per wall s) at a band error of ``error_bar``, and how it was read.

    Candidates: every row at least as accurate (error <= error_bar), at its own speed; and the PID sweep
    read at exactly that error, interpolating log speed linearly in log error between the two adjacent
    tolerances whose errors bracket it. Returns the fastest candidate as {"sim_s_per_wall_s", "how",
    "bound"}; ``bound`` says what a ratio of diffsusp's speed to it is: "" a measurement at equal
    accuracy; "lower" when no diffrax row is as accurate (compared with the most accurate, which is
    faster than diffrax at that error would be); "upper" when every row is at least as accurate (diffrax
    with a looser tolerance might be faster still). None without rows that have errors."""
    rows = [r for r in rows if r.get("band_error_bar") is not None and r.get("sim_s_per_wall_s")]
    if not rows or error_bar is None:
        return None
    cands = [(r["sim_s_per_wall_s"], r["method"]) for r in rows if r["band_error_bar"] <= error_bar]
    sweep = sorted((r for r in rows if r.get("rtol")), key=lambda r: -r["rtol"])
    for lo, hi in zip(sweep, sweep[1:]):  # lo: looser tolerance, hi: the next tighter one
        e_lo, e_hi = lo["band_error_bar"], hi["band_error_bar"]
        if e_hi <= error_bar < e_lo and e_hi > 0:
            w = math.log(e_lo / error_bar) / math.log(e_lo / e_hi)
            speed = math.exp((1 - w) * math.log(lo["sim_s_per_wall_s"]) + w * math.log(hi["sim_s_per_wall_s"]))
            cands.append((speed, f"{lo['method']} .. rtol {hi['rtol']:.0e}, interpolated at {error_bar:.2e} bar"))
    if cands:
        speed, how = max(cands)
        every = all(r["band_error_bar"] <= error_bar for r in rows)
        return {"sim_s_per_wall_s": speed, "how": how + ("; every diffrax row as accurate: the ratio is an upper "
                                                         "bound" if every else ""), "bound": "upper" if every else ""}
    best = min(rows, key=lambda r: r["band_error_bar"])  # none as accurate: the most accurate, faster than needed
    return {"sim_s_per_wall_s": best["sim_s_per_wall_s"], "bound": "lower",
            "how": f"no diffrax row as accurate: vs the most accurate, {best['method']} "
                   f"({best['band_error_bar']:.2e} bar; the ratio is a lower bound)"}


def _compile_gradient(duration_s, batch, mode, checkpoint, sensitivity, seed):
    """(compiled value and gradient, its args, timing and memory dict, the objective) of the sizing objective."""
    import jax
    import jax.numpy as jnp

    J, opts = objective(duration_s, checkpoint, sensitivity)
    args = (jnp.asarray(0.75e-3), jnp.asarray(30.0 * BAR), road_keys(batch, seed))
    t0 = time.perf_counter()
    lowered = jax.jit(value_and_gradient(J, mode)).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    info = {"duration_s": duration_s, "batch": batch, "mode": mode, "checkpoint": checkpoint,
            "sensitivity": sensitivity, "n_steps": opts.n_steps, "grad_trace_lower_s": t1 - t0,
            "grad_compile_s": t2 - t1, "grad_compile_total_s": t2 - t0, "grad_memory": memory_stats(compiled)}
    return compiled, args, info, J


def _rotated_calls(calls, repeats):
    """Wall times of ``repeats`` rounds in which each (compiled, args) of ``calls`` is called once, in turn:
    a spell in which this shared machine runs slower falls on all of them alike, not on one."""
    walls = [[] for _ in calls]
    for _ in range(repeats):
        for (fn, args), w in zip(calls, walls):
            t = time.perf_counter()
            _block(fn(*args))
            w.append(time.perf_counter() - t)
    return walls


def _interleaved_calls(fn_a, fn_b, args, repeats):
    """Median wall times of fn_a and fn_b called alternately (a, b, a, b, ...) and the median of the
    ratios a / b of each adjacent pair: a drift of the machine's speed over the run cancels in the ratio."""
    a, b = _rotated_calls([(fn_a, args), (fn_b, args)], repeats)
    return statistics.median(a), a, statistics.median(b), b, statistics.median(x / y for x, y in zip(a, b))


def _gradient_worker(spec):
    """In a fresh process (so that the peak RSS is this configuration's own): compile and time the value
    and gradient (spec['mode'], 'reverse' or 'forward') and the forward pass of the objective at
    spec['duration_s'], called alternately, then compile (only, for the memory analysis) the gradient at each
    of spec['memory_durations_s']. Returns {"timed": .., "memory": [..]}."""
    import jax

    D, b, seed = spec["duration_s"], spec["batch"], spec["seed"]
    how = (spec["mode"], spec["checkpoint"], spec["sensitivity"])
    compiled, args, out, J = _compile_gradient(D, b, *how, seed)
    out["label"] = spec["label"]
    need = (out["grad_memory"] or {}).get("peak_bytes", 0)
    avail = available_memory_bytes()
    if avail is not None and need > 0.5 * avail:
        out["not_run"] = f"needs {need / GB:.1f} GB by the memory analysis, {avail / GB:.1f} GB available: not executed"
    else:
        t = time.perf_counter()
        value, grads = _block(compiled(*args))
        out["grad_warmup_s"] = time.perf_counter() - t
        t = time.perf_counter()
        fc = jax.jit(J).lower(*args).compile()
        out["forward_compile_total_s"] = time.perf_counter() - t
        out["forward_memory"] = memory_stats(fc)
        _block(fc(*args))
        (out["grad_wall_s"], out["grad_walls_s"], out["forward_wall_s"], out["forward_walls_s"],
         out["grad_over_forward"]) = _interleaved_calls(compiled, fc, args, spec["repeats"])
        out["rss_peak_bytes"] = peak_rss_bytes()
        out.update(value_bar=float(value), dJ_dvolume_bar_per_L=float(grads[0]) * 1e-3,
                   dJ_dprecharge_bar_per_bar=float(grads[1]) * BAR)
    del compiled
    memory = []
    keep = ("duration_s", "n_steps", "mode", "checkpoint", "sensitivity", "grad_compile_total_s", "grad_memory")
    for d in spec["memory_durations_s"]:
        if d == D:
            memory.append({k: out[k] for k in keep} | {"label": spec["label"]})
            continue
        _, _, info, _ = _compile_gradient(d, b, *how, seed)
        memory.append({k: info[k] for k in keep} | {"label": spec["label"]})
    return {"timed": out, "memory": memory}


def run_worker(spec, log):
    """Run :func:`_gradient_worker` in a child process (same interpreter and XLA flags); its dict."""
    cmd = [sys.executable, "-m", "diffsusp.bench", "--worker", json.dumps(spec)]
    env = dict(os.environ, **{_CHILD_ENV: "1"})
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    for line in proc.stdout.splitlines():
        if line.startswith(_RESULT_TAG):
            return json.loads(line[len(_RESULT_TAG):])
    tail = " | ".join(proc.stderr.strip().splitlines()[-5:])
    log(f"      worker failed (exit {proc.returncode}): {tail}")
    return {"timed": {"error": f"exit {proc.returncode}: {tail}", "label": spec["label"], "mode": spec["mode"],
                      "sensitivity": spec["sensitivity"], "checkpoint": spec["checkpoint"],
                      "batch": spec["batch"], "duration_s": spec["duration_s"]}, "memory": []}


def _exact_gradient_row(rows):
    """The executed reverse-mode row with exact derivatives (the exact derivative of the computed solution),
    or {}."""
    return next((r for r in rows if r.get("mode") == "reverse" and r.get("sensitivity") == "exact"
                 and "grad_wall_s" in r), {})


def _gradient_differences(rows):
    """Add to each executed row the largest relative difference of its two derivatives from those of
    :func:`_exact_gradient_row`."""
    exact = _exact_gradient_row(rows) or None
    for r in rows:
        if exact is None or "grad_wall_s" not in r:
            continue
        keys = ("dJ_dvolume_bar_per_L", "dJ_dprecharge_bar_per_bar")
        r["grad_rel_diff"] = max(abs(r[k] - exact[k]) / max(abs(exact[k]), 1e-300) for k in keys)


def section_gradient(run: Run):
    s = run.s
    rows, scaling = [], []
    durations = sorted(set(s.scaling_durations_s) | {s.duration_s})
    for label, mode, checkpoint, sensitivity in GRADIENT_MODES:
        # the memory scaling of every mode but the exact forward one (its memory is the held-W one's)
        mem_d = durations if (mode, sensitivity) != ("forward", "exact") else [s.duration_s]
        spec = {"label": label, "mode": mode, "checkpoint": checkpoint, "sensitivity": sensitivity,
                "duration_s": s.duration_s, "batch": s.gradient_batch, "repeats": s.repeats, "seed": s.seed,
                "memory_durations_s": mem_d}
        run.log(f"      gradient {label}, batch {s.gradient_batch}, {s.duration_s:g} s (fresh process; then compile "
                f"only at {', '.join(format(d, 'g') for d in mem_d)} s for the memory analysis) ...")
        res = run_worker(spec, run.log)
        r = res["timed"]
        r.setdefault("label", label)
        rows.append(r)
        scaling += res["memory"]
        mem = r.get("grad_memory") or {}
        if "grad_wall_s" in r:
            run.log(f"        -> value and gradient {r['grad_wall_s']:.3f} s, forward {r['forward_wall_s']:.3f} s (called "
                    f"alternately), ratio {r['grad_over_forward']:.2f}; compile {r['grad_compile_total_s']:.1f} s "
                    f"(forward {r['forward_compile_total_s']:.1f} s); compiled peak {mem.get('peak_bytes', 0) / GB:.3f} "
                    f"GB, process peak RSS {r['rss_peak_bytes'] / GB:.3f} GB")
        elif "not_run" in r:
            run.log(f"        -> {r['not_run']}")
        for m in res["memory"]:
            mm = m.get("grad_memory") or {}
            run.log(f"        memory at {m['n_steps']:6d} steps: temp {mm.get('temp_size_in_bytes', 0) / GB:.4f} GB, "
                    f"peak {mm.get('peak_bytes', 0) / GB:.4f} GB (compile {m['grad_compile_total_s']:.1f} s)")
        _gradient_differences(rows)
        run.section("gradient", {"rows": rows, "scaling": scaling})
    fits = {}
    for label, *_ in GRADIENT_MODES:
        pts = [(m["n_steps"], m["grad_memory"]["temp_size_in_bytes"]) for m in scaling
               if m.get("label") == label and m.get("grad_memory")]
        if len(pts) >= 2:
            fits[label] = fit_exponent(*zip(*pts))
    run.section("gradient", {"rows": rows, "scaling": scaling, "memory_exponent": fits})


# A gradient row counts for the targets if its derivatives are this close to the exact ones (relative).
GRADIENT_AGREEMENT = 1.0e-3


def _best_gradient(rows):
    """The fastest executed gradient row within GRADIENT_AGREEMENT of the exact derivatives (a row without
    that comparison, because the exact reverse-mode row did not run, does not count)."""
    ok = [r for r in rows if "grad_over_forward" in r and r.get("grad_rel_diff") is not None
          and r["grad_rel_diff"] <= GRADIENT_AGREEMENT]
    return min(ok, key=lambda r: r["grad_over_forward"]) if ok else {}


def _rotated_fit(run: Run, rows, x_key):
    """Exponent of wall time in ``x_key`` from the rows' programs called in rotation (``_rotated_calls``,
    ``repeats`` rounds, the median per row; stored in each row as ``rotated_wall_s``)."""
    walls = _rotated_calls([r["_call"] for r in rows], run.s.repeats)
    for r, w in zip(rows, walls):
        r["rotated_walls_s"], r["rotated_wall_s"] = w, statistics.median(w)
    return fit_exponent([r[x_key] for r in rows], [r["rotated_wall_s"] for r in rows])


def section_scaling(run: Run):
    """Cost against duration and batch. Each row is compiled and timed on its own (the forward table's way);
    the exponents come from the rows' programs then called in rotation, so that a slow spell of the machine
    during one row does not bend the fit."""
    s = run.s
    nd = max(run.device_counts())
    rows = [run.forward_row("rosenbrock", nd, s.scaling_batch, duration_s=D, tag="scaling")
            for D in s.scaling_durations_s]
    doc = {"devices": nd, "batch": s.scaling_batch}
    if len(rows) >= 2:
        run.log(f"      scaling: the {len(rows)} durations called in rotation, {s.repeats} rounds ...")
        doc["duration_exponent"] = _rotated_fit(run, rows, "duration_s")
    doc["duration_rows"] = [_public(r) for r in rows]

    def batch_rows(n_dev):
        return [r for k, r in run._forward.items()
                if k[0] == "rosenbrock" and k[1] == n_dev and k[3] == s.duration_s and k[4] == "None"]

    # the forward rows on all devices, else on one (quick runs have a single batch on all devices)
    brows = next((rows_ for rows_ in (batch_rows(nd), batch_rows(1)) if len(rows_) >= 2), [])
    big = [r for r in brows if r["batch"] >= 64]
    use = big if len(big) >= 2 else brows
    if len(use) >= 2:
        run.log(f"      scaling: batches {[r['batch'] for r in use]} called in rotation, {s.repeats} rounds ...")
        doc["batch_exponent"] = _rotated_fit(run, use, "batch")
        doc["batch_fit_range"] = [min(r["batch"] for r in use), max(r["batch"] for r in use)]
        doc["batch_fit_devices"] = use[0]["devices"]
        doc["batch_rows"] = [_public(r) for r in use]
    run.log(f"        -> exponent in duration {doc.get('duration_exponent', float('nan')):.3f}, in batch "
            f"{doc.get('batch_exponent', float('nan')):.3f} (batches {doc.get('batch_fit_range')})")
    run.section("scaling", doc)


def section_roads(run: Run):
    import jax

    s = run.s
    rows = []
    for nd in run.device_counts():
        if s.road_batch % nd:
            continue
        fn, bsh = road_program(s.duration_s, nd)
        keys = jax.device_put(road_keys(s.road_batch, s.seed), bsh)
        timing, (h, _), _ = time_program(fn, (keys,), s.repeats, run.log,
                                         f"road generation, {s.road_batch} roads of {road_length_m(s.duration_s):.1f} m, "
                                         f"{nd} device(s)")
        rows.append({"roads": s.road_batch, "length_m": road_length_m(s.duration_s), "samples": int(h.shape[-1]),
                     "devices": nd, **timing, "roads_per_s": s.road_batch / timing["wall_s"]})
    run.section("roads", {"rows": rows})


def float_promotions(fn, args):
    """Source locations (in diffsusp) where the traced program makes float64 values from float32 ones (or
    from none): the places that promote a float32 computation to float64. Returns [(location, primitive)]."""
    import jax
    from jax.extend import core as jcore

    try:
        from jax._src import source_info_util
    except ImportError:  # pragma: no cover
        source_info_util = None
    limit = jax.config.jax_traceback_in_locations_limit
    jax.config.update("jax_traceback_in_locations_limit", 200)  # deep enough to reach diffsusp's frames
    try:
        closed = jax.make_jaxpr(fn)(*args)
    finally:
        jax.config.update("jax_traceback_in_locations_limit", limit)
    found = {}

    def is64(v):
        return getattr(getattr(v, "aval", None), "dtype", None) == np.dtype("float64")

    def subs(eqn):
        for v in eqn.params.values():
            for x in (v if isinstance(v, (list, tuple)) else [v]):
                if isinstance(x, jcore.ClosedJaxpr):
                    yield x.jaxpr
                elif isinstance(x, jcore.Jaxpr):
                    yield x

    def walk(jaxpr):
        for e in jaxpr.eqns:
            inner = list(subs(e))
            if inner:
                for j in inner:
                    walk(j)
                continue
            if any(is64(o) for o in e.outvars) and not any(is64(v) for v in e.invars):
                where = "inside JAX (no diffsusp frame)"
                if source_info_util is not None:
                    try:
                        frame = source_info_util.user_frame(e.source_info.traceback)
                    except Exception:  # the private API moved: fall back to its summary string
                        frame = None
                        where = _short_path(source_info_util.summarize(e.source_info))
                    if frame is not None:
                        where = f"{_short_path(frame.file_name)}:{frame.start_line} ({frame.function_name})"
                found.setdefault(where, e.primitive.name)

    walk(closed.jaxpr)

    def order(item):
        m = re.match(r"(.*):(\d+)", item[0])
        return (m.group(1), int(m.group(2))) if m else (item[0], 0)

    return sorted(found.items(), key=order)


def section_float32(run: Run):
    import jax
    import jax.numpy as jnp

    from .simulate import simulate

    s = run.s
    nd = max(run.device_counts())
    b = s.float32_batch if s.float32_batch % nd == 0 else s.float32_batch * nd
    r64 = run.forward_row("rosenbrock", nd, b)
    r32 = run.forward_row("rosenbrock", nd, b, dtype=jnp.float32, tag="float32")
    D = s.duration_s
    opts = scenario_options(D)
    p32 = jax.tree.map(lambda a: a.astype(jnp.float32), scenario_params(D))
    w32 = jax.tree.map(lambda a: a.astype(jnp.float32), make_road(jax.random.PRNGKey(0), D))
    shapes = jax.eval_shape(lambda p, w: simulate(p, w, opts), p32, w32)
    promotions = float_promotions(lambda p, w: simulate(p, w, opts), (p32, w32))
    doc = {
        "batch": b, "devices": nd,
        "float64": _public(r64), "float32": _public(r32),
        "speedup_float32": r64["wall_s"] / r32["wall_s"],
        "band_difference_float32_vs_float64_bar": float(np.max(np.abs(r32["_bands"] - r64["_bands"]))),
        "band_error_float32_bar": r32["band_error_bar"], "band_error_float64_bar": r64["band_error_bar"],
        "dtype_final_state": str(shapes.final_state.dtype),
        "dtype_metrics": sorted({str(v.dtype) for v in shapes.metrics.values()}),
        "promotions_to_float64": [{"where": w, "primitive": p} for w, p in promotions],
    }
    run.log(f"        -> float32 {r32['wall_s']:.3f} s vs float64 {r64['wall_s']:.3f} s "
            f"(x{doc['speedup_float32']:.2f}); |band32 - band64| max {doc['band_difference_float32_vs_float64_bar']:.2e} "
            f"bar; state {doc['dtype_final_state']}, "
            f"metrics {'/'.join(doc['dtype_metrics'])}; {len(promotions)} place(s) make float64 from float32")
    for w, p in promotions[:12]:
        run.log(f"           {p:<22} {w}")
    run.section("float32", doc)


SECTION_FUNCS = {"reference": section_reference, "forward": section_forward, "scipy": section_scipy,
                 "diffrax": section_diffrax, "gradient": section_gradient, "scaling": section_scaling,
                 "roads": section_roads, "float32": section_float32}


# ------------------------------------------------------------------------------------------------- targets
def _status(ok):
    return "PASS" if ok else "MISS"


def _best_forward(results, method="rosenbrock"):
    rows = [r for r in results["sections"].get("forward", {}).get("rows", []) if r["method"] == method]
    if not rows:
        return None
    top = max(r["batch"] for r in rows)
    return max((r for r in rows if r["batch"] == top), key=lambda r: r["sim_s_per_wall_s"])


def evaluate_targets(results, settings: Settings):
    """Every target of the issue with its measured value and PASS / MISS (or NOT RUN with the reason)."""
    sec = results["sections"]
    out = []

    def add(name, required, value, unit, ok, note=""):
        if value is None:
            out.append({"target": name, "required": required, "measured": None, "unit": unit, "status": "NOT RUN",
                        "note": note})
        else:
            out.append({"target": name, "required": required, "measured": float(value), "unit": unit,
                        "status": _status(ok(value)), "note": note})

    methods = sorted(settings.methods, key=lambda m: m != "rosenbrock")  # the default method first
    for method in methods:
        top = _best_forward(results, method)
        note = "" if top is None else f"{method}, batch {top['batch']}, {top['devices']} device(s)"
        if top is not None and top["batch"] != 1024:
            note += " (the target is stated for batch 1024)"
        add(f"forward throughput (batch {top['batch'] if top else 1024}, {method})", ">= 3000 simulated s per wall s",
            None if top is None else top["sim_s_per_wall_s"], "sim s / wall s", lambda v: v >= 3000, note)
    best = _best_forward(results)

    dfx = sec.get("diffrax", {})
    same = dfx.get("diffsusp_same_batch") or []
    for method in methods:
        ds = next((r for r in same if r["method"] == method), None)
        eq = None if ds is None else diffrax_at_equal_accuracy(ds.get("band_error_bar"), dfx.get("rows") or [])
        ratio, note = None, ""
        if eq is not None:
            ratio = ds["sim_s_per_wall_s"] / eq["sim_s_per_wall_s"]
            note = (f"diffsusp {ds['band_error_bar']:.2e} bar vs {eq['how']}; "
                    f"batch {ds['batch']}, 1 device")
        add(f"forward vs diffrax at equal accuracy ({method})", ">= 5x", ratio, "x", lambda v: v >= 5, note)

    sp = sec.get("scipy", {}).get("rows")
    ratio, note = None, ""
    if sp and best is not None:
        per_traj = best["wall_s"] / best["batch"] * settings.duration_s / best["duration_s"]
        ratio = sp[0]["wall_per_trajectory_s"] / per_traj
        note = f"per trajectory: scipy {sp[0]['wall_per_trajectory_s']:.2f} s vs diffsusp {per_traj * 1e3:.2f} ms"
        if sp[0]["duration_s"] != settings.duration_s:
            note += f" (scipy timed on {sp[0]['duration_s']:g} s and scaled)"
    add("forward vs scipy LSODA", ">= 1000x", ratio, "x", lambda v: v >= 1000, note)

    gsec = sec.get("gradient", {})
    g = _best_gradient(gsec.get("rows", []))
    rev = _exact_gradient_row(gsec.get("rows", []))
    gnote = f"{g.get('label')}, batch {g.get('batch')}, {g.get('duration_s', 0):g} s" if g else ""
    if rev and rev is not g:
        gnote += f" ({rev['label']}: {rev['grad_over_forward']:.2f}x, compile {rev['grad_compile_total_s']:.1f} s)"
    if g.get("grad_rel_diff"):
        gnote += f"; derivatives within {g['grad_rel_diff']:.1e} of the exact"
    add("gradient time / forward time", "<= 3", g.get("grad_over_forward"), "x", lambda v: v <= 3, gnote)
    fits = gsec.get("memory_exponent", {})
    others = "; ".join(f"{k}: {v:.2f}" for k, v in fits.items() if k != g.get("label"))
    add("gradient memory vs steps (exponent)", "<= 0.5 (sqrt)", fits.get(g.get("label")), "-", lambda v: v <= 0.5,
        f"compiled temp memory, {g.get('label', '-')}" + (f"; {others}" if others else ""))
    rss = g.get("rss_peak_bytes") if "grad_wall_s" in g else None
    mem = (g.get("grad_memory") or {}).get("peak_bytes")
    add(f"gradient peak memory (batch {settings.gradient_batch} x {settings.duration_s:g} s)", "< 2 GB",
        None if rss is None else rss / GB, "GB",
        lambda v: v < 2.0, (f"{g.get('label')}; process peak RSS" if g else "")
        + ("" if mem is None else f"; compiled executable {mem / GB:.3f} GB"))

    fwd_rows = [r for r in sec.get("forward", {}).get("rows", []) if r["method"] == "rosenbrock"]
    add("compile forward", "< 5 s", max((r["compile_total_s"] for r in fwd_rows), default=None), "s",
        lambda v: v < 5, "trace + XLA compile (median of the row's compilations), slowest rosenbrock forward row")
    add("compile gradient", "< 15 s", g.get("grad_compile_total_s"), "s", lambda v: v < 15,
        f"{g.get('label')}" + (f" ({rev['label']}: {rev['grad_compile_total_s']:.1f} s)" if rev and rev is not g
                               else "") if g else "")

    roads = sec.get("roads", {}).get("rows", [])
    rbest = min(roads, key=lambda r: r["wall_s"]) if roads else None
    add(f"road generation ({settings.road_batch} roads)", "< 1 s", None if rbest is None else rbest["wall_s"], "s",
        lambda v: v < 1.0, "" if rbest is None else f"{rbest['devices']} device(s), {rbest['length_m']:.1f} m each")

    sc = sec.get("scaling", {})
    durations = ", ".join(format(r["duration_s"], "g") for r in sc.get("duration_rows", []))
    add("cost vs duration (exponent)", "0.9 - 1.1", sc.get("duration_exponent"), "-", lambda v: 0.9 <= v <= 1.1,
        f"durations {durations} s" if durations else "")
    rng = sc.get("batch_fit_range")
    add("cost vs batch above 64 (exponent)", "0.9 - 1.1", sc.get("batch_exponent"), "-", lambda v: 0.9 <= v <= 1.1,
        "" if not rng else f"batches {rng[0]}-{rng[1]} on {sc.get('batch_fit_devices')} device(s)"
        + (" (below 64: not the target's range)" if rng[0] < 64 else ""))
    if settings.quick:
        for t in out:
            t["note"] = ("quick sizes; " + t["note"]).rstrip("; ")
    return out


# ------------------------------------------------------------------------------------------------- report
def _err(v):
    """A band error for the progress lines and the table."""
    return "- (no reference)" if v is None else f"{v:.2e} bar"


def _fmt(v, spec=".3g"):
    """format(v, spec), or "-" (padded to the spec's width) for a missing or non-finite value."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        width = re.match(r"\d*", spec).group(0)
        return "-".rjust(int(width)) if width else "-"
    return format(v, spec)


def report(results) -> str:
    """The whole table as text."""
    s = results["settings"]
    sec = results["sections"]
    info = results.get("machine", {})
    L = []
    L.append(f"diffsusp benchmark: default vehicle, ISO 8608 class {ROAD_CLASS}, {SPEED_MPS * 3.6:g} km/h, "
             f"{s['duration_s']:g} s at dt {DT_S * 1e3:g} ms; medians of {s['repeats']} calls after a warm-up")
    if info:
        L.append(f"machine: {info.get('cpu_count')} CPU cores, {info.get('device_count')} JAX device(s) "
                 f"({info.get('platform')}), jax {info.get('jax')}; load average at start "
                 f"{_fmt((info.get('load_average_start') or [None])[0], '.2f')}")
    if s.get("quick"):
        L.append("QUICK RUN: small sizes; the PASS/MISS below apply to these sizes, not to the issue's settings")

    ref = sec.get("reference", {}).get("rows", [])
    if ref:
        r = ref[0]
        L.append(f"\n[reference] {r['solver']}; {r['roads']} road(s), {r['duration_s']:g} s; uncertainty "
                 f"(vs rtol 1e-9) {_fmt(r['uncertainty_bar'], '.1e')} bar")

    hdr = (f"  {'method':<44} {'dev':>3} {'batch':>5} {'compile s':>9} {'wall s':>8} {'traj/s':>9} "
           f"{'sim s/s':>9} {'ms/traj':>9} {'band err bar':>12} {'div':>4}")

    def line(name, r):
        return (f"  {name:<44} {r.get('devices', 1):>3} {r.get('batch', 1):>5} {_fmt(r.get('compile_total_s'), '9.1f')} "
                f"{_fmt(r.get('wall_s'), '8.3f')} {_fmt(r.get('trajectories_per_s'), '9.2f')} "
                f"{_fmt(r.get('sim_s_per_wall_s'), '9.1f')} {_fmt(r.get('ms_per_trajectory'), '9.2f')} "
                f"{_fmt(r.get('band_error_bar'), '12.2e')} {r.get('diverged', '-'):>4}")

    fw = sec.get("forward", {}).get("rows", [])
    if fw:
        L.append("\n[forward] diffsusp simulate, road generation included, metrics only (save_every=0)")
        L.append(hdr)
        for r in fw:
            L.append(line(f"diffsusp {r['method']}", r))
    sp = sec.get("scipy", {})
    if sp.get("rows"):
        r = sp["rows"][0]
        L.append(f"\n[scipy] {r['method']}, one trajectory of {r['duration_s']:g} s at a time")
        L.append(f"  wall {r['wall_s']:.2f} s per trajectory ({r['sim_s_per_wall_s']:.2f} simulated s per wall s), "
                 f"{r['rhs_evaluations']} right-hand sides, {r['jacobians']} Jacobians; band error "
                 f"{_err(r['band_error_bar'])}")
    elif sp.get("skipped"):
        L.append(f"\n[scipy] not run: {sp['skipped']}")
    dfx = sec.get("diffrax", {})
    if dfx.get("rows"):
        L.append(f"\n[diffrax] the same JAX right-hand side, vmapped, saving the corner pressures every 1 ms; every "
                 f"program of this table timed in rotation (one call each a round)")
        L.append(hdr)
        for r in dfx["rows"]:
            L.append(line(r["method"][:44], r))
        same = dfx.get("diffsusp_same_batch") or []
        for r in same:
            L.append(line(f"diffsusp {r['method']} (same batch, 1 device)", r))
        ns = f"{EDGE_MARGIN_S * 1e9:g} ns"
        L.append(f"  (jump_ts: the adaptive solver restarts {ns} before and after each impact edge; constant step: "
                 f"steps to {ns} before and from {ns} after each edge)")
        for r in same:
            eq = diffrax_at_equal_accuracy(r.get("band_error_bar"), dfx["rows"])
            if eq is not None:
                L.append(f"  at diffsusp {r['method']}'s accuracy ({r['band_error_bar']:.2e} bar) diffrax reaches "
                         f"{eq['sim_s_per_wall_s']:.1f} simulated s per wall s ({eq['how']}): diffsusp "
                         f"{r['sim_s_per_wall_s'] / eq['sim_s_per_wall_s']:.2f}x")
    elif dfx.get("skipped"):
        L.append(f"\n[diffrax] not run: {dfx['skipped']}")
    gr = sec.get("gradient", {})
    if gr.get("rows"):
        L.append("\n[gradient] value and gradient of the mean smooth pressure band w.r.t. volume and precharge; the "
                 "forward pass of the same objective called alternately with it")
        L.append(f"  {'mode':<26} {'batch':>5} {'compile s':>9} {'grad s':>8} {'fwd s':>8} {'ratio':>6} "
                 f"{'compiled GB':>11} {'temp GB':>8} {'RSS GB':>7} {'vs exact':>8}")
        for r in gr["rows"]:
            mem = r.get("grad_memory") or {}
            L.append(f"  {r.get('label', '-'):<26} {r.get('batch', 0):>5} "
                     f"{_fmt(r.get('grad_compile_total_s'), '9.1f')} {_fmt(r.get('grad_wall_s'), '8.2f')} "
                     f"{_fmt(r.get('forward_wall_s'), '8.2f')} {_fmt(r.get('grad_over_forward'), '6.2f')} "
                     f"{_fmt(mem.get('peak_bytes', 0) / GB if mem else None, '11.3f')} "
                     f"{_fmt(mem.get('temp_size_in_bytes', 0) / GB if mem else None, '8.3f')} "
                     f"{_fmt(r['rss_peak_bytes'] / GB if r.get('rss_peak_bytes') and 'grad_wall_s' in r else None, '7.3f')} "
                     f"{_fmt(r.get('grad_rel_diff'), '8.1e')}"
                     + (f"  ({r['not_run']})" if r.get("not_run") else "") + (f"  (error {r['error']})" if r.get("error") else ""))
        L.append("  (vs exact: largest relative difference of the two derivatives from the exact reverse-mode ones; "
                 "forward, W held: the W-matrix held constant under differentiation, Options.sensitivity = \"w-method\")")
        if gr.get("scaling"):
            fits = gr.get("memory_exponent", {})
            for label, *_ in GRADIENT_MODES:
                cells = [f"{m['n_steps']} steps {_fmt((m.get('grad_memory') or {}).get('temp_size_in_bytes', 0) / GB, '.4f')}"
                         for m in gr["scaling"] if m.get("label") == label and m.get("grad_memory")]
                if len(cells) >= 2:
                    L.append(f"  compiled temp memory [GB], {label}: " + "; ".join(cells)
                             + f"; exponent {_fmt(fits.get(label), '.3f')}")
    sc = sec.get("scaling", {})
    if sc.get("duration_rows"):
        L.append(f"\n[scaling] rosenbrock, batch {sc['batch']}, {sc['devices']} device(s)")
        def walls(r):
            rot = r.get("rotated_wall_s")
            return f"{r['wall_s']:.3f} s wall" + (f" ({rot:.3f} s in rotation)" if rot is not None else "")

        L.append("  " + "; ".join(f"{r['duration_s']:g} s: {walls(r)}" for r in sc["duration_rows"]))
        if sc.get("batch_rows"):
            L.append("  " + "; ".join(f"batch {r['batch']}: {walls(r)}" for r in sc["batch_rows"]))
        if any(r.get("rotated_wall_s") is not None for r in sc["duration_rows"] + sc.get("batch_rows", [])):
            L.append("  (the exponents are fitted to the times in rotation: each program called once a round, "
                     "so that a slow spell of the machine falls on all of them)")
        L.append(f"  exponent in duration {_fmt(sc.get('duration_exponent'), '.3f')}; in batch "
                 f"{_fmt(sc.get('batch_exponent'), '.3f')} over batches {sc.get('batch_fit_range')} on "
                 f"{sc.get('batch_fit_devices', '-')} device(s)")
    rd = sec.get("roads", {}).get("rows", [])
    if rd:
        L.append("\n[roads] road generation alone (vmap of iso8608_tracks over keys)")
        for r in rd:
            L.append(f"  {r['roads']} roads x {r['length_m']:.1f} m ({r['samples']} samples, 2 tracks), {r['devices']} "
                     f"device(s): {r['wall_s'] * 1e3:.1f} ms (compile {r['compile_total_s']:.1f} s)")
    f32 = sec.get("float32", {})
    if f32.get("float32"):
        L.append(f"\n[float32] rosenbrock, batch {f32['batch']}, {f32['devices']} device(s): float32 "
                 f"{f32['float32']['wall_s']:.3f} s vs float64 {f32['float64']['wall_s']:.3f} s "
                 f"(speed-up {f32['speedup_float32']:.2f}); max |band32 - band64| "
                 f"{f32['band_difference_float32_vs_float64_bar']:.2e} bar; band error float32 "
                 f"{_fmt(f32['band_error_float32_bar'], '.2e')} / float64 {_fmt(f32['band_error_float64_bar'], '.2e')} bar")
        L.append(f"  dtypes out of simulate with float32 inputs: state {f32['dtype_final_state']}, metrics "
                 f"{'/'.join(f32['dtype_metrics'])}; float64 made from float32 at "
                 f"{len(f32['promotions_to_float64'])} place(s):")
        for p in f32["promotions_to_float64"]:
            L.append(f"    {p['primitive']:<22} {p['where']}")

    L.append("\n[targets]")
    L.append(f"  {'target':<50} {'required':<31} {'measured':>10} {'unit':<14} {'status':<7} note")
    for t in results.get("targets", []):
        L.append(f"  {t['target']:<50} {t['required']:<31} {_fmt(t['measured'], '10.4g')} {t['unit']:<14} "
                 f"{t['status']:<7} {t['note']}")
    return "\n".join(L)


# ----------------------------------------------------------------------------------------------- entry
def compile_from_scratch():
    """Turn JAX's persistent compilation cache off in this process: with a user's ``JAX_COMPILATION_CACHE_DIR``
    a compile time would read the load of a cached executable. JAX decides whether to use the cache once a
    process, at its first compilation, so this must come first: ``run`` and the gradient workers start with it
    (a process that compiled before calling ``run``, as the tests do, keeps its earlier choice)."""
    import jax

    jax.config.update("jax_enable_compilation_cache", False)


def run(settings: Settings, out_dir="results/benchmark", log=print):
    """Run the selected sections in order, saving benchmark.json after each; returns the results dict."""
    import jax

    import diffsusp

    compile_from_scratch()
    r = Run(settings, out_dir, log)
    r.results["machine"] = {"cpu_count": os.cpu_count(), "device_count": len(jax.devices()),
                            "platform": jax.devices()[0].platform, "jax": jax.__version__,
                            "diffsusp": diffsusp.__version__, "load_average_start": _loadavg(),
                            "xla_flags": os.environ.get("XLA_FLAGS", "")}
    if settings.devices > len(jax.devices()):
        log(f"note: {settings.devices} devices asked for, {len(jax.devices())} available")
    order = [s for s in SECTIONS if s in settings.sections]
    if "reference" not in order and any(s in order for s in ("forward", "scipy", "diffrax", "float32")):
        log("note: no reference section: band errors are not computed")
    t_start = time.perf_counter()
    for i, name in enumerate(order, 1):
        log(f"[{i}/{len(order)}] {name} ... ({time.perf_counter() - t_start:.0f} s so far)")
        SECTION_FUNCS[name](r)
    r.results["total_wall_s"] = time.perf_counter() - t_start
    r.results["targets"] = evaluate_targets(r.results, settings)
    text = report(r.results)
    r.results["table"] = text
    path = r.save()
    log(text)
    log(f"wrote {path}")
    return r.results


def settings_from_args(args) -> Settings:
    s = QUICK if args.quick else Settings()
    changes = {"devices": args.devices}
    if args.repeats is not None:
        changes["repeats"] = args.repeats
    if args.batches:
        changes["batches"] = tuple(args.batches)
    if args.sections:
        changes["sections"] = tuple(args.sections)
    return dataclasses.replace(s, **changes)


def validate(args):
    if args.repeats is not None and args.repeats < 1:
        raise ConfigError("--repeats", args.repeats, "an integer >= 1")
    if args.devices < 1:
        raise ConfigError("--devices", args.devices, "an integer >= 1")
    if args.batches and any(b < 1 for b in args.batches):
        raise ConfigError("--batches", " ".join(map(str, args.batches)), "integers >= 1")
    for sname in args.sections or ():
        if sname not in SECTIONS:
            raise ConfigError("--sections", sname, "any of " + ", ".join(SECTIONS))
    out = os.path.abspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ConfigError("--out", args.out, "a folder (this path is an existing file)")


def add_arguments(p):
    p.add_argument("--out", "-o", metavar="DIR", default="results/benchmark",
                   help="output folder for benchmark.json (default: results/benchmark)")
    p.add_argument("--quick", action="store_true",
                   help="small sizes (batches 1 and 8, 2 s runs, 2 repeats): checks that everything runs")
    p.add_argument("--repeats", type=int, metavar="N", default=None,
                   help="timed calls per measurement after the warm-up, median reported (default 5; quick 2)")
    p.add_argument("--batches", type=int, nargs="+", metavar="B", default=None,
                   help="batch sizes of the forward table (default 1 64 256 1024; quick 1 8)")
    p.add_argument("--devices", type=int, metavar="N", default=os.cpu_count() or 1,
                   help="CPU devices (XLA host platform device count); rows on 1 and on N devices "
                        f"(default: the number of cores, {os.cpu_count()})")
    p.add_argument("--sections", nargs="+", metavar="S", default=None,
                   help="run only these sections (default all: " + " ".join(SECTIONS) + ")")


def env_with_devices(n, env=None):
    """A copy of the environment whose XLA_FLAGS ask for n host-platform (CPU) devices."""
    env = dict(os.environ if env is None else env)
    flags = re.sub(rf"{_DEVICE_FLAG}=\S+", "", env.get("XLA_FLAGS", "")).strip()
    env["XLA_FLAGS"] = (flags + f" {_DEVICE_FLAG}={n}").strip()
    return env


def has_device_flag(n, env=None):
    return f"{_DEVICE_FLAG}={n}" in (os.environ if env is None else env).get("XLA_FLAGS", "").split()


def _needs_restart(args):
    return args.devices > 1 and not has_device_flag(args.devices) and not os.environ.get(_CHILD_ENV)


def _restart(argv, n_devices):
    """Run ``python -m diffsusp.bench argv`` with XLA_FLAGS asking for n CPU devices; its exit code."""
    env = env_with_devices(n_devices)
    env[_CHILD_ENV] = "1"
    return subprocess.call([sys.executable, "-m", "diffsusp.bench", *argv], env=env)


def _cmd_bench(args) -> int:
    validate(args)
    if _needs_restart(args):
        # JAX has started in this process (importing diffsusp starts it): its device count is fixed.
        return _restart(_argv_of(args), args.devices)
    run(settings_from_args(args), args.out)
    return 0


def _argv_of(args):
    argv = ["--out", args.out, "--devices", str(args.devices)]
    if args.quick:
        argv.append("--quick")
    if args.repeats is not None:
        argv += ["--repeats", str(args.repeats)]
    if args.batches:
        argv += ["--batches", *map(str, args.batches)]
    if args.sections:
        argv += ["--sections", *args.sections]
    return argv


def register(subparsers, common):
    """Add ``diffsusp bench [--out DIR] [--quick] [--repeats N] [--batches B ...] [--devices N] [--sections ...]``."""
    p = subparsers.add_parser(
        "bench", help="speed and memory benchmark against scipy and diffrax, with the targets (PASS/MISS)",
        description="Benchmark the default vehicle on ISO 8608 class B roads (10 km/h, 20 s): forward throughput\n"
                    "per batch size and device count, scipy LSODA and diffrax on the same equations, accuracy\n"
                    "against a tight reference, gradient time and memory, scaling, road generation, float32.\n"
                    "Prints a table with every target and PASS/MISS, and writes DIR/benchmark.json\n"
                    "(see docs/performance.md). The full run's length follows the speeds it measures: about\n"
                    "half an hour at the targets' speeds on 2 cores, hours at a tenth of them.",
        epilog="examples:\n  diffsusp bench --quick\n  diffsusp bench --devices 2 --out results/benchmark\n"
               "  diffsusp bench --sections forward roads --batches 64 256",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=_cmd_bench)


def main(argv=None) -> int:
    """``python -m diffsusp.bench`` / ``studies/benchmark.py``: same options as ``diffsusp bench``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--worker"]:
        compile_from_scratch()
        print(_RESULT_TAG + json.dumps(_gradient_worker(json.loads(argv[1])), default=_json_default), flush=True)
        return 0
    p = argparse.ArgumentParser(prog="diffsusp bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        validate(args)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if _needs_restart(args):
        return _restart(argv, args.devices)
    run(settings_from_args(args), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
