"""The one module that knows the state vector: layout, scaling, static state and right-hand side.

State (SI, before scaling), for G hydraulic groups:

| slice        | what                                   | unit  | scale  |
|--------------|----------------------------------------|-------|--------|
| 0            | platform heave Z                       | m     | 1e-3   |
| 1, 2         | roll theta_x, pitch theta_y            | rad   | 1e-3   |
| 3:7          | wheel heights z_1..z_4                 | m     | 1e-3   |
| 7:14         | the seven velocities, same order       | m/s   | 1e-2   |
| 14:14+G      | node pressures (gauge)                 | Pa    | 1e5    |
| next 4       | accumulator line flows Q_i (into acc.) | m^3/s | 1e-3   |
| next 4       | gas volumes V_g,i                      | m^3   | 1e-3   |
| next 4       | gas temperatures T_i                   | K     | 1      |

The integrator advances ``y = (x - x_static) / scale``: deviations from the static equilibrium in mm,
mrad, cm/s, bar, L/s, L and K, all O(1), which keeps float32 usable and the Jacobian well conditioned.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import hydraulics as H
from . import kinematics as K
from . import road as R
from . import vehicle as V
from .params import CORNERS, Options, Params, replace

N_MECH = 14


class Layout(NamedTuple):
    """Index slices of the state for a given number of hydraulic groups."""

    n_groups: int

    @property
    def size(self):
        return N_MECH + self.n_groups + 12

    @property
    def pressure(self):
        return slice(N_MECH, N_MECH + self.n_groups)

    @property
    def flow(self):
        return slice(N_MECH + self.n_groups, N_MECH + self.n_groups + 4)

    @property
    def gas_volume(self):
        return slice(N_MECH + self.n_groups + 4, N_MECH + self.n_groups + 8)

    @property
    def temperature(self):
        return slice(N_MECH + self.n_groups + 8, N_MECH + self.n_groups + 12)

    def names(self):
        """A name with its SI unit for every state entry (for messages and diagnostics)."""
        c = CORNERS
        return (
            ["Z [m]", "theta_x [rad]", "theta_y [rad]"]
            + [f"z_{k} [m]" for k in c]
            + ["dZ/dt [m/s]", "dtheta_x/dt [rad/s]", "dtheta_y/dt [rad/s]"]
            + [f"dz_{k}/dt [m/s]" for k in c]
            + [f"p_node{g + 1} [Pa]" for g in range(self.n_groups)]
            + [f"Q_{k} [m^3/s]" for k in c]
            + [f"V_gas_{k} [m^3]" for k in c]
            + [f"T_gas_{k} [K]" for k in c]
        )


def layout(opts: Options) -> Layout:
    return Layout(len(opts.groups))


def _scale_entries(lay: Layout) -> np.ndarray:
    """The scale of every state entry (the module table), as a NumPy array: known when the program is traced."""
    return np.concatenate([np.full(7, 1e-3), np.full(7, 1e-2), np.full(lay.n_groups, 1e5), np.full(4, 1e-3),
                           np.full(4, 1e-3), np.full(4, 1.0)])


def state_scale(lay: Layout, dtype=float):
    """The scale s of every state entry (the module table): the integrator's y is (x - x_static) / s."""
    return jnp.asarray(_scale_entries(lay), dtype)


def dtype_of(params: Params):
    """The floating type of the parameters (float64 by default; float32 if all leaves are float32)."""
    return jnp.result_type(*jax.tree.leaves(params))


def static_pressure(params: Params):
    """Cylinder pressure at rest (gauge, Pa): ``p = G L2 / (L1 A)`` with G the static corner load (Eq. 6)."""
    F = K.static_cylinder_force(V.static_corner_load(params.vehicle), params.linkage)
    return F / H.piston_area(params.cylinder)


def static_state(params: Params, opts: Options):
    """SI state at rest on flat ground: x = 0, node pressures from the load, accumulators charged
    isothermally at the wall temperature (model spec section 4, "static initial state")."""
    lay = layout(opts)
    p = static_pressure(params)
    acc = params.accumulator
    dt = dtype_of(params)
    vg = H.static_gas_volume(p, acc) * jnp.ones(4, dt)
    return jnp.concatenate(
        [
            jnp.zeros(N_MECH, dt),
            jnp.ones(lay.n_groups, dt) * p,
            jnp.zeros(4, dt),
            vg,
            jnp.ones(4, dt) * acc.wall_temperature_K,
        ]
    )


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
    corner_pressure: jax.Array  # (4,) node pressure seen by each cylinder, Pa
    suspension_force: jax.Array  # (4,) G_i, N
    tyre_force: jax.Array  # (4,) N
    travel: jax.Array  # (4,) cylinder stroke x_i, m
    accumulator_oil: jax.Array  # (4,) V_oil, m^3
    platform_accel: jax.Array  # Z'', m/s^2


