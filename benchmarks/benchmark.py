"""Speed and memory benchmark: diffsusp side by side with scipy and diffrax, and the targets it must show.

    python benchmarks/benchmark.py [--out DIR] [--quick] [--repeats N] [--batches B ...] [--devices N]
                                   [--sections S ...]

examples:
    python benchmarks/benchmark.py --quick
    python benchmarks/benchmark.py --devices 2 --out results/benchmark
    python benchmarks/benchmark.py --sections forward roads --batches 64 256

One process, one run: the default vehicle on ISO 8608 class B roads at 10 km/h for 20 s (dt = 1 ms), every
time a median of ``repeats`` (>= 5) calls after one warm-up call, compilation timed apart (tracing and
lowering, then XLA compilation). Sections (``docs/performance.md`` says what each measures):

1. ``reference``: the accuracy reference, diffrax Tsit5 at rtol = atol = 1e-10 (scaled state, O(1) units)
   on the first few roads, stepping onto every knot of the road interpolant and restarting at the
   impact's edges; its own uncertainty is its distance to the same solve at rtol = 1e-9. Its bands from
   the 1 ms samples (for the 1 ms rows), and the continuous extremes: the band and the whole run's peak
   from samples every 0.25 ms, each local extreme refined by a parabola (``programs.sampled_extremes``).
2. ``forward``: ``simulate`` with road generation inside one jitted, vmapped function over road keys, for
   each method ("rosenbrock", the default, and "rk4"), batch size and device count (the batch sharded
   over a one-axis ``jax.sharding.Mesh`` of 1 and of all devices by :mod:`diffsusp.batch`): trajectories
   per second and simulated seconds per wall second; and the default settings (rosenbrock at the step
   ``stepsize.choose_step`` picks for 0.05 bar) at the largest batch beside the 1 ms row, their ratio from
   calls in rotation.
3. ``scipy``: the same equations (the independent NumPy right-hand side of
   :mod:`diffsusp.reference_numpy`) through ``scipy.integrate.solve_ivp`` (LSODA, rtol = atol = 1e-6 on the
   scaled state), one trajectory at a time.
4. ``diffrax``: the same JAX right-hand side (``model.scaled_rhs``) through ``diffrax.diffeqsolve``, Tsit5
   with a PID controller over a sweep of tolerances (rtol = atol = 1e-4 ... 1e-8, the issue's 1e-6 among
   them) and Tsit5 at a constant 1 ms step, both stepping over the impact's edges
   (:func:`~benchmarks.programs.jump_times`), vmapped over the batch, saving the corner pressures every
   1 ms; diffsusp's speed is compared with diffrax's at diffsusp's accuracy
   (:func:`~benchmarks.report.diffrax_at_equal_accuracy`).
5. ``accuracy``: time to accuracy. For each tolerance (1 ... 1e-3 bar) and diffsusp method, the step
   ``stepsize.choose_step`` picks on the reference roads (capped below any step ``build.step_check``
   refuses, as ``solver.dt_s = "auto"`` does) and the forward program at that step; diffrax Tsit5 and a
   stiff solver (Kvaerno5; at a smaller batch where batch 256 would be far too slow) with the PID
   controller, rtol 1e-3 down to the first as accurate as diffsusp's most accurate row (or 1e-9), saving
   every 1 ms of the whole run, its extremes refined the same way; batch 256 on one device, every program
   timed in rotation;
   errors the max of the band's and the peak's against the continuous reference. Writes
   DIR/work_precision.png (error against speed).
6. ``gradient``: value and gradient of the mean smooth pressure band over a batch w.r.t. accumulator
   volume and precharge (:data:`~benchmarks.programs.GRADIENT_MODES`): reverse mode
   (``jax.value_and_grad``) checkpointed (default) and not (``checkpoint_every=-1``), forward mode (both
   parameters as tangents of one pass) with the W-matrix held constant (``Options.sensitivity =
   "w-method"``) and exact; each in a fresh process so that its peak RSS is its own: time against the
   forward pass of the same objective (called alternately), derivatives against the exact reverse-mode
   ones, memory from the compiled executable's memory analysis and from ``resource.getrusage``; and the
   compiled memory against the number of steps (durations of the scaling section).
7. ``scaling``: wall time against duration (fixed batch) and against batch (forward rows), log-log
   exponents.
8. ``layouts``: the forward cost against the number of cylinders (2 ... 12 axle lines), called in rotation.
9. ``roads``: road generation alone, ``vmap`` of ``road.iso8608_tracks`` over keys, each device its share.
10. ``float32``: params and road arrays cast to float32 (x64 stays on): speed, band error, and where the
   computation is promoted to float64 (from the jaxpr).

Accuracy everywhere but in the accuracy section is the max over the reference roads and corners of |band -
band_reference| (bar), bands taken like ``simulate``'s metric at 1 ms: max - min of the node pressure at t_k
= k dt, t_k >= 5 s; rows at another step (the default settings', the accuracy section's) are compared with
the continuous extremes, which their metrics approximate (the cubic between steps longer than 1 ms).

The run prints a table with every target of ``benchmarks/targets.toml`` and PASS/MISS, and writes
DIR/benchmark.json after every section. Its process runs with diffsusp's settings (``diffsusp.configure``:
float64, the XLA:CPU options, ``--devices`` CPU devices, which XLA fixes when JAX starts, so :func:`main`
applies them first) and without JAX's persistent compilation cache (:func:`compile_from_scratch`). The
full run's length follows the speeds it measures; ``--quick`` checks that every part runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import time

if __package__ in (None, ""):  # run as a script: the repository root holds the benchmarks package
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import diffsusp  # noqa: E402
from benchmarks import report  # noqa: E402
from benchmarks.programs import (  # noqa: E402
    DT_S, EDGE_MARGIN_S, FINE_DT_S, GRADIENT_MODES, ROAD_CLASS, SPEED_MPS, RoadsSimulated, diffrax_program, float_promotions, forward_program,
    make_road, objective, road_batch, road_keys, road_length_m, road_program, scenario_options, scenario_params,
    value_and_gradient, window_times)
from benchmarks.report import GB  # noqa: E402
from benchmarks.timing import (  # noqa: E402
    available_memory_bytes, fit_exponent, interleaved_calls, memory_stats, peak_rss_bytes, rotated_calls, speeds,
    time_program)
from diffsusp.io import batch  # noqa: E402
from diffsusp.setup import build
from diffsusp.core import reference_numpy, stepsize
from diffsusp.cli import check_out  # noqa: E402
from diffsusp.errors import EXIT_INPUT, EXIT_OK, ConfigError  # noqa: E402
from diffsusp.io.files import atomic_write, to_json, write_text  # noqa: E402
from diffsusp.units import BAR, LITRE  # noqa: E402
from diffsusp.core.simulate import simulate  # noqa: E402

SECTIONS = ("reference", "forward", "scipy", "diffrax", "accuracy", "gradient", "scaling", "layouts", "roads", "float32")
METHODS = ("rosenbrock", "rk4")
_RESULT_TAG = "BENCH-RESULT "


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
    accuracy_tolerances_bar: tuple = (1.0, 0.3, 0.1, 0.05, 0.01, 3e-3, 1e-3)  # diffsusp's step chosen from each
    accuracy_rtols: tuple = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9)  # the accuracy section's PID sweeps
    stiff_solver: str = "Kvaerno5"
    stiff_call_limit_s: float = 20.0  # a stiff call projected beyond this at diffrax_batch runs a smaller batch
    sweep_call_limit_s: float = 120.0  # a diffrax sweep stops after a call longer than this
    gradient_batch: int = 64
    scaling_batch: int = 64
    scaling_durations_s: tuple = (5.0, 10.0, 20.0, 40.0)
    layout_lines: tuple = (2, 4, 6, 12)  # axle lines of the layouts section's vehicles
    layout_batch: int = 1024
    layout_duration_s: float = 2.0
    road_batch: int = 1024
    float32_batch: int = 256
    scipy_duration_s: float = 0.0  # 0: the full duration
    sections: tuple = SECTIONS
    seed: int = 0
    quick: bool = False


QUICK = Settings(duration_s=2.0, batches=(1, 8), repeats=2, compile_repeats=1, reference_roads=1, diffrax_batch=8,
                 gradient_batch=8, scaling_batch=8, scaling_durations_s=(1.0, 2.0), road_batch=64, float32_batch=8,
                 layout_lines=(2, 3), layout_batch=8, layout_duration_s=1.0, accuracy_tolerances_bar=(0.3, 0.05, 0.01),
                 accuracy_rtols=(1e-3, 1e-5, 1e-7), quick=True)
DEFAULT_TOLERANCE_BAR = stepsize.TOLERANCE_BAR  # solver.dt_s = "auto"'s tolerance: the default settings' step


def band_error(bands, reference):
    """Max over roads and corners of |band - reference| (bar) for the roads both have; None if none."""
    per_road = road_errors(bands, reference)
    return None if per_road is None else float(np.max(per_road))


def road_errors(values, reference):
    """Max over corners of |value - reference| (bar) of each road both have, as a list; None if none."""
    if reference is None or values is None:
        return None
    n = min(len(values), len(reference))
    if n == 0:
        return None
    return np.max(np.abs(np.asarray(values)[:n] - np.asarray(reference)[:n]), axis=1).tolist()


# ------------------------------------------------------------------------------------------------ the run
class Run:
    """State of one benchmark run: settings, results (written after every section), cached forward rows."""

    def __init__(self, settings: Settings, out_dir, log=print):
        self.s = settings
        self.out_dir = out_dir
        self.log = log
        self.results = {"settings": dataclasses.asdict(settings), "sections": {}, "targets": []}
        self._forward = {}
        self.reference = None  # (n_roads, 4) reference bands, bar, from the 1 ms samples
        self.reference_by_duration = {}
        self.reference_fine = None  # {"band": .., "peak": ..} (n_roads, 4), bar: the continuous extremes
        self._steps = {}

    # --- output ---
    def save(self):
        self.results["targets"] = report.evaluate_targets(self.results, self.s)
        path = os.path.join(self.out_dir, "benchmark.json")
        write_text(path, to_json(self.results))
        return path

    def section(self, name, doc):
        doc["load_average_end"] = _loadavg()
        self.results["sections"][name] = doc
        self.save()

    # --- shared pieces ---
    def forward_row(self, method, n_devices, batch, duration_s=None, dtype=None, tag="forward", dt_s=DT_S,
                    peaks=False):
        """Compile and time the forward program at the step ``dt_s`` (cached on its arguments): one row of the
        forward table. ``band_error_bar`` is against the reference of the row's own sampling: the 1 ms samples
        at dt = 1 ms, else the continuous extremes (the metrics take the cubic between longer steps, and a
        shorter step samples more often); with ``peaks`` the row has the peaks' errors too."""
        D = self.s.duration_s if duration_s is None else duration_s
        key = (method, n_devices, batch, D, str(dtype), dt_s, peaks)
        if key in self._forward:
            return self._forward[key]
        prog = forward_program(D, method, n_devices, dtype, dt_s, peaks)
        params = scenario_params(D)
        if dtype is not None:
            params = jax.tree.map(lambda a: a.astype(dtype), params)
        args = prog.place((road_keys(batch, self.s.seed),), (params,))
        label = (f"{tag} {method:<10} {n_devices} device(s) batch {batch:5d} {D:g} s"
                 + (f" dt {dt_s * 1e3:.4g} ms" if dt_s != DT_S else "")
                 + (f" {np.dtype(dtype).name}" if dtype is not None else ""))
        timing, out, compiled = time_program(prog.fn, args, self.s.repeats, self.log, label, self.s.compile_repeats)
        bands, diverged = np.asarray(out["pressure_band_bar"], dtype=float), out["diverged_step"]
        fine = self.reference_fine if D == self.s.duration_s else None
        fine_band = band_error(bands, None if fine is None else fine["band"])
        row = {"method": method, "devices": n_devices, "batch": batch, "duration_s": D, "dt_s": dt_s,
               "steps": int(round(D / dt_s)), "dtype": "float64" if dtype is None else str(np.dtype(dtype)), **timing,
               **speeds(batch, D, timing["wall_s"]),
               "diverged": int(np.sum(np.asarray(diverged) >= 0)),
               "band_error_bar": band_error(bands, self.reference_by_duration.get(D)) if dt_s == DT_S else fine_band,
               "band_error_continuous_bar": fine_band,
               "band_FL_first_road_bar": float(bands[0, 0]),
               "_bands": bands, "_call": (compiled, args)}
        if peaks:
            pk = np.asarray(out["peak_pressure_bar"], dtype=float)
            per_road = [road_errors(bands, None if fine is None else fine["band"]),
                        road_errors(pk, None if fine is None else fine["peak"])]
            row.update(peak_error_bar=None if per_road[1] is None else max(per_road[1]), _peaks=pk)
            if per_road[0] is not None:
                row["road_errors_bar"] = [max(a, b) for a, b in zip(*per_road)]  # band and peak, each road
                row["error_bar"] = max(row["road_errors_bar"])
        self._forward[key] = row
        return row

    def step_choice(self, method, tolerance_bar):
        """diffsusp's step for ``method`` at ``tolerance_bar`` (a :class:`diffsusp.stepsize.StepChoice`), chosen
        on the reference roads as ``solver.dt_s = "auto"`` chooses it: the chooser capped below each step the
        stability check refuses (``diffsusp.setup.build.step_choice``). Cached per method and tolerance."""
        key = (method, tolerance_bar)
        if key not in self._steps:
            D = self.s.duration_s
            params, opts = scenario_params(D), scenario_options(D, method)
            wheels = road_batch(self.s.reference_roads, D, self.s.seed)
            t0 = time.perf_counter()
            choice = build.stable_choice(params, wheels, opts, tolerance_bar)
            self._steps[key] = choice
            self.log(f"      step for {method} at {tolerance_bar:g} bar: {choice.dt_s * 1e3:.4g} ms (pilot error "
                     f"{choice.error_bar:.2e} bar on {choice.trajectories} road(s), reference step "
                     f"{choice.reference_dt_s * 1e3:g} ms, {len(choice.trials)} step(s) tried; "
                     f"{time.perf_counter() - t0:.1f} s)")
        return self._steps[key]

    def device_counts(self):
        n = min(self.s.devices, len(jax.devices()))
        return (1,) if n <= 1 else (1, n)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _public(row):
    return {k: v for k, v in row.items() if not k.startswith("_")}


