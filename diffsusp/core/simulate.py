"""``simulate``: one pure function from parameters and wheel inputs to metrics and decimated outputs.

``simulate(params, wheel, opts)`` is jit-, vmap- and grad-compatible: ``params`` (a :class:`Params`
pytree) and ``wheel`` (a :class:`diffsusp.road.WheelInput`) are numeric pytrees, ``opts`` (an
:class:`Options`) is static. It starts from the static equilibrium, advances the scaled state with the
chosen fixed-step method in a checkpointed ``lax.scan``, reduces the metrics online at every step and
returns the outputs decimated every ``opts.save_every`` steps.

A run that blows up (a non-finite state or a deviation beyond 1e4 scaled units: 10 m, 10 000 bar)
freezes its state at the last good step and reports the step and the state entry in
``Result.diverged_step`` / ``diverged_entry``, so that no NaN reaches the outputs; :func:`check` turns that
into a :class:`SimulationError` with what to change. The metrics of a diverged run cover only the steps
before it and must not be used: test ``diverged_step >= 0`` (batched studies must drop or flag such runs).
"""

# Annotations are evaluated (no ``from __future__ import annotations``), so that help() shows their shapes.
import dataclasses
import functools
from typing import Annotated, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import hydraulics as H
from . import integrate as I
from . import metrics as M
from . import model
from . import road as R
from . import route as RT
from . import vehicle as V
from .params import Options, Params
from .road import WheelInput
from .. import runtime
from ..runtime import kept_jit
from ..shapes import Metrics, PerRunIndex, State, Trace
from ..units import BAR, GRAVITY, KMH, LITRE, MM

# The model at one stage of a step, jitted so that the stages of a step, alike in shapes, are traced once
# (XLA inlines the calls: the compiled program is the same).
_stage_frame = jax.jit(model.frame, static_argnums=(4,))

# A scaled deviation beyond this is no physical state: 10 m, 10 000 bar, 100 m/s, 10 m^3 of oil.
BLOWUP = 1.0e4


class Result(NamedTuple):
    """What :func:`simulate` returns; shapes in the annotations (:mod:`diffsusp.shapes`)."""

    metrics: Metrics  # hard metrics
    smooth: Metrics  # their differentiable versions
    trace: Trace
    final_state: State  # SI state at the end
    diverged_step: PerRunIndex  # -1 if the run stayed finite
    diverged_entry: PerRunIndex  # index of the state entry that blew up first


class SimulationError(RuntimeError):
    """A run diverged: says when, which state and what to change."""


class _Carry(NamedTuple):
    y: jax.Array
    running: M.Running
    bad_step: jax.Array
    bad_entry: jax.Array
    # The valves' opening at the stage times of the step about to be taken, computed by the step before, since
    # computing it inside the step (or reading it from the chunk's inputs) repeats it in every kernel that uses
    # it: 12-18 % of a step (docs/performance.md).
    valves: jax.Array


class _Run(NamedTuple):
    """What every stage of a run reads and none changes: its inputs and the constants derived from them once."""

    params: Params
    wheel: WheelInput
    statics: model.Statics  # as a step reads them: a native batch's shared entries stay unbatched
    statics_b: model.Statics  # one per trajectory, batch last (for a single run the step's)
    ref: jax.Array  # the SI static state the scaled state deviates from: (n[, B])
    scale: jax.Array  # the scale of each state entry, against the trailing batch axis: (n[, 1])
    tyre_static: jax.Array  # the tyres' static load, N
    group_static: Optional[jax.Array]  # each group's static tyre load, N (G[, B]), where the run reports its stability
    route_table: Optional[RT.Table]  # the route's ground sampled once for the steps' lookups (route.table), or None
    sections: list  # the Wk weighting's biquads at the step (metrics.wk_sections)
    segments: jax.Array  # the road's interpolants, built once outside the loop (road.segment_table)
    dt: float | jax.Array  # opts.dt_s, or simulate_at's traced step

    @property
    def batched(self) -> bool:
        """Whether the state carries a trailing batch axis (a native batch of wheel inputs)."""
        return self.wheel.h.ndim == 3


def _warn_if_float32():
    """One warning (at trace time) where JAX computes in float32 because x64 is off: no silent float32."""
    if not jax.config.jax_enable_x64:
        import warnings

        warnings.warn("diffsusp: jax_enable_x64 is off, so this simulation computes in float32 (the model is "
                      "specified in float64): call diffsusp.configure() before the first computation",
                      Float32Warning, stacklevel=3)


class Float32Warning(UserWarning):
    """A simulation traced with x64 off (float32)."""


# A single trajectory of up to this many steps runs in well under a second even as LLVM's unoptimised build,
# which compiles about 2 s sooner (docs/performance.md): diffsusp simulate's run, which runs once.
QUICK_STEPS = 50_000


def _short_single(arguments) -> bool:
    return (runtime.in_one_off_runs() and arguments["wheel"].h.ndim == 2
            and arguments["opts"].n_steps <= QUICK_STEPS)


