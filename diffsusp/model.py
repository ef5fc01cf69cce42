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

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import hydraulics as H
from . import kinematics as K
from . import road as R
from . import vehicle as V
from .params import Options, Params, replace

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
        c = V.CORNERS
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


def state_scale(lay: Layout):
    return jnp.concatenate(
        [
            jnp.full(7, 1e-3),
            jnp.full(7, 1e-2),
            jnp.full(lay.n_groups, 1e5),
            jnp.full(4, 1e-3),
            jnp.full(4, 1e-3),
            jnp.full(4, 1.0),
        ]
    )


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
    vg = H.static_gas_volume(p, acc) * jnp.ones(4)
    return jnp.concatenate(
        [
            jnp.zeros(N_MECH),
            jnp.full(lay.n_groups, 1.0) * p,
            jnp.zeros(4),
            vg,
            jnp.full(4, 1.0) * acc.wall_temperature_K,
        ]
    )


class Frame(NamedTuple):
    """Everything the right-hand side computes at one instant (SI), for outputs and metrics."""

    rates: jax.Array  # dx/dt, SI
    corner_pressure: jax.Array  # (4,) node pressure seen by each cylinder, Pa
    suspension_force: jax.Array  # (4,) G_i, N
    tyre_force: jax.Array  # (4,) N
    travel: jax.Array  # (4,) cylinder stroke x_i, m
    accumulator_oil: jax.Array  # (4,) V_oil, m^3
    platform_accel: jax.Array  # Z'', m/s^2


def frame(t, x, params: Params, wheel, opts: Options) -> Frame:
    """Evaluate the model at time t and SI state x."""
    lay = layout(opts)
    veh, cyl, acc, oil = params.vehicle, params.cylinder, params.accumulator, params.oil
    cg = jnp.asarray(opts.corner_group)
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
    p = p_node[cg]
    G = p * area * ratio + veh.seal_damping_Ns_per_m * ud

    y_road, yd_road = R.evaluate(wheel, t, veh.wheelbase_m)
    F_tyre = V.tyre_force(V.static_tyre_deflection(veh) + y_road - z, yd_road - zd, veh)
    F_ext = V.impact_force(t, params.impact)
    Zdd, thxdd, thydd, zdd = V.accelerations(G, F_tyre, F_ext, veh, params.impact)

    open_ = H.valve_open(t, acc)
    dQ, dvg, dT = H.branch_rates(p, Q, vg, T, open_, acc, oil)
    net_out = jax.ops.segment_sum(area * stroke_rate + open_ * Q, cg, num_segments=lay.n_groups)
    dp = -oil.bulk_modulus_Pa / H.node_volumes(stroke, cyl, cg, lay.n_groups) * net_out

    rates = jnp.concatenate(
        [jnp.stack([Zd, thxd, thyd]), zd, jnp.stack([Zdd, thxdd, thydd]), zdd, dp, dQ, dvg, dT]
    )
    return Frame(rates, p, G, F_tyre, stroke, acc.volume_m3 - vg, Zdd)


def scaled_rhs(params: Params, wheel, opts: Options):
    """``f(t, y)`` of the scaled deviation state, and the maps between y and the SI state."""
    lay = layout(opts)
    ref = static_state(params, opts)
    scale = state_scale(lay)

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