def _loadavg():
    try:
        return list(os.getloadavg())
    except OSError:
        return None


# ------------------------------------------------------------------------------------------------ sections
def section_reference(run: Run):
    """diffrax Tsit5 at rtol 1e-10 (and 1e-9, its uncertainty) on the first roads, for every duration used: the
    bands of the 1 ms samples (what the 1 ms rows' metrics sample), and the continuous extremes, the band and
    the whole run's peak from samples every FINE_DT_S refined between them (``programs.sampled_extremes``)."""
    s = run.s
    n = s.reference_roads
    rows = []
    for D in (s.duration_s,):
        fn = diffrax_program(D, adaptive=True, step_onto_knots=True, sample_dt_s=FINE_DT_S)
        keys, params = road_keys(n, s.seed), scenario_params(D)
        t0 = time.perf_counter()
        compiled = fn.lower(keys, params, jnp.asarray(1e-10)).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(keys, params, jnp.asarray(1e-10)))
        wall = time.perf_counter() - t0
        loose = jax.block_until_ready(compiled(keys, params, jnp.asarray(1e-9)))
        out, loose = ({k: np.asarray(v, float) for k, v in o.items()} for o in (out, loose))
        bands, steps = out["band_1ms_bar"], out["steps"]
        run.reference_by_duration[D] = bands
        if D == s.duration_s:
            run.reference = bands
            run.reference_fine = {"band": out["band_bar"], "peak": out["peak_bar"]}
        row = {"duration_s": D, "roads": n, "solver": "diffrax Tsit5, PID rtol = atol = 1e-10 (scaled state), "
               f"steps onto the road knots, restarts {EDGE_MARGIN_S * 1e9:g} ns past the impact edges", "compile_total_s": compile_s, "wall_s": wall,
               "steps_per_road": steps.astype(int).tolist(), "bands_bar": bands.tolist(),
               "uncertainty_bar": float(np.max(np.abs(bands - loose["band_1ms_bar"]))),
               "fine_dt_s": FINE_DT_S, "bands_continuous_bar": out["band_bar"].tolist(),
               "peaks_bar": out["peak_bar"].tolist(),
               "uncertainty_continuous_bar": float(max(np.max(np.abs(out[k] - loose[k])) for k in ("band_bar", "peak_bar"))),
               "sampling_1ms_bar": float(np.max(np.abs(out["band_bar"] - bands)))}
        rows.append(row)
        run.log(f"      reference {D:g} s, {n} road(s): compile {compile_s:.1f} s, run {wall:.1f} s, "
                f"{int(np.mean(steps))} steps per road, band FL of road 0 {bands[0, 0]:.4f} bar, "
                f"|rtol 1e-10 - rtol 1e-9| = {row['uncertainty_bar']:.2e} bar; continuous band and peak "
                f"(every {FINE_DT_S * 1e3:g} ms, refined): uncertainty {row['uncertainty_continuous_bar']:.2e} bar, "
                f"the 1 ms samples' band off it by up to {row['sampling_1ms_bar']:.2e} bar")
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
                        f"s per wall s, band error {report.error_text(r['band_error_bar'])}, {r['diverged']} diverged")
        run.section("forward", {"rows": rows})
    run.section("forward", {"rows": rows, "default_rows": _default_rows(run)})