@kept_jit(static_argnames=("opts",), quick=_short_single)
def simulate(params: Params, wheel: WheelInput, opts: Options = Options()) -> Result:
    """Simulate the vehicle on ``wheel`` inputs for ``opts.duration_s`` from rest.

    Args:
        params: numeric parameters, SI (``diffsusp.params.default_params()`` for the default vehicle).
        wheel: road or wheel-input history (``diffsusp.road``); a batch of B of them (e.g.
            ``jax.vmap(iso8608_road)(keys)``) simulates B trajectories, each params leaf then shared by the
            batch or one per trajectory (the batch rule of :mod:`diffsusp.shapes`).
        opts: static structure (groups, step, method, decimation).
    Returns:
        :class:`Result`: metrics in bar, mm, s, m/s^2 and decimated traces; for a batch every leaf leads with
        the axis of B, as ``jax.vmap(simulate)`` over the batched leaves would give (and equal to it). The
        shapes: ``help(diffsusp.Result)``, and of the dicts' keys ``help(diffsusp.shapes.Metrics)``,
        ``help(diffsusp.shapes.Trace)``.

    A batch runs natively rather than through vmap: the state is (n, B), every operation of a step is
    elementwise over the trailing batch axis, which XLA's CPU backend vectorises (a vmapped step puts the
    batch first and the 4 corners last). ``rosenbrock-dense`` (a dense Jacobian per trajectory) is vmapped.
    """
    return _simulate(params, wheel, opts, None)


@kept_jit(static_argnames=("opts",))
def simulate_at(params: Params, wheel: WheelInput, opts: Options, dt_s: Annotated[jax.Array, "()"],
                record: Annotated[jax.Array, "()"] = True) -> Result:
    """:func:`simulate` with the step ``dt_s`` an argument: one compiled program runs at any step (the step
    chooser's pilot, :mod:`diffsusp.stepsize`). ``opts.dt_s`` is the finest step it may be given (the program
    holds ``opts.n_steps`` steps); it takes ``round(opts.duration_s / dt_s)`` of them and skips the rest.
    The metrics are simulate's at that step with the extremes of the cubic between steps (as a chosen step
    takes them, ``Options.cubic_extremes``). The traces hold a sample before every ``opts.save_every``-th of
    the program's ``opts.n_steps`` steps, the run's being those before its own steps only:
    :func:`traces_at` takes them out at a decimation of the step's. ``record``: a traced switch of the traces
    (False: zeros, and the steps skip their samples), so that runs that need only the metrics (the pilot's)
    and a run that needs the traces share one program."""
    dtype = model.dtype_of(params)  # the step in the parameters' type: a float32 run stays float32
    return _simulate(params, wheel, opts, jnp.asarray(dt_s, dtype=dtype), jnp.asarray(record, dtype=bool))


