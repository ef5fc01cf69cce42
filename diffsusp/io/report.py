"""The files of one simulation: the content of summary.json and the columns of timeseries.csv.

``summary.json`` holds the metrics (per-cylinder lists in cylinder order, labelled by ``"cylinders"``
(:func:`diffsusp.params.cylinder_labels`), and scalars), their smooth versions, the resolved config, the unit of every metric and the run's facts;
``timeseries.csv`` the decimated trace, one column a quantity and cylinder, its unit in its name.
:func:`validity` says, one line a check, where a run left the model's range of validity.
"""

from __future__ import annotations

import jax
import numpy as np

from ..core import kinematics as K
from ..core.metrics import LIFT_OFF_FRACTION
from ..core.params import cylinder_labels
from ..units import BAR, LITRE, MM, P_ATM
from .files import unit_of

_TRACE_ORDER = ("t_s", "pressure_bar", "height_mm", "roll_mrad", "pitch_mrad", "road_mm", "wheel_mm",
                "stroke_mm", "tyre_force_kN", "accumulator_oil_L")
_ALIAS = {"pressure": "p"}
# Per-group series whose unit has more than one word: (quantity, unit) of their columns, e.g. valve_flow_G1_L_per_min.
_GROUP_SERIES = {"valve_flow_L_per_min": ("valve_flow", "L_per_min")}