def frame(t, x, params: Params, wheel, opts: Options, t_pulse=None, road=None, valve=None) -> Frame:
    """Evaluate the model at time t and SI state x.

    ``t_pulse``: time at which a rectangular impact pulse is read (default t). A fixed-step integrator passes
    the midpoint of its step, so that a pulse edge on a step boundary acts on exactly the steps it covers
    (reading it at each stage would make the error first order in dt); smooth pulses are read at t.
    ``road``: the wheel inputs ``road.evaluate(wheel, t, wheelbase)`` if already sampled (the simulation
    samples them ahead for a whole chunk of steps); default: looked up here.
    ``valve``: the valves' opening ``hydraulics.valve_open(t, accumulator)`` if already computed (the
    simulation computes it a step ahead and carries it); default: computed here.
    """
    lay = layout(opts)
    veh, cyl, acc, oil = params.vehicle, params.cylinder, params.accumulator, params.oil
    cg = opts.corner_group
    Z, thx, thy = x[0], x[1], x[2]
    z = x[3:7]
    Zd, thxd, thyd = x[7], x[8], x[9]
    zd = x[10:14]
    p_node = x[lay.pressure]
    Q, vg, T = x[lay.flow], x[lay.gas_volume], x[lay.temperature]

    u = z - V.attachment_heights(Z, thx, thy, veh)
    ud = zd - V.attachment_heights(Zd, thxd, thyd, veh)
    stroke, ratio = K.stroke_and_ratio(u, params.linkage)
    stroke_rate = -ratio * ud
    area = H.piston_area(cyl)
    p = H.group_take(p_node, cg)
    G = p * area * ratio + veh.seal_damping_Ns_per_m * ud

    y_road, yd_road = R.evaluate(wheel, t, veh.wheelbase_m) if road is None else road
    F_tyre = V.tyre_force(V.static_tyre_deflection(veh) + y_road - z, yd_road - zd, veh)
    imp = params.impact
    F_ext = V.impact_force(t if t_pulse is None else jnp.where(imp.rise_s > 0, t, t_pulse), imp)
    Zdd, thxdd, thydd, zdd = V.accelerations(G, F_tyre, F_ext, veh, imp)

    open_ = H.valve_open(t, acc) if valve is None else valve
    dQ, dvg, dT = H.branch_rates(p, Q, vg, T, open_, acc, oil)
    net_out = H.group_sum(area * stroke_rate + open_ * Q, cg, lay.n_groups)
    dp = -oil.bulk_modulus_Pa / H.node_volumes(stroke, cyl, cg, lay.n_groups) * net_out

    rates = _rows([jnp.stack([Zd, thxd, thyd]), zd, jnp.stack([Zdd, thxdd, thydd]), zdd, dp, dQ, dvg, dT])
    return Frame(rates, p, G, F_tyre, stroke, acc.volume_m3 - vg, Zdd)


def scaled_rhs(params: Params, wheel, opts: Options):
    """``f(t, y)`` of the scaled deviation state, and the maps between y and the SI state."""
    lay = layout(opts)
    ref = static_state(params, opts)
    scale = state_scale(lay, ref.dtype)

    def to_si(y):
        return ref + scale * y

    def f(t, y):
        return frame(t, to_si(y), params, wheel, opts).rates / scale

    return f, to_si


def linearise(params: Params, opts: Options):
    """Jacobian of the scaled right-hand side at rest on a flat road with no impact (``jax.jacfwd``).

    Its eigenvalues are those of the SI model (the scaling is a similarity transform).
    """
    quiet = replace(params, impact__force_N=0.0 * params.impact.force_N)
    f, _ = scaled_rhs(quiet, R.flat_road(), opts)
    return jax.jacfwd(f, argnums=1)(jnp.asarray(0.0), jnp.zeros(layout(opts).size))


def hydraulic_structure(opts: Options):
    """Static indices of the stiff hydraulic sub-system: node pressures (hubs) and the four accumulator
    branches (leaves of 3 entries: Q_i, V_g,i, T_i), each attached to its cylinder's node."""
    lay = layout(opts)
    q, v, T = lay.flow.start, lay.gas_volume.start, lay.temperature.start
    hubs = tuple(range(lay.pressure.start, lay.pressure.stop))
    leaves = tuple((q + i, v + i, T + i) for i in range(4))
    return hubs, leaves, tuple(opts.corner_group)


