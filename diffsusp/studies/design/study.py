"""Accumulator sizing by gradient descent through the whole rollout, robust over a batch of random roads.

The paper sized its accumulator (volume V0, precharge p0) with a grid of co-simulations (paper section 4.4,
Figs. 11-12). Here the design variables (default ``accumulator.volume_L`` and ``accumulator.precharge_bar``;
optionally the orifice and line sizes) are moved by a constrained gradient method through
:func:`diffsusp.simulate.simulate`, run on a batch of ISO 8608 roads at once (``vmap``).

Problem, over the design z = log(x) (x in engineering units, so that one step is a relative change and
every variable has the same scale), inside the box lo <= x <= hi (catalogue bounds, kept by projection)::

    minimise   f(x) = E_roads[ J_road(x) ] + c_V * V0          (J: see OBJECTIVES; c_V: volume cost)
    subject to g_i(x) <= 0,  i in CONSTRAINTS (each a value over its limit minus 1, worst road)

Constraints (docs/model.md sections 4 and 7; each is reported at the answer with its value and whether it is
active): impact pressure <= 20 bar; platform height change <= 50 mm; diaphragm pressure ratio
p_max / p0 <= 8 (gauge pressures); precharge <= 0.9 x the lowest working pressure; the accumulator never
empty while driving; the volume within its catalogue bounds (the box).

Every constraint is evaluated on the smooth metrics with a margin that makes it a guarantee for the hard
metrics: a mean-log-sum-exp soft maximum over n samples with temperature tau lies in [max - tau log n, max]
(:mod:`diffsusp.metrics`), so ``smooth + tau log n`` bounds the hard maximum from above (twice that for a
max - min). Over the roads the worst case is a log-sum-exp with a small temperature, again an upper bound.
So a design that satisfies the smooth constraints satisfies the hard ones.

Method: augmented Lagrangian in log space with box projection, minimised by a projected BFGS trust region,
projected L-BFGS directions of ``optax.scale_by_lbfgs`` with a line search, or ``optax.adam``
(``design.method``): :mod:`diffsusp.studies.design.optimiser`.

Start: the config's design, or (``design.start = "scan"``, default) the best of it and the cell centres of a
coarse grid of the box, evaluated forward (their simulations are counted): near the paper's design the band
and the worst-road impact pressure are rough in the design (local minima; docs/design.md), and a local
method started there stays there. The scan and the objective map are forward evaluations of many designs,
run by :func:`diffsusp.io.batch.run` (each item a design, simulated on every road); a map can keep its finished
chunks in a :class:`diffsusp.io.store.ChunkStore` (:func:`map_store`) and resume.

Derivatives: the number of design variables (<= 5) is smaller than the number of outputs (objective and
five constraints), so the whole Jacobian comes from forward mode (``jax.jacfwd``: one simulation of every
road carrying one tangent per variable), with no reverse pass and no checkpointed tape.

Degeneracy (docs/model.md section 4): while an accumulator never empties, the gas volume at the working point
depends only on V0 (p0 + p_atm), so the objective is flat along that hyperbola. Its gradient has no
component there, so the iterates do not drift along it; what fixes the answer on it is an active bound or
constraint (volume bound, precharge rule, pressure ratio) or the volume cost. :func:`degeneracy` says which.

Config: the ``[design]`` section (:data:`SECTION`, read by ``diffsusp optimize`` through
:func:`diffsusp.setup.config.load_config`). Outputs: :func:`write_outputs` (history.csv, answer.json and the figures
of :mod:`diffsusp.studies.design.plots`, all or none).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from typing import Any, Callable, NamedTuple, Optional

import numpy as np

from ... import units as U
from ...errors import ConfigError
from ...io import batch as B
from ...io.store import ChunkStore, ranges
from ...setup import build
from ...setup import config as C
from .optimiser import Evaluation, Outcome, minimise
from .section import FREE, SEARCH_KEYS, _free_variables, _start_value

# The names of the study's section and report are the study's too (diffsusp.studies.design.study.SECTION, ...).
from .section import CONSTRAINTS, ESTIMATES, METHODS, OBJECTIVES, PRECHARGE, SECTION, VOLUME, free_count  # noqa: F401

RMS_SAMPLE_EVERY = 5  # steps between the pressure samples of the rms objective (see _objective_per_road)
ROAD_TEMPERATURE = 2.5e-4  # log-sum-exp temperature of the worst road, in units of a constraint's limit
BATCH_TRAJECTORIES = 64  # trajectories per call of the forward program (designs x roads)


# ------------------------------------------------------------------------------------------------- problem
class Spec(NamedTuple):
    """What changes the compiled evaluator (static)."""

    opts: Any  # diffsusp.params.Options
    fields: tuple  # Params fields of the free variables
    factors: tuple  # engineering -> SI
    groups: tuple  # the group of each per-group variable, None for one shared by every group
    objective: str
    cvar_fraction: float
    spectrum: Any = None  # a diffsusp.linear.RoadSpectrum: evaluate on the linear estimate, not on the roads


@dataclasses.dataclass
class Problem:
    """A sizing problem: the static spec, the numbers it is evaluated with and the box (log space)."""

    spec: Spec
    free: tuple  # Free entries
    base: Any  # Params (SI) of the non-free values
    wheels: Any  # batched WheelInput (leading axis: road)
    consts: dict  # limits, mask, volume cost (arrays; no recompile when they change)
    lower: np.ndarray  # log of the bounds, engineering units
    upper: np.ndarray
    start: np.ndarray  # log of the start values
    design: dict  # the [design] section
    cfg: dict  # the resolved config (core sections and [design])
    static_bar: np.ndarray  # static pressure of each hydraulic group, bar
    step: Any = None  # the diffsusp.stepsize.StepChoice of an "auto" step (None: given, or the linear estimate)

    @property
    def n_roads(self) -> int:
        return int(np.shape(self.wheels.h)[0])

    def values(self, z) -> dict:
        """{name: engineering value} of a log-space design."""
        return {f.title: float(np.exp(v)) for f, v in zip(self.free, np.asarray(z, dtype=float))}

    def precharge(self, z) -> np.ndarray:
        """The precharge of each group (bar) at a log-space design: free, or the config's."""
        n_groups = len(self.spec.opts.groups)
        p0 = np.broadcast_to(np.asarray(self.cfg["accumulator"]["precharge_bar"], dtype=float), (n_groups,)).copy()
        for f, v in zip(self.free, np.asarray(z, dtype=float)):
            if f.name == PRECHARGE:
                p0[slice(None) if f.group is None else f.group] = math.exp(v)
        return p0

    def core_config(self) -> dict:
        """The core sections of the config (without [design])."""
        return {s: self.cfg[s] for s in C.SECTIONS}


