"""Hydraulics: cylinder nodes, accumulator branch, gas, hard stops, surge (seed Eqs. 7-20, docs/model.md section 4).

Pressures are gauge (relative to the vented rod side) except where a name says ``_abs``; the gas law uses
absolute pressure, ``p_abs = p + P_ATM``.

- Node (one per hydraulic group): ``dp/dt = K_eff / V_node * (-sum_i A dx_i/dt - sum_k Q_k)`` with
  ``V_node = sum_i (V_dead + A (x0 + x_i))``.
- Accumulator branch (seed Eqs. 15-18 as corrected): ``I dQ/dt = p_node - p_acc - R Q - dp_orifice(Q)``,
  ``I = rho l_a / A_a`` (A_a the line's bore area; the seed divides by the orifice area),
  ``R = 128 mu l_a / (pi d_a^4)`` (Hagen-Poiseuille; the seed prints d_a^2),
  ``dp_orifice = rho Q |Q| / (2 Cd^2 A_d^2)`` (Eq. 15 inverted: smooth at Q = 0, unlike sqrt(dp)).
- Gas (nitrogen, ideal, thermal time constant tau; contains the seed's isothermal charge and adiabatic
  discharge as the limits tau -> 0 and tau -> inf): ``dT/dt = (T_w - T)/tau - (gamma - 1) T dV_g/dt / V_g``,
  ``p_gas_abs = m R_s T / V_g`` with ``m R_s = p0_abs V0 / T_w``.
- Diaphragm stops: oil volume ``V_oil = V0 - V_g`` kept in ``[0, V0 (1 - min_gas_fraction)]`` by smooth stiff
  penalty pressures on the oil side (empty: the port closes and the oil side falls below the gas pressure;
  full: the gas cannot shrink further).
"""

import jax
import jax.numpy as jnp
import numpy as np

from ..units import P_ATM
from . import operation as OP


def piston_area(cyl):
    """Plunger area A of a cylinder, m^2."""
    return jnp.pi * cyl.bore_m**2 / 4.0


def group_sum(values, corner_group, n_groups):
    """Sum of per-cylinder values (axis 0: n cylinders, then any batch axes) over each group of the static
    ``corner_group`` tuple. Static slices and adds rather than ``segment_sum`` (a scatter, slow in a loop
    on CPU)."""
    groups = [[i for i, g in enumerate(corner_group) if g == k] for k in range(n_groups)]
    return jnp.stack([sum(values[i] for i in members) for members in groups])


def group_take(node_values, corner_group):
    """Per-cylinder values (axis 0) of the node each cylinder belongs to (static ``corner_group``)."""
    return jnp.stack([node_values[g] for g in corner_group])


def cylinder_volumes(x, cyl):
    """Oil volume of each cylinder with its port, ``V_dead + A (x0 + x_i)``, m^3; x: stroke per cylinder, m."""
    return cyl.dead_volume_m3 + piston_area(cyl) * (cyl.oil_column_m + x)


def node_volumes(x, cyl, corner_group, n_groups):
    """Oil volume of each group node, ``sum_i (V_dead + A (x0 + x_i))``, m^3. x: stroke per cylinder, m;
    corner_group: the static group of each cylinder (``Options.corner_group``)."""
    return group_sum(cylinder_volumes(x, cyl), tuple(int(g) for g in corner_group), n_groups)


def _line(section):
    """(length, bore) of an accumulator line (``Accumulator``) or of a cylinder's link (``Link``), m."""
    if hasattr(section, "line_length_m"):
        return section.line_length_m, section.line_bore_m
    return section.length_m, section.bore_m


def line_inertance(line, oil):
    """Fluid inertance ``I = rho l / A`` of the accumulator line (seed Eq. 17, corrected: A the line's bore
    area) or of a cylinder's link, Pa s^2/m^3."""
    length, bore = _line(line)
    return oil.density_kg_m3 * length / (jnp.pi * bore**2 / 4.0)


def line_resistance(line, oil):
    """Laminar resistance ``R = 128 mu l / (pi d^4)`` of the accumulator line (seed Eq. 18, corrected) or
    of a cylinder's link, Pa s/m^3."""
    length, bore = _line(line)
    return 128.0 * oil.viscosity_Pa_s * length / (jnp.pi * bore**4)