def _default_rows(run: Run):
    """The default settings' rows: rosenbrock at the step chosen for DEFAULT_TOLERANCE_BAR, at the largest batch
    on each device count, each beside the 1 ms row of the same batch and devices, the two called in rotation
    for their ratio (``default_over_1ms``)."""
    s = run.s
    b = max(s.batches)
    if "rosenbrock" not in s.methods:
        return []
    choice = run.step_choice("rosenbrock", DEFAULT_TOLERANCE_BAR)
    out = []
    for nd in run.device_counts():
        if b % nd:
            continue
        ms = run.forward_row("rosenbrock", nd, b)
        row = run.forward_row("rosenbrock", nd, b, dt_s=choice.dt_s, peaks=True, tag="forward default")
        walls = rotated_calls([row["_call"], ms["_call"]], s.repeats)
        ratio = statistics.median(x / y for x, y in zip(walls[1], walls[0]))
        out.append({**_public(row), "settings": "default", "tolerance_bar": DEFAULT_TOLERANCE_BAR,
                    "pilot_error_bar": choice.error_bar, "default_over_1ms": ratio,
                    "rotated_walls_s": walls[0], "rotated_walls_1ms_s": walls[1]})
        run.log(f"        -> default settings (step {choice.dt_s * 1e3:.4g} ms for {DEFAULT_TOLERANCE_BAR:g} bar): "
                f"{row['sim_s_per_wall_s']:.1f} simulated s per wall s, {ratio:.2f}x the 1 ms row's speed (median of "
                f"{s.repeats} pairs in rotation); band and peak error {report.error_text(row.get('error_bar'))}")
    return out