def make_problem(cfg: dict, warn: Callable[[str], None] = C.warn, estimate: str = "time") -> Problem:
    """A :class:`Problem` from a config loaded with :data:`SECTION`; the checks that need the model, no run.
    ``estimate="linear"``: every design is evaluated on the linear estimate (``diffsusp.linear.estimate``: the
    road's spectrum, no time stepping and no road batch) instead of the road batch's simulations.

    Raises ConfigError for settings no design can satisfy (precharge rule or pressure ratio against the
    static pressure, which every run passes through at t = 0) and for a time step beyond the stability limit.
    """
    import jax


    design = cfg["design"]
    free = _free_variables(design, cfg)
    lower, upper, start = [], [], []
    for f in free:
        lo, hi = design[f.bounds_key]
        lower.append(math.log(lo))
        upper.append(math.log(hi))
        start.append(math.log(_start_value(f, cfg)))
    duration = cfg["solver"]["duration_s"]
    road = cfg["road"]
    group_bar = build.static_bar(cfg)
    low_bar, high_bar = float(np.min(group_bar)), float(np.max(group_bar))

    enforce = design["constraints"]
    frac, ratio = design["precharge_fraction"], design["pressure_ratio_max"]
    if PRECHARGE in design["free"]:
        p_key = "design.precharge_bounds_bar"
        p_lo, p_hi = p_val = design["precharge_bounds_bar"]
    else:
        p_lo = p_hi = p_val = cfg["accumulator"]["precharge_bar"]
        p_key = "accumulator.precharge_bar"
    p_lo, p_hi = np.min(p_lo), np.max(p_hi)  # a list of one per group: its extremes
    # Every run starts at the static pressure, so the lowest working pressure is at most, and the peak at
    # least, the static one: these two checks need no simulation (per group: the least and most loaded).
    if "precharge" in enforce and p_lo > frac * low_bar:
        raise ConfigError(p_key, p_val, f"a lowest precharge <= {frac:g} x the static pressure {low_bar:.1f} bar = "
                          f"{frac * low_bar:.1f} bar (the least loaded group): the lowest working pressure never "
                          "exceeds the static one, so no design in these bounds meets the precharge rule")
    if "ratio" in enforce and high_bar / p_hi > ratio:
        raise ConfigError(p_key, p_val, f"a highest precharge >= static pressure / pressure_ratio_max = "
                          f"{high_bar:.1f} / {ratio:g} = {high_bar / ratio:.1f} bar (the most loaded group): the peak "
                          "pressure is at least the static one, so no design in these bounds meets the pressure-ratio "
                          "limit")
    if "stability" in enforce and not cfg["vehicle"]["cg_z_m"] > 0:
        raise ConfigError("vehicle.cg_z_m", cfg["vehicle"]["cg_z_m"], "> 0 (m, the centre of gravity's height above "
                          "the ground) for the constraint stability in design.constraints")
    if "stability" in enforce and not build.to_options(cfg, dt_s=1e-3).support:  # any step: the grouping is read
        raise ConfigError("hydraulics.groups", cfg["hydraulics"]["groups"], "three or more groups whose load centres "
                          "span a support polygon, for the constraint stability in design.constraints")
    if "impact" in enforce and (cfg["impact"]["force_N"] == 0 or cfg["impact"]["time_s"] >= duration):
        warn("the impact constraint is enforced but no impact happens in the run (impact.force_N = 0 or "
             "impact.time_s beyond solver.duration_s): it is met trivially")

    # The checks that compile (time step) come last; an "auto" step is chosen on the corners of the free box:
    # the stiffest design is one (the least gas at the smallest volume and precharge together, not at either
    # alone). Past three free variables, on the two extreme corners and the ends of each range.
    spans = [[(FREE[n].name, b) for b in design[FREE[n].bounds_key]] for n in design["free"]]
    if len(spans) <= 3:
        picks = itertools.product(*spans)
    else:
        picks = [[s[0] for s in spans], [s[1] for s in spans]] + [[end] for s in spans for end in s]
    corners = [C.with_values(cfg, dict(pick)) for pick in picks]
    spectrum = None
    if estimate == "linear" and (design["objective"] == "event_attitude" or "reconnect" in enforce):
        raise ConfigError("design.objective" if design["objective"] == "event_attitude" else "design.constraints",
                          design["objective"] if design["objective"] == "event_attitude" else enforce,
                          "no lift or lower event for the linear estimate (--estimate linear): it is the model at "
                          "rest on a road spectrum; use --estimate time")
    if estimate == "linear":  # no step to choose and no roads: a flat road stands for the batch of one estimate
        run = build.at_rest(cfg, save_every=0)
        spectrum = run.spectrum()
    else:
        run = build.run(cfg, warn, variants=[cfg] + corners,
                        save_every=RMS_SAMPLE_EVERY if design["objective"] == "rms" else 0)
    if road["kind"] == "iso8608" and spectrum is None:
        wheels = run.roads(jax.random.split(jax.random.PRNGKey(road["seed"]), design["n_roads"]), warn)
    else:
        wheels = jax.tree.map(lambda a: a[None], run.wheel)
    params, opts = run.params, run.opts
    consts = {
        "impact_limit_bar": design["impact_limit_bar"], "height_limit_mm": design["height_limit_mm"],
        "pressure_ratio_max": ratio, "precharge_fraction": frac,
        "volume_cost_per_L": design["volume_cost_per_L"], "stability_limit_deg": cfg["route"]["stability_limit_deg"],
        "reconnect_limit_bar": design["reconnect_limit_bar"],
        "enforce": [1.0 if c in enforce else 0.0 for c in CONSTRAINTS],
    }
    consts = {k: np.asarray(v, dtype=float) for k, v in consts.items()}
    spec = Spec(opts, tuple(f.field for f in free), tuple(f.factor for f in free), tuple(f.group for f in free),
                design["objective"], float(design["cvar_fraction"]), spectrum)
    return Problem(spec, free, params, wheels, consts, np.array(lower), np.array(upper), np.array(start),
                   design, cfg, group_bar, run.choice)