def link_frequency_hz(link, oil, cylinder_volume_m3, n_in_group=1):
    """Natural frequency of a cylinder's link with the piston held and the accumulator shut, Hz (docs/model.md
    section 9): the link's inertance I between the cylinder's compliance C_c = V_c / K and the manifold's
    C_m = V_m / K shared by the group's n links oscillating together, ``omega^2 = (1/C_c + n/C_m) / I``."""
    K_eff = oil.bulk_modulus_Pa
    stiffness = K_eff / cylinder_volume_m3 + n_in_group * K_eff / link.manifold_volume_m3
    return jnp.sqrt(stiffness / line_inertance(link, oil)) / (2.0 * jnp.pi)


def orifice_coefficient(acc, oil):
    """``k = rho / (2 Cd^2 A_d^2)`` of the throttle orifice, Pa s^2/m^6: its drop is ``k Q |Q|``."""
    area = jnp.pi * acc.orifice_m**2 / 4.0
    return oil.density_kg_m3 / (2.0 * acc.discharge_coefficient**2 * area**2)


def throttle_stiffness(Q, acc, oil):
    """``2 k |Q| / I``, 1/s: how fast the throttle's drop ``k Q |Q|`` damps the line's flow about a flow Q (the
    tangent of the drop, seed Eq. 15, over the line's inertance, Eq. 17; zero at Q = 0, the rest state)."""
    return 2.0 * orifice_coefficient(acc, oil) * jnp.abs(Q) / line_inertance(acc, oil)


def orifice_drop(Q, acc, oil):
    """Pressure drop over the throttle orifice for flow Q (m^3/s), Pa (seed Eq. 15 inverted)."""
    return orifice_coefficient(acc, oil) * Q * jnp.abs(Q)


def gas_constant_mass(acc):
    """``m R_s = p0_abs V0 / T_w`` of the nitrogen charge, J/K."""
    return (acc.precharge_Pa + P_ATM) * acc.volume_m3 / acc.wall_temperature_K


def gas_pressure_abs(gas_volume, temperature, acc):
    """Ideal-gas pressure ``m R_s T / V_g``, Pa absolute."""
    return gas_constant_mass(acc) * temperature / gas_volume


@jax.custom_jvp
def _softplus_difference(a, b):
    """``softplus(a) - softplus(b)`` (softplus(x) = log(1 + e^x)) with one logarithm instead of two.

    With ``e_a = exp(-|a|)``: softplus(a) = max(a, 0) + log1p(e_a), and
    ``log1p(e_a) - log1p(e_b) = log1p((e_a - e_b) / (1 + e_b))``, as accurate as the difference of the two
    (to an ulp of the larger log1p). The derivatives are the sigmoids of a and -b, from the same
    exponentials (also at 0, where max and abs have none). The log1p is the dearest operation of the
    right-hand side on CPU (about 6 ns an element, ``docs/performance.md``); it and the exponentials are
    skipped where no argument is near its corner (:func:`_near_corner`).
    """
    return _softplus_difference_and_sigmoids(a, b, with_sigmoids=False)[0]


def _softplus_difference_and_sigmoids(a, b, with_sigmoids=True):
    def branch(a, b, smooth):
        value = jnp.maximum(a, 0.0) - jnp.maximum(b, 0.0)
        if smooth:
            ea, eb = jnp.exp(-jnp.abs(a)), jnp.exp(-jnp.abs(b))
            value = value + jnp.log1p((ea - eb) / (1.0 + eb))
        if not with_sigmoids:
            return (value,)
        if smooth:
            return value, _sigmoid(a), _sigmoid(b)
        return value, (a >= 0).astype(value.dtype), (b >= 0).astype(value.dtype)

    return jax.lax.cond(_near_corner(a, b), lambda a, b: branch(a, b, True), lambda a, b: branch(a, b, False), a, b)