def section_scipy(run: Run):
    try:
        from scipy.integrate import solve_ivp
    except ImportError:
        run.section("scipy", {"skipped": "scipy is not installed"})
        return
    D = run.s.scipy_duration_s or run.s.duration_s
    params = scenario_params(D)
    opts = scenario_options(D)
    wheel = make_road(jax.random.fold_in(jax.random.PRNGKey(run.s.seed), 0), D)
    f = reference_numpy.ScaledRHS(params, wheel, opts.groups)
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
            f"{report.error_text(row['band_error_bar'])}")
    run.section("scipy", {"rows": [row]})


def section_diffrax(run: Run):
    """diffrax's Tsit5 on the same right-hand side: the PID controller over a sweep of tolerances (loose to
    tight, stopping at the first as accurate as the most accurate diffsusp method, since tighter ones are
    only slower) and the constant 1 ms step; diffsusp's methods at the same batch on one device beside
    them. :func:`~benchmarks.report.diffrax_at_equal_accuracy` reads diffrax's speed at each diffsusp
    method's accuracy."""
    if importlib.util.find_spec("diffrax") is None:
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
                f"{report.error_text(r['band_error_bar'])}")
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
    # after the warm-up calls above), so that a drift of a shared machine's speed falls on all of them alike.
    ds_rows = [dict(r) for r in ds_full]
    run.log(f"      {s.repeats} rounds of the {len(rows)} diffrax and {len(ds_rows)} diffsusp programs in rotation")
    walls = rotated_calls([r["_call"] for r in rows + ds_rows], s.repeats)
    for r, w in zip(rows + ds_rows, walls):
        wall = statistics.median(w)
        r.update({"wall_s": wall, "walls_s": w, "timed": "in rotation", **speeds(b, D, wall)})
    for name, r in [(r["method"], r) for r in rows] + [("diffsusp " + r["method"], r) for r in ds_rows]:
        run.log(f"        {name}: {r['sim_s_per_wall_s']:.1f} simulated s per wall s in rotation")
    run.section("diffrax", {"rows": [_public(r) for r in rows], "diffsusp_same_batch": [_public(r) for r in ds_rows]})


def _errors_of(out, n_roads, reference_fine):
    """The band and peak errors (bar) of a fine diffrax output against the continuous reference, over its
    first ``n_roads`` roads: (band, peak, their max), None where there is no reference."""
    if reference_fine is None:
        return None, None, None
    band = band_error(np.asarray(out["band_bar"], float)[:n_roads], reference_fine["band"])
    peak = band_error(np.asarray(out["peak_bar"], float)[:n_roads], reference_fine["peak"])
    return band, peak, max(band, peak)


def _stiff_batch(run: Run, fn, args_of, rtol):
    """The stiff solver's batch: the accuracy section's diffrax batch, unless a probe call (at a batch of 8,
    the loosest tolerance) projects a call of it beyond ``stiff_call_limit_s``; then the largest halving
    whose projection fits, at least the probe's (which holds the reference roads). Returns (batch, probe
    seconds per trajectory, the probe's executable and timing where the batch is the probe's, else None)."""
    s = run.s
    probe = min(s.diffrax_batch, max(8, s.reference_roads))
    timing, _, compiled = time_program(fn, args_of(probe, rtol), 0, run.log,
                                       f"accuracy diffrax {s.stiff_solver} probe rtol {rtol:.0e}, batch {probe}")
    per = timing["warmup_s"] / probe
    b = s.diffrax_batch
    while b > probe and per * b > s.stiff_call_limit_s:
        b //= 2
    b = max(b, probe)
    return b, per, (compiled, timing) if b == probe else None