def traces_at(trace: dict, opts: Options, dt_s: float, save_every: int) -> dict:
    """The traces of :func:`simulate_at` (run with ``opts``, ``opts.save_every`` 1, at the step ``dt_s``) as
    :func:`simulate` at that step with ``save_every`` records them: the samples before steps 0, save_every,
    2 save_every, ... of its round(duration / dt_s) steps. Host arrays (NumPy); a batch's time axis second."""
    if opts.save_every != 1:
        raise ValueError("traces_at takes the traces of a program that records every step (opts.save_every = 1)")
    n = int(round(opts.duration_s / float(dt_s)))
    kept = slice(0, -(-n // save_every) * save_every, save_every)
    at = (slice(None), kept) if np.ndim(trace["t_s"]) == 2 else kept  # a batch: the time axis second
    return {k: np.asarray(v)[at] for k, v in trace.items()}


def _simulate(params: Params, wheel, opts: Options, step_s, record=None) -> Result:
    """:func:`simulate` at the step ``opts.dt_s`` (``step_s`` None) or at a traced ``step_s``; ``record``: None
    (the traces recorded), or a traced switch of them."""
    _warn_if_float32()
    batched = wheel.h.ndim == 3
    n_batch = wheel.h.shape[0] if batched else None
    p_axes = batch_axes(params, opts, n_batch)
    if batched and opts.method == "rosenbrock-dense":
        return jax.vmap(_simulate, in_axes=(p_axes, _wheel_axes(wheel), None, None, None))(params, wheel, opts, step_s,
                                                                                          record)
    if batched and 0 < opts.block < n_batch:
        return _in_blocks(params, p_axes, wheel, opts, n_batch, step_s, record)
    dt = opts.dt_s if step_s is None else step_s
    active = None if step_s is None else jnp.round(opts.duration_s / step_s).astype(int)
    run = _prepare(params, wheel, opts, p_axes, dt)
    carry = _start(run, opts, p_axes)
    carry, trace = _integrate(run, opts, p_axes, carry, active, record)
    if M.dense(opts, dt):  # the end of the run is a sample too: a metric still moving there is then no step short
        carry = carry._replace(running=_end_sample(run, opts, carry, opts.n_steps if active is None else active))
    return _finish(run, opts, carry, trace)


def _prepare(params: Params, wheel, opts: Options, p_axes, dt) -> _Run:
    """The rest state, statics and constants of a run, computed once rather than at every step."""
    batched = wheel.h.ndim == 3
    if batched:
        n_batch = wheel.h.shape[0]
        ref = _per_trajectory(model.static_state, params, opts, p_axes, n_batch)
        st_b = _per_trajectory(model.statics, params, opts, p_axes, n_batch)
        st = _step_statics(params, p_axes, opts, st_b)
    else:
        ref = model.static_state(params, opts)
        st = st_b = model.statics(params, opts)
    scale = model.state_scale(model.layout(opts), ref.dtype)
    tyre_static = st.load + params.vehicle.unsprung_mass_kg * GRAVITY
    group_static = _group_static(params, st, opts, ref.shape[1:]) if opts.support else None
    sections = M.wk_sections(dt)
    scale_b = scale[:, None] if batched else scale  # per-entry constants broadcast against the batch axis
    return _Run(params, wheel, st, st_b, ref, scale_b, tyre_static, group_static, _route_table(wheel, st, opts),
                sections, R.segment_table(wheel), dt)


def _route_table(wheel, st, opts: Options):
    """The route's ground on a grid from behind the rearmost line to past where the front line is a second after
    the run, once per run: the steps look it up (a cubic) instead of evaluating its transitions. None: no route."""
    route = getattr(wheel, "route", None)
    if route is None or wheel.tracks is not None:
        return None
    start = -jnp.max(st.lag) - 1.0
    end = lambda r: RT.motion(r, opts.duration_s + 1.0)[0] + 1.0  # noqa: E731
    if RT.geometry_batched(route):  # a ground per trajectory
        return jax.vmap(lambda r: RT.table(r, start, end(r)), in_axes=(RT.batch_axes(route),))(route)
    # One ground for the batch (its speeds may differ): one table, to past the farthest trajectory's end.
    return RT.table(route, start, jnp.max(end(route)))


def _wheel_axes(wheel):
    """vmap's in_axes of a native batch of wheel inputs: 0 for every leaf but the route's fields the batch shares
    (route.batch_axes)."""
    axes = jax.tree.map(lambda _: 0, wheel)
    route = getattr(wheel, "route", None)
    return axes if route is None else dataclasses.replace(axes, route=RT.batch_axes(route))


def _per_trajectory(f, params: Params, opts: Options, p_axes, n_batch: int):
    """``f(params, opts)`` of each trajectory of a native batch, batch last, as the batched state holds it."""
    return jax.vmap(lambda p: f(p, opts), in_axes=(p_axes,), out_axes=-1, axis_size=n_batch)(params)


def _start(run: _Run, opts: Options, p_axes) -> _Carry:
    """The carry at t = 0: at rest, the reductions seeded from the statics, no divergence yet."""
    if run.batched:
        start = jax.vmap(functools.partial(_rest_carry, opts), in_axes=(_wheel_axes(run.wheel), p_axes, -1, -1),
                         out_axes=-1)
        carry = start(run.wheel, run.params, run.ref, run.statics_b)
    else:
        carry = _rest_carry(opts, run.wheel, run.params, run.ref, run.statics)
    return carry._replace(valves=_valves_at(run, opts, jnp.asarray(0)))


def _rest_carry(opts: Options, wheel, params: Params, x0, st) -> _Carry:
    """One trajectory's carry at rest, without the valves (which the whole batch computes at once)."""
    fr0 = model.frame(jnp.asarray(0.0), x0, params, wheel, opts, statics_=st)
    running = M.start(st.pressure / BAR, 0.0, fr0.travel / MM, opts, params.operation)
    return _Carry(jnp.zeros(model.layout(opts).size, x0.dtype), running, jnp.asarray(-1), jnp.asarray(-1), None)


def _integrate(run: _Run, opts: Options, p_axes, carry: _Carry, active, record=None):
    """All the steps in a checkpointed scan, the road sampled a chunk ahead: (carry at the end, traces or None)."""
    return I.scan_steps(
        functools.partial(_step, run, opts),
        carry,
        opts.n_steps,
        opts.save_every,
        opts.checkpoint_every,
        sample=functools.partial(_record, run, opts, p_axes) if opts.save_every else None,
        prepare=functools.partial(_road_ahead, run, opts),
        active=active,
        record=record,
    )


def _step(run: _Run, opts: Options, k, c: _Carry, road) -> _Carry:
    """Step k: advance the state, fold it into the reductions, freeze a run that blew up."""
    t = k.astype(run.ref.dtype) * run.dt
    mid = t + 0.5 * run.dt  # the step's rectangular-pulse reading time (see model.frame)
    stages = [(_stage_road(opts, road, i), c.valves[i]) for i in range(4)]
    y_new, x, fr = _advance(run, opts, t, mid, c.y, stages)
    running = _fold(run, opts, c.running, t, x, fr, stages[0][0])
    y_next, bad_step, bad_entry = _guard(c, k, y_new)
    return _Carry(y_next, running, bad_step, bad_entry, _valves_at(run, opts, k + 1))


def _stage_road(opts: Options, road, i):
    """Stage i's entry of a step's road read ahead (:func:`_road_ahead`'s rows of the step and the next): (y,
    ydot[, (a_x, a_y), the route's Ground at the step's start, which only the metrics read])."""
    j, ahead = I.distinct_nodes(opts.method)[1][i]
    return (tuple(jax.tree.map(lambda a: a[ahead, j], part) for part in road[:3])
            + tuple(jax.tree.map(lambda a: a[0], part) for part in road[3:]))


def _advance(run: _Run, opts: Options, t, mid, y, stages):
    """The scaled state a step on with ``opts.method``, and the SI state and frame at its start (for the metrics)."""
    p, st, dt = run.params, run.statics, run.dt
    f = functools.partial(_scaled_rates, run, opts, mid)
    if run.ref.dtype == jnp.float64 and opts.method != "rosenbrock-dense":
        # RK4 is affine invariant, and so is a W-method whose W-matrix is transformed with the state (the
        # Jacobian pieces in SI units): the stages are taken in physical units, so that the state is scaled
        # once a step rather than at every stage (the same step to rounding; docs/performance.md). In
        # float32 the physical entries would lose the digits of their small excursions from rest (a band
        # 20x further from float64's, tests/test_simulate.py::test_float32_stays_near_float64).
        rates = functools.partial(_rates, run, opts, mid)
        x = _physical(run, y)
        fr = _frame(run, opts, mid, t, x, stages[0])
        if opts.method == "rosenbrock":
            jac = model.hydraulic_jacobian(t, x, p, opts, fr.rates, dt, stages[0][1], scaled=False, statics_=st)
            solve = model.hydraulic_solver(model.hydraulic_structure(opts), _held(jac, opts), dt)
            x_new = I.rosenbrock_step(rates, t, x, dt, k1=fr.rates, solve=solve, inputs=stages)
        else:
            x_new = I.rk4_step(rates, t, x, dt, k1=fr.rates, inputs=stages)
        return (x_new - run.ref) / run.scale, x, fr
    if opts.method == "rosenbrock":
        k1, (x, fr) = _frame_scaled(run, opts, mid, t, y, stages[0])
        jac = _held(model.hydraulic_jacobian(t, x, p, opts, fr.rates, dt, stages[0][1], statics_=st), opts)
        solve = model.hydraulic_solver(model.hydraulic_structure(opts), jac, dt)
        return I.rosenbrock_step(f, t, y, dt, k1=k1, solve=solve, inputs=stages), x, fr
    if opts.method == "rosenbrock-dense":
        first = functools.partial(_frame_scaled, run, opts, mid, inputs=stages[0])
        J, (k1, (x, fr)) = _jac_and_value(first, t, y)
        return I.rosenbrock_step(f, t, y, dt, J=_held(J, opts), k1=k1, inputs=stages), x, fr
    k1, (x, fr) = _frame_scaled(run, opts, mid, t, y, stages[0])
    return I.rk4_step(f, t, y, dt, k1=k1, inputs=stages), x, fr


def _fold(run: _Run, opts: Options, running: M.Running, t, x, fr, road) -> M.Running:
    """The reductions with the SI state ``x`` and its frame at time t folded in (``road``: the step's road read
    ahead, its route's ground at t the last entry): the metrics are computed online."""
    Z, Zd = x[0], x[3 + model.layout(opts).n_cylinders]
    veh = run.params.vehicle
    ground = road[3] if len(road) > 3 else None
    if ground is not None:  # heights from the route's ground under the vehicle (docs/model.md section 10)
        Z, Zd = Z - ground.height, Zd - ground.rate
    if fr.command is not None:  # and from the commanded height during a lift (docs/model.md section 11)
        Z, Zd = Z - fr.command, Zd - fr.command_rate
    stability = _stability(veh, run.statics.arms, opts, x, fr, ground, run.group_static) if opts.support else None
    events = None
    if opts.operation:
        events = ((x[1], x[2]), x[model.layout(opts).relief_oil])
    return M.update(running, t, fr, Z, run.tyre_static, run.statics.accumulator.volume_m3,
                    run.params.impact.time_s, opts, run.sections, Zd=Zd, dt=run.dt, stability=stability,
                    events=events)


def _stability(veh, arms, opts: Options, x, fr, ground, group_static):
    """(the stability angle of every edge of the support (deg), each group's load over its static one) of the SI
    state x with its frame: the groups' loads are the sums of their tyres' vertical forces (docs/model.md
    section 10); ``ground`` the route's under the vehicle (its accelerations), or None."""
    accel = None if ground is None else (ground.a_x, ground.a_y)
    angles = V.stability_angles(veh, arms, opts.groups, opts.support, (x[1], x[2]), accel)
    return angles, H.group_sum(fr.tyre_force, opts.corner_group, len(opts.groups)) / group_static


def _group_static(params: Params, st, opts: Options, batch_shape=()):
    """Each group's static load, N (G, *batch_shape): the sum of its tyres' static forces (the suspension's load
    and its unsprung mass), against a native batch's trailing axis where given."""
    tyre = st.load + params.vehicle.unsprung_mass_kg * GRAVITY
    return H.group_sum(tyre * jnp.ones(tyre.shape[:1] + tuple(batch_shape), tyre.dtype), opts.corner_group,
                       len(opts.groups))


def _guard(c: _Carry, k, y_new):
    """(state, diverged step, entry) after step k: a run that blew up keeps its last good state, so no NaN spreads."""
    fresh = (c.bad_step < 0) & (_count_blown(y_new) > 0)
    bad_step = jnp.where(fresh, k, c.bad_step)
    # Which entry blew up is looked for only on a step where some run did (under vmap: on every step).
    entry = c.bad_entry.dtype
    worst = jax.lax.cond(
        jnp.any(fresh), lambda: _largest_entry(y_new).astype(entry), lambda: jnp.zeros(jnp.shape(fresh), entry)
    )
    bad_entry = jnp.where(fresh, worst, c.bad_entry)
    return jnp.where((bad_step < 0), y_new, c.y), bad_step, bad_entry


def _record(run: _Run, opts: Options, p_axes, c: _Carry, k):
    """The decimated outputs before step k, for the traces."""
    t = k.astype(run.ref.dtype) * run.dt
    x = _physical(run, c.y)
    if run.batched:
        sample = jax.vmap(functools.partial(_sample, opts, t), in_axes=(-1, _wheel_axes(run.wheel), p_axes, -1))
        return sample(x, run.wheel, run.params, run.statics_b)
    return _sample(opts, t, x, run.wheel, run.params, run.statics)


def _sample(opts: Options, t, x, wheel, params: Params, st):
    """One trajectory's outputs at time t in the units the traces report."""
    fr = model.frame(t, x, params, wheel, opts, statics_=st)
    veh = params.vehicle
    yr, _ = R.evaluate(wheel, t, st.lag, lateral_m=V.lateral_positions(veh, st.arms))
    ground = model.route_ground(wheel, t, veh)
    height, wheels = x[0], x[model.layout(opts).wheels]
    if ground is not None:  # heights from the ground plane under the vehicle; the attitude stays the world's
        plane = ground.height - ground.grade * st.arms.b + ground.cross_slope * st.arms.a
        height, yr, wheels = height - ground.height, yr - plane, wheels - plane
    out = {
        "t_s": t,
        "pressure_bar": fr.corner_pressure / BAR,
        "height_mm": height / MM,
        "roll_mrad": x[1] * 1e3,  # ISO 8855: > 0 lifts the left side
        "pitch_mrad": x[2] * 1e3,  # > 0 lifts the rear
        "wheel_mm": wheels / MM,
        "road_mm": yr / MM,
        "stroke_mm": fr.travel / MM,
        "tyre_force_kN": fr.tyre_force / 1e3,
        "accumulator_oil_L": fr.accumulator_oil / LITRE,
    }
    if ground is not None:
        out.update({"route_s_m": ground.s, "speed_kmh": ground.speed / KMH, "ground_mm": ground.height / MM,
                    "grade_percent": 100 * ground.grade, "cross_slope_percent": 100 * ground.cross_slope,
                    "a_x_mps2": ground.a_x, "a_y_mps2": ground.a_y})
    if fr.command is not None:  # the supply circuit: heights from the commanded one, the sections' flows
        out.update({"height_mm": out["height_mm"] - fr.command / MM, "height_command_mm": fr.command / MM,
                    "valve_flow_L_per_min": fr.valve_flow / LITRE * 60.0})
    if opts.support:  # where the resultant meets the ground, the support's smallest angle, each group's load
        px, py = V.resultant_point(veh, (x[1], x[2]), None if ground is None else (ground.a_x, ground.a_y))
        angles, loads = _stability(veh, st.arms, opts, x, fr, ground, _group_static(params, st, opts))
        out.update({"resultant_x_m": px, "resultant_y_m": py, "stability_angle_deg": jnp.min(angles, axis=0),
                    "group_load_fraction": loads})
    return out


def _end_sample(run: _Run, opts: Options, c: _Carry, k_end) -> M.Running:
    """The reductions with the state at t = k_end dt folded in, since the steps fold the state at their start only."""
    k_end = jnp.asarray(k_end)
    t = k_end.astype(run.ref.dtype) * run.dt
    road = _road_ahead(run, opts, jnp.reshape(k_end, (1,)))
    x = _physical(run, c.y)
    # The pulse is read at the last step's midpoint.
    at_end = _stage_road(opts, road, 0)
    fr = _frame(run, opts, t - 0.5 * run.dt, t, x, (at_end, _valves_at(run, opts, k_end)[0]))
    return _fold(run, opts, c.running, t, x, fr, at_end)


def _finish(run: _Run, opts: Options, carry: _Carry, trace) -> Result:
    """The metrics from the reductions and the SI final state, batch first, as the caller reads them."""
    if run.batched:
        hard, smooth = jax.vmap(lambda r, sb: M.finish(r, sb, opts, run.dt), in_axes=(-1, -1))(
            carry.running, run.statics_b.pressure / BAR)
        trace = jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), trace) if trace else {}
        return Result(hard, smooth, trace, _physical(run, carry.y).T, carry.bad_step, carry.bad_entry)
    hard, smooth = M.finish(carry.running, run.statics.pressure / BAR, opts, run.dt)
    return Result(hard, smooth, trace or {}, _physical(run, carry.y), carry.bad_step, carry.bad_entry)