def hydraulic_jacobian(t, x, params: Params, opts: Options, rates=None, dt=None, valve=None, scaled=True):
    """Jacobian pieces of the stiff hydraulic sub-system, scaled (default) or SI, for ``integrate.arrow_solver``.

    The stiff modes live here: the orifice's flow-dependent resistance, the diaphragm stops, a short
    thermal time constant, and their coupling with the node pressure through the line (dQ/dt depends on
    p_node, dp_node/dt on Q). The linearly implicit method treats this part implicitly; the mechanical part
    (platform, wheels, cylinder strokes) explicitly. Returns (J_leaf, J_leaf_hub, J_hub_leaf, J_hub): nested
    lists of the entries J_leaf[i][j], J_leaf_hub[i], J_hub_leaf[i] (each (4,) per corner, or None where
    structurally zero) and J_hub (G,),
    each with the batch axes of x (if any) trailing. ``valve``: the valves' opening at t, if already
    computed (as for :func:`frame`). ``scaled=False``: the same pieces in SI units, d rate_i / d state_j (the
    scaled ones are these times s_j / s_i, a diagonal similarity, so a W-method takes the same step in either).
    """
    lay = layout(opts)
    acc, oil, cyl = params.accumulator, params.oil, params.cylinder
    cg = opts.corner_group
    p = H.group_take(x[lay.pressure], cg)
    open_ = H.valve_open(t, acc) if valve is None else valve
    entry = _scale_entries(lay) if scaled else np.ones(lay.size)  # the scales of p and (Q, V_g, T), or SI
    s_p = float(entry[lay.pressure][0])
    s = tuple(float(entry[sl][0]) for sl in (lay.flow, lay.gas_volume, lay.temperature))
    # Every branch is elementwise in its corner (and in any batch axes): entry [i][j] of the four 3 x 4
    # blocks is one (4, ...) array, d(rate_i / s_i) / d(input_j / s_j) (s = 1: SI units).
    rows = H.branch_jacobian(p, x[lay.flow], x[lay.gas_volume], x[lay.temperature], open_, acc, oil)
    scales = (s_p,) + s

    def scaled_entry(d, ratio):  # None: a structural zero (``integrate.arrow_solver`` skips its terms)
        return None if d is None else d * ratio

    J_leaf = [[scaled_entry(rows[i][1 + j], scales[1 + j] / s[i]) for j in range(3)] for i in range(3)]
    J_leaf_hub = [scaled_entry(rows[i][0], s_p / s[i]) for i in range(3)]
    stroke, _ = K.stroke_and_ratio(x[3:7] - V.attachment_heights(x[0], x[1], x[2], params.vehicle), params.linkage)
    v_node = H.node_volumes(stroke, cyl, cg, lay.n_groups)
    dp_dq = -oil.bulk_modulus_Pa / H.group_take(v_node, cg) * open_ * s[0] / s_p
    J_hub_leaf = [dp_dq, None, None]  # the node's pressure rate depends on its branches' flows alone
    if rates is not None:
        # The orifice's resistance 2 k |Q| vanishes at Q = 0 and grows with the flow: a Jacobian taken where
        # the flow reverses sees no stiffness, and the step then overshoots into a period-2 oscillation that
        # grows. A W-method keeps its order for any approximation, so W takes the orifice at the largest
        # flow the step can reach, |Q| + dt |dQ/dt|, which errs on the damped side.
        reach = dt * jnp.abs(rates[lay.flow])
        extra = open_ * 2.0 * H.orifice_coefficient(acc, oil) * reach / H.line_inertance(acc, oil)
        J_leaf[0][0] = J_leaf[0][0] - extra
    return J_leaf, J_leaf_hub, J_hub_leaf, jnp.zeros_like(x[lay.pressure])


@functools.partial(jax.jit, static_argnames=("opts",))
def step_amplification(params: Params, opts: Options, dt: float):
    """Spectral radius of one step of ``opts.method`` on the model linearised at rest, step dt.

    A linear system ``y' = J y`` advances by ``y_{n+1} = R y_n``; the step is stable for the linearised
    model when every eigenvalue of R lies in the unit disc. This measures the method actually used (for
    "rosenbrock", its partly explicit W) rather than a bound for one eigenvalue at a time.
    """
    from . import integrate as I

    J = linearise(params, opts)
    n = J.shape[0]

    def f(t, y):
        return J @ y

    if opts.method == "rk4":
        step = lambda y: I.rk4_step(f, 0.0, y, dt)  # noqa: E731
    elif opts.method == "rosenbrock-dense":
        step = lambda y: I.rosenbrock_step(f, 0.0, y, dt, J=J)  # noqa: E731
    else:
        pieces = hydraulic_jacobian(jnp.asarray(0.0), static_state(params, opts), params, opts)
        solve = I.arrow_solver(*hydraulic_structure(opts), *pieces, dt)
        step = lambda y: I.rosenbrock_step(f, 0.0, y, dt, solve=solve)  # noqa: E731
    R = jax.vmap(step, out_axes=1)(jnp.eye(n))
    return jnp.max(jnp.abs(jnp.linalg.eigvals(R)))