def section_accuracy(run: Run):
    """Time to accuracy (issue item 5): diffsusp's step chosen for each tolerance (``stepsize.choose_step`` on
    the reference roads, capped below the steps the stability check refuses), its forward program at that
    step; diffrax's Tsit5 and a stiff solver over PID tolerances (loose to tight, up to the first as accurate
    as the most accurate diffsusp row), saving every 1 ms of the whole run, the extremes refined between the
    samples (saving every 0.25 ms, as the reference does, would cost diffrax 1.8x its time for sampling
    errors far below its own); all at the diffrax batch on one device, their errors (the band's and the
    peak's) against the continuous reference, and every program timed in rotation. Writes
    DIR/work_precision.png."""
    if importlib.util.find_spec("diffrax") is None:
        run.section("accuracy", {"skipped": "diffrax is not installed"})
        return
    s = run.s
    if run.reference_fine is None:
        run.log("      the accuracy section compares with the continuous reference: the reference section first")
        section_reference(run)
    D, b, n_ref = s.duration_s, s.diffrax_batch, s.reference_roads
    params = scenario_params(D)
    rows = []
    for method in s.methods:  # every step first: one pilot program per method
        for tol in s.accuracy_tolerances_bar:
            run.step_choice(method, tol)
    for method in s.methods:
        for tol in s.accuracy_tolerances_bar:
            choice = run.step_choice(method, tol)
            r = run.forward_row(method, 1, b, dt_s=choice.dt_s, peaks=True, tag="accuracy")
            rows.append({"method": "diffsusp " + method, "solver": "diffsusp " + method, "tolerance_bar": tol,
                         "rtol": None, "dt_s": choice.dt_s, "steps": r["steps"], "pilot_error_bar": choice.error_bar,
                         "band_error_bar": r["band_error_continuous_bar"], "peak_error_bar": r.get("peak_error_bar"),
                         "error_bar": r.get("error_bar"), "road_errors_bar": r.get("road_errors_bar"),
                         "devices": 1, "batch": b, "duration_s": D, "compile_total_s": r["compile_total_s"],
                         "diverged": r["diverged"], "_call": r["_call"]})
            run.log(f"        -> diffsusp {method} at {tol:g} bar: dt {choice.dt_s * 1e3:.4g} ms, band error "
                    f"{report.error_text(rows[-1]['band_error_bar'])}, peak error {report.error_text(r.get('peak_error_bar'))}")
    goal = min((r["error_bar"] for r in rows if r["error_bar"] is not None), default=None)

    def sweep(solver, batch_size, built=None, note=""):
        fn = stiff if solver == s.stiff_solver else diffrax_program(D, True, solver=solver, sample_dt_s=DT_S)
        compiled, first = built or (None, None)
        for rtol in sorted(s.accuracy_rtols, reverse=True):
            args = (road_keys(batch_size, s.seed), params, jnp.asarray(rtol))
            timing, out, compiled = time_program(fn, args, 0, run.log, f"accuracy diffrax {solver} rtol {rtol:.0e}, "
                                                 f"batch {batch_size}", compiled=compiled)
            if first is None:
                first = timing
            else:  # one program for every tolerance (rtol is an argument): its compilation is the first row's
                timing.update({k: first[k] for k in ("trace_lower_s", "compile_s", "compile_totals_s", "compile_total_s")})
            band, peak, err = _errors_of(out, n_ref, run.reference_fine)
            steps = np.asarray(out["steps"])
            rows.append({"method": "diffrax " + solver, "solver": "diffrax " + solver, "tolerance_bar": None,
                         "rtol": rtol, "dt_s": None, "steps": float(np.mean(steps)), "max_steps": int(np.max(steps)),
                         "band_error_bar": band, "peak_error_bar": peak, "error_bar": err, "devices": 1,
                         "batch": batch_size, "duration_s": D, **{k: timing[k] for k in ("compile_total_s", "warmup_s")},
                         "note": note, "_call": (compiled, args)})
            run.log(f"        -> {np.mean(steps):.0f} steps (at most {int(np.max(steps))}), band error "
                    f"{report.error_text(band)}, peak error {report.error_text(peak)}")
            if goal is not None and err is not None and err <= goal:
                break
            if timing["warmup_s"] > s.sweep_call_limit_s:
                rows[-1]["note"] = (note + "; " if note else "") + (f"sweep stopped: a call took {timing['warmup_s']:.0f} "
                                                                    f"s (> {s.sweep_call_limit_s:g} s)")
                run.log(f"        -> {rows[-1]['note']}")
                break

    stiff = diffrax_program(D, True, solver=s.stiff_solver, sample_dt_s=DT_S)
    sweep("Tsit5", b)
    loosest = max(s.accuracy_rtols)
    sb, per, probe = _stiff_batch(run, stiff, lambda n, rtol: (road_keys(n, s.seed), params, jnp.asarray(rtol)), loosest)
    note = "" if sb == b else (f"batch {sb}, not {b}: a call at batch {b} would take about {per * b:.0f} s at rtol "
                               f"{loosest:.0e} (probe); speed per trajectory at batch {sb}")
    if note:
        run.log(f"      {s.stiff_solver}: {note}")
    sweep(s.stiff_solver, sb, built=probe, note=note)
    # Every program of the section once a round, so that a drift of the host's speed falls on all alike.
    # (diffsusp's rows of one step share a forward row, its call among them once)
    calls = list({id(r["_call"]): r["_call"] for r in rows}.items())
    run.log(f"      {s.repeats} rounds of the section's {len(calls)} programs in rotation ...")
    walls = dict(zip((k for k, _ in calls), rotated_calls([c for _, c in calls], s.repeats)))
    for r in rows:
        w = walls[id(r["_call"])]
        r.update({"wall_s": statistics.median(w), "walls_s": w, "timed": "in rotation",
                  **speeds(r["batch"], D, statistics.median(w))})
        what = f"{r['tolerance_bar']:g} bar" if r["rtol"] is None else f"rtol {r['rtol']:.0e}"
        run.log(f"        {r['method']} {what}: {r['sim_s_per_wall_s']:.1f} simulated s per wall s, error "
                f"{report.error_text(r['error_bar'])}")
    doc = {"batch": b, "devices": 1, "duration_s": D, "reference_roads": n_ref, "fine_dt_s": FINE_DT_S, "stiff_solver": s.stiff_solver,
           "stiff_batch": sb, "rows": [_public(r) for r in rows]}
    doc["figure"] = work_precision_figure(doc, os.path.join(run.out_dir, "work_precision.png"))
    run.section("accuracy", doc)


