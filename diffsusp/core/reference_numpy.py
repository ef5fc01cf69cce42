"""An independent NumPy implementation of the model's right-hand side (docs/model.md sections 2-5 and 9).

Written from the model specification and ``docs/model.md``, not by calling diffsusp's JAX functions, so
it serves twice:

- as the right-hand side a user without diffsusp would hand to ``scipy.integrate.solve_ivp`` (the
  benchmark's baseline, ``benchmarks/benchmark.py``), one trajectory at a time;
- as an independent check of the JAX right-hand side ``diffsusp.model.frame`` (``tests/test_reference_numpy.py``:
  equal rates to 1e-10 relative at random states and on a road).

It reads only the numbers of a :class:`diffsusp.params.Params` (converted to NumPy once) and the arrays of a
:class:`diffsusp.road.WheelInput`, and uses the same state layout and scaling as ``diffsusp.model``. For N
axle lines (``vehicle.axle_x_m``, front first), n = 2N cylinders (cylinder 2k the left of line k + 1 at
y = +track/2, 2k + 1 its right at y = -track/2) and G hydraulic groups, the SI state is::

    Z, theta_x, theta_y, z_1..z_n, the 3 + n velocities in the same order,
    p_1..p_G node pressures (gauge), Q_1..Q_n line flows, V_g,1..V_g,n gas volumes, T_1..T_n gas temperatures
    (links on: then p_cyl,1..p_cyl,n cylinder pressures and q_1..q_n link flows; p_1..p_G are the manifolds)

scaled ``y = (x - x_static) / scale`` with scales 1e-3 (m, rad), 1e-2 (m/s, rad/s), 1e5 (Pa), 1e-3 (m^3/s),
1e-3 (m^3), 1 (K), 1e5 (Pa), 1e-3 (m^3/s), so the same initial state (y = 0) and the same road drive both.

Equations (SI; ISO 8855 axes x forward, y left, z up; cylinder i at (x_i, y_i), the centre of gravity at
(cg_x, cg_y), lever arms ``a_i = y_i - cg_y``, ``b_i = -(x_i - cg_x)``):

- linkage (seed Eqs. 1-6): ``sin(a + c - j) = sin(a - j) - u / L_BD``,
  ``AC = sqrt(L_AB^2 + L_BC^2 - 2 L_AB L_BC cos(a + c - b))``, stroke ``x = AC(c) - AC(0)``,
  ``L1 = L_AB L_BC sin(a + c - b) / AC``, ``L2 = L_BD cos(a + c - j)``, ``dx/dt = -(L1/L2) du/dt``,
  suspension force ``G = p A L1/L2 + c_s du/dt`` with p the pressure in the cylinder and u the wheel height
  relative to its attachment ``z_i0 = Z + a_i theta_x + b_i theta_y`` (Eq. 22; theta_x > 0 lifts the left,
  theta_y > 0 the rear);
- platform (Eq. 23, and section 10): ``M Z'' = sum G - M g - F_ext``,
  ``I_x theta_x'' = sum a_i G_i - F_ext (y_F - cg_y) + M h (a_y + g theta_x)``,
  ``I_y theta_y'' = sum b_i G_i + F_ext (x_F - cg_x) + M h (g theta_y - a_x)`` with (x_F, y_F) =
  (impact.longitudinal_m, impact.lateral_m), h = cg_z_m and (a_x, a_y) the route's (0 without one);
  wheels (Eq. 24): ``m z'' = F_t - G - m g``;
- tyre: ``F_t = 0.5 (r + sqrt(r^2 + eps^2))``, ``r = k_t (delta_st + y - z) + c_t (y' - z')``, delta_st such
  that F_t at rest is G_static,i + m g exactly;
- static load split (section 9): every cylinder of group g carries G_g, the G_g minimise ``sum n_g G_g^2``
  subject to ``sum G_i = M g``, ``sum a_i G_i = 0``, ``sum b_i G_i = 0`` (solved as its KKT system), and
  ``p_g = G_g L2 / (L1 A)`` at c = 0;
- node (one per group, links off): ``dp/dt = -K_eff / V_node (sum A dx/dt + sum open Q)``,
  ``V_node = sum (V_dead + A (x0 + x))``;
- links on: cylinder chamber ``dp_cyl,i/dt = -K_eff / V_i (A dx_i/dt + open Q_i + q_i)``,
  ``V_i = V_dead + A (x0 + x_i)``; link ``I_l dq_i/dt = p_cyl,i - p_g(i) - R_l q_i`` with
  ``I_l = rho l / (pi d^2 / 4)``, ``R_l = 128 mu l / (pi d^4)``; manifold ``dp_g/dt = K_eff / V_m sum_{i in g} q_i``;
- branch (Eqs. 15-18 as corrected), on the pressure p of its cylinder:
  ``I dQ/dt = p - p_acc - R Q - rho Q|Q| / (2 Cd^2 A_d^2)`` with
  ``I = rho l_a / A_a``, ``R = 128 mu l_a / (pi d_a^4)``; a closed valve gives ``dQ/dt = -Q / tau_valve``;
- gas (V0 and p0 those of the cylinder's group): ``dV_g/dt = -open Q``,
  ``dT/dt = (T_w - T)/tau - (gamma - 1) T (dV_g/dt) / V_g``,
  ``p_acc = m R_s T / V_g - p_atm + p_stop(V0 - V_g)``, ``m R_s = (p0 + p_atm) V0 / T_w``,
  ``p_stop = k_s w (softplus((V_oil/V0 - (1 - f_min))/w) - softplus(-(V_oil/V0)/w))``; at rest charged
  isothermally against its group's static pressure;
- impact: ``F_ext = F (e((t - t0)/rise) - e((t - t0 - T)/rise))``, ``e(s) = (1 - cos(pi clip(s, 0, 1)))/2``;
- road: cubic Hermite in (h, dh/ds) on the grid (or linear in h), zero outside the grid, ``y' = v dy/ds``;
  a road (``tracks`` None) gives cylinder 2k track 0 and 2k + 1 track 1, line i at s = v t - (x_1 - x_i);
  explicit histories give cylinder i row ``tracks[i]`` with no lag;
- route (section 10): line 1 at s(t) instead of v t (constant acceleration along each segment), the ground
  ``integral of grade ds + y cross_slope(s)`` added at every wheel, ``a_y = v^2 kappa`` at the CG's distance;
- supply circuit (section 11, ``operation``): 3 G + 4 more states (spool flows, the loop's integrals, the
  filtered roll, pitch, mean lift and command, relief oil); the command a sum over the events of
  ``sign r (ramp(t - t0) - ramp(t - t0 - |h|/r))``, ramp the integral of the raised-cosine step over the blend;
  ``e_g = a_g th_x,f + b_g th_y,f + h_f - Z_f``; the spool ``Q_v' = (sat(Q_cmd) - Q_v) / tau_v``; the delivered
  flow through the compensators, the pump's flow sharing and the lowering clip; the relief valve; every clip
  with a quadratic corner (0 below -w, x above w, (x + w)^2 / 4w between); the
  compensated accumulators' pilot flow into the gas while an event shuts the valve.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

P_ATM = 1.01325e5  # Pa
GRAVITY = 9.81  # m/s^2


def _numbers(section) -> dict:
    """The fields of a params section as floats (scalars) or float arrays (per line or per group)."""
    out = {}
    for f in dataclasses.fields(section):
        v = np.asarray(getattr(section, f.name), dtype=float)
        out[f.name] = float(v) if v.ndim == 0 else v
    return out


def cylinder_positions(axle_x_m, track_m):
    """(x, y) of the n = 2N cylinders, m: line by line from the front, left (y = +track/2) before right."""
    axle_x = np.atleast_1d(np.asarray(axle_x_m, dtype=float))
    return np.repeat(axle_x, 2), np.tile([0.5 * track_m, -0.5 * track_m], axle_x.size)


def load_split(x, y, cg_x, cg_y, groups, total_N):
    """Static suspension load G_g of each group, N: every cylinder of group g carries G_g and the G_g minimise
    ``sum_g n_g G_g^2`` under the vertical-force and the two moment equations about the centre of gravity.

    Solved as the KKT system ``[[2 diag(n), C^T], [C, 0]] (G, lambda) = (0, d)``, C the 3 x G matrix of the
    equations' coefficients; raises ValueError for fewer than three groups, collinear group load centres or a
    load that is not positive (centre of gravity outside the support)."""
    n_groups = len(groups)
    if n_groups < 3:
        raise ValueError(f"a statically determinate support needs at least 3 hydraulic groups, got {n_groups}")
    a, b = y - cg_y, -(x - cg_x)
    n = np.array([len(g) for g in groups], dtype=float)
    C = np.array([[len(g) for g in groups], [a[list(g)].sum() for g in groups], [b[list(g)].sum() for g in groups]],
                 dtype=float)
    # Collinear load centres make C rank-deficient: the moments about one axis are then not controlled.
    centres = np.array([[x[list(g)].mean(), y[list(g)].mean()] for g in groups])
    spread = centres - centres.mean(axis=0)
    sv = np.linalg.svd(spread, compute_uv=False)
    if sv.size < 2 or sv[1] <= 1e-9 * max(sv[0], 1e-300):
        raise ValueError(f"the load centres of the hydraulic groups {groups} are collinear: "
                         "no support in roll or pitch")
    kkt = np.zeros((n_groups + 3, n_groups + 3))
    kkt[:n_groups, :n_groups] = np.diag(2.0 * n)
    kkt[:n_groups, n_groups:] = C.T
    kkt[n_groups:, :n_groups] = C
    rhs = np.concatenate([np.zeros(n_groups), [total_N, 0.0, 0.0]])
    G = np.linalg.solve(kkt, rhs)[:n_groups]
    if np.any(G <= 0.0):
        raise ValueError(f"static group loads {G} N: the centre of gravity ({cg_x}, {cg_y}) m lies outside the support")
    return G


class Constants:
    """Every number the right-hand side needs, as floats or NumPy arrays (one entry per cylinder or group),
    with the derived constants computed once. ``links``: cylinders joined to their group's manifold by lines
    (``params.link``) rather than forming one node."""

    def __init__(self, params, groups, links=False, operation=False):
        for name in ("vehicle", "linkage", "cylinder", "oil", "accumulator", "impact"):
            setattr(self, name, _numbers(getattr(params, name)))
        self.links = bool(links)
        self.operation = bool(operation)
        self.op = {f.name: np.asarray(getattr(params.operation, f.name), dtype=float)
                   for f in dataclasses.fields(params.operation)} if self.operation else None
        self.link = _numbers(params.link) if self.links else None
        veh, link, cyl, oil, acc = self.vehicle, self.linkage, self.cylinder, self.oil, self.accumulator
        self.axle_x = np.atleast_1d(np.asarray(veh["axle_x_m"], dtype=float))
        self.n_lines = self.axle_x.size
        n = self.n_cylinders = 2 * self.n_lines
        self.x, self.y = cylinder_positions(self.axle_x, veh["track_m"])
        self.arm_x = self.y - veh.get("cg_y_m", 0.0)  # a_i: roll lever arm, > 0 on the left
        self.arm_y = -(self.x - veh.get("cg_x_m", 0.0))  # b_i: pitch lever arm, > 0 behind the CG
        self.groups = tuple(tuple(int(i) for i in g) for g in groups)
        self.n_groups = len(self.groups)
        flat = sorted(i for g in self.groups for i in g)
        if flat != list(range(n)):
            raise ValueError(f"groups {self.groups} must partition the cylinders 0..{n - 1}")
        cg = np.zeros(n, dtype=int)
        for g, members in enumerate(self.groups):
            cg[list(members)] = g
        self.cylinder_group = cg
        self.membership = np.zeros((self.n_groups, n))  # membership[g, i] = 1 if cylinder i is in group g
        self.membership[cg, np.arange(n)] = 1.0

        def per_group(v):
            return np.broadcast_to(np.asarray(v, dtype=float), (self.n_groups,)).copy()

        # Accumulator volume and precharge: one value per group, and then per cylinder from its group.
        self.v0_group, self.p0_group = per_group(acc["volume_m3"]), per_group(acc["precharge_Pa"])
        self.v0, self.p0 = self.v0_group[cg], self.p0_group[cg]
        self.gas_mR = (self.p0 + P_ATM) * self.v0 / acc["wall_temperature_K"]

        self.area = math.pi * cyl["bore_m"] ** 2 / 4.0
        self.inertance = oil["density_kg_m3"] * acc["line_length_m"] / (math.pi * acc["line_bore_m"] ** 2 / 4.0)
        self.resistance = 128.0 * oil["viscosity_Pa_s"] * acc["line_length_m"] / (math.pi * acc["line_bore_m"] ** 4)
        orifice_area = math.pi * acc["orifice_m"] ** 2 / 4.0
        self.orifice_k = oil["density_kg_m3"] / (2.0 * acc["discharge_coefficient"] ** 2 * orifice_area**2)
        if self.links:
            lk = self.link
            self.link_inertance = oil["density_kg_m3"] * lk["length_m"] / (math.pi * lk["bore_m"] ** 2 / 4.0)
            self.link_resistance = 128.0 * oil["viscosity_Pa_s"] * lk["length_m"] / (math.pi * lk["bore_m"] ** 4)
            self.manifold_volume = per_group(lk["manifold_volume_m3"])
        self.ac0 = float(self._cylinder_length(np.zeros(1))[0])

        self.group_load = load_split(self.x, self.y, veh.get("cg_x_m", 0.0), veh.get("cg_y_m", 0.0), self.groups,
                                     veh["sprung_mass_kg"] * GRAVITY)
        load = self.group_load[cg]  # static suspension load of each cylinder, N
        F = load + veh["unsprung_mass_kg"] * GRAVITY
        eps = veh["tyre_smoothing_N"]
        self.tyre_deflection = (F - eps * eps / (4.0 * F)) / veh["tyre_stiffness_N_per_m"]
        ang0 = link["a_rad"] - link["b_rad"]
        L1 = link["L_AB_m"] * link["L_BC_m"] * math.sin(ang0) / self.ac0
        L2 = link["L_BD_m"] * math.cos(link["a_rad"] - link["j_rad"])
        self.static_pressure = self.group_load * L2 / L1 / self.area  # per group, Pa

    # --- state layout ---
    @property
    def size(self):
        base = 6 + 5 * self.n_cylinders + self.n_groups + (2 * self.n_cylinders if self.links else 0)
        return base + (3 * self.n_groups + 4 if self.operation else 0)

    def slices(self):
        """Index slices of the state: positions, velocities, node pressures, Q, V_g, T, and with links p_cyl, q."""
        n, G = self.n_cylinders, self.n_groups
        s = {"pos": slice(0, 3 + n), "vel": slice(3 + n, 6 + 2 * n), "p": slice(6 + 2 * n, 6 + 2 * n + G)}
        start = 6 + 2 * n + G
        for name in ("Q", "vg", "T") + (("p_cyl", "q") if self.links else ()):
            s[name], start = slice(start, start + n), start + n
        if self.operation:
            for name, count in (("valve", G), ("integral", G), ("filters", 4), ("relief", G)):
                s[name], start = slice(start, start + count), start + count
        return s

    # --- linkage (seed Eqs. 1-6) ---
    def _cylinder_length(self, c):
        link = self.linkage
        ang = link["a_rad"] + c - link["b_rad"]
        return np.sqrt(link["L_AB_m"] ** 2 + link["L_BC_m"] ** 2 - 2.0 * link["L_AB_m"] * link["L_BC_m"] * np.cos(ang))

    def linkage_state(self, u):
        """(stroke x, lever ratio L1/L2) for wheel displacements u (n,) relative to the frame, m."""
        link = self.linkage
        a, j = link["a_rad"], link["j_rad"]
        c = np.arcsin(math.sin(a - j) - u / link["L_BD_m"]) - (a - j)
        ac = self._cylinder_length(c)
        L1 = link["L_AB_m"] * link["L_BC_m"] * np.sin(a + c - link["b_rad"]) / ac
        L2 = link["L_BD_m"] * np.cos(a + c - j)
        return ac - self.ac0, L1 / L2

    # --- gas and stops ---
    def accumulator_pressure(self, vg, T, v0=None, gas_mR=None):
        """Gauge pressure on the oil side of each accumulator, Pa: ideal gas plus the diaphragm stops
        (V0 and m R_s per cylinder, or those given)."""
        acc = self.accumulator
        v0 = self.v0 if v0 is None else v0
        gas_mR = self.gas_mR if gas_mR is None else gas_mR
        w = acc["stop_smoothing"]
        oil_fraction = (v0 - vg) / v0
        stop = acc["stop_stiffness_Pa"] * w * (
            np.logaddexp((oil_fraction - (1.0 - acc["min_gas_fraction"])) / w, 0.0) - np.logaddexp(-oil_fraction / w, 0.0)
        )
        return gas_mR * T / vg - P_ATM + stop

    def _accumulator_slope(self, vg, T, v0, gas_mR):
        """d p_acc / d V_g (Pa/m^3): gas ``-m R_s T / V_g^2`` and the stops
        ``-(k_s / V0) (sigmoid(over) + sigmoid(under))``."""
        acc = self.accumulator
        w = acc["stop_smoothing"]
        f = (v0 - vg) / v0
        sig = lambda a: 0.5 * (1.0 + np.tanh(0.5 * a))  # noqa: E731
        over, under = (f - (1.0 - acc["min_gas_fraction"])) / w, -f / w
        return -gas_mR * T / vg**2 - acc["stop_stiffness_Pa"] / v0 * (sig(over) + sig(under))

    def static_gas_volume(self, p):
        """Isothermal charge of each group's accumulators at its gauge pressure p (G,): V_g (G,) solving
        p_acc(V_g, T_w) = p (Newton from V0 p0_abs / p_abs), with the group's V0 and p0."""
        acc = self.accumulator
        v0, Tw = self.v0_group, acc["wall_temperature_K"]
        mR = (self.p0_group + P_ATM) * v0 / Tw
        vg = np.clip(v0 * (self.p0_group + P_ATM) / (p + P_ATM), acc["min_gas_fraction"] * v0, v0)
        for _ in range(100):
            r = self.accumulator_pressure(vg, Tw, v0, mR) - p
            new = np.clip(vg - r / self._accumulator_slope(vg, Tw, v0, mR), 1e-4 * v0, 2.0 * v0)
            done = np.all(np.abs(new - vg) <= 1e-15 * v0)
            vg = new
            if done:
                break
        return vg

    def static_state(self):
        """SI state at rest on flat ground (x = 0, node pressures from the load split, isothermal charge)."""
        n, cg = self.n_cylinders, self.cylinder_group
        p = self.static_pressure
        parts = [np.zeros(6 + 2 * n), p, np.zeros(n), self.static_gas_volume(p)[cg],
                 np.full(n, self.accumulator["wall_temperature_K"])]
        if self.links:
            parts += [p[cg], np.zeros(n)]
        if self.operation:
            parts += [np.zeros(3 * self.n_groups + 4)]
        return np.concatenate(parts)

    def scale(self):
        n = self.n_cylinders
        parts = [np.full(3 + n, 1e-3), np.full(3 + n, 1e-2), np.full(self.n_groups, 1e5), np.full(n, 1e-3),
                 np.full(n, 1e-3), np.ones(n)]
        if self.links:
            parts += [np.full(n, 1e5), np.full(n, 1e-3)]
        if self.operation:
            parts += [np.full(3 * self.n_groups + 4, 1e-3)]
        return np.concatenate(parts)

    # --- the supply circuit (section 11) ---
    def _events(self):
        op = self.op
        start, height, rate = (np.atleast_1d(op[k]) for k in ("event_start_s", "event_height_m", "event_rate_mps"))
        return start, height, rate, start + np.abs(height) / rate + float(op["blend_s"])

    def in_event(self, t):
        start, _, _, end = self._events()
        return float(np.any((t >= start) & (t < end)))

    def command(self, t):
        """(Z_ref, dZ_ref/dt) at time t: each event's velocity a raised-cosine step up over the blend, held, and
        the same step down |h| / r later."""
        b = float(self.op["blend_s"])
        z = v = 0.0
        for t0, h, r, _ in zip(*self._events()):
            for sign, tau in ((1.0, t - t0), (-1.0, t - t0 - abs(h) / r)):
                if tau <= 0:
                    continue
                if tau < b:
                    u = math.pi * tau / b
                    step, ramp = 0.5 * (1 - math.cos(u)), 0.5 * (tau - b / math.pi * math.sin(u))
                else:
                    step, ramp = 1.0, tau - 0.5 * b
                z += sign * np.sign(h) * r * ramp
                v += sign * np.sign(h) * r * step
        return z, v

    def supply(self, p_node, q_valve):
        """(delivered flow, relief flow) of each group, m^3/s; every clip with a quadratic corner (section 11)."""
        op = self.op
        relu = lambda a, w: np.where(a >= w, a, np.where(a <= -w, 0.0, (a + w) ** 2 / (4 * w)))  # noqa: E731
        step = lambda a, w: np.clip((a + w) / (2 * w), 0.0, 1.0)  # noqa: E731
        clip01 = lambda a: relu(a, 0.02) - relu(a - 1.0, 0.02)  # noqa: E731
        w = 0.5e5
        highest = p_node[0]
        for g in range(1, p_node.size):
            highest = p_node[g] + relu(highest - p_node[g], w)
        pump = highest + op["pump_margin_Pa"] - relu(highest + op["pump_margin_Pa"] - op["pump_max_Pa"], w)
        share_up = step(q_valve, 1e-3 * op["valve_flow_m3s"])
        up = q_valve * share_up * clip01((pump - p_node) / op["compensator_Pa"])
        down = q_valve * (1.0 - share_up) * clip01(p_node / op["lowering_min_Pa"])
        demand = up.sum() / op["pump_flow_m3s"]
        delivered = up / (1.0 + relu(demand - 1.0, 0.02)) + down
        relief = op["relief_flow_m3s"] * relu(p_node - op["relief_Pa"], 0.02 * op["relief_override_Pa"]) / (
            op["relief_override_Pa"])
        return delivered, relief

    def impact_force(self, t):
        imp = self.impact
        rise = max(imp["rise_s"], 1e-12)

        def edge(s):
            return 0.5 * (1.0 - math.cos(math.pi * min(max(s, 0.0), 1.0)))

        return imp["force_N"] * (edge((t - imp["time_s"]) / rise) - edge((t - imp["time_s"] - imp["duration_s"]) / rise))

    def valve_open(self, t):
        acc = self.accumulator
        isolated = acc["isolated_from_s"] <= t < acc["isolated_until_s"]
        lifting = self.operation and float(self.op["isolate"]) > 0 and self.in_event(t) > 0
        return acc["connected"] * (0.0 if isolated or lifting else 1.0)