def _physical(run: _Run, y):
    """The SI state of the scaled deviation y (``model.scaled_rhs``'s map)."""
    return run.ref + run.scale * y


def _frame(run: _Run, opts: Options, t_pulse, t, x, inputs):
    """The model at one stage, its road and valves read ahead (``inputs``), the pulse at ``t_pulse``."""
    road, valve = inputs
    return _stage_frame(t, x, run.params, run.wheel, opts, t_pulse, road, valve, run.statics)


def _frame_scaled(run: _Run, opts: Options, t_pulse, t, y, inputs):
    """The scaled rates at the scaled state y, and (SI state, frame) for the metrics."""
    x = _physical(run, y)
    fr = _frame(run, opts, t_pulse, t, x, inputs)
    return fr.rates / run.scale, (x, fr)


def _scaled_rates(run: _Run, opts: Options, t_pulse, t, y, inputs):
    """The scaled rates alone, as a stepper calls them at its later stages."""
    return _frame_scaled(run, opts, t_pulse, t, y, inputs)[0]


def _rates(run: _Run, opts: Options, t_pulse, t, x, inputs):
    """The SI rates, for the stages taken in physical units."""
    return _frame(run, opts, t_pulse, t, x, inputs).rates


def _stage_times(run: _Run, opts: Options, ks, nodes=None):
    """The stage times of steps ks, shape ks.shape + (4,) + (1,) if batched (against the batch axis)."""
    times = I.stage_times(ks.astype(run.ref.dtype) * run.dt, run.dt, opts.method, nodes)
    return times.reshape(times.shape + (1,) * run.batched)


