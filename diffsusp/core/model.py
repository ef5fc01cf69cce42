"""The one module that knows the state vector: layout, scaling, static state and right-hand side.

State (SI, before scaling), for n = 2N cylinders and G hydraulic groups:

| slice              | what                                   | unit  | scale  |
|--------------------|----------------------------------------|-------|--------|
| 0                  | platform heave Z                       | m     | 1e-3   |
| 1, 2               | roll theta_x, pitch theta_y            | rad   | 1e-3   |
| 3 : 3+n            | wheel heights z_1..z_n                 | m     | 1e-3   |
| 3+n : 6+2n         | the 3+n velocities, same order         | m/s   | 1e-2   |
| next G             | node pressures (gauge; with links: the manifolds) | Pa | 1e5 |
| next n             | accumulator line flows Q_i (into acc.) | m^3/s | 1e-3   |
| next n             | gas volumes V_g,i                      | m^3   | 1e-3   |
| next n             | gas temperatures T_i                   | K     | 1      |
| with links: next n | cylinder pressures p_i (gauge)         | Pa    | 1e5    |
| with links: next n | link flows q_i (cylinder to manifold)  | m^3/s | 1e-3   |
| with the supply circuit (``Options.operation``, docs/model.md section 11):         |
| next G             | valve sections' spool flows Q_v        | m^3/s | 1e-3   |
| next G             | the levelling errors' integrals        | m s   | 1e-3   |
| next 4             | filtered roll, pitch, mean lift, command | rad, m | 1e-3 |
| next G             | oil out through each relief valve      | m^3   | 1e-3   |

The integrator advances ``y = (x - x_static) / scale``: deviations from the static equilibrium in mm,
mrad, cm/s, bar, L/s, L and K, all O(1), which keeps float32 usable and the Jacobian well conditioned.
"""

# Annotations are evaluated (no ``from __future__ import annotations``), so that help() shows their shapes.
import dataclasses
from typing import Annotated, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..runtime import kept_jit
from ..shapes import Array, Jacobian
from . import hydraulics as H
from . import kinematics as K
from . import operation as OP
from . import road as R
from . import route as RT
from . import vehicle as V
from .params import Accumulator, Options, Params, cylinder_labels, replace