def work_precision_figure(doc, path):
    """Error (bar) against simulated seconds per wall second, both logarithmic, one line with markers per
    solver, diffsusp's points labelled with their tolerance: written to ``path`` (PNG); its file name."""
    from diffsusp.io.plots import figure

    fig, ax = figure(7.5, 5.0)
    markers = dict(zip(("diffsusp rosenbrock", "diffsusp rk4", "diffrax Tsit5"), "osD"))
    for solver in dict.fromkeys(r["solver"] for r in doc["rows"]):
        pts = [r for r in doc["rows"] if r["solver"] == solver and r.get("error_bar") is not None]
        if not pts:
            continue
        # diffsusp's tolerances that chose one step share a point and its label
        merged = {}
        for r in pts:
            key = r["dt_s"] if r.get("tolerance_bar") is not None else id(r)
            merged.setdefault(key, (r, []))[1].append(r.get("tolerance_bar"))
        pts = sorted(merged.values(), key=lambda p: p[0]["sim_s_per_wall_s"])
        # an error of 0 (below rounding) is drawn at 1e-12 bar, the floor of the log axis
        err = [max(r["error_bar"], 1e-12) for r, _ in pts]
        first = pts[0][0]
        label = solver + (f" (batch {first['batch']})" if first["batch"] != doc["batch"] else "")
        ax.plot([r["sim_s_per_wall_s"] for r, _ in pts], err, marker=markers.get(solver, "^"), label=label)
        for (r, tols), e in zip(pts, err):
            if tols[0] is not None:
                ax.annotate(", ".join(f"{t:g}" for t in tols), (r["sim_s_per_wall_s"], e), textcoords="offset points",
                            xytext=(4, 4), fontsize=7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("speed [simulated s / wall s]")
    ax.set_ylabel("error: max of band and peak error [bar]")
    ax.set_title(f"Work-precision: batch {doc['batch']} x {doc['duration_s']:g} s, ISO 8608 class {ROAD_CLASS} roads at "
                 f"{SPEED_MPS * 3.6:g} km/h, {doc['devices']} device\nerrors over {doc['reference_roads']} "
                 "reference road(s); labels: diffsusp's tolerance [bar]", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120), "wb")
    return os.path.basename(path)


def _compile_gradient(duration_s, batch, mode, checkpoint, sensitivity, seed, dt_s=DT_S):
    """(compiled value and gradient, its args, timing and memory dict, the objective) of the sizing objective."""
    J, opts = objective(duration_s, checkpoint, sensitivity, dt_s)
    args = (jnp.asarray(0.75e-3), jnp.asarray(30.0 * BAR), road_keys(batch, seed))
    t0 = time.perf_counter()
    lowered = jax.jit(value_and_gradient(J, mode)).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    info = {"duration_s": duration_s, "batch": batch, "mode": mode, "checkpoint": checkpoint,
            "sensitivity": sensitivity, "dt_s": dt_s, "n_steps": opts.n_steps, "grad_trace_lower_s": t1 - t0,
            "grad_compile_s": t2 - t1, "grad_compile_total_s": t2 - t0, "grad_memory": memory_stats(compiled)}
    return compiled, args, info, J


