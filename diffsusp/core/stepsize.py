"""The integration step chosen from a tolerance on the pressure metrics (docs/model.md section 6).

:func:`choose_step` runs a pilot: the given roads and designs, each a call of one compiled single-run
program whose step is an argument (:func:`diffsusp.simulate.simulate_at`), at a reference step and then at
growing steps on a ladder. The error of a step is the largest difference, over the pilot's trajectories and
cylinders, of its pressure band and peak from the reference's, plus the reference's own error (estimated by
step doubling with the method's order). The chosen step is the largest of the ladder such that it and every
smaller one keep that error within ``SAFETY`` times the tolerance (the margin is for the roads and designs
the pilot did not see); a step that diverges, or whose error grows much faster than the method's order
predicts from the step below (the onset of an instability, :data:`GROWTH`), fails. With a stability margin
(an explicit method under solver.method = "auto") the ladder goes on past the tolerance, for stability
only, until it is that factor above the largest step it may choose, and the chosen step stays that factor
inside the first unstable one. Every step of the ladder divides the run and lands on
the impact's edges, so a rectangular pulse acts on whole steps. docs/model.md says why this mechanism and
what it measured.

One step per program: a study chooses once, with its whole range of designs and roads in the pilot, so
that its designs share one compiled program and its objective stays smooth.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .integrate import ORDER
from .model import as_float32
from .params import Options, Params
from .road import WheelInput
from ..runtime import kept_jit, precompile_in_background, usable_cores

TOLERANCE_BAR = 0.05  # the default: a band is read to about 0.1 bar
SAFETY = 0.5  # the pilot's error must stay within this fraction of the tolerance
METRICS = ("pressure_band_bar", "peak_pressure_bar")  # the metrics the tolerance is on
# The pilot's reference run reports it too: the throttles' stiffness on the road, for an explicit method's cap.
FLOW = "peak_accumulator_flow_L_per_min"
REFERENCE_DT_S = 1.0e-3  # the reference step, halved (at most twice) while its own error exceeds a tenth
# of the tolerance
REFERENCE_HALVINGS = 2
# The share of the tolerance float32's rounding may take at the chosen step (float32_difference), as the
# reference's own error may: a Monte-Carlo study then runs its roads in float32 (montecarlo.arithmetic = "auto").
ROUNDING_SHARE = 0.1
LADDER_RATIO = 2.0 ** 0.25  # successive steps tried grow by at least this factor
# A step whose error grows more than this factor beyond the method's order from the step below it is past
# the onset of an instability (RK4 near its limit: 4e-4 -> 0.14 bar for a 21 % larger step): it fails.
GROWTH = 4.0
MAX_DT_S = 0.02  # no step beyond this is tried (50 Hz: the road and wheel-hop content needs more)
# A pilot's program holds a run's outputs (choose_step's outputs) only where its trace, a sample at every finest
# step, holds at most this many steps x cylinders (about 56 bytes each), since every pilot run writes that
# buffer: the default vehicle's 20 s at 0.25 ms (320 000) gains its first call the run's compile; the 6-line
# module's 20 s (960 000) took as long either way (docs/performance.md).
OUTPUT_SAMPLES = 500_000


class StepChoice(NamedTuple):
    dt_s: float  # the chosen step, s
    error_bar: float  # the pilot's estimate of the band and peak error at dt_s, bar
    tolerance_bar: float
    reference_dt_s: float
    reference_error_bar: float  # the reference's own estimated error, bar
    trials: tuple  # ((dt_s, error_bar), ...) of the ladder, ascending; inf where the run diverged
    trajectories: int  # runs in the pilot
    method: str = "rosenbrock"  # the method the step is for
    why: str = ""  # where the method was chosen too (solver.method = "auto"): why this one, in a sentence
    methods: tuple = ()  # and then ((method, dt_s or None, error_bar or None, cost, note), ...) of each candidate
    # Each cylinder's peak flow through its accumulator's throttle, L/min, the largest of the pilot's runs at the
    # reference step (() where unknown)
    peak_flow_L_per_min: tuple = ()
    # The finest step of the pilot's program where it records a run's outputs (choose_step's outputs): a run at
    # the chosen step calls that program (program_options); 0 where the program returns the pilot's metrics alone
    program_dt_s: float = 0.0
    # The pilot's band and peak difference between float32 and float64 runs at dt_s, bar (float32_difference;
    # inf where one diverged), where a Monte-Carlo study asked (montecarlo.arithmetic = "auto"); None: not run
    float32_difference_bar: Optional[float] = None

    @classmethod
    def read(cls, path: Optional[str]) -> Optional["StepChoice"]:
        """The choice kept in ``path`` (:meth:`write`); None where there is none or it is unreadable (the pilot
        then runs again and rewrites it)."""
        import json
        import os

        if path is None or not os.path.exists(path):
            return None
        try:
            with open(path, encoding="utf-8") as f:
                doc = json.load(f)  # Python's json reads back the Infinity of a diverged trial
            return cls(**{**doc, "trials": tuple(tuple(map(float, t)) for t in doc["trials"]),
                          "peak_flow_L_per_min": tuple(doc.get("peak_flow_L_per_min", ())),
                          "methods": tuple(tuple(m) for m in doc.get("methods", ()))})
        except (OSError, ValueError, TypeError):
            return None

    def write(self, path: Optional[str]) -> None:
        """Keep the choice in ``path`` as JSON, atomically (a reader never sees half a file); a folder that
        cannot be written, or no path, keeps nothing, silently (the compilation cache already said so)."""
        import json
        import os

        if path is None:
            return
        tmp = f"{path}.{os.getpid()}.tmp"
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(self._asdict(), f)
            os.replace(tmp, path)
        except OSError:
            if os.path.exists(tmp):
                os.remove(tmp)

    def summary(self) -> dict:
        """The choice for summary.json: the step, its error estimate and how it was found."""
        out = {"dt_s": self.dt_s, "method": self.method, "error_bar": self.error_bar,
               "tolerance_bar": self.tolerance_bar, "reference_dt_s": self.reference_dt_s,
               "reference_error_bar": self.reference_error_bar, "pilot_trajectories": self.trajectories,
               "trials": [{"dt_s": h, "error_bar": (e if math.isfinite(e) else None)} for h, e in self.trials]}
        if self.float32_difference_bar is not None:
            out["float32_difference_bar"] = self.float32_difference_bar
        if self.peak_flow_L_per_min:
            out["pilot_peak_accumulator_flow_L_per_min"] = list(self.peak_flow_L_per_min)
        if self.why:
            out["method_chosen"] = {"why": self.why, "candidates": [
                {"method": m, "dt_s": h, "error_bar": e, "cost_s_per_simulated_s": c, "note": n}
                for m, h, e, c, n in self.methods]}
        return out


def impact_edges(params: Params, duration_s: float) -> np.ndarray:
    """The instants inside the run at which a rectangular impact pulse switches (none for a smooth pulse or
    no force), for every trajectory's impact."""
    imp = params.impact
    force, rise = np.ravel(np.asarray(imp.force_N, float)), np.ravel(np.asarray(imp.rise_s, float))
    if not np.any(force != 0) or np.all(rise > 0):
        return np.zeros(0)
    t0 = np.ravel(np.asarray(imp.time_s, float))
    edges = np.unique(np.concatenate([t0, t0 + np.ravel(np.asarray(imp.duration_s, float))]))
    return edges[(edges > 0) & (edges < duration_s)]