# ----------------------------------------------------------------------------------------------- evaluation
def _logsumexp_max(v, tau, axis=0):
    """Smooth upper bound of max(v) along an axis: tau log sum exp(v / tau), in [max, max + tau log n]."""
    import jax

    return tau * jax.nn.logsumexp(v / tau, axis=axis)


def cvar(values, fraction):
    """Mean of the worst ``fraction`` of ``values`` (largest first), the fractional road weighted in part.

    CVaR_a = (1 / (a N)) (sum of the floor(a N) largest + (a N - floor(a N)) x the next one).
    """
    import jax.numpy as jnp

    n = values.shape[0]
    k = fraction * n
    ranked = -jnp.sort(-values)
    w = np.clip(k - np.arange(n), 0.0, 1.0)  # 1 for the floor(k) worst, the remainder for the next
    return jnp.sum(ranked * w) / k


def _objective_per_road(spec: Spec, res):
    """J per road (engineering units) from a batched Result."""
    import jax.numpy as jnp

    if spec.objective in ("band", "cvar"):
        return jnp.max(res.smooth["pressure_band_bar"], axis=-1)
    if spec.objective == "wk_accel":
        return res.smooth["wk_rms_accel_mps2"]
    if spec.objective == "event_attitude":  # lift and lower events (docs/model.md section 11)
        return res.smooth["event_attitude_error_mrad"]
    if spec.spectrum is not None:  # rms: the estimate's window RMS of the pressure
        return jnp.max(res.rms_bar, axis=-1)
    # rms: the pressure sampled every RMS_SAMPLE_EVERY steps. The mean square of a stationary signal sampled
    # at any fixed interval is an unbiased estimate of its mean square (aliasing moves power between
    # frequencies but does not change it), so this needs no per-step reduction.
    opts = spec.opts
    t = res.trace["t_s"][0]
    w = (t >= opts.metrics_from_s - 1e-9).astype(float)[None, :, None]
    p = res.trace["pressure_bar"]
    mean = jnp.sum(w * p, axis=1, keepdims=True) / jnp.sum(w)
    rms = jnp.sqrt(jnp.sum(w * (p - mean) ** 2, axis=1) / jnp.sum(w))
    return jnp.max(rms, axis=-1)


