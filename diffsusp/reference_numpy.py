"""An independent NumPy implementation of the model's right-hand side (model spec sections 2-5).

Written from the model specification and ``docs/model.md``, not by calling diffsusp's JAX functions, so
it serves twice:

- as the right-hand side a user without diffsusp would hand to ``scipy.integrate.solve_ivp`` (the
  benchmark's baseline, ``benchmarks/benchmark.py``), one trajectory at a time;
- as an independent check of the JAX right-hand side ``diffsusp.model.frame`` (``tests/test_reference_numpy.py``:
  equal rates to 1e-10 relative at random states and on a road).

It reads only the numbers of a :class:`diffsusp.params.Params` (converted to Python floats once) and the
arrays of a :class:`diffsusp.road.WheelInput`, and uses the same state layout and scaling as
``diffsusp.model`` (SI state, for G hydraulic groups)::

    0 Z, 1-2 theta_x theta_y, 3-6 z_1..z_4, 7-13 the seven velocities,
    14..14+G node pressures (gauge), then 4 line flows Q_i, 4 gas volumes V_g,i, 4 gas temperatures T_i

scaled ``y = (x - x_static) / scale`` with scales 1e-3 (m, rad), 1e-2 (m/s, rad/s), 1e5 (Pa), 1e-3 (m^3/s),
1e-3 (m^3), 1 (K), so the same initial state (y = 0) and the same road drive both.

Equations (SI; corners FL, FR, RL, RR with sx = (-1, 1, -1, 1), sy = (-1, -1, 1, 1)):

- linkage (seed Eqs. 1-6): ``sin(a + c - j) = sin(a - j) - u / L_BD``,
  ``AC = sqrt(L_AB^2 + L_BC^2 - 2 L_AB L_BC cos(a + c - b))``, stroke ``x = AC(c) - AC(0)``,
  ``L1 = L_AB L_BC sin(a + c - b) / AC``, ``L2 = L_BD cos(a + c - j)``, ``dx/dt = -(L1/L2) du/dt``,
  suspension force ``G = p A L1/L2 + c_s du/dt`` with u the wheel height relative to its attachment
  ``z_i0 = Z + sx (track/2) theta_x + sy (wheelbase/2) theta_y`` (Eq. 22);
- platform (Eq. 23): ``M Z'' = sum G - M g - F_ext``, ``I_x theta_x'' = (track/2) sum sx G - F_ext r_x``,
  ``I_y theta_y'' = (wheelbase/2) sum sy G - F_ext r_y``; wheels (Eq. 24): ``m z'' = F_t - G - m g``;
- tyre: ``F_t = 0.5 (r + sqrt(r^2 + eps^2))``, ``r = k_t (delta_st + y - z) + c_t (y' - z')``, delta_st such
  that F_t at rest is G_static + m g exactly;
- node (one per group): ``dp/dt = -K_eff / V_node (sum A dx/dt + sum open Q)``,
  ``V_node = sum (V_dead + A (x0 + x))``;
- branch (Eqs. 15-18 as corrected): ``I dQ/dt = p - p_acc - R Q - rho Q|Q| / (2 Cd^2 A_d^2)`` with
  ``I = rho l_a / A_a``, ``R = 128 mu l_a / (pi d_a^4)``; a closed valve gives ``dQ/dt = -Q / tau_valve``;
- gas: ``dV_g/dt = -open Q``, ``dT/dt = (T_w - T)/tau - (gamma - 1) T (dV_g/dt) / V_g``,
  ``p_acc = m R_s T / V_g - p_atm + p_stop(V0 - V_g)``, ``m R_s = (p0 + p_atm) V0 / T_w``,
  ``p_stop = k_s w (softplus((V_oil/V0 - (1 - f_min))/w) - softplus(-(V_oil/V0)/w))``;
- impact: ``F_ext = F (e((t - t0)/rise) - e((t - t0 - T)/rise))``, ``e(s) = (1 - cos(pi clip(s, 0, 1)))/2``;
- road: cubic Hermite in (h, dh/ds) on the grid (or linear in h), front wheels at s = v t, rear wheels a
  wheelbase behind, zero outside the grid; ``y' = v dy/ds``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

P_ATM = 1.01325e5  # Pa
GRAVITY = 9.81  # m/s^2
SX = np.array([-1.0, 1.0, -1.0, 1.0])
SY = np.array([-1.0, -1.0, 1.0, 1.0])
N_MECH = 14


def _floats(section) -> dict:
    return {f.name: float(np.asarray(getattr(section, f.name))) for f in dataclasses.fields(section)}


class Constants:
    """Every number the right-hand side needs, as Python floats, with the derived constants computed once."""

    def __init__(self, params, groups):
        for name in ("vehicle", "linkage", "cylinder", "oil", "accumulator", "impact"):
            setattr(self, name, _floats(getattr(params, name)))
        veh, link, cyl, oil, acc = self.vehicle, self.linkage, self.cylinder, self.oil, self.accumulator
        self.groups = tuple(tuple(g) for g in groups)
        self.n_groups = len(self.groups)
        cg = np.zeros(4, dtype=int)
        for g, members in enumerate(self.groups):
            cg[list(members)] = g
        self.corner_group = cg
        self.membership = np.zeros((self.n_groups, 4))  # membership[g, i] = 1 if corner i is in group g
        self.membership[cg, np.arange(4)] = 1.0

        self.area = math.pi * cyl["bore_m"] ** 2 / 4.0
        self.inertance = oil["density_kg_m3"] * acc["line_length_m"] / (math.pi * acc["line_bore_m"] ** 2 / 4.0)
        self.resistance = 128.0 * oil["viscosity_Pa_s"] * acc["line_length_m"] / (math.pi * acc["line_bore_m"] ** 4)
        orifice_area = math.pi * acc["orifice_m"] ** 2 / 4.0
        self.orifice_k = oil["density_kg_m3"] / (2.0 * acc["discharge_coefficient"] ** 2 * orifice_area**2)
        self.gas_mR = (acc["precharge_Pa"] + P_ATM) * acc["volume_m3"] / acc["wall_temperature_K"]
        self.ac0 = self._cylinder_length(np.zeros(1))[0]

        load = 0.25 * veh["sprung_mass_kg"] * GRAVITY  # static load per corner, N
        F = load + veh["unsprung_mass_kg"] * GRAVITY
        eps = veh["tyre_smoothing_N"]
        self.tyre_deflection = (F - eps * eps / (4.0 * F)) / veh["tyre_stiffness_N_per_m"]
        ang0 = link["a_rad"] - link["b_rad"]
        L1 = link["L_AB_m"] * link["L_BC_m"] * math.sin(ang0) / self.ac0
        L2 = link["L_BD_m"] * math.cos(link["a_rad"] - link["j_rad"])
        self.static_pressure = load * L2 / L1 / self.area

    # --- linkage (seed Eqs. 1-6) ---
    def _cylinder_length(self, c):
        link = self.linkage
        ang = link["a_rad"] + c - link["b_rad"]
        return np.sqrt(link["L_AB_m"] ** 2 + link["L_BC_m"] ** 2 - 2.0 * link["L_AB_m"] * link["L_BC_m"] * np.cos(ang))

    def linkage_state(self, u):
        """(stroke x, lever ratio L1/L2) for wheel displacements u (4,) relative to the frame, m."""
        link = self.linkage
        a, j = link["a_rad"], link["j_rad"]
        c = np.arcsin(math.sin(a - j) - u / link["L_BD_m"]) - (a - j)
        ac = self._cylinder_length(c)
        L1 = link["L_AB_m"] * link["L_BC_m"] * np.sin(a + c - link["b_rad"]) / ac
        L2 = link["L_BD_m"] * np.cos(a + c - j)
        return ac - self.ac0, L1 / L2

    # --- gas and stops ---
    def accumulator_pressure(self, vg, T):
        """Gauge pressure on the oil side of each accumulator, Pa: ideal gas plus the diaphragm stops."""
        acc = self.accumulator
        v0, w = acc["volume_m3"], acc["stop_smoothing"]
        oil_fraction = (v0 - vg) / v0
        stop = acc["stop_stiffness_Pa"] * w * (
            np.logaddexp((oil_fraction - (1.0 - acc["min_gas_fraction"])) / w, 0.0) - np.logaddexp(-oil_fraction / w, 0.0)
        )
        return self.gas_mR * T / vg - P_ATM + stop

    def _accumulator_slope(self, vg, T):
        """d p_acc / d V_g at one accumulator (Pa/m^3): gas ``-m R_s T / V_g^2`` and the stops
        ``-(k_s / V0) (sigmoid(over) + sigmoid(under))``."""
        acc = self.accumulator
        v0, w = acc["volume_m3"], acc["stop_smoothing"]
        f = (v0 - vg) / v0
        sig = lambda a: 0.5 * (1.0 + math.tanh(0.5 * a))  # noqa: E731
        over, under = (f - (1.0 - acc["min_gas_fraction"])) / w, -f / w
        return -self.gas_mR * T / vg**2 - acc["stop_stiffness_Pa"] / v0 * (sig(over) + sig(under))

    def static_gas_volume(self, p):
        """Isothermal charge at gauge pressure p: V_g solving p_acc(V_g, T_w) = p (Newton from V0 p0_abs / p_abs)."""
        acc = self.accumulator
        v0, Tw = acc["volume_m3"], acc["wall_temperature_K"]
        vg = min(max(v0 * (acc["precharge_Pa"] + P_ATM) / (p + P_ATM), acc["min_gas_fraction"] * v0), v0)
        for _ in range(100):
            r = float(self.accumulator_pressure(np.array([vg]), Tw)[0]) - p
            new = min(max(vg - r / self._accumulator_slope(vg, Tw), 1e-4 * v0), 2.0 * v0)
            done = abs(new - vg) <= 1e-15 * v0
            vg = new
            if done:
                break
        return vg

    def static_state(self):
        """SI state at rest on flat ground (x = 0, node pressures from the load, isothermal charge)."""
        p = self.static_pressure
        return np.concatenate([np.zeros(N_MECH), np.full(self.n_groups, p), np.zeros(4),
                               np.full(4, self.static_gas_volume(p)), np.full(4, self.accumulator["wall_temperature_K"])])

    def scale(self):
        return np.concatenate([np.full(7, 1e-3), np.full(7, 1e-2), np.full(self.n_groups, 1e5),
                               np.full(4, 1e-3), np.full(4, 1e-3), np.ones(4)])

    def impact_force(self, t):
        imp = self.impact
        rise = max(imp["rise_s"], 1e-12)

        def edge(s):
            return 0.5 * (1.0 - math.cos(math.pi * min(max(s, 0.0), 1.0)))

        return imp["force_N"] * (edge((t - imp["time_s"]) / rise) - edge((t - imp["time_s"] - imp["duration_s"]) / rise))

    def valve_open(self, t):
        acc = self.accumulator
        isolated = acc["isolated_from_s"] <= t < acc["isolated_until_s"]
        return acc["connected"] * (0.0 if isolated else 1.0)


class Road:
    """Wheel inputs from the arrays of a ``diffsusp.road.WheelInput`` (h, dh, step, origin, speed, tracks,
    delayed, interp), evaluated in NumPy."""

    def __init__(self, wheel):
        self.h = np.asarray(wheel.h, dtype=float)
        self.dh = np.asarray(wheel.dh, dtype=float)
        self.step = float(np.asarray(wheel.step))
        self.origin = float(np.asarray(wheel.origin))
        self.speed = float(np.asarray(wheel.speed))
        self.rows = np.asarray(wheel.tracks, dtype=int)
        self.lag = np.asarray([1.0 if d else 0.0 for d in wheel.delayed])
        self.hermite = wheel.interp == "hermite"
        self.n = self.h.shape[-1]

    def __call__(self, t, wheelbase_m):
        """(y, dy/dt), each (4,), m and m/s, for corners FL, FR, RL, RR at time t (s)."""
        u = (self.speed * t - self.lag * wheelbase_m - self.origin) / self.step
        inside = (u >= 0.0) & (u <= self.n - 1)
        k = np.clip(np.floor(u), 0, self.n - 2).astype(int)
        s = u - k
        h0, h1 = self.h[self.rows, k], self.h[self.rows, k + 1]
        if self.hermite:
            m0, m1 = self.dh[self.rows, k] * self.step, self.dh[self.rows, k + 1] * self.step
            s2, s3 = s * s, s * s * s
            y = (2 * s3 - 3 * s2 + 1) * h0 + (s3 - 2 * s2 + s) * m0 + (3 * s2 - 2 * s3) * h1 + (s3 - s2) * m1
            dyds = 6 * (s2 - s) * (h0 - h1) + (3 * s2 - 4 * s + 1) * m0 + (3 * s2 - 2 * s) * m1
        else:
            y, dyds = h0 + s * (h1 - h0), h1 - h0
        return np.where(inside, y, 0.0), np.where(inside, self.speed * dyds / self.step, 0.0)


def rates(t, x, c: Constants, road: Road):
    """dx/dt (SI) of the state x (SI) at time t (s)."""
    veh, cyl, acc, oil = c.vehicle, c.cylinder, c.accumulator, c.oil
    G_ = c.n_groups
    half_track, half_base = 0.5 * veh["track_m"], 0.5 * veh["wheelbase_m"]
    Z, thx, thy, z = x[0], x[1], x[2], x[3:7]
    Zd, thxd, thyd, zd = x[7], x[8], x[9], x[10:14]
    p_node = x[14:14 + G_]
    Q, vg, T = x[14 + G_:18 + G_], x[18 + G_:22 + G_], x[22 + G_:26 + G_]

    u = z - (Z + SX * half_track * thx + SY * half_base * thy)
    ud = zd - (Zd + SX * half_track * thxd + SY * half_base * thyd)
    stroke, ratio = c.linkage_state(u)
    stroke_rate = -ratio * ud
    p = p_node[c.corner_group]
    G = p * c.area * ratio + veh["seal_damping_Ns_per_m"] * ud

    y, yd = road(t, veh["wheelbase_m"])
    r = veh["tyre_stiffness_N_per_m"] * (c.tyre_deflection + y - z) + veh["tyre_damping_Ns_per_m"] * (yd - zd)
    eps = veh["tyre_smoothing_N"]
    F_tyre = 0.5 * (r + np.sqrt(r * r + eps * eps))
    F_ext = c.impact_force(t)
    imp = c.impact
    Zdd = (G.sum() - F_ext) / veh["sprung_mass_kg"] - GRAVITY
    thxdd = (half_track * (SX * G).sum() - F_ext * imp["lateral_m"]) / veh["roll_inertia_kgm2"]
    thydd = (half_base * (SY * G).sum() - F_ext * imp["longitudinal_m"]) / veh["pitch_inertia_kgm2"]
    zdd = (F_tyre - G) / veh["unsprung_mass_kg"] - GRAVITY

    open_ = c.valve_open(t)
    drive = p - c.accumulator_pressure(vg, T) - c.resistance * Q - c.orifice_k * Q * np.abs(Q)
    dQ = open_ * drive / c.inertance - (1.0 - open_) * Q / acc["valve_time_constant_s"]
    dvg = -open_ * Q
    dT = (acc["wall_temperature_K"] - T) / acc["thermal_time_constant_s"] - (acc["gamma"] - 1.0) * T * dvg / vg
    v_node = c.membership @ (cyl["dead_volume_m3"] + c.area * (cyl["oil_column_m"] + stroke))
    dp = -oil["bulk_modulus_Pa"] / v_node * (c.membership @ (c.area * stroke_rate + open_ * Q))

    return np.concatenate([[Zd, thxd, thyd], zd, [Zdd, thxdd, thydd], zdd, dp, dQ, dvg, dT])


class ScaledRHS:
    """``f(t, y)`` of the scaled deviation state (as ``diffsusp.model.scaled_rhs``), in NumPy.

    ``params``: a diffsusp Params (only its numbers are read); ``wheel``: a WheelInput; ``groups``: the
    hydraulic groups (``Options.groups``). ``to_si(y)`` maps back to the SI state; ``corner_pressure_bar(y)``
    gives the node pressure seen by each cylinder, bar.
    """

    def __init__(self, params, wheel, groups):
        self.constants = Constants(params, groups)
        self.road = Road(wheel)
        self.ref = self.constants.static_state()
        self.scale_ = self.constants.scale()
        self.size = self.ref.shape[0]

    def to_si(self, y):
        return self.ref + self.scale_ * y

    def __call__(self, t, y):
        return rates(t, self.ref + self.scale_ * y, self.constants, self.road) / self.scale_

    def corner_pressure_bar(self, y):
        """(..., 4) node pressure of each cylinder, bar, from scaled states (..., n)."""
        x = self.ref + self.scale_ * np.asarray(y)
        return x[..., 14:14 + self.constants.n_groups][..., self.constants.corner_group] / 1e5