class Route:
    """A route (docs/model.md section 10) from the arrays of a ``diffsusp.core.route.Route``, evaluated segment by
    segment in NumPy: s(t), v(t), a_x(t), and the grade, cross-slope and curvature at a distance, each moving
    between segments over a raised cosine of length ``transition_m`` centred on the boundary (overlapping
    transitions add)."""

    def __init__(self, route):
        f = lambda a: np.asarray(a, dtype=float)  # noqa: E731
        self.length, self.grade, self.cross = f(route.length_m), f(route.grade), f(route.cross_slope)
        self.kappa, self.v_end = f(route.curvature_per_m), f(route.speed_mps)
        self.width = float(np.asarray(route.transition_m))
        self.start = np.concatenate([[0.0], np.cumsum(self.length)[:-1]])  # where each segment starts, m
        v_start = np.concatenate([[float(np.asarray(route.start_speed_mps))], self.v_end[:-1]])
        self.pieces, t = [], 0.0  # (start time, start distance, start speed, acceleration) of each piece
        for s0, length, v0, v1 in zip(self.start, self.length, v_start, self.v_end):
            if v0 + v1 <= 0.0:  # at rest from here on
                self.pieces.append((t, s0, 0.0, 0.0))
                break
            self.pieces.append((t, s0, v0, (v1 * v1 - v0 * v0) / (2.0 * length)))
            t += 2.0 * length / (v0 + v1)
        else:
            self.pieces.append((t, self.start[-1] + self.length[-1], self.v_end[-1], 0.0))  # on past the end

    def motion(self, t):
        """(s, v, a_x) at time t (s)."""
        t0, s0, v0, a = self.pieces[0]
        for piece in self.pieces:
            if t >= piece[0]:
                t0, s0, v0, a = piece
        dt = t - t0
        return s0 + v0 * dt + 0.5 * a * dt * dt, v0 + a * dt, a

    def _blend(self, values, s):
        """(value, d/ds, integral from 0) of a segment property at distance s (array)."""
        s = np.asarray(s, dtype=float)
        value, slope, integral = values[0] + 0.0 * s, 0.0 * s, values[0] * s
        w = self.width
        for k in range(1, values.size):
            jump, x = values[k] - values[k - 1], s - self.start[k]
            x0 = -self.start[k]  # the transition's coordinate at s = 0
            if w > 0:
                inside = np.abs(x) < w / 2
                u = np.clip(x / w, -0.5, 0.5)
                value = value + jump * np.where(inside, 0.5 * (1 + np.sin(np.pi * u)), (x > 0) * 1.0)
                slope = slope + jump * np.where(inside, np.pi / (2 * w) * np.cos(np.pi * u), 0.0)

                def area(x):  # integral of the step from -infinity to x
                    return np.where(np.abs(x) < w / 2, 0.5 * (x + w / 2) - w / (2 * np.pi) * np.cos(np.pi * np.clip(x / w, -0.5, 0.5)),
                                    np.maximum(x, 0.0))
                integral = integral + jump * (area(x) - area(x0))
            else:
                value = value + jump * (x > 0)
                integral = integral + jump * (np.maximum(x, 0.0) - max(x0, 0.0))
        return value, slope, integral

    def ground(self, s, y):
        """(height, its rate along s) of the ground at distances s and lateral positions y (arrays, m)."""
        grade, _, z = self._blend(self.grade, s)
        cross, dcross, _ = self._blend(self.cross, s)
        return z + y * cross, grade + y * dcross

    def curvature(self, s):
        return self._blend(self.kappa, s)[0]