def _road_ahead(run: _Run, opts: Options, ks):
    """The road at the distinct nodes of steps ks and of the step after them (integrate.distinct_nodes), (len(ks)
    + 1, nodes, n cylinders[, B]), sampled a chunk ahead of its steps; on a route also its accelerations there,
    (a_x, a_y) of (len(ks) + 1, nodes[, B]) each, as a third entry, and the Ground under the centre of gravity at
    the steps' starts, (len(ks) + 1[, B]) each field, as a fourth. A step reads its stages from its row and the
    next (:func:`_stage_road`), in place: a copy laid out per stage cost about 4 % of a run (docs/performance.md)."""
    # One vectorised lookup at the step's distinct times only gives the values of a lookup per stage, which
    # costs 6 % more (docs/performance.md).
    nodes, sources = I.distinct_nodes(opts.method)
    corners_axis = -1 - run.batched  # (..., nodes, 1 cylinder[, 1 batch])
    times = jnp.expand_dims(_stage_times(run, opts, jnp.concatenate([ks, ks[-1:] + 1]), nodes), corners_axis)
    lateral = V.lateral_positions(run.params.vehicle, run.statics.arms)
    if run.route_table is None:
        return R.evaluate(run.wheel, times, run.statics.lag, run.segments, lateral)
    # The route's motion and accelerations depend on time only: computed once with the road, not at every stage.
    # A loop over the nodes makes the motion an array: XLA would recompute it in every fusion that reads it (the
    # road's gather, the route's, each output's), about a third of a route's cost (docs/performance.md).
    by_node = jax.lax.map(functools.partial(RT.motion, run.wheel.route),
                          jnp.moveaxis(jnp.squeeze(times, corners_axis), 1, 0))
    motion = tuple(jnp.moveaxis(m, 0, 1) for m in by_node)
    road = R.evaluate(run.wheel, times, run.statics.lag, run.segments, lateral, run.route_table,
                      tuple(jnp.expand_dims(m, corners_axis) for m in motion))
    veh = run.params.vehicle
    accel = model.route_accelerations(run.wheel, None, veh, run.route_table, motion)
    # The metrics read the ground at stage 0 only (the step's start): its height and slopes are looked up there.
    j = sources[0][0]
    ground = model.route_ground(run.wheel, None, veh, run.route_table, tuple(m[:, j] for m in motion))
    return road + (accel, ground)