def labels_of(n_cylinders: int):
    """The labels of n cylinders in cylinder order (FL.. for two lines, 1L.. otherwise)."""
    return cylinder_labels(n_cylinders // 2)


def group_labels(n_groups: int):
    """The hydraulic groups' labels G1..Gn, in the order of ``hydraulics.groups`` (layout's order)."""
    return tuple(f"G{g + 1}" for g in range(n_groups))


def summary(metrics: dict, smooth: dict, cfg: dict, run: dict, opts=None) -> dict:
    """The content of summary.json: metrics (per-cylinder lists in cylinder order, per-group lists in group
    order, scalars), config, units, the cylinders' and the groups' labels. Given ``opts`` with a support, the
    edge of the smallest stability angle is written as the two groups it joins (``["G1", "G3"]``)."""
    n = len(np.asarray(metrics["static_pressure_bar"]))
    out = {k: np.asarray(v, dtype=float) for k, v in metrics.items()}
    groups = {}
    if opts is not None:
        labels = group_labels(len(opts.groups))
        groups = {"groups": list(labels)}
        if "min_stability_edge" in out and opts.support:
            k, m = int(out["min_stability_edge"]), len(opts.support)
            out["min_stability_edge"] = [labels[opts.support[k]], labels[opts.support[(k + 1) % m]]]
    return {
        "metrics": {**out, "smooth": {k: np.asarray(v, dtype=float) for k, v in smooth.items()}},
        "config": cfg,
        "units": {k: unit_of(k) for k in metrics},
        "cylinders": list(labels_of(n)),
        **groups,
        "run": run,
    }


def step_summary(choice, dt_s: float) -> dict:
    """summary.json's "step": the step the run took and, where it was chosen from solver.tolerance_bar
    (``choice``, a :class:`diffsusp.stepsize.StepChoice`; None for a given step), the pilot's error estimate
    of the pressure band and peak at it, the tolerance and the steps tried."""
    return {"dt_s": dt_s, "chosen": False} if choice is None else {"chosen": True, **choice.summary()}


def timeseries_columns(trace: dict):
    """(column names with units, 2-D array) of the decimated trace; per-cylinder quantities get _FL.. (_1L..)."""
    names, cols = [], []
    keys = [k for k in _TRACE_ORDER if k in trace] + sorted(k for k in trace if k not in _TRACE_ORDER)
    for k in keys:
        v = np.asarray(trace[k], dtype=float)
        if v.ndim == 1:
            names.append(k)
            cols.append(v)
        elif v.ndim == 2:
            quantity, unit = _GROUP_SERIES[k] if k in _GROUP_SERIES else k.rsplit("_", 1)
            quantity = _ALIAS.get(quantity, quantity)
            per_group = k.startswith("group_") or k in _GROUP_SERIES
            labels = group_labels(v.shape[1]) if per_group else labels_of(v.shape[1])
            names += [f"{quantity}_{c}_{unit}" for c in labels]
            cols += list(v.T)
    return names, np.stack(cols, axis=1)


def write_timeseries(f, trace: dict):
    """timeseries.csv: time to 0.1 ms, every other column to 6 significant digits."""
    names, data = timeseries_columns(trace)
    f.write(",".join(names) + "\n")
    for row in data:
        f.write(f"{row[0]:.4f}," + ",".join(f"{x:.6g}" for x in row[1:]) + "\n")


# The model's range of validity (docs/model.md, "Range of validity").
CAVITATION_ABS_BAR = 0.1  # oil releases air and cavitates near this absolute pressure; the model has neither
CAVITATION_BAR = (CAVITATION_ABS_BAR * BAR - P_ATM) / BAR  # the same threshold, gauge
STOP_OVERRUN = 0.01  # fraction of V0: the diaphragm stops are built to hold the oil volume within this
LIFT_OFF_SHARE = 0.10  # share of the run a tyre may spend lifted off
LINKAGE_MARGIN, CYLINDER_MARGIN = K.LINKAGE_MARGIN, K.CYLINDER_MARGIN  # the strokes' margins (kinematics)
# The metrics the checks read (a Monte-Carlo study keeps them for every road).
VALIDITY_METRICS = ("min_pressure_bar", "min_accumulator_oil_L", "max_accumulator_oil_L", "lift_off_time_s",
                    "min_stroke_mm", "max_stroke_mm")


def _per_run(value, batched):
    """A parameter as NumPy, shaped to broadcast against per-cylinder metrics ((n,) or (B, n))."""
    v = np.asarray(value, dtype=float)
    return v[..., None] if batched and v.ndim == 1 else v


def _cylinder_volume(volume_m3, cfg, batched):
    """Each cylinder's accumulator volume V0, m^3, from a value per run or per group (``accumulator.volume_L``
    a list in cfg)."""
    if not isinstance(cfg["accumulator"]["volume_L"], list):
        return _per_run(volume_m3, batched)
    from ..core.stepsize import REFERENCE_DT_S
    from ..setup.build import to_options

    groups = to_options(cfg, dt_s=REFERENCE_DT_S).corner_group  # any step: only the grouping is read
    return np.asarray(volume_m3, dtype=float)[..., np.asarray(groups)]


def _where(hit, value, worst, runs):
    """("at FL, FR" or "on 3 of 100 roads", the worst hit's value, "FL" or "FL of road 7", its index)."""
    masked = np.where(hit, value, np.inf if worst == "min" else -np.inf)
    idx = np.unravel_index(np.argmin(masked) if worst == "min" else np.argmax(masked), masked.shape)
    labels = labels_of(hit.shape[-1])
    corner = labels[idx[-1]]
    if hit.ndim == 2:
        one = runs[:-1] if runs.endswith("s") else runs
        where = f"on {int(hit.any(axis=-1).sum())} of {hit.shape[0]} {runs}"
        return where, float(value[idx]), f"{corner} of {one} {idx[0]}", idx
    return "at " + ", ".join(labels[i] for i in np.flatnonzero(hit)), float(value[idx]), corner, idx


def validity(metrics: dict, params, cfg: dict, runs: str = "roads") -> list[str]:
    """One line for each way a run left the model's range of validity (no ``warning:`` prefix; the caller
    prints them, e.g. through ``config.warn``), each naming the cylinders, the value reached, the threshold
    and what to change. Empty for a run inside it.

    metrics: hard metrics of :func:`diffsusp.simulate` (per-cylinder arrays (n,), or (B, n) for a batch of B
    runs, called ``runs``; only :data:`VALIDITY_METRICS` are read, a check whose metrics are missing is
    skipped); params: the run's :class:`~diffsusp.params.Params` (leaves scalars or (B,)); cfg: the resolved
    config (``accumulator.connected``, ``solver.duration_s``). Pure NumPy, no JAX computation. Checks:

    - cavitation: ``min_pressure_bar`` below :data:`CAVITATION_BAR` (0.1 bar absolute);
    - accumulator beyond its stops (accumulators connected, in cfg and in params): ``min_accumulator_oil_L``
      below -1 % of V0 (empty stop overrun), ``max_accumulator_oil_L`` above the full stop V0 - V_min less
      1 % of V0 (bottomed);
    - tyre lift-off: ``lift_off_time_s`` above 10 % of the run;
    - linkage near its geometric limit: the stroke within 10 % of the width of
      :func:`diffsusp.kinematics.stroke_range` from either end;
    - cylinder near its bottom: the stroke below -x0 (no oil column left) plus 10 % of x0;
    - stability (a run with ``Options.support``): ``min_stability_angle_deg`` below ``route.stability_limit_deg``.
    """
    m = {k: np.asarray(v, dtype=float) for k, v in metrics.items() if k in VALIDITY_METRICS}
    p = jax.tree.map(np.asarray, params)
    batched = any(v.ndim == 2 for v in m.values())
    acc, lines = p.accumulator, []

    limit = cfg.get("route", {}).get("stability_limit_deg")
    if limit is not None and "min_stability_angle_deg" in metrics:
        angle = np.asarray(metrics["min_stability_angle_deg"], dtype=float)
        if np.any(angle < limit):
            worst = int(np.argmin(angle)) if angle.ndim else None
            on = "" if worst is None else f" (on {int(np.sum(angle < limit))} of {angle.size} {runs}, least on {worst})"
            lines.append(f"stability: the smallest stability angle of the support is {float(np.min(angle)):.3g} deg"
                         f"{on}, below route.stability_limit_deg = {limit:g} deg: a lower centre of gravity "
                         "(vehicle.cg_z_m), a gentler route (slower in the bends, less cross-slope) or a wider "
                         "support")

    if "min_pressure_bar" in m and np.any(hit := m["min_pressure_bar"] < CAVITATION_BAR):
        where, v, at, _ = _where(hit, m["min_pressure_bar"], "min", runs)
        lines.append(f"cavitation {where}: the pressure falls to {v:.3g} bar gauge (at {at}), below "
                     f"{CAVITATION_BAR:.2f} bar gauge ({CAVITATION_ABS_BAR:g} bar absolute); the model has no "
                     "cavitation or air release, so its pressures and forces there are not physical: drive a "
                     "gentler road or slower, or let the accumulators feed the cylinders faster (a larger "
                     "accumulator.orifice_mm)")

    v0 = _cylinder_volume(acc.volume_m3, cfg, batched) / LITRE
    connected = bool(cfg["accumulator"]["connected"]) & (_per_run(acc.connected, batched) > 0)
    if "min_accumulator_oil_L" in m:
        oil = m["min_accumulator_oil_L"]
        if np.any(hit := (oil < -STOP_OVERRUN * v0) & connected):
            where, v, at, _ = _where(hit, oil / v0, "min", runs)
            lines.append(f"accumulator empty stop overrun {where}: the oil volume falls to {v:.2%} of V0 (at {at}), "
                         f"beyond -{STOP_OVERRUN:.0%} of V0; the node pressure fell far below the precharge and "
                         "the smooth stop no longer holds the oil at 0: lower accumulator.precharge_bar below "
                         "the working pressure")
    if "max_accumulator_oil_L" in m:
        oil = m["max_accumulator_oil_L"]
        full = 1.0 - _per_run(acc.min_gas_fraction, batched)
        if np.any(hit := (oil > (full - STOP_OVERRUN) * v0) & connected):
            where, v, at, _ = _where(hit, oil / v0, "max", runs)
            limit = np.max(full) - STOP_OVERRUN
            lines.append(f"accumulator bottomed {where}: the oil volume reaches {v:.2%} of V0 (at {at}), above the "
                         f"full stop V0 - V_min less {STOP_OVERRUN:.0%} of V0 = {limit:.0%} of V0; the gas is "
                         "fully compressed and the stop, not the gas, carries the pressure: raise "
                         "accumulator.volume_L or accumulator.precharge_bar")

    duration = float(cfg["solver"]["duration_s"])
    if "lift_off_time_s" in m and np.any(hit := m["lift_off_time_s"] > LIFT_OFF_SHARE * duration):
        where, v, at, _ = _where(hit, m["lift_off_time_s"], "max", runs)
        lines.append(f"tyre lift-off {where}: a tyre is off the road (force below {LIFT_OFF_FRACTION:.0%} of static) "
                     f"for {v:.3g} s "
                     f"(at {at}), over {LIFT_OFF_SHARE:.0%} of the {duration:g} s run; the point-contact tyre "
                     "and the metrics then describe a jumping vehicle, not one following the road: lower "
                     "road.speed_kmh or the road class")

    if "min_stroke_mm" in m and "max_stroke_mm" in m:
        low, high = (_per_run(x, batched) / MM for x in K.stroke_range(p.linkage))
        span = high - low
        gap_low, gap_high = (m["min_stroke_mm"] - low) / span, (high - m["max_stroke_mm"]) / span
        if np.any(hit := np.minimum(gap_low, gap_high) < LINKAGE_MARGIN):
            where, _, at, idx = _where(hit, np.minimum(gap_low, gap_high), "min", runs)
            side_low = gap_low[idx] <= gap_high[idx]
            v = m["min_stroke_mm" if side_low else "max_stroke_mm"][idx]
            end = np.broadcast_to(low if side_low else high, hit.shape)[idx]
            lines.append(f"linkage near its geometric limit {where}: the stroke reaches {v:.4g} mm (at {at}), "
                         f"{abs(end - v):.3g} mm from the linkage's limit at {end:.4g} mm, closer than "
                         f"{LINKAGE_MARGIN:.0%} of its stroke range ({np.min(low):.4g} to {np.max(high):.4g} mm); "
                         "at the limits a lever arm (L1 or L2) vanishes and the lever ratio L1/L2 is singular: "
                         "reduce the wheel travel (road, speed) or change the linkage (linkage.a_deg, j_deg, L_BD_m)")
        x0 = _per_run(p.cylinder.oil_column_m, batched) / MM
        if np.any(hit := m["min_stroke_mm"] < -(1.0 - CYLINDER_MARGIN) * x0):
            where, v, at, _ = _where(hit, m["min_stroke_mm"], "min", runs)
            lines.append(f"cylinder near its bottom {where}: the stroke falls to {v:.4g} mm (at {at}), within "
                         f"{CYLINDER_MARGIN:.0%} of the oil column x0 = {np.max(x0):.4g} mm from the bottom at "
                         f"x = -x0; the model has no end stop in the cylinder and an oil column x0 + x <= 0 is not "
                         "physical: raise cylinder.oil_column_m or reduce the wheel travel")
    return lines


def layout_summary(cfg: dict, params, opts) -> dict:
    """summary.json's ``"layout"``: the axle lines and cylinders (ISO 8855 axes from the reference point), each
    hydraulic group's cylinders, static load per suspension and pressure, its load centre, the support
    polygon of those centres, and (given ``vehicle.cg_z_m``) the stability angles of its sides."""
    from ..core import layout, model

    veh = cfg["vehicle"]
    labels = labels_of(opts.n_cylinders)
    st = model.statics_compiled(params, opts)
    load_kN = np.asarray(st.load, dtype=float) / 1e3
    group_bar = np.asarray(st.group_pressure, dtype=float) / BAR
    centres = layout.group_centres(veh["axle_x_m"], veh["track_m"], opts.groups)
    x, y = layout.cylinder_positions(veh["axle_x_m"], veh["track_m"])
    out = {
        "axle_x_m": list(veh["axle_x_m"]), "track_m": veh["track_m"],
        "cg_m": [veh["cg_x_m"], veh["cg_y_m"]] + ([veh["cg_z_m"]] if veh["cg_z_m"] > 0 else []),
        "cylinders": {c: {"x_m": float(x[i]), "y_m": float(y[i]), "static_pressure_bar": float(np.asarray(st.pressure)[i]) / BAR}
                      for i, c in enumerate(labels)},
        "groups": [{"cylinders": [labels[i] for i in g], "static_load_per_suspension_kN": float(load_kN[g[0]]),
                    "static_pressure_bar": float(group_bar[k]), "load_centre_m": centres[k].tolist()}
                   for k, g in enumerate(opts.groups)],
        "support_polygon_m": layout.support_polygon(centres).tolist(),
    }
    if veh["cg_z_m"] > 0:
        s = layout.layout_stability(veh["axle_x_m"], veh["track_m"], opts.groups, (veh["cg_x_m"], veh["cg_y_m"]),
                                    veh["cg_z_m"])
        out["stability"] = {
            "min_angle_deg": s.min_angle_deg, "direction": s.direction,
            "sides": [{"groups": [int(a) + 1, int(b) + 1], "distance_m": float(d), "angle_deg": float(a_deg)}
                      for (a, b), d, a_deg in zip(s.sides, s.distance_m, s.angle_deg)],
        }
    return out