class Road:
    """Wheel inputs from the arrays of a ``diffsusp.road.WheelInput`` (h, dh, step, origin, speed, tracks,
    interp), evaluated in NumPy for the cylinders of axle lines at ``axle_x_m`` (m, front first)."""

    def __init__(self, wheel, axle_x_m, track_m=None):
        self.route = Route(wheel.route) if getattr(wheel, "route", None) is not None and wheel.tracks is None else None
        if self.route is not None and track_m is None:
            raise ValueError("a wheel input with a route needs track_m (its cross-slope at each wheel)")
        self.h = np.asarray(wheel.h, dtype=float)
        self.dh = np.asarray(wheel.dh, dtype=float)
        self.step = float(np.asarray(wheel.step))
        self.origin = float(np.asarray(wheel.origin))
        self.speed = float(np.asarray(wheel.speed))
        axle_x = np.atleast_1d(np.asarray(axle_x_m, dtype=float))
        n = 2 * axle_x.size
        if wheel.tracks is None:
            # A road: left cylinders on track 0, right on track 1, each line its distance behind the front line.
            self.rows = np.arange(n) % 2
            self.lag = np.repeat(axle_x[0] - axle_x, 2)
        else:
            self.rows = np.asarray(wheel.tracks, dtype=int)
            if self.rows.size != n:
                raise ValueError(f"the wheel input has {self.rows.size} rows, the vehicle {n} cylinders")
            self.lag = np.zeros(n)
        self.hermite = wheel.interp == "hermite"
        self.n = self.h.shape[-1]
        self.y = np.tile([0.5, -0.5], n) [:n] * (0.0 if track_m is None else float(track_m))  # left +, right -

    def __call__(self, t, lag_m=None):
        """(y, dy/dt), each (n,), m and m/s, per cylinder at time t (s); ``lag_m`` (n,) overrides the lags."""
        lag = self.lag if lag_m is None else np.asarray(lag_m, dtype=float)
        s_front, speed = (self.speed * t, self.speed) if self.route is None else self.route.motion(t)[:2]
        u = (s_front - lag - self.origin) / self.step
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
        y, yd = np.where(inside, y, 0.0), np.where(inside, speed * dyds / self.step, 0.0)
        if self.route is None:
            return y, yd
        height, slope = self.route.ground(s_front - lag, self.y)
        return y + height, yd + speed * slope