def _near_corner(a, b):
    """Whether some entry of a or b is near enough to 0 that exp(-|x|) is not 0 in their dtype (|x| < 750
    in float64, 109 in float32: -log of the smallest subnormal, plus 5).

    Beyond that the softplus and the sigmoid are exactly their corners max(x, 0) and the step, so the
    branch without exponentials gives the same numbers. The stops' arguments are mostly thousands of
    smoothing widths from their corners in a run (an oil fraction of a few tenths against widths of 1e-4),
    and the exponentials and the logarithm cost 9-15 % of a ROS34PW2 step (``docs/performance.md``). One
    answer for the whole (batch of) arguments, for ``lax.cond``; under vmap the cond becomes a select and
    both branches run.
    """
    far = float(-np.log(np.finfo(jnp.result_type(a)).smallest_subnormal) + 5.0)
    return jnp.any((jnp.abs(a) < far) | (jnp.abs(b) < far))


@jax.custom_jvp
def _sigmoid(a):
    """``1 / (1 + e^-a)`` from ``exp(-|a|)`` (the exponential the stops' softplus takes too)."""
    ea = jnp.exp(-jnp.abs(a))
    return jnp.where(a >= 0, 1.0, ea) / (1.0 + ea)


@_sigmoid.defjvp
def _sigmoid_jvp(primals, tangents):
    s = _sigmoid(*primals)
    return s, s * (1.0 - s) * tangents[0]


@_softplus_difference.defjvp
def _softplus_difference_jvp(primals, tangents):
    value, sigmoid_a, sigmoid_b = _softplus_difference_and_sigmoids(*primals)
    da, db = tangents
    return value, sigmoid_a * da - sigmoid_b * db


def _stop_arguments(oil_volume, acc):
    """The softplus arguments of the full and the empty stop (see :func:`stop_pressure`)."""
    fraction = oil_volume / acc.volume_m3
    return (fraction - (1.0 - acc.min_gas_fraction)) / acc.stop_smoothing, -fraction / acc.stop_smoothing


def stop_pressure(oil_volume, acc):
    """Smooth hard stops of the diaphragm on the oil side, Pa.

    Zero inside ``[0, V0 (1 - min_gas_fraction)]``; outside it grows by ``stop_stiffness_Pa`` per unit
    overlap (as a fraction of V0), with a smooth corner ``stop_smoothing`` wide. Positive when over-full,
    negative when the oil runs out (port closed).
    """
    over, under = _stop_arguments(oil_volume, acc)
    return acc.stop_stiffness_Pa * acc.stop_smoothing * _softplus_difference(over, under)


def accumulator_pressure(gas_volume, temperature, acc):
    """Gauge pressure on the oil side of the accumulator: gas plus stops, Pa."""
    return gas_pressure_abs(gas_volume, temperature, acc) - P_ATM + stop_pressure(acc.volume_m3 - gas_volume, acc)


def valve_open(t, acc, op=None):
    """Opening of the 2/2 valve at time t: ``connected`` unless inside the isolation window or, given the supply
    circuit's ``op`` (:class:`diffsusp.params.Operation`), inside a lift or lower event that isolates the
    accumulators. One law for both (docs/model.md section 11): the valve closes and opens at once, the line's
    flow dying with ``valve_time_constant_s`` after it closes."""
    isolated = (t >= acc.isolated_from_s) & (t < acc.isolated_until_s)
    open_ = acc.connected * jnp.where(isolated, 0.0, 1.0)
    if op is not None:
        open_ = open_ * (1.0 - op.isolate * OP.in_event(t, op))
    return open_


def pilot_conductance(gas_volume, temperature, acc, compensation_s):
    """``1 / R_comp = C_gas / tau_comp`` of the compensating pilot flow into an isolated accumulator (m^3/s per Pa;
    docs/model.md section 11): ``C_gas = V_g / (gamma p_gas_abs)``, the gas's adiabatic compliance, so that the
    accumulator follows its cylinder's pressure with the time constant ``compensation_s``. The flow
    ``(p_node - p_acc) / R_comp`` comes from the supply, not from the node."""
    return gas_volume / (acc.gamma * gas_pressure_abs(gas_volume, temperature, acc) * compensation_s)