def lattice(duration_s: float, edges=(), lo: float = 1e-5, hi: float = MAX_DT_S) -> np.ndarray:
    """The steps ``duration / n`` in [lo, hi] on which every edge falls on a step boundary (within 1e-9 of a
    step), ascending."""
    n = np.arange(max(1, math.ceil(duration_s / hi - 1e-9)), math.floor(duration_s / lo + 1e-9) + 1)
    for edge in np.unique(np.asarray(edges, float)):  # an edge at a time on the survivors: fewer each time
        k = edge * n / duration_s  # the steps from the start to the edge
        n = n[np.abs(k - np.round(k)) < 1e-6]
    return np.sort(duration_s / n)


def _ladder(steps: np.ndarray, start: float) -> list:
    """From ``start`` up, the steps of the lattice that grow by at least :data:`LADDER_RATIO` each."""
    out = [start]
    while True:  # a search per rung: the lattice holds up to millions of steps, the ladder a few dozen
        i = np.searchsorted(steps, out[-1] * LADDER_RATIO * (1 - 1e-9))
        if i >= len(steps):
            return out[1:]
        out.append(float(steps[i]))


def _pilot(opts: Options):
    """The pilot of ``opts`` (its dt_s the finest step): (params, wheel, dt) -> (metrics, diverged) of a batch,
    each trajectory a call of one compiled single-run program (:func:`_pilot_one`), on a thread per core (a
    single run's program compiles in about half the time of a native batch's: docs/performance.md)."""
    from .simulate import _wheel_axes, batch_axes

    def run(params, wheel, dt):
        if wheel.h.ndim == 2:
            return jax.block_until_ready(_pilot_one(params, wheel, dt, opts))
        n = _count(wheel)
        p_axes, w_axes = batch_axes(params, opts, n), _wheel_axes(wheel)
        take = lambda axes, tree, i: jax.tree.map(  # noqa: E731
            lambda ax, a: a if ax is None else a[i], axes, tree, is_leaf=lambda x: x is None)
        with concurrent.futures.ThreadPoolExecutor(min(n, usable_cores())) as pool:
            runs = list(pool.map(lambda i: jax.block_until_ready(
                _pilot_one(take(p_axes, params, i), take(w_axes, wheel, i), dt, opts)), range(n)))
        return jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *runs)

    return run