class _Estimated(NamedTuple):
    """The linear estimate in the place of a batched Result: one "road" (the spectrum's expectation)."""

    metrics: dict
    smooth: dict
    diverged_step: Any
    rms_bar: Any


def _linear_result(params, spec: Spec) -> _Estimated:
    import jax.numpy as jnp

    from ...core import linear as L

    m = {k: jnp.asarray(v)[None] for k, v in L.estimate(params, spec.opts, spec.spectrum).items()}
    return _Estimated(m, m, jnp.asarray([-1]), m["pressure_rms_bar"])


def _outputs(z, base, wheels, consts, spec: Spec):
    """(out vector [f, g_1..g_5], aux) of one design z (log engineering units) over the road batch."""
    import jax.numpy as jnp

    from ...core import params as P
    from ...core.simulate import simulate

    x = jnp.exp(z)
    changes, per_group = {}, {}
    for i, (field, factor, group) in enumerate(zip(spec.fields, spec.factors, spec.groups)):
        if group is None:
            changes[field] = x[i] * factor
        else:
            per_group.setdefault(field, {})[group] = x[i] * factor
    changes.update({field: jnp.stack([v[g] for g in sorted(v)]) for field, v in per_group.items()})
    params = P.replace(base, **changes)
    if spec.spectrum is not None:
        res = _linear_result(params, spec)
    else:
        res = simulate(params, wheels, spec.opts)  # the road batch as one native batch
    opts = spec.opts
    groups = [list(g) for g in opts.groups]
    sizes = np.array([len(g) for g in groups], dtype=float)
    log_n = math.log(max(opts.n_steps, 2))
    tb, tm = opts.smooth_bar, opts.smooth_mm
    s, h = res.smooth, res.metrics

    per_road = _objective_per_road(spec, res)
    f = cvar(per_road, spec.cvar_fraction) if spec.objective == "cvar" else jnp.mean(per_road)
    # The volume per cylinder (a per-group volume weighted by its group's cylinders).
    v0_L = params.accumulator.volume_m3 / U.LITRE
    v0_L = jnp.sum(v0_L * sizes) / sizes.sum() if jnp.ndim(v0_L) else v0_L
    f = f + consts["volume_cost_per_L"] * v0_L
    p0_bar = params.accumulator.precharge_Pa / U.BAR

    # Per road: the smooth value plus the margin that bounds the hard metric (module docstring); the diaphragm
    # rules per group (each group's peak and lowest pressure against its own precharge), the worst group.
    impact = jnp.max(s["impact_pressure_bar"], axis=-1) + tb * log_n
    height = s["height_change_mm"] + 2 * tm * log_n
    peak = jnp.stack([jnp.max(s["peak_pressure_bar"][..., g], axis=-1) for g in groups], axis=-1)
    low = jnp.stack([jnp.min(s["min_pressure_bar"][..., g], axis=-1) for g in groups], axis=-1)
    ratio = jnp.max((peak + tb * log_n) / p0_bar, axis=-1)
    pre = jnp.max(p0_bar / jnp.maximum(low - tb * log_n, 1.0), axis=-1)
    # A step with the oil below 1 % of V0 has a logistic indicator > 1/2, so a smooth empty time below half a
    # step means no empty step at all; log2 keeps the scale of a long emptiness moderate.
    empty = jnp.max(s["empty_time_s"], axis=-1)
    # The smooth minimum of the stability angle lies in [min, min + tau log n]: less that margin bounds it below.
    # Without a support (no vehicle.cg_z_m) there is no angle: the row reads -1 (met) and cannot be enforced.
    stable = "min_stability_angle_deg" in s
    angle = s["min_stability_angle_deg"] - opts.smooth_deg * log_n if stable else jnp.full_like(height, jnp.nan)
    # The smooth surge (a mean-log-sum-exp over the samples, then over the events) plus its margin bounds the hard
    # one above. Without events there is none: the row reads -1 (met) and cannot be enforced.
    events = "reconnect_surge_bar" in s
    n_events = max(int(np.shape(params.operation.event_start_s)[-1]), 1)  # the soft max over the events: log E more
    surge = (jnp.max(s["reconnect_surge_bar"], axis=-1) + tb * (log_n + math.log(n_events)) if events
             else jnp.full_like(height, jnp.nan))
    g_road = jnp.stack([
        impact / consts["impact_limit_bar"] - 1.0,
        height / consts["height_limit_mm"] - 1.0,
        ratio / consts["pressure_ratio_max"] - 1.0,
        pre / consts["precharge_fraction"] - 1.0,
        jnp.log2(1.0 + empty / (0.5 * opts.dt_s)) - 1.0,
        1.0 - angle / consts["stability_limit_deg"] if stable else -jnp.ones_like(height),
        surge / consts["reconnect_limit_bar"] - 1.0 if events else -jnp.ones_like(height),
    ])
    g = _logsumexp_max(g_road, ROAD_TEMPERATURE, axis=1)
    aux = {
        "per_road": per_road,
        "g_road": g_road,
        "diverged": jnp.max(res.diverged_step),
        "hard": dict(h),
        "smooth": dict(s),
        "value": {"impact_bar": impact, "height_mm": height, "ratio": ratio, "precharge_over_pmin": pre,
                  "empty_s": empty, "stability_deg": angle, "surge_bar": surge},
    }
    return jnp.concatenate([f[None], g]), aux