def _valves_at(run: _Run, opts: Options, k):
    """The valves' opening at the stage times of step k: (4 stages[, 1 or B])."""
    return H.valve_open(_stage_times(run, opts, k), run.params.accumulator,
                        run.params.operation if opts.operation else None)


# Params fields with an axis of their own, last (diffsusp.params): always (per line) or optionally (per group).
_PER_LINE = ("axle_x_m",)
_PER_GROUP = model.PER_GROUP
_PER_EVENT = ("event_start_s", "event_height_m", "event_rate_mps")  # one value per event, last


def batch_axes(params: Params, opts: Options, n_batch=None):
    """0 for the params leaves that carry the batch's axis (first), None for those shared by a batch of
    ``n_batch`` trajectories (all None for a single run); refuses a leaf of any other shape."""
    n, lines, groups = n_batch, opts.n_lines, len(opts.groups)

    def axis(path, a):
        name, shape = path[-1].name, tuple(jnp.shape(a))
        if name in _PER_LINE:
            allowed = {(lines,): None, (n, lines): 0}
        elif name in _PER_GROUP:  # (G,) shared by a batch unless G = B: then (B,) is per trajectory
            allowed = {(): None, (groups,): None, (n,): 0, (n, groups): 0}
        elif name in _PER_EVENT:  # (E,) shared, (B, E) per trajectory: E is the leaf's own last axis
            events = shape[-1] if shape else "E"
            allowed = {(events,): None, (n, events): 0}
        else:
            allowed = {(): None, (n,): 0}
        allowed = {k: v for k, v in allowed.items() if None not in k}  # a single run: no batch shapes
        if shape not in allowed:
            raise ValueError(f"params field {name} of shape {shape}: {' or '.join(map(str, allowed))} for "
                             f"{lines} axle lines, {groups} groups" + (f" and a batch of {n}" if n else ""))
        return allowed[shape]

    return jax.tree_util.tree_map_with_path(axis, params)