def _pilot_one(params: Params, wheel: WheelInput, dt, opts: Options):
    """One trajectory of the pilot: (metrics, diverged). With ``opts.save_every`` (:func:`program_options`) the
    program is :func:`diffsusp.simulate.simulate_at` itself, the run's whole outputs (its traces switched off
    here), so that a run at the chosen step calls the program the pilot compiled; else :func:`_pilot_run`'s
    (:func:`precompile` starts either with these arguments)."""
    from .simulate import simulate_at

    if not opts.save_every:
        return _pilot_run(params, wheel, dt, opts=opts)
    res = simulate_at(params, wheel, opts, dt, False)  # the traces' switch off: the pilot reads the metrics
    return {k: res.metrics[k] for k in METRICS + (FLOW,)}, res.diverged_step


@kept_jit(static_argnames=("opts",))
def _pilot_run(params: Params, wheel: WheelInput, dt, opts: Options):
    """:func:`diffsusp.simulate.simulate_at`'s metrics the tolerance is on, its peak throttle flows (:data:`FLOW`) and
    its divergence, one program per ``opts`` (kept on disk, as the run's own: :func:`diffsusp.runtime.kept_jit`)."""
    from .simulate import simulate_at

    res = simulate_at(params, wheel, opts, dt)
    return {k: res.metrics[k] for k in METRICS + (FLOW,)}, res.diverged_step


def program_options(opts: Options, program_dt_s: float) -> Options:
    """The options of a pilot's program that records a run's outputs (``choose_step(..., outputs=True)``):
    ``opts`` (the run's, at any step) built for the finest step ``program_dt_s`` (its StepChoice's), a trace
    sample at every step, which :func:`diffsusp.simulate.traces_at` decimates as the run's ``save_every``."""
    return dataclasses.replace(opts, dt_s=program_dt_s, save_every=1)


class _Plan(NamedTuple):
    """What a pilot may try: its steps and its program."""

    probed: np.ndarray  # the lattice the ladder climbs (past the cap by a stability margin)
    steps: np.ndarray  # those that may be chosen
    reference_dt_s: float  # the first reference step
    program: Options  # the pilot program's options: its dt_s the finest step it may be given