def branch_rates(p_node, Q, gas_volume, temperature, open_, acc, oil, pilot=None, p_acc=None):
    """Right-hand side of one accumulator branch (line + orifice + gas), arrays per accumulator.

    Returns (dQ/dt, dV_g/dt, dT/dt). When the valve is closed the line flow decays with
    ``valve_time_constant_s`` and no oil reaches the gas but the compensating pilot flow: ``pilot`` its
    conductance (:func:`pilot_conductance`, times 1 where compensation runs and 0 elsewhere; None: none).
    ``p_acc``: :func:`accumulator_pressure` of the state, if the caller needs it too (computed here otherwise).
    """
    p_acc = accumulator_pressure(gas_volume, temperature, acc) if p_acc is None else p_acc
    drive = p_node - p_acc - line_resistance(acc, oil) * Q - orifice_drop(Q, acc, oil)
    dQ = open_ * drive / line_inertance(acc, oil) - (1.0 - open_) * Q / acc.valve_time_constant_s
    dVg = -open_ * Q if pilot is None else -open_ * Q - pilot * (p_node - p_acc)
    dT = (acc.wall_temperature_K - temperature) / acc.thermal_time_constant_s - (
        acc.gamma - 1.0
    ) * temperature * dVg / gas_volume
    return dQ, dVg, dT


def branch_jacobian(p_node, Q, gas_volume, temperature, open_, acc, oil):
    """Derivatives of :func:`branch_rates` (dQ/dt, dV_g/dt, dT/dt) with respect to (p_node, Q, V_g, T), SI.

    Returns rows[i][j]: d rate_i / d input_j, each an array like the inputs, or None where a derivative
    vanishes identically (dV_g/dt depends on Q alone; nothing in the branch on p_node but dQ/dt). Written
    out rather than by forward mode, which carried zero tangents through the whole branch once per input
    (14 % of a ROS34PW2 step); equal to ``jax.jacfwd(branch_rates)`` to
    rounding (``tests/test_hydraulics.py``).
    """
    inertance = line_inertance(acc, oil)
    k_orifice = orifice_coefficient(acc, oil)
    m_rs = gas_constant_mass(acc)
    over, under = _stop_arguments(acc.volume_m3 - gas_volume, acc)
    # d p_acc / d V_g: the gas law's -m R_s T / V_g^2, and the stops through d V_oil = -d V_g.
    # The stops' slopes are the softplus's sigmoids (the steps where no argument is near its corner; XLA drops
    # the unused softplus value).
    _, sigmoid_over, sigmoid_under = _softplus_difference_and_sigmoids(over, under)
    dpacc_dvg = -m_rs * temperature / gas_volume**2 - acc.stop_stiffness_Pa * (sigmoid_over + sigmoid_under) / (
        acc.volume_m3
    )
    drive = open_ / inertance
    dvg = -open_ * Q
    heat = (acc.gamma - 1.0) * temperature / gas_volume  # d(dT/dt) / d(-dV_g/dt)
    zero = jnp.zeros_like(Q)
    d_q = [
        drive + zero,
        -drive * (line_resistance(acc, oil) + 2.0 * k_orifice * jnp.abs(Q)) - (1.0 - open_) / acc.valve_time_constant_s,
        -drive * dpacc_dvg,
        -drive * m_rs / gas_volume,
    ]
    d_vg = [None, -open_ + zero, None, None]
    d_t = [None, heat * open_, heat * dvg / gas_volume,
           -1.0 / acc.thermal_time_constant_s - (acc.gamma - 1.0) * dvg / gas_volume]
    return [d_q, d_vg, d_t]


def static_gas_volume(p_node, acc, iterations=40):
    """Isothermal charge at a node pressure p_node (gauge, Pa): gas volume V_g, m^3.

    ``V_g = V0 p0_abs / p_abs`` while p > p0, else V0 (empty, inactive); solved exactly with the smooth stops
    by Newton's method from that closed form, so that the initial state is an exact equilibrium.
    """
    v0 = acc.volume_m3
    guess = jnp.clip(v0 * (acc.precharge_Pa + P_ATM) / (p_node + P_ATM), acc.min_gas_fraction * v0, v0)

    def residual(vg):
        return accumulator_pressure(vg, acc.wall_temperature_K, acc) - p_node

    def newton(_, vg):
        r, dr = jax.jvp(residual, (vg,), (jnp.ones_like(vg),))
        return jnp.clip(vg - r / dr, 0.01 * acc.min_gas_fraction * v0, 2.0 * v0)

    return jax.lax.fori_loop(0, iterations, newton, guess)