def rates(t, x, c: Constants, road: Road):
    """dx/dt (SI) of the state x (SI) at time t (s)."""
    veh, cyl, acc, oil = c.vehicle, c.cylinder, c.accumulator, c.oil
    n, cg, sl = c.n_cylinders, c.cylinder_group, c.slices()
    pos, vel = x[sl["pos"]], x[sl["vel"]]
    Z, thx, thy, z = pos[0], pos[1], pos[2], pos[3:]
    Zd, thxd, thyd, zd = vel[0], vel[1], vel[2], vel[3:]
    p_node = x[sl["p"]]
    Q, vg, T = x[sl["Q"]], x[sl["vg"]], x[sl["T"]]

    u = z - (Z + c.arm_x * thx + c.arm_y * thy)
    ud = zd - (Zd + c.arm_x * thxd + c.arm_y * thyd)
    stroke, ratio = c.linkage_state(u)
    stroke_rate = -ratio * ud
    p = x[sl["p_cyl"]] if c.links else p_node[cg]  # the pressure acting on each plunger and accumulator branch
    G = p * c.area * ratio + veh["seal_damping_Ns_per_m"] * ud

    y, yd = road(t)
    r = veh["tyre_stiffness_N_per_m"] * (c.tyre_deflection + y - z) + veh["tyre_damping_Ns_per_m"] * (yd - zd)
    eps = veh["tyre_smoothing_N"]
    F_tyre = 0.5 * (r + np.sqrt(r * r + eps * eps))
    F_ext = c.impact_force(t)
    imp = c.impact
    Zdd = (G.sum() - F_ext) / veh["sprung_mass_kg"] - GRAVITY
    # The horizontal tyre forces (reacting the route's accelerations and the tilted weight) act h below the CG.
    ax = ay = 0.0
    if road.route is not None:
        s_front, v, ax = road.route.motion(t)
        ay = v * v * float(road.route.curvature(s_front - (c.axle_x[0] - veh.get("cg_x_m", 0.0))))
    mh = veh["sprung_mass_kg"] * veh.get("cg_z_m", 0.0)
    roll = (c.arm_x * G).sum() - F_ext * (imp["lateral_m"] - veh.get("cg_y_m", 0.0)) + mh * (ay + GRAVITY * thx)
    pitch = (c.arm_y * G).sum() + F_ext * (imp["longitudinal_m"] - veh.get("cg_x_m", 0.0)) + mh * (GRAVITY * thy - ax)
    thxdd = roll / veh["roll_inertia_kgm2"]
    thydd = pitch / veh["pitch_inertia_kgm2"]
    zdd = (F_tyre - G) / veh["unsprung_mass_kg"] - GRAVITY

    open_ = c.valve_open(t)
    p_acc = c.accumulator_pressure(vg, T)
    drive = p - p_acc - c.resistance * Q - c.orifice_k * Q * np.abs(Q)
    dQ = open_ * drive / c.inertance - (1.0 - open_) * Q / acc["valve_time_constant_s"]
    dvg = -open_ * Q
    if c.operation and float(c.op["compensate"]) * float(c.op["isolate"]) > 0 and c.in_event(t) > 0:
        p_gas = c.gas_mR * T / vg  # absolute: the gas's adiabatic compliance V_g / (gamma p)
        dvg = dvg - acc["connected"] * (p - p_acc) * vg / (acc["gamma"] * p_gas * float(c.op["compensation_s"]))
    dT = (acc["wall_temperature_K"] - T) / acc["thermal_time_constant_s"] - (acc["gamma"] - 1.0) * T * dvg / vg
    chamber = cyl["dead_volume_m3"] + c.area * (cyl["oil_column_m"] + stroke)  # oil in each cylinder, m^3
    out = c.area * stroke_rate + open_ * Q  # oil leaving each cylinder's chamber towards the plunger and accumulator
    K = oil["bulk_modulus_Pa"]
    if c.links:
        q = x[sl["q"]]
        dp_cyl = -K / chamber * (out + q)
        dq = (p - p_node[cg] - c.link_resistance * q) / c.link_inertance
        dp = K / c.manifold_volume * (c.membership @ q)
        tail = [dp_cyl, dq]
    else:
        dp = -K / (c.membership @ chamber) * (c.membership @ out)
        tail = []
    if c.operation:
        op = c.op
        q_valve, integral, filt = x[sl["valve"]], x[sl["integral"]], x[sl["filters"]]
        z_ref, v_ref = c.command(t)
        lift = -np.mean(u)
        a_g = (c.membership @ c.arm_x) / c.membership.sum(axis=1)
        b_g = (c.membership @ c.arm_y) / c.membership.sum(axis=1)
        error = a_g * filt[0] + b_g * filt[1] + filt[2] - filt[3]
        q_cmd = (c.membership @ (c.area * ratio)) * (v_ref - op["k_p_per_s"] * error - op["k_i_per_s2"] * integral)
        rated = op["valve_flow_m3s"]
        w = 0.02 * rated
        relu = lambda a: np.where(a >= w, a, np.where(a <= -w, 0.0, (a + w) ** 2 / (4 * w)))  # noqa: E731
        sat = -rated + relu(q_cmd + rated) - relu(q_cmd - rated)
        delivered, relief = c.supply(p_node, q_valve)
        stiffness = K / c.manifold_volume if c.links else K / (c.membership @ chamber)
        dp = dp + stiffness * (delivered - relief)
        tail += [(sat - q_valve) / op["valve_lag_s"], error, (np.array([thx, thy, lift, z_ref]) - filt) / op["filter_s"],
                 relief]

    return np.concatenate([[Zd, thxd, thyd], zd, [Zdd, thxdd, thydd], zdd, dp, dQ, dvg, dT] + tail)