def _plan(params: Params, opts: Options, max_dt_s: float, stability_margin: float, outputs: bool) -> _Plan:
    """The steps :func:`choose_step` may try and the options of its program."""
    duration = opts.duration_s
    hi = min(max_dt_s, MAX_DT_S)
    # With a stability margin the ladder goes on past the tolerance and the cap, for stability only.
    # Steps land on the impact's edges and on the start of the metrics' window: a window starting between two
    # steps moves the band by the signal's rate times a fraction of a step, an error of order 1 in the step
    # (0.02 bar at 0.3 ms on a 6 s run, whose 1 s window often starts at its band's extreme).
    edges = np.concatenate([impact_edges(params, duration),
                            [opts.metrics_from_s] if 0.0 < opts.metrics_from_s < duration else []])
    probed = lattice(duration, edges, hi=hi * max(1.0, stability_margin))
    steps = probed[probed <= hi * (1 + 1e-9)]
    if steps.size == 0:
        raise ValueError(f"no step up to {max_dt_s:g} s divides solver.duration_s = {duration:g} s and lands "
                         "on the impact's edges")
    below = steps[steps <= REFERENCE_DT_S * (1 + 1e-9)]
    h_ref = float(below[-1] if below.size else steps[0])
    finest = steps[steps <= h_ref / 2**REFERENCE_HALVINGS * (1 + 1e-9)]
    fine = float(finest[-1]) if finest.size else h_ref
    program = (program_options(opts, fine) if outputs and duration / fine * opts.n_cylinders <= OUTPUT_SAMPLES
               else dataclasses.replace(opts, dt_s=fine, save_every=0))
    return _Plan(probed, steps, h_ref, program)


def precompile(params: Params, wheel: WheelInput, opts: Options, max_dt_s: float = MAX_DT_S,
               stability_margin: float = 1.0, outputs: bool = False, float32: bool = False) -> None:
    """Start compiling the program :func:`choose_step` with these arguments will run, on a thread (its first
    call waits for it), so that the caller's checks run meanwhile. ``wheel``: one of the pilot's trajectories
    (its shapes are the program's). ``float32``: the program of :func:`float32_difference`'s float32 runs."""
    from .simulate import simulate_at

    program = _plan(params, opts, max_dt_s, stability_margin, outputs).program
    dt = jnp.asarray(program.dt_s)
    if float32:
        params, wheel, dt = as_float32((params, wheel, dt))
    if program.save_every:  # the arguments of _pilot_one's calls, the traces switched off
        precompile_in_background(simulate_at, params, wheel, program, dt, False, name="compile-pilot")
    else:
        precompile_in_background(_pilot_run, params, wheel, dt, opts=program, name="compile-pilot")