def _gradient_worker(spec):
    """In a fresh process (so that the peak RSS is this configuration's own): compile and time the value
    and gradient (spec['mode'], 'reverse' or 'forward') and the forward pass of the objective at
    spec['duration_s'], called alternately, then compile (only, for the memory analysis) the gradient at each
    of spec['memory_durations_s']. Returns {"timed": .., "memory": [..]}."""
    D, b, seed = spec["duration_s"], spec["batch"], spec["seed"]
    how = (spec["mode"], spec["checkpoint"], spec["sensitivity"])
    compiled, args, out, J = _compile_gradient(D, b, *how, seed, spec.get("dt_s", DT_S))
    out["label"] = spec["label"]
    need = (out["grad_memory"] or {}).get("peak_bytes", 0)
    avail = available_memory_bytes()
    if avail is not None and need > 0.5 * avail:
        out["not_run"] = f"needs {need / GB:.1f} GB by the memory analysis, {avail / GB:.1f} GB available: not executed"
    else:
        t = time.perf_counter()
        value, grads = jax.block_until_ready(compiled(*args))
        out["grad_warmup_s"] = time.perf_counter() - t
        t = time.perf_counter()
        fc = jax.jit(J).lower(*args).compile()
        out["forward_compile_total_s"] = time.perf_counter() - t
        out["forward_memory"] = memory_stats(fc)
        jax.block_until_ready(fc(*args))
        (out["grad_wall_s"], out["grad_walls_s"], out["forward_wall_s"], out["forward_walls_s"],
         out["grad_over_forward"]) = interleaved_calls(compiled, fc, args, spec["repeats"])
        out["rss_peak_bytes"] = peak_rss_bytes()
        out.update(value_bar=float(value), dJ_dvolume_bar_per_L=float(grads[0]) * LITRE,
                   dJ_dprecharge_bar_per_bar=float(grads[1]) * BAR)
    del compiled
    memory = []
    keep = ("duration_s", "n_steps", "mode", "checkpoint", "sensitivity", "grad_compile_total_s", "grad_memory")
    for d in spec["memory_durations_s"]:
        if d == D:
            memory.append({k: out[k] for k in keep} | {"label": spec["label"]})
            continue
        _, _, info, _ = _compile_gradient(d, b, *how, seed, spec.get("dt_s", DT_S))
        memory.append({k: info[k] for k in keep} | {"label": spec["label"]})
    return {"timed": out, "memory": memory}


def run_worker(spec, log):
    """Run :func:`_gradient_worker` in a child process (same interpreter and XLA flags); its dict."""
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", json.dumps(spec)]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in proc.stdout.splitlines():
        if line.startswith(_RESULT_TAG):
            return json.loads(line[len(_RESULT_TAG):])
    tail = " | ".join(proc.stderr.strip().splitlines()[-5:])
    log(f"      worker failed (exit {proc.returncode}): {tail}")
    return {"timed": {"error": f"exit {proc.returncode}: {tail}", "label": spec["label"], "mode": spec["mode"],
                      "sensitivity": spec["sensitivity"], "checkpoint": spec["checkpoint"],
                      "batch": spec["batch"], "duration_s": spec["duration_s"]}, "memory": []}


def _gradient_differences(rows):
    """Add to each executed row the largest relative difference of its two derivatives from those of
    :func:`~benchmarks.report.exact_gradient_row`."""
    exact = report.exact_gradient_row(rows) or None
    for r in rows:
        if exact is None or "grad_wall_s" not in r:
            continue
        keys = ("dJ_dvolume_bar_per_L", "dJ_dprecharge_bar_per_bar")
        r["grad_rel_diff"] = max(abs(r[k] - exact[k]) / max(abs(exact[k]), 1e-300) for k in keys)


def section_gradient(run: Run):
    s = run.s
    rows, scaling = [], []
    durations = sorted(set(s.scaling_durations_s) | {s.duration_s})
    # Every mode at the 1 ms step, then forward mode with W held at the step chosen for the default tolerance
    # (what a sizing study with solver.dt_s = "auto" differentiates; its memory is the 1 ms row's).
    chosen = run.step_choice("rosenbrock", stepsize.TOLERANCE_BAR).dt_s
    modes = [m + (DT_S,) for m in GRADIENT_MODES]
    modes.append((f"forward, W held, chosen step {chosen * 1e3:.4g} ms", "forward", True, "w-method", chosen))
    for label, mode, checkpoint, sensitivity, dt in modes:
        # the memory scaling of every mode but the exact forward one (its memory is the held-W one's)
        mem_d = durations if (mode, sensitivity) != ("forward", "exact") and dt == DT_S else [s.duration_s]
        spec = {"label": label, "mode": mode, "checkpoint": checkpoint, "sensitivity": sensitivity,
                "duration_s": s.duration_s, "batch": s.gradient_batch, "repeats": s.repeats, "seed": s.seed,
                "memory_durations_s": mem_d, "dt_s": dt}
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


def _rotated_fit(run: Run, rows, x_key):
    """Exponent of wall time in ``x_key`` from the rows' programs called in rotation (``rotated_calls``,
    ``repeats`` rounds, the median per row; stored in each row as ``rotated_wall_s``)."""
    walls = rotated_calls([r["_call"] for r in rows], run.s.repeats)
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
                if k[0] == "rosenbrock" and k[1] == n_dev and k[3] == s.duration_s and k[4] == "None"
                and k[5] == DT_S and not k[6]]

    # the forward rows on all devices, else on one (quick runs have a single batch on all devices)
    brows = next((rows_ for rows_ in (batch_rows(nd), batch_rows(1)) if len(rows_) >= 2), [])
    big = [r for r in brows if r["batch"] >= report.target("batch_exponent")["from_batch"]]  # the target's range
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


def layout_vehicle(n_lines, duration_s):
    """The layouts section's vehicle: N lines 1.5 m apart, track 1.8 m, 17 t per suspension (the seed's load),
    inertias of a uniform 3 m wide deck as long as the lines span plus 1.5 m, the 3-point support."""
    mass = 2 * n_lines * 17e3
    x = 1.5 * ((n_lines - 1) / 2 - np.arange(n_lines))
    f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
    params = diffsusp.replace(scenario_params(duration_s), vehicle__axle_x_m=f(x), vehicle__track_m=f(1.8),
                              vehicle__sprung_mass_kg=f(mass), vehicle__roll_inertia_kgm2=f(mass * 3.0**2 / 12),
                              vehicle__pitch_inertia_kgm2=f(mass * (1.5 * n_lines) ** 2 / 12))
    return params, scenario_options(duration_s, groups=diffsusp.three_point(n_lines))