class ScaledRHS:
    """``f(t, y)`` of the scaled deviation state (as ``diffsusp.model.scaled_rhs``), in NumPy.

    ``params``: a diffsusp Params (only its numbers are read); ``wheel``: a WheelInput; ``groups``: the
    hydraulic groups (``Options.groups``); ``links``: ``Options.links``. ``to_si(y)`` maps back to the SI
    state; ``corner_pressure_bar(y)`` gives the pressure in each cylinder, bar.
    """

    def __init__(self, params, wheel, groups, links=False, operation=False):
        self.constants = Constants(params, groups, links, operation)
        self.road = Road(wheel, self.constants.axle_x, self.constants.vehicle["track_m"])
        self.ref = self.constants.static_state()
        self.scale_ = self.constants.scale()
        self.size = self.ref.shape[0]

    def to_si(self, y):
        return self.ref + self.scale_ * y

    def __call__(self, t, y):
        return rates(t, self.ref + self.scale_ * y, self.constants, self.road) / self.scale_

    def corner_pressure_bar(self, y):
        """(..., n) pressure in each cylinder, bar, from scaled states (..., size)."""
        c = self.constants
        x = self.ref + self.scale_ * np.asarray(y)
        sl = c.slices()
        return (x[..., sl["p_cyl"]] if c.links else x[..., sl["p"]][..., c.cylinder_group]) / 1e5