def choose_step(params: Params, wheel: WheelInput, opts: Options, tolerance_bar: float = TOLERANCE_BAR,
                max_dt_s: float = MAX_DT_S, log: Optional[Callable[[str], None]] = None,
                stability_margin: float = 1.0, outputs: bool = False) -> StepChoice:
    """The largest step whose pressure band and peak errors stay within ``tolerance_bar`` (see the module).

    Args:
        params, wheel: the pilot, as :func:`~diffsusp.simulate.simulate` takes them (a batch of roads, params
            per trajectory for several designs).
        opts: the run's structure (method, groups, duration, window); its dt_s is ignored.
        tolerance_bar: the error allowed on the band and peak, bar.
        max_dt_s: the largest step to try (the stability limit of the linearised model, from the caller).
        log: called with one line per trial.
        stability_margin: where the ladder ends at an instability (a step that diverged or whose error grew
            past :data:`GROWTH`), the chosen step is at most that step over this factor (an explicit method's
            margin for the roads the pilot did not see).
        outputs: the pilot's program records a run's whole outputs (every metric, a trace sample every step),
            where that trace is at most :data:`OUTPUT_SAMPLES` long: a single run at the chosen step then needs
            no program of its own (:func:`program_options` of the choice's ``program_dt_s``).
    """
    duration = opts.duration_s
    probed, steps, h_ref, program = _plan(params, opts, max_dt_s, stability_margin, outputs)
    hi, fine = min(max_dt_s, MAX_DT_S), program.dt_s
    if log:
        log(f"      choosing the step for {tolerance_bar:g} bar: a pilot of {_count(wheel)} run(s) of "
            f"{duration:g} s ({opts.method}), one program for every step tried ...")
    run = _pilot(program)
    p = ORDER[opts.method]
    cache, flows = {}, {}

    def metrics(h):
        if h not in cache:
            m, diverged = run(params, wheel, jnp.asarray(h))
            ok = bool(np.all(np.asarray(diverged) < 0))
            cache[h] = (np.stack([np.asarray(m[k], float) for k in METRICS]) if ok else None)
            flow = np.asarray(m[FLOW], float) if ok and FLOW in m else None
            flows[h] = () if flow is None else tuple(float(q) for q in np.max(flow.reshape(-1, flow.shape[-1]), 0))
        return cache[h]

    def difference(h, ref):
        m = metrics(h)
        return math.inf if m is None or ref is None else float(np.max(np.abs(m - ref)))

    # The reference and its own error, by doubling: e(h) ~ |m(h2) - m(h)| / ((h2 / h)^p - 1).
    while True:
        up = _ladder(steps, h_ref)
        h2 = up[0] if up else None
        ref = metrics(h_ref)
        if h2 is not None:
            ref_err = difference(h2, ref) / ((h2 / h_ref) ** p - 1.0)
        else:  # the largest step allowed (a stability cap): its error by the step below it, unknown without one
            down = steps[(steps >= fine * (1 - 1e-9)) & (steps < h_ref * (1 - 1e-9))]
            ref_err = (difference(float(down[-1]), ref) / (1.0 - (down[-1] / h_ref) ** p) if down.size
                       else math.inf)
        smaller = steps[(steps <= h_ref / 2 * (1 + 1e-9)) & (steps >= fine * (1 - 1e-9))]
        if (ref is not None and ref_err <= 0.1 * tolerance_bar) or not smaller.size:
            break
        h_ref = float(smaller[-1])
    if log:
        log(f"      reference step {h_ref * 1e3:.4g} ms (its own error about {ref_err:.2g} bar)")
    trials, passed = [], []  # every step run; those that may be chosen (within the tolerance and the cap)
    prev_h, prev_e, choosing, unstable_at = h_ref, ref_err, True, math.inf
    for h in _ladder(probed, h_ref):
        e = difference(h, ref) + ref_err
        trials.append((h, e))
        if log:
            log(f"      step {h * 1e3:.4g} ms: band and peak error {e:.2g} bar" if math.isfinite(e) else
                f"      step {h * 1e3:.4g} ms: diverged")
        if not e <= GROWTH * max(prev_e, 1e-3 * tolerance_bar) * (h / prev_h) ** p:
            unstable_at = h
            break
        choosing = choosing and e <= SAFETY * tolerance_bar and h <= hi * (1 + 1e-9)
        if choosing:
            passed.append((h, e))
        elif h >= (passed[-1][0] if passed else h_ref) * stability_margin * (1 - 1e-9):
            break  # stable this far above the largest step that may be chosen: far enough
        prev_h, prev_e = h, e
    inside = [(h, e) for h, e in passed if h * stability_margin <= unstable_at * (1 + 1e-9)]
    chosen, err = inside[-1] if inside else (h_ref, ref_err)
    if log and len(inside) < len(passed):
        log(f"      unstable at {unstable_at * 1e3:.4g} ms: the step {stability_margin:g}x inside it, "
            f"{chosen * 1e3:.4g} ms")
    return StepChoice(chosen, err, tolerance_bar, h_ref, ref_err, tuple(trials), _count(wheel), opts.method,
                      peak_flow_L_per_min=flows.get(h_ref, ()),
                      program_dt_s=fine if program.save_every else 0.0)


def float32_difference(params: Params, wheel: WheelInput, opts: Options, dt_s: float) -> float:
    """The largest difference, bar, of the pressure band and peak between the pilot's runs at ``dt_s`` in float32
    and in float64 (inf where either diverged): the rounding float32 adds to a step's error. The float64 runs
    call the program :func:`choose_step` compiled (without outputs); the float32 runs a program of their own."""
    program = _plan(params, opts, MAX_DT_S, 1.0, False).program
    run = _pilot(program)
    m64, d64 = run(params, wheel, jnp.asarray(dt_s))
    m32, d32 = run(as_float32(params), as_float32(wheel), jnp.asarray(dt_s, jnp.float32))
    if np.any(np.asarray(d64) >= 0) or np.any(np.asarray(d32) >= 0):
        return math.inf
    return float(max(np.max(np.abs(np.asarray(m32[k], float) - np.asarray(m64[k], float))) for k in METRICS))


def _count(wheel) -> int:
    return int(wheel.h.shape[0]) if wheel.h.ndim == 3 else 1