# --- Closed forms of the seed's hydraulic-impact analysis (Eqs. 7-14) and sizing helpers (Eqs. 19-20) ---


def wave_speed(oil):
    """Pressure-wave speed ``c = sqrt(K_eff / rho)``, m/s (seed Eq. 8)."""
    return jnp.sqrt(oil.bulk_modulus_Pa / oil.density_kg_m3)


def joukowsky_surge(velocity_mps, oil):
    """Joukowsky surge of a sudden flow stop ``dP = rho c v``, Pa (seed Eqs. 7-8)."""
    return oil.density_kg_m3 * wave_speed(oil) * velocity_mps


def linked_cylinder_surge(road_rate_mps, oil):
    """Two linked cylinders (seed Eqs. 9-14): ``v = 0.5 dY/dt`` and ``dP = 0.5 rho c dY/dt``, Pa."""
    return joukowsky_surge(0.5 * road_rate_mps, oil)


def shock_volume_L(flow_L_per_min, p_min, p_max, line_length_m, impact_time_s):
    """The seed's empirical shock-absorber volume (Eq. 19), litres.

    ``V_a = 0.004 Q P2 (0.0164 l_a - t) / (P2 - P1)`` with Q the line flow in L/min, l_a the line length in
    m, t the time from the start to the end of the impact in s, P1 the working and P2 the largest allowed
    pressure, both in one consistent unit (any: only their ratio enters). An empirical formula, kept as the
    seed prints it; it is negative when t > 0.0164 l_a, i.e. it only applies to very short impacts.
    """
    return 0.004 * flow_L_per_min * p_max * (0.0164 * line_length_m - impact_time_s) / (p_max - p_min)


def gas_spring_stiffness(area_m2, gas_pressure_abs_Pa, gas_volume_m3, gamma=1.4):
    """Gas-spring stiffness at the cylinder ``K = A^2 gamma p_abs / V_g``, N/m (seed Eq. 20, adiabatic).

    The seed's Eq. 20 mixes the initial and impact volumes; this is the derivative ``A^2 dp/dV`` of the
    adiabatic law at the current state. gamma = 1 gives the isothermal stiffness.
    """
    return area_m2**2 * gamma * gas_pressure_abs_Pa / gas_volume_m3


# --- Segmented line for pressure-wave studies ---


def line_segments(length_m, bore_m, n_segments, oil):
    """Lumped constants of a line cut into N segments: (inertance, capacitance, laminar resistance) each."""
    area = jnp.pi * bore_m**2 / 4.0
    seg = length_m / n_segments
    inertance = oil.density_kg_m3 * seg / area
    capacitance = area * seg / oil.bulk_modulus_Pa
    resistance = 128.0 * oil.viscosity_Pa_s * seg / (jnp.pi * bore_m**4)
    return inertance, capacitance, resistance


def segmented_line_rates(state, inlet_pressure_Pa, outlet_flow_m3s, constants):
    """Right-hand side of a line of N inertance-capacitance segments fed at a fixed inlet pressure.

    state = (q_0..q_{N-1}, p_1..p_N): q_k the flow into node k+1, p_k the node pressures; the outlet takes
    ``outlet_flow_m3s`` from node N (0 for a closed valve). A sudden stop of a flow q0 gives the Joukowsky
    surge rho c v at the valve with a period 4 l / c.
    """
    inertance, capacitance, resistance = constants
    n = state.shape[0] // 2
    q, p = state[:n], state[n:]
    upstream = jnp.concatenate([jnp.reshape(inlet_pressure_Pa, (1,)), p[:-1]])
    dq = (upstream - p - resistance * q) / inertance
    outflow = jnp.concatenate([q[1:], jnp.reshape(outlet_flow_m3s, (1,))])
    dp = (q - outflow) / capacitance
    return jnp.concatenate([dq, dp])