def _step_statics(params: Params, p_axes, opts: Options, st_b: model.Statics) -> model.Statics:
    """The statics as a native batch's step reads them: what the batch shares stays shared, a column (n, 1) or
    a scalar, rather than a copy per trajectory (``st_b``, the vmapped statics): a per-trajectory copy of a
    shared constant is one more array each stage reads (the step ran 12-15 % slower with them)."""
    shared = lambda tree: all(a is None for a in jax.tree.leaves(tree, is_leaf=lambda x: x is None))  # noqa: E731
    if shared((p_axes.vehicle, p_axes.linkage, p_axes.cylinder)):
        st = model.statics(params, opts, accumulator=False)
        st = jax.tree.map(lambda a: a[..., None] if jnp.ndim(a) else a, st)
    else:
        st = st_b
    acc, cg = params.accumulator, np.asarray(opts.corner_group)
    spread = {}
    for f in model.PER_GROUP:
        v, axis = jnp.asarray(getattr(acc, f)), getattr(p_axes.accumulator, f)
        if axis is None and v.ndim:  # one per group, shared: (G,) -> (n, 1)
            spread[f] = v[cg][:, None]
        elif v.ndim == 2:  # per trajectory and group: (B, G) -> (n, B)
            spread[f] = jnp.moveaxis(v[:, cg], -1, 0)
    return st._replace(accumulator=dataclasses.replace(acc, **spread))