def _jitted(spec: Spec, derivatives: bool):
    import jax

    if derivatives:
        def fn(z, base, wheels, consts):
            def outputs(zz):
                out, aux = _outputs(zz, base, wheels, consts, spec)
                return out, (out, aux)

            jac, (out, aux) = jax.jacfwd(outputs, has_aux=True)(z)
            return out, jac, aux
    else:
        def fn(z, base, wheels, consts):
            return _outputs(z, base, wheels, consts, spec)
    return jax.jit(fn)


_COMPILED: dict = {}


def evaluator(problem: Problem, derivatives: bool = True):
    """A compiled function of one design z (with its Jacobian, or forward only) and its compile time (s).

    Compiled ahead of time once per spec and shapes, and kept, so that repeated problems (tests, the study)
    compile once.
    """
    base, wheels, consts = problem.base, problem.wheels, problem.consts
    key = (problem.spec, derivatives, tuple(np.shape(wheels.h)))
    if key not in _COMPILED:
        t0 = time.perf_counter()
        compiled = _jitted(problem.spec, derivatives).lower(np.zeros(len(problem.free)), base, wheels, consts).compile()
        _COMPILED[key] = (compiled, time.perf_counter() - t0)
    compiled, seconds = _COMPILED[key]
    return (lambda z: compiled(np.asarray(z, dtype=float), base, wheels, consts)), seconds