def section_layouts(run: Run):
    """Forward cost per trajectory against the number of cylinders (2, 4, 6, 12 axle lines at batch 1024),
    the programs called in rotation; and, for the largest layout, its scaled block (``Options.block``)
    against the four-cylinder block of 128 called alternately."""
    s = run.s
    nd = max(run.device_counts())
    D, B = s.layout_duration_s, s.layout_batch
    rows, calls = [], []
    for n_lines in s.layout_lines:
        params, opts = layout_vehicle(n_lines, D)
        prog = batch.program(RoadsSimulated(D), opts, jax.devices()[:nd])
        args = prog.place((road_keys(B, s.seed),), (params,))
        timing, out, compiled = time_program(prog.fn, args, 1, run.log, f"layouts {n_lines:2d} lines batch {B} {D:g} s")
        rows.append({"lines": n_lines, "cylinders": 2 * n_lines, "block": opts.block, "batch": B, "duration_s": D,
                     "compile_total_s": timing["compile_total_s"],
                     "diverged": int(np.sum(np.asarray(out["diverged_step"]) >= 0))})
        calls.append((compiled, args))
    run.log(f"      layouts: {len(calls)} programs called in rotation, {s.repeats} rounds ...")
    for row, walls in zip(rows, rotated_calls(calls, s.repeats)):
        row["wall_s"] = statistics.median(walls)
        row["walls_s"] = walls
        row["us_per_trajectory_step"] = 1e6 * row["wall_s"] / (B * D / DT_S)
        run.log(f"        {row['lines']:2d} lines ({row['cylinders']:2d} cylinders, block {row['block']}): "
                f"{row['us_per_trajectory_step']:.2f} us a trajectory-step")
    doc = {"devices": nd, "rows": rows}
    if len(rows) >= 2:
        doc["cylinder_exponent"] = fit_exponent([r["cylinders"] for r in rows], [r["wall_s"] for r in rows])
        run.log(f"        -> cost ~ cylinders^{doc['cylinder_exponent']:.2f}")
    params, opts = layout_vehicle(s.layout_lines[-1], D)
    # the unscaled block: batch_block trajectories whatever the state (Options.block divides by entries / 20)
    fixed = dataclasses.replace(opts, batch_block=opts.batch_block * opts.n_cylinders * 5 // 20)
    if fixed.block != opts.block:
        progs = [batch.program(RoadsSimulated(D), o, jax.devices()[:nd]) for o in (opts, fixed)]
        args = progs[0].place((road_keys(B, s.seed),), (params,))
        fns = [time_program(p.fn, args, 0)[2] for p in progs]
        scaled_s, _, fixed_s, _, ratio = interleaved_calls(fns[0], fns[1], args, s.repeats)
        doc["block_comparison"] = {"lines": s.layout_lines[-1], "scaled_block": opts.block, "fixed_block": fixed.block,
                                   "scaled_wall_s": scaled_s, "fixed_wall_s": fixed_s, "scaled_over_fixed": ratio}
        run.log(f"        {s.layout_lines[-1]} lines: block {opts.block} over block {fixed.block}: {ratio:.3f} "
                f"(median of {s.repeats} alternated pairs)")
    run.section("layouts", doc)


def section_roads(run: Run):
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


def section_float32(run: Run):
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
                 "diffrax": section_diffrax, "accuracy": section_accuracy, "gradient": section_gradient, "scaling": section_scaling,
                 "layouts": section_layouts,
                 "roads": section_roads, "float32": section_float32}


# ----------------------------------------------------------------------------------------------- entry
def compile_from_scratch():
    """Turn JAX's persistent compilation cache off in this process: with a user's ``JAX_COMPILATION_CACHE_DIR``
    a compile time would read the load of a cached executable. JAX decides whether to use the cache once a
    process, at its first compilation, so this must come first: ``run`` and the gradient workers start with it
    (a process that compiled before calling ``run``, as the tests do, keeps its earlier choice)."""
    jax.config.update("jax_enable_compilation_cache", False)


def run(settings: Settings, out_dir="results/benchmark", log=print):
    """Run the selected sections in order, saving benchmark.json after each; returns the results dict.

    The process should run with diffsusp's settings (``diffsusp.configure``, as :func:`main` does)."""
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
    r.results["targets"] = report.evaluate_targets(r.results, settings)
    text = report.report(r.results)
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
    if args.tolerances:
        changes["accuracy_tolerances_bar"] = tuple(args.tolerances)
    if args.rtols:
        changes["accuracy_rtols"] = tuple(args.rtols)
    if args.accuracy_batch:
        changes["diffrax_batch"] = args.accuracy_batch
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
    check_out(args.out)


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
    p.add_argument("--tolerances", type=float, nargs="+", metavar="BAR", default=None,
                   help="the accuracy section's tolerances of diffsusp's chosen step, bar (default 1 0.3 0.1 0.05 0.01 "
                        "3e-3 1e-3)")
    p.add_argument("--rtols", type=float, nargs="+", metavar="R", default=None,
                   help="the accuracy section's diffrax rtols (default 1e-3 .. 1e-9)")
    p.add_argument("--accuracy-batch", type=int, metavar="B", default=None,
                   help="batch of the diffrax and accuracy sections (default 256)")


def main(argv=None) -> int:
    """``python benchmarks/benchmark.py [options]``; with ``--worker SPEC`` one gradient configuration (the
    run's child process). Returns the exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--worker"]:  # XLA_FLAGS, and with them the device count, come from the parent
        diffsusp.configure()
        compile_from_scratch()
        print(_RESULT_TAG + json.dumps(_gradient_worker(json.loads(argv[1])), default=_json_default), flush=True)
        return EXIT_OK
    p = argparse.ArgumentParser(prog="python benchmarks/benchmark.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        validate(args)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_INPUT
    diffsusp.configure(cpu_devices=args.devices)
    run(settings_from_args(args), args.out)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