class Layout(NamedTuple):
    """Index slices of the state for n cylinders, G hydraulic groups, links on or off and the supply circuit."""

    n_groups: int
    n_cylinders: int = 4
    links: bool = False
    operation: bool = False

    @property
    def n_mech(self):
        return 6 + 2 * self.n_cylinders

    @property
    def n_hydraulic(self):
        """The entries up to and including the links: the state without the supply circuit."""
        return self.n_mech + self.n_groups + (5 if self.links else 3) * self.n_cylinders

    @property
    def size(self):
        return self.n_hydraulic + (3 * self.n_groups + 4 if self.operation else 0)

    def _supply(self, k, count):  # the k-th block of the supply circuit, after the hydraulics
        start = self.n_hydraulic + k * self.n_groups
        return slice(start, start + count)

    @property
    def valve_flow(self):
        return self._supply(0, self.n_groups)

    @property
    def level_integral(self):
        return self._supply(1, self.n_groups)

    @property
    def filters(self):
        """The filtered roll, pitch, mean lift and command of the levelling loop."""
        return self._supply(2, 4)

    @property
    def relief_oil(self):
        start = self.n_hydraulic + 2 * self.n_groups + 4
        return slice(start, start + self.n_groups)

    def _block(self, k):  # the k-th per-cylinder block after the node pressures
        start = self.n_mech + self.n_groups + k * self.n_cylinders
        return slice(start, start + self.n_cylinders)

    @property
    def wheels(self):
        return slice(3, 3 + self.n_cylinders)

    @property
    def wheel_rates(self):
        return slice(6 + self.n_cylinders, self.n_mech)

    @property
    def pressure(self):
        return slice(self.n_mech, self.n_mech + self.n_groups)

    @property
    def flow(self):
        return self._block(0)

    @property
    def gas_volume(self):
        return self._block(1)

    @property
    def temperature(self):
        return self._block(2)

    @property
    def cylinder_pressure(self):
        """The cylinders' own pressures (links on); with links off each cylinder reads its group's node."""
        return self._block(3)

    @property
    def link_flow(self):
        return self._block(4)

    def names(self):
        """A name with its SI unit for every state entry (for messages and diagnostics)."""
        c = cylinder_labels(self.n_cylinders // 2)
        node = "p_manifold" if self.links else "p_node"
        return (
            ["Z [m]", "theta_x [rad]", "theta_y [rad]"]
            + [f"z_{k} [m]" for k in c]
            + ["dZ/dt [m/s]", "dtheta_x/dt [rad/s]", "dtheta_y/dt [rad/s]"]
            + [f"dz_{k}/dt [m/s]" for k in c]
            + [f"{node}{g + 1} [Pa]" for g in range(self.n_groups)]
            + [f"Q_{k} [m^3/s]" for k in c]
            + [f"V_gas_{k} [m^3]" for k in c]
            + [f"T_gas_{k} [K]" for k in c]
            + ([f"p_{k} [Pa]" for k in c] + [f"q_link_{k} [m^3/s]" for k in c] if self.links else [])
            + (self._supply_names() if self.operation else [])
        )

    def _supply_names(self):
        g = range(1, self.n_groups + 1)
        return ([f"Q_valve_G{k} [m^3/s]" for k in g] + [f"level_integral_G{k} [m s]" for k in g]
                + ["theta_x_filtered [rad]", "theta_y_filtered [rad]", "lift_filtered [m]", "command_filtered [m]"]
                + [f"relief_oil_G{k} [m^3]" for k in g])


def layout(opts: Options) -> Layout:
    return Layout(len(opts.groups), opts.n_cylinders, opts.links, opts.operation)


def _scale_entries(lay: Layout) -> np.ndarray:
    """The scale of every state entry (the module table), as a NumPy array: known when the program is traced."""
    n = lay.n_cylinders
    parts = [np.full(3 + n, 1e-3), np.full(3 + n, 1e-2), np.full(lay.n_groups, 1e5), np.full(n, 1e-3),
             np.full(n, 1e-3), np.full(n, 1.0)]
    if lay.links:
        parts += [np.full(n, 1e5), np.full(n, 1e-3)]
    if lay.operation:
        parts += [np.full(3 * lay.n_groups + 4, 1e-3)]
    return np.concatenate(parts)


def state_scale(lay: Layout, dtype=float):
    """The scale s of every state entry (the module table): the integrator's y is (x - x_static) / s."""
    return jnp.asarray(_scale_entries(lay), dtype)


def dtype_of(params: Params):
    """The floating type of the parameters (float64 by default; float32 if all leaves are float32)."""
    return jnp.result_type(*jax.tree.leaves(params))


def as_float32(tree):
    """``tree`` with its floating leaves as float32 (its integers as they are): parameters and a road so cast run
    in float32 arithmetic, which a simulation takes from its parameters' type (:func:`dtype_of`)."""
    def cast(a):
        a = jnp.asarray(a)
        return a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a

    return jax.tree.map(cast, tree)


PER_GROUP = ("volume_m3", "precharge_Pa")  # the accumulator fields that may hold one value per group


def cylinder_accumulator(acc: Accumulator, opts: Options) -> Accumulator:
    """The accumulators with a per-group field (last axis, :mod:`diffsusp.params`) spread to the cylinders
    (axis 0, batch axes trailing); fields that are one value for every group are left as they are."""
    def spread(v):
        v = jnp.asarray(v)
        if v.ndim == 0:
            return v
        if v.shape[-1] != len(opts.groups):
            raise ValueError(f"a per-group accumulator value of shape {v.shape}: its last axis must have one "
                             f"entry per group ({len(opts.groups)})")
        return jnp.moveaxis(v[..., np.asarray(opts.corner_group)], -1, 0)

    return dataclasses.replace(acc, **{f: spread(getattr(acc, f)) for f in PER_GROUP})


class Statics(NamedTuple):
    """What the right-hand side needs of the layout and the static equilibrium, computed once per run.

    Per-cylinder arrays (n, *batch); ``group_pressure`` (G, *batch). ``accumulator``: the parameters with
    per-group values spread to the cylinders (:func:`cylinder_accumulator`)."""

    arms: tuple  # (a_i, b_i), m: lever arms about the centre of gravity
    lag: jax.Array  # x_1 - x_i, m: how far behind the first line each cylinder meets the road
    load: jax.Array  # G_i at rest, N
    tyre_deflection: jax.Array  # delta_st,i, m
    pressure: jax.Array  # each cylinder's static pressure, Pa
    group_pressure: jax.Array  # each group's static pressure, Pa
    accumulator: Accumulator


def statics(params: Params, opts: Options, accumulator: bool = True) -> Statics:
    """The layout's lever arms and road delays and the static load split (docs/model.md section 9) of one vehicle
    (unbatched params; a native batch vmaps it with the batch axis last); ``accumulator=False`` leaves the
    accumulator out (None): the rest reads only the vehicle, linkage and cylinder."""
    veh = params.vehicle
    n = jnp.shape(veh.axle_x_m)[-1] * 2
    if n != opts.n_cylinders:
        raise ValueError(f"vehicle.axle_x_m has {n // 2} lines but the groups cover {opts.n_cylinders} cylinders")
    arms = V.lever_arms(veh)
    G_group = V.static_group_loads(arms, opts.groups, veh.sprung_mass_kg)
    take = np.asarray(opts.corner_group)
    area = H.piston_area(params.cylinder)
    p_group = K.static_cylinder_force(G_group, params.linkage) / area
    load = G_group[take]
    return Statics(arms, V.line_lags(veh), load, V.static_tyre_deflection(load, veh), p_group[take], p_group,
                   cylinder_accumulator(params.accumulator, opts) if accumulator else None)


def statics_compiled(params: Params, opts: Options) -> Statics:
    """:func:`statics` as one compiled program, for callers outside a trace (the config's checks, the reports):
    its few dozen operations run one by one would each be a program of their own. The statics read the groups
    alone, so the program is keyed by them: runs of other steps, lengths or methods share it."""
    return _statics_of_groups(params, Options(groups=opts.groups))


@kept_jit(static_argnames=("opts",), quick=True)  # run once, briefly: compiled quickly
def _statics_of_groups(params: Params, opts: Options) -> Statics:
    return statics(params, opts)


@kept_jit(static_argnames=("opts",), quick=True)  # run once, briefly: compiled quickly
def static_pressure(params: Annotated[Params, "()"], opts: Options = Options()) -> Annotated[Array, "(n_cyl,)"]:
    """Static pressure of each cylinder (gauge, Pa): ``p_g = G_g L2 / (L1 A)`` of its group's load (jitted,
    ``opts`` static, as :func:`linearise`)."""
    return statics(params, opts).pressure


def static_state(params: Params, opts: Options):
    """SI state at rest on flat ground: x = 0, node pressures from the load split, each accumulator charged
    isothermally at the wall temperature against its group's pressure (docs/model.md sections 4 and 9)."""
    lay = layout(opts)
    st = statics(params, opts)
    acc = st.accumulator
    dt = dtype_of(params)
    n = lay.n_cylinders
    vg = H.static_gas_volume(st.pressure, acc) * jnp.ones(n, dt)
    parts = [jnp.zeros(lay.n_mech, dt), st.group_pressure.astype(dt), jnp.zeros(n, dt), vg,
             jnp.ones(n, dt) * acc.wall_temperature_K]
    if lay.links:
        parts += [st.pressure.astype(dt), jnp.zeros(n, dt)]
    if lay.operation:  # the valves shut, the loop at rest, no relief oil yet
        parts += [jnp.zeros(3 * lay.n_groups + 4, dt)]
    return jnp.concatenate(parts)


@jax.custom_jvp
def _rows(pieces):
    """``jnp.concatenate(pieces)`` (along axis 0), whose tangents of a native batch (pieces (n_i, B)) are
    written block by block into zeros (``dynamic_update_slice``) rather than concatenated.

    The same values and derivatives. Under ``jax.jacfwd`` (a vmap of the tangents) a concatenation of the
    tangents moves to axis 1 of (tangents, n, batch) arrays, which XLA's CPU backend fuses as a per-element
    choice among the pieces, so the forward-mode gradient runs faster with the tangents written in place
    (``docs/performance.md``). The values, and the tangents of one trajectory (what a vmap over trajectories,
    diffrax's or the dense Rosenbrock's, sees), stay a concatenation: under that vmap the update slices
    become scatters, which run slower.
    """
    return jnp.concatenate(pieces)


@_rows.defjvp
def _rows_jvp(primals, tangents):
    (pieces,), (dpieces,) = primals, tangents
    value = jnp.concatenate(pieces)
    if value.ndim < 2:
        return value, jnp.concatenate(dpieces)
    out, start = jnp.zeros_like(value), 0
    for piece in dpieces:
        out = jax.lax.dynamic_update_slice_in_dim(out, piece.astype(out.dtype), start, axis=0)
        start += piece.shape[0]
    return value, out


class Frame(NamedTuple):
    """Everything the right-hand side computes at one instant (SI), for outputs and metrics."""

    rates: jax.Array  # dx/dt, SI
    corner_pressure: jax.Array  # (n,) pressure in each cylinder (its group's node, or its own with links), Pa
    suspension_force: jax.Array  # (n,) G_i, N
    tyre_force: jax.Array  # (n,) N
    travel: jax.Array  # (n,) cylinder stroke x_i, m
    accumulator_oil: jax.Array  # (n,) V_oil, m^3
    platform_accel: jax.Array  # Z'', m/s^2
    pressure_rate: jax.Array  # (n,) d(corner_pressure)/dt, Pa/s: the metrics' cubic between steps
    accumulator_flow: jax.Array  # (n,) Q, the flow through each accumulator's line and throttle, m^3/s
    # With the supply circuit (Options.operation), else None: the command Z_ref (m) and its rate (m/s), the
    # platform's mean lift above its wheels h_mean (m), each group's delivered valve flow (G,) (m^3/s), and each
    # accumulator's pressure (n,) (Pa), for the event metrics.
    command: Optional[jax.Array] = None
    command_rate: Optional[jax.Array] = None
    lift: Optional[jax.Array] = None
    valve_flow: Optional[jax.Array] = None
    accumulator_pressure: Optional[jax.Array] = None


def frame(t, x, params: Params, wheel, opts: Options, t_pulse=None, road=None, valve=None, statics_=None) -> Frame:
    """Evaluate the model at time t and SI state x.

    ``t_pulse``: time at which a rectangular impact pulse is read (default t). A fixed-step integrator passes
    the midpoint of its step, so that a pulse edge on a step boundary acts on exactly the steps it covers
    (reading it at each stage would make the error first order in dt); smooth pulses are read at t.
    ``road``: the wheel inputs ``road.evaluate(wheel, t, lag)`` if already sampled (the simulation
    samples them ahead for a whole chunk of steps), and on a route its accelerations
    (:func:`route_accelerations`) as a third entry; default: looked up here.
    ``valve``: the valves' opening ``hydraulics.valve_open(t, accumulator)`` if already computed (the
    simulation computes it a step ahead and carries it); default: computed here.
    ``statics_``: :func:`statics` of the run, if already computed (the simulation computes it once).
    """
    lay = layout(opts)
    st = statics(params, opts) if statics_ is None else statics_
    veh, cyl, oil = params.vehicle, params.cylinder, params.oil
    acc = st.accumulator
    cg = opts.corner_group
    Z, thx, thy = x[0], x[1], x[2]
    z = x[lay.wheels]
    Zd, thxd, thyd = x[3 + lay.n_cylinders], x[4 + lay.n_cylinders], x[5 + lay.n_cylinders]
    zd = x[lay.wheel_rates]
    p_node = x[lay.pressure]
    Q, vg, T = x[lay.flow], x[lay.gas_volume], x[lay.temperature]

    u = z - V.attachment_heights(Z, thx, thy, st.arms)
    ud = zd - V.attachment_heights(Zd, thxd, thyd, st.arms)
    stroke, ratio = K.stroke_and_ratio(u, params.linkage)
    stroke_rate = -ratio * ud
    area = H.piston_area(cyl)
    p = x[lay.cylinder_pressure] if lay.links else H.group_take(p_node, cg)
    G = p * area * ratio + veh.seal_damping_Ns_per_m * ud

    if road is None:
        road = R.evaluate(wheel, t, st.lag, lateral_m=V.lateral_positions(veh, st.arms))
    y_road, yd_road = road[:2]
    F_tyre = V.tyre_force(st.tyre_deflection + y_road - z, yd_road - zd, veh)
    imp = params.impact
    F_ext = V.impact_force(t if t_pulse is None else jnp.where(imp.rise_s > 0, t, t_pulse), imp)
    accel = road[2] if len(road) > 2 else route_accelerations(wheel, t, veh)
    Zdd, thxdd, thydd, zdd = V.accelerations(G, F_tyre, F_ext, veh, imp, st.arms, (thx, thy), accel)

    op = params.operation if lay.operation else None
    open_ = H.valve_open(t, acc, op) if valve is None else valve
    pilot = p_acc = None
    if lay.operation:  # the compensated accumulators follow their cylinders while an event isolates them
        gate = acc.connected * op.isolate * op.compensate * OP.in_event(t, op)
        pilot = gate * H.pilot_conductance(vg, T, acc, op.compensation_s)
        p_acc = H.accumulator_pressure(vg, T, acc)  # once: the branch and the event metrics read it
    dQ, dvg, dT = H.branch_rates(p, Q, vg, T, open_, acc, oil, pilot, p_acc)
    out = area * stroke_rate + open_ * Q  # oil leaving each cylinder's chamber but through its link
    if lay.links:
        q = x[lay.link_flow]
        dp_cyl = -oil.bulk_modulus_Pa / H.cylinder_volumes(stroke, cyl) * (out + q)
        dq = (p - H.group_take(p_node, cg) - H.line_resistance(params.link, oil) * q) / H.line_inertance(params.link, oil)
        stiffness = oil.bulk_modulus_Pa / params.link.manifold_volume_m3
        dp = stiffness * H.group_sum(q, cg, lay.n_groups)
        tail = [dp_cyl, dq]
    else:
        stiffness = oil.bulk_modulus_Pa / H.node_volumes(stroke, cyl, cg, lay.n_groups)
        dp = -stiffness * H.group_sum(out, cg, lay.n_groups)
        tail = []
    supply = {}
    if lay.operation:
        q_in, q_relief, supply_rates, supply = _supply(t, x, opts, params, st, p_node, u, area * ratio)
        supply["accumulator_pressure"] = p_acc
        dp = dp + stiffness * (q_in - q_relief)
        tail = tail + supply_rates

    rates = _rows([jnp.stack([Zd, thxd, thyd]), zd, jnp.stack([Zdd, thxdd, thydd]), zdd, dp, dQ, dvg, dT] + tail)
    p_rate = dp_cyl if lay.links else H.group_take(dp, cg)
    return Frame(rates, p, G, F_tyre, stroke, acc.volume_m3 - vg, Zdd, p_rate, Q, **supply)


def group_lever_arms(arms, opts: Options):
    """(a_g, b_g): the lateral and longitudinal lever arms of each group's load centre about the centre of gravity
    (its cylinders' mean), (G, *batch), so that ``a_g theta_x + b_g theta_y`` is the platform's height there."""
    return tuple(jnp.stack([sum(v[i] for i in g) / len(g) for g in opts.groups]) for v in (arms.a, arms.b))


def _supply(t, x, opts: Options, params: Params, st: Statics, p_node, u, oil_per_lift):
    """The supply circuit's flows into the nodes and its states' rates (docs/model.md section 11): (delivered flow,
    relief flow) per group (m^3/s), the rates of the valve flows, integrals, filters and relief oil, and the
    :class:`Frame` entries it adds. ``p_node``: the pressures the sections feed (the nodes, or with links the
    manifolds); ``u``: each wheel's height relative to its attachment (m, + up); ``oil_per_lift``: each cylinder's
    oil per unit of wheel lift at its present stroke, A dx/du (m^2)."""
    lay, op, cg = layout(opts), params.operation, opts.corner_group
    q_valve, integral = x[lay.valve_flow], x[lay.level_integral]
    filtered, thx, thy = x[lay.filters], x[1], x[2]
    z_ref, v_ref = OP.command(t, op)
    lift = -jnp.mean(u, axis=0)  # the platform above its wheels, as the stroke sensors see it
    a_g, b_g = group_lever_arms(st.arms, opts)
    error = a_g * filtered[0] + b_g * filtered[1] + (filtered[2] - filtered[3])  # > 0: the group's corner too high
    command = H.group_sum(oil_per_lift, cg, lay.n_groups) * (v_ref - op.k_p_per_s * error - op.k_i_per_s2 * integral)
    d_valve = (OP.saturate(command, op.valve_flow_m3s) - q_valve) / op.valve_lag_s
    signal = jnp.stack([thx, thy, lift, z_ref + jnp.zeros_like(lift)])
    d_filtered = (signal - filtered) / op.filter_s
    q_in, q_relief = OP.supply_flows(p_node, q_valve, op)
    entries = dict(command=z_ref, command_rate=v_ref, lift=lift, valve_flow=q_in)
    return q_in, q_relief, [d_valve, error, d_filtered, q_relief], entries


def _at_centre_of_gravity(route, t, veh, motion=None):
    """(s, v, a_x, s_cg) at time t: line 1's distance, speed and acceleration (``motion``, if computed), and the
    centre of gravity's distance."""
    s, v, ax = RT.motion(route, t) if motion is None else motion
    return s, v, ax, s - (V.per_cylinder(veh.axle_x_m)[0] - veh.cg_x_m)


def route_accelerations(wheel, t, veh, table=None, motion=None):
    """(a_x, a_y) of the sprung mass at time t on the wheel input's route (m/s^2; a_y = v^2 kappa at the centre
    of gravity's distance), None without a route (docs/model.md section 10). ``table``: the route's
    :func:`diffsusp.core.route.table` to look the curvature up in; ``motion``: its (s, v, a_x) at t if computed."""
    route = getattr(wheel, "route", None)
    if route is None:
        return None
    _, v, ax, s_cg = _at_centre_of_gravity(route, t, veh, motion)
    kappa = RT.curvature(route, s_cg) if table is None else RT.lookup(table, s_cg, ground=False)[4]
    return ax, v * v * kappa


class Ground(NamedTuple):
    """The route's ground under the centre of gravity at a time: its height (m) and rate (m/s), the grade and
    cross-slope there (fractions), the route's accelerations (m/s^2), its distance and speed (m, m/s)."""

    height: jax.Array
    rate: jax.Array
    grade: jax.Array
    cross_slope: jax.Array
    a_x: jax.Array
    a_y: jax.Array
    s: jax.Array
    speed: jax.Array


def route_ground(wheel, t, veh, table=None, motion=None):
    """The :class:`Ground` under the centre of gravity at time t on the wheel input's route, None without one: what
    heights are measured from on a route (docs/model.md section 10). ``table``: the route's
    :func:`diffsusp.core.route.table` to look the ground up in (default: evaluated); ``motion``: the route's
    (s, v, a_x) at t, if computed."""
    route = getattr(wheel, "route", None)
    if route is None:
        return None
    s, v, ax, s_cg = _at_centre_of_gravity(route, t, veh, motion)
    if table is None:
        z, grade, cross, dcross = RT.surface(route, s_cg)
        kappa = RT.curvature(route, s_cg)
    else:
        z, grade, cross, dcross, kappa = RT.lookup(table, s_cg)
    y = veh.cg_y_m
    return Ground(z + y * cross, v * (grade + y * dcross), grade, cross, ax, v * v * kappa, s, v)


def scaled_rhs(params: Params, wheel, opts: Options):
    """``f(t, y)`` of the scaled deviation state, and the maps between y and the SI state."""
    lay = layout(opts)
    ref = static_state(params, opts)
    scale = state_scale(lay, ref.dtype)
    st = statics(params, opts)

    def to_si(y):
        return ref + scale * y

    def f(t, y):
        return frame(t, to_si(y), params, wheel, opts, statics_=st).rates / scale

    return f, to_si


def without_events(params: Params) -> Params:
    """The parameters with no lift or lower event (docs/model.md section 11): the model at rest, whatever the time,
    as the linearisations read it (the levelling loop stays, with its gains)."""
    none = jnp.zeros(jnp.shape(params.operation.event_start_s)[:-1] + (0,))
    return replace(params, operation__event_start_s=none, operation__event_height_m=none, operation__event_rate_mps=none)


def structure(opts: Options) -> Options:
    """The fields of ``opts`` the right-hand side reads (the groups, the links, the supply circuit), the rest
    at their defaults: programs of the model alone are keyed by them, shared by runs of any step, length,
    method or output."""
    return Options(groups=opts.groups, links=opts.links, operation=opts.operation)


def linearise(params: Annotated[Params, "()"], opts: Options) -> Jacobian:
    """Jacobian of the scaled right-hand side at rest on a flat road with no impact and no lift or lower event
    (``jax.jacfwd``).

    Its eigenvalues are those of the SI model (the scaling is a similarity transform). One compiled program per
    :func:`structure` of ``opts`` (called outside a trace it runs as one, not operation by operation).
    """
    return _linearise(params, structure(opts))


@kept_jit(static_argnames=("opts",), quick=True)  # run once, briefly: compiled quickly
def _linearise(params: Params, opts: Options) -> Jacobian:
    quiet = without_events(replace(params, impact__force_N=0.0 * params.impact.force_N))
    f, _ = scaled_rhs(quiet, R.flat_road(), opts)
    return jax.jacfwd(f, argnums=1)(jnp.asarray(0.0), jnp.zeros(layout(opts).size))


def hydraulic_structure(opts: Options):
    """Static indices of the stiff hydraulic sub-system: node pressures (hubs) and the n accumulator
    branches (leaves of 3 entries: Q_i, V_g,i, T_i), each attached to its cylinder's node."""
    lay = layout(opts)
    q, v, T = lay.flow.start, lay.gas_volume.start, lay.temperature.start
    hubs = tuple(range(lay.pressure.start, lay.pressure.stop))
    leaves = tuple((q + i, v + i, T + i) for i in range(lay.n_cylinders))
    if lay.links:  # with links each branch hangs from its cylinder's pressure, which hangs from its link
        sl_p, sl_q = lay.cylinder_pressure, lay.link_flow
        return hubs, leaves, tuple(opts.corner_group), tuple(range(sl_p.start, sl_p.stop)), \
            tuple(range(sl_q.start, sl_q.stop))
    return hubs, leaves, tuple(opts.corner_group)


def hydraulic_solver(structure, pieces, dt):
    """``v -> W^-1 v`` of the W-method (``integrate.arrow_solver``) for :func:`hydraulic_structure` and the
    pieces of :func:`hydraulic_jacobian`."""
    from . import integrate as I

    hubs, leaves, leaf_hub, *link_index = structure
    J_leaf, J_leaf_hub, J_hub_leaf, J_hub, *link = pieces
    links = (*link_index, *link[0]) if link_index else None
    return I.arrow_solver(hubs, leaves, leaf_hub, J_leaf, J_leaf_hub, J_hub_leaf, J_hub, dt, links=links)


def hydraulic_jacobian(t, x, params: Params, opts: Options, rates=None, dt=None, valve=None, scaled=True,
                       statics_=None):
    """Jacobian pieces of the stiff hydraulic sub-system, scaled (default) or SI, for ``integrate.arrow_solver``.

    The stiff modes live here: the orifice's flow-dependent resistance, the diaphragm stops, a short
    thermal time constant, and their coupling with the node pressure through the line (dQ/dt depends on
    p_node, dp_node/dt on Q). The linearly implicit method treats this part implicitly; the mechanical part
    (platform, wheels, cylinder strokes) explicitly. Returns (J_leaf, J_leaf_hub, J_hub_leaf, J_hub): nested
    lists of the entries J_leaf[i][j], J_leaf_hub[i], J_hub_leaf[i] (each (n,) per cylinder, or None where
    structurally zero) and J_hub (G,),
    each with the batch axes of x (if any) trailing; with links a fifth piece, the link chain
    (J_pq, J_qp, J_qq, J_qm, J_mq) of ``integrate.arrow_solver``, and the branches hang from the cylinders'
    own pressures. ``valve``: the valves' opening at t, if already
    computed (as for :func:`frame`). ``scaled=False``: the same pieces in SI units, d rate_i / d state_j (the
    scaled ones are these times s_j / s_i, a diagonal similarity, so a W-method takes the same step in either).
    """
    lay = layout(opts)
    st = statics(params, opts) if statics_ is None else statics_
    acc, oil, cyl = st.accumulator, params.oil, params.cylinder
    cg = opts.corner_group
    p = x[lay.cylinder_pressure] if lay.links else H.group_take(x[lay.pressure], cg)
    open_ = H.valve_open(t, acc) if valve is None else valve
    entry = _scale_entries(lay) if scaled else np.ones(lay.size)  # the scales of p and (Q, V_g, T), or SI
    s_p = float(entry[lay.pressure][0])
    s = tuple(float(entry[sl][0]) for sl in (lay.flow, lay.gas_volume, lay.temperature))
    # Every branch is elementwise in its cylinder (and in any batch axes): entry [i][j] of the four 3 x 4
    # blocks is one (n, ...) array, d(rate_i / s_i) / d(input_j / s_j) (s = 1: SI units).
    rows = H.branch_jacobian(p, x[lay.flow], x[lay.gas_volume], x[lay.temperature], open_, acc, oil)
    scales = (s_p,) + s

    def scaled_entry(d, ratio):  # None: a structural zero (``integrate.arrow_solver`` skips its terms)
        return None if d is None else d * ratio

    J_leaf = [[scaled_entry(rows[i][1 + j], scales[1 + j] / s[i]) for j in range(3)] for i in range(3)]
    J_leaf_hub = [scaled_entry(rows[i][0], s_p / s[i]) for i in range(3)]
    stroke, _ = K.stroke_and_ratio(x[lay.wheels] - V.attachment_heights(x[0], x[1], x[2], st.arms), params.linkage)
    if lay.links:
        v_node = H.cylinder_volumes(stroke, cyl)
    else:
        v_node = H.group_take(H.node_volumes(stroke, cyl, cg, lay.n_groups), cg)
    dp_dq = -oil.bulk_modulus_Pa / v_node * open_ * s[0] / s_p
    J_hub_leaf = [dp_dq, None, None]  # the node's pressure rate depends on its branches' flows alone
    if rates is not None:
        # The orifice's resistance 2 k |Q| vanishes at Q = 0 and grows with the flow: a Jacobian taken where
        # the flow reverses sees no stiffness, and the step then overshoots into a period-2 oscillation that
        # grows. A W-method keeps its order for any approximation, so W takes the orifice at the largest
        # flow the step can reach, |Q| + dt |dQ/dt|, which errs on the damped side.
        reach = dt * jnp.abs(rates[lay.flow])
        extra = open_ * H.throttle_stiffness(reach, acc, oil)
        J_leaf[0][0] = J_leaf[0][0] - extra
    J_hub = jnp.zeros_like(x[lay.pressure])
    if lay.operation:  # a relief valve that opens is stiff (its node's rate falls steeply with the pressure above it)
        slope = OP.relief_slope(x[lay.pressure], params.operation)
        hub_volume = (params.link.manifold_volume_m3 if lay.links
                      else H.node_volumes(stroke, cyl, cg, lay.n_groups))
        J_hub = -oil.bulk_modulus_Pa / hub_volume * slope
    if not lay.links:
        return J_leaf, J_leaf_hub, J_hub_leaf, J_hub
    s_q = float(entry[lay.link_flow][0])
    inertance, K_eff = H.line_inertance(params.link, oil), oil.bulk_modulus_Pa
    zero = jnp.zeros_like(x[lay.link_flow])
    chain = (-K_eff / v_node * s_q / s_p,  # dp_i/dq_i
             zero + s_p / (inertance * s_q),  # dq_i/dp_i
             zero - H.line_resistance(params.link, oil) / inertance,  # dq_i/dq_i
             zero - s_p / (inertance * s_q),  # dq_i/dp_manifold
             zero + K_eff / params.link.manifold_volume_m3 * s_q / s_p)  # dp_manifold/dq_i
    return J_leaf, J_leaf_hub, J_hub_leaf, J_hub, chain


def step_amplification(params: Params, opts: Options, dt: float):
    """Spectral radius of one step of ``opts.method`` on the model linearised at rest, step dt.

    A linear system ``y' = J y`` advances by ``y_{n+1} = R y_n``; the step is stable for the linearised
    model when every eigenvalue of R lies in the unit disc. This measures the method actually used (for
    "rosenbrock", its partly explicit W) rather than a bound for one eigenvalue at a time. Two compiled
    programs: :func:`linearise` (the one the other checks at rest run too, compiled once) and the step's matrix.
    """
    return _step_amplification(linearise(params, opts), params, opts, dt)


@kept_jit(static_argnames=("opts",), quick=True)  # run once, briefly: compiled quickly
def _step_amplification(J, params: Params, opts: Options, dt):
    """:func:`step_amplification` of the Jacobian at rest ``J`` (:func:`linearise`'s)."""
    from . import integrate as I

    n = J.shape[0]

    def f(t, y):
        return J @ y

    if opts.method == "rk4":
        step = lambda y: I.rk4_step(f, 0.0, y, dt)  # noqa: E731
    elif opts.method == "rosenbrock-dense":
        step = lambda y: I.rosenbrock_step(f, 0.0, y, dt, J=J)  # noqa: E731
    else:
        pieces = hydraulic_jacobian(jnp.asarray(0.0), static_state(params, opts), params, opts)
        solve = hydraulic_solver(hydraulic_structure(opts), pieces, dt)
        step = lambda y: I.rosenbrock_step(f, 0.0, y, dt, solve=solve)  # noqa: E731
    R = jax.vmap(step, out_axes=1)(jnp.eye(n))
    return jnp.max(jnp.abs(jnp.linalg.eigvals(R)))