def _in_blocks(params: Params, p_axes, wheel, opts: Options, n_batch: int, step_s=None, record=None) -> Result:
    """A batch of B trajectories as ceil(B / opts.block) equal native blocks, one after the other
    (``lax.map``), padded with copies of the last trajectory to a whole number of blocks; the padding is
    dropped from the results. ``p_axes``: 0 for the per-trajectory params leaves, None for shared ones."""
    n_blocks = -(-n_batch // opts.block)
    size = -(-n_batch // n_blocks)  # equal blocks, at most n_blocks - 1 padded trajectories
    pad = n_blocks * size - n_batch

    def split(a):
        a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a
        return a.reshape((n_blocks, size) + a.shape[1:])

    # lax.map maps every leaf it is given: shared leaves stay outside, as None in the mapped tree.
    def over_axes(axes, f, *trees):
        return jax.tree.map(f, axes, *trees, is_leaf=lambda x: x is None)

    w_axes = _wheel_axes(wheel)
    mapped = [over_axes(axes, lambda ax, a: None if ax is None else split(a), tree)
              for axes, tree in ((p_axes, params), (w_axes, wheel))]

    def one(block):
        bp, bw = block
        shared = lambda axes, tree, b: over_axes(axes, lambda ax, a, x: a if ax is None else x, tree, b)  # noqa: E731
        return _simulate(shared(p_axes, params, bp), shared(w_axes, wheel, bw), opts, step_s, record)

    out = jax.lax.map(one, tuple(mapped))
    return jax.tree.map(lambda a: a.reshape((n_blocks * size,) + a.shape[2:])[:n_batch], out)


def _held(jacobian, opts: Options):
    """The W-matrix's Jacobian as derivatives see it: constant for ``opts.sensitivity == "w-method"``."""
    return jax.lax.stop_gradient(jacobian) if opts.sensitivity == "w-method" else jacobian


def _count_blown(y):
    """How many entries of y (state axis 0; (n,) or (n, B)) are NaN or beyond ``BLOWUP`` in size.

    Counted by a product with a vector of ones rather than a reduction over axis 0: XLA's CPU backend emits
    that reduction, fused with the step's last update, as a scalar loop per trajectory, which cost 11 % of
    a ROS34PW2 step (``docs/performance.md``). The count of 0/1 entries is exact.
    """
    blown = ~(jnp.abs(y) < BLOWUP)  # NaN compares False: counted too
    return jnp.ones(y.shape[0], y.dtype) @ blown.astype(y.dtype)


def _largest_entry(y):
    """argmax_i |y_i| over the state axis 0 with NaN as the largest (works for (n,) and (n, B))."""
    a = jnp.abs(y)
    a = jnp.where(jnp.isnan(a), jnp.inf, a)
    return jnp.argmax(a, axis=0)


def _jac_and_value(frame_scaled, t, y):
    """Jacobian of the scaled rates in y, the rates and the frame, from one forward-mode pass."""

    def rates(yy):
        r, aux = frame_scaled(t, yy)
        return r, (r, aux)

    J, aux = jax.jacfwd(rates, has_aux=True)(y)
    return J, aux


# Causes of a divergence that :func:`diagnose` tells apart, by what the last good state shows.
GEOMETRY, PRESSURE, STEP = "the linkage's geometric limit", "a pressure limit", "the time step"
INPUT = "an input the model cannot follow"  # a step half as long diverges too
TIPPED = "the vehicle tipped over its support"  # the resultant's ground point left the support polygon
NEAR_LIMIT = 0.05  # a wheel travel within this fraction of the linkage's range of an end is at the limit
PRESSURE_LIMIT_BAR = 2000.0  # far beyond any cylinder's rating: the hydraulics have run away


def diagnose(result: Result, params: Params, opts: Options, wheel=None) -> tuple[str, str]:
    """(cause, advice) of a diverged single run, read from its last good state (``Result.final_state``).

    Tipped over: given ``Options.support``, the smallest stability angle before the divergence was negative (the
    resultant of gravity and inertia met the ground outside the support polygon: a tall load in a bend, on a
    cross-slope or braking, docs/model.md section 10), whatever the state then blew up in.
    The linkage's geometric limit: a wheel travel within ``NEAR_LIMIT`` of an end of the range in which the
    balance arm exists (``kinematics.travel_range``), or a road input beyond it; a pressure limit: a node
    pressure beyond ``PRESSURE_LIMIT_BAR`` or below absolute zero; otherwise the time step, which a smaller one
    may cure (the step was checked against the linearised model at rest, not against the motion reached).
    With the ``wheel`` input that cause is measured rather than assumed: the run is repeated at half the step,
    and where that diverges too the cause is an input (an absurd value), not the step.
    """
    from . import kinematics as K
    from .params import cylinder_labels
    from ..units import P_ATM

    x = np.asarray(result.final_state, dtype=float)
    if opts.support:  # the angles of the last good state, with the route's accelerations then
        t = int(np.asarray(result.diverged_step)) * opts.dt_s
        accel = None if wheel is None else model.route_accelerations(wheel, t, params.vehicle)
        angles = np.asarray(V.stability_angles(params.vehicle, model.statics_compiled(params, opts).arms,
                                               opts.groups, opts.support, (x[1], x[2]), accel))
        if np.min(angles) < 0:
            k, m = int(np.argmin(angles)), len(opts.support)
            edge = f"G{opts.support[k] + 1}-G{opts.support[(k + 1) % m] + 1}"
            return TIPPED, (f"the stability angle of the support was {float(np.min(angles)):.1f} deg at t = {t:.2f} s "
                            f"over the edge {edge} (the resultant's ground point outside the polygon of the groups' "
                            "load centres): lower the centre of gravity (vehicle.cg_z_m) or drive the route slower, "
                            "with wider bends or less cross-slope (route.segments)")
    lay = model.layout(opts)
    link = params.linkage
    labels = cylinder_labels(opts.n_lines)
    u = x[lay.wheels] - np.asarray(V.attachment_heights(x[0], x[1], x[2], model.statics(params, opts).arms))
    lo, hi = (float(np.asarray(v)) for v in K.travel_range(link))
    span = hi - lo
    road_mm = 0.0
    if wheel is not None and np.size(wheel.h):
        road_mm = float(np.max(np.abs(np.asarray(wheel.h)))) / MM
    near = [labels[i] for i in range(len(u)) if u[i] - lo < NEAR_LIMIT * span or hi - u[i] < NEAR_LIMIT * span]
    limits = f"the balance arm allows wheel travel from {lo / MM:+.0f} to {hi / MM:+.0f} mm"
    if near:
        where = f"wheel travel {', '.join(f'{c} {u[labels.index(c)] / MM:+.0f} mm' for c in near)}"
        road = f" (the road spans +-{road_mm:.0f} mm)" if road_mm else ""
        return GEOMETRY, (f"{where} and {limits}{road}: a smaller step does not help; use a smoother road "
                          "(road.class) or a lower road.speed_kmh, or a linkage with more travel (linkage)")
    p_bar = x[lay.pressure] / BAR
    worst = float(p_bar[np.argmax(np.abs(p_bar))])
    if worst > PRESSURE_LIMIT_BAR or worst < -P_ATM / BAR:
        return PRESSURE, (f"a node pressure reached {worst:.0f} bar gauge (static {float(np.max(model.static_pressure(params, opts))) / BAR:.0f} "
                          "bar): the oil column is bottomed or torn; enlarge accumulator.orifice_mm or "
                          "accumulator.volume_L, or lower the load or the road input")
    if wheel is not None:
        half = simulate(params, wheel, dataclasses.replace(opts, dt_s=opts.dt_s / 2, save_every=0))
        if int(np.asarray(half.diverged_step)) >= 0:
            t_half = int(np.asarray(half.diverged_step)) * opts.dt_s / 2
            return INPUT, (f"a step half as long ({opts.dt_s / 2:g} s) diverges too, at t = {t_half:.4f} s, so a "
                           f"smaller step does not help ({limits}, pressures within range): check the inputs, first "
                           "any value warned as outside its plausible range, and the load and road they meet")
    advice = ("use solver.method = \"rosenbrock\"" if opts.method == "rk4"
              else f"halve solver.dt_s (to {opts.dt_s / 2:g} s)")
    return STEP, (f"the motion reached a stiffness the step {opts.dt_s:g} s cannot follow ({limits}, pressures "
                  f"within range): {advice}")


def check(result: Annotated[Result, "()"], opts: Options, params: Optional[Params] = None,
          wheel: Optional[Annotated[WheelInput, "()"]] = None) -> None:
    """Raise :class:`SimulationError` if the run diverged (outside jit); with ``params`` the message gives the
    cause and the advice that fits it (:func:`diagnose`)."""
    step = int(np.asarray(result.diverged_step))
    if step < 0:
        return
    names = model.layout(opts).names()
    entry = names[int(np.asarray(result.diverged_entry))]
    if params is None:
        hint = ("use solver method 'rosenbrock'" if opts.method == "rk4" else "halve solver.dt_s") + \
            ", or enlarge accumulator.orifice_mm / check the hard stops (accumulator.volume_L, precharge_bar)"
    else:
        cause, advice = diagnose(result, params, opts, wheel)
        hint = f"cause: {cause}; {advice}"
    raise SimulationError(
        f"the simulation diverged at t = {step * opts.dt_s:.4f} s: {entry} blew up (dt_s = {opts.dt_s:g}, "
        f"method {opts.method}); {hint}"
    )