@dataclasses.dataclass(frozen=True)
class Designs:
    """The local program of :func:`diffsusp.io.batch.run` for forward evaluations: an item is a design (log
    space), simulated on every road of the batch; returns its out vector, its aux and the first diverged step
    of its roads (-1: none). Equal specs are equal programs, so the scan and the map share one compilation."""

    spec: Spec

    def __call__(self, opts, z, base, wheels, consts) -> dict:
        import jax

        one = lambda zz: _outputs(zz, base, wheels, consts, self.spec)  # opts is spec.opts
        # The linear estimate one design after another: its LAPACK calls unbatched (docs/model.md, "Linear analysis")
        out, aux = jax.lax.map(one, z) if self.spec.spectrum is not None else jax.vmap(one)(z)
        # The aux is returned although unused: without it XLA fuses the program otherwise, to other last digits.
        return {"out": out, "aux": aux, "diverged_step": aux["diverged"]}


def chunk_designs(problem: Problem) -> int:
    """Designs per call of the forward program: :data:`BATCH_TRAJECTORIES` trajectories (designs x roads)."""
    return max(1, BATCH_TRAJECTORIES // max(problem.n_roads, 1))


_FORWARD: dict = {}


def _forward_program(problem: Problem, shared: tuple):
    """(local program, padded batch, compile seconds) of the forward program, compiled ahead of its first call
    (which reuses it) so that its compile time is known; kept per spec and shapes."""
    local = Designs(problem.spec)
    prog = B.program(local, problem.spec.opts)
    size = B.padded_batch(chunk_designs(problem), prog.n_devices)
    key = (local, size, tuple(np.shape(problem.wheels.h)))
    if key not in _FORWARD:
        t0 = time.perf_counter()
        prog.fn.lower(*prog.place((np.zeros((size, len(problem.free))),), shared)).compile()
        _FORWARD[key] = time.perf_counter() - t0
    return local, size, _FORWARD[key]


# ------------------------------------------------------------------------------------------- running one
def evaluation_of(fn) -> Callable[[np.ndarray], Evaluation]:
    """Wrap a compiled evaluator (derivatives) into z -> Evaluation."""

    def evaluate(z):
        out, jac, aux = fn(z)
        out, jac = np.asarray(out, dtype=float), np.asarray(jac, dtype=float)
        return Evaluation(np.asarray(z, dtype=float).copy(), float(out[0]), out[1:], jac[0], jac[1:], aux)

    return evaluate


def scan_designs(problem: Problem) -> np.ndarray:
    """The config's design and the centres of a scan_points^n grid of cells of the box (log space)."""
    k, n = problem.design["scan_points"], len(problem.free)
    centres = [problem.lower[i] + (np.arange(k) + 0.5) / k * (problem.upper[i] - problem.lower[i]) for i in range(n)]
    mesh = np.stack(np.meshgrid(*centres, indexing="ij"), axis=-1).reshape(-1, n)
    return np.concatenate([problem.start[None], mesh])


def choose_start(problem: Problem, progress=None) -> tuple[np.ndarray, dict]:
    """Forward-evaluate :func:`scan_designs` on the road batch; the start is the feasible design with the lowest
    objective, or, if none is feasible, the least violated one. Returns (z, report)."""
    z = scan_designs(problem)
    out, seconds, compile_s = forward_batch(problem, z)
    enforce = problem.consts["enforce"] > 0
    f = out[:, 0]
    viol = np.max(np.where(enforce, out[:, 1:], -np.inf), axis=1) if enforce.any() else np.full(len(z), -1.0)
    ok = np.isfinite(f) & np.isfinite(viol)
    feasible = ok & (viol <= problem.design["tolerance"])
    if feasible.any():
        i = int(np.argmin(np.where(feasible, f, np.inf)))
    elif ok.any():
        i = int(np.argmin(np.where(ok, viol, np.inf)))
    else:
        i = 0
    report = {"designs": [problem.values(x) for x in z], "objective": f.tolist(), "max_violation": viol.tolist(),
              "chosen": i, "simulations": len(z) * problem.n_roads, "wall_s": seconds,
              "compile_s": compile_s}
    if progress:
        progress(report)
    return z[i], report


def run(problem: Problem, progress=None, scan_progress=None) -> tuple[Outcome, dict]:
    """Optimise a problem; returns the outcome and timing ({compile_s, evaluation_s, simulations, scan}).

    With ``design.start = "scan"`` the start is chosen by :func:`choose_start` (its simulations are counted in
    ``simulations``). Raises :class:`diffsusp.simulate.SimulationError` if a road diverges at the start
    design; a diverged road at a later trial design rejects that step (the trust region or the line-search
    step shrinks).
    """
    from ...core.simulate import SimulationError

    d = problem.design
    scan = None
    z0 = problem.start
    if d["start"] == "scan":
        z0, scan = choose_start(problem, scan_progress)
    fn, compile_s = evaluator(problem, derivatives=True)
    evaluate = evaluation_of(fn)

    diverged = []

    def checked(z):
        e = evaluate(z)
        if int(np.asarray(e.aux["diverged"])) >= 0:
            diverged.append(z)
            return e._replace(f=float("nan"))
        return e

    t0 = time.perf_counter()
    start = checked(z0)
    if not np.isfinite(start.f):
        raise SimulationError(
            "the simulation diverged at the start design on at least one road of the batch: halve solver.dt_s, "
            "use solver.method = 'rosenbrock', or change the start values")
    first = [start]

    def cached(z):  # the optimiser's first call is the start, already evaluated
        if first and np.array_equal(np.asarray(z, dtype=float), first[0].z):
            return first.pop()
        return checked(z)

    out = minimise(cached, z0, problem.lower, problem.upper, iterations=d["iterations"],
                   max_step=d["max_step"], penalty=d["penalty"], tolerance=d["tolerance"], method=d["method"],
                   enforce=problem.consts["enforce"] > 0, names=CONSTRAINTS, progress=progress)
    wall = time.perf_counter() - t0
    scan_sims = scan["simulations"] if scan else 0
    return out, {"compile_s": compile_s, "evaluation_s": wall, "evaluations": out.evaluations,
                 "simulations": out.evaluations * problem.n_roads + scan_sims, "scan_simulations": scan_sims,
                 "scan_s": scan["wall_s"] if scan else 0.0, "scan_compile_s": scan["compile_s"] if scan else 0.0,
                 "scan": scan, "diverged_evaluations": len(diverged)}


def forward_batch(problem: Problem, zs, progress=None, store: Optional[ChunkStore] = None):
    """Objective and constraints (N, 7) of N designs (log space), forward only, in chunks of
    :func:`chunk_designs` designs, each one call of :func:`diffsusp.io.batch.run` (one compiled program, shared by
    the start scan and the map); a design on which a road diverged gives NaN. ``store`` (:func:`map_store`)
    keeps the finished chunks, and those it already holds are read back, not computed (resume).
    Returns (out, seconds, compile seconds)."""
    zs = np.asarray(zs, dtype=float)
    shared = (problem.base, problem.wheels, problem.consts)
    local, size, compile_s = _forward_program(problem, shared)
    chunks = ranges(len(zs), chunk_designs(problem))
    done = {}
    if store is not None:
        if store.chunks != chunks:
            raise ValueError(f"the store's plan ({len(store.chunks)} chunks) is not this batch's ({len(chunks)})")
        done = store.done()
        store.prepare()
    out = np.full((len(zs), 1 + len(CONSTRAINTS)), np.nan)
    t0 = time.perf_counter()
    for a, b in chunks:
        if (a, b) in done:
            out[a:b] = done[(a, b)]["out"]
            continue
        res = B.run(local, (zs[a:b],), shared, problem.spec.opts, batch=size)
        o = np.array(res["out"], dtype=float)
        o[res["diverged_step"] >= 0] = np.nan
        out[a:b] = o
        if store is not None:
            store.write(a, b, {"out": o})
        if progress:
            progress(b, len(zs), time.perf_counter() - t0)
    return out, time.perf_counter() - t0, compile_s


def grid(problem: Problem, points: int, progress=None, store: Optional[ChunkStore] = None):
    """Forward evaluation on a points x points grid of the first two free variables (log spaced over their box;
    others at their start values). Returns (axes (2, points) in engineering units, out (P, P, 6), seconds,
    compile seconds); constraints not enforced read -1. ``store``: see :func:`forward_batch`."""
    if len(problem.free) < 2:
        raise ValueError("the map needs two free variables")
    axes = [np.linspace(problem.lower[i], problem.upper[i], points) for i in range(2)]
    zz = np.array([[np.r_[a, b, problem.start[2:]] for b in axes[1]] for a in axes[0]])  # (P, P, n)
    out, seconds, compile_s = forward_batch(problem, zz.reshape(-1, zz.shape[-1]), progress, store)
    enforce = problem.consts["enforce"] > 0
    out[:, 1:][:, ~enforce] = -1.0
    return np.exp(np.array(axes)), out.reshape(points, points, -1), seconds, compile_s


def map_store(problem: Problem, points: int, folder: str, key: str = "--out") -> ChunkStore:
    """The chunk files of a points x points :func:`grid` in ``folder/chunks`` (``folder/plan.json`` beside),
    checked against the problem (the core config, the [design] keys that set a design's value) and the model's
    sources; ``key`` is the option a bad file's error names."""
    design = {k: v for k, v in problem.design.items() if k not in SEARCH_KEYS}
    spec = {"config": problem.core_config(), "design": design, "points": points}
    return ChunkStore(folder, "design-map", spec, points * points, chunk_designs(problem), names=["out"], key=key,
                      differs="a different config, [design] section or map size",
                      plan_hint="design.n_roads (the designs per chunk)")
