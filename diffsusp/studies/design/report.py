"""The sizing's reports: the constraint table, the V0 x p0 degeneracy statement, answer.json, history.csv, the
progress line and the output files of ``diffsusp optimize`` (the problem and the search: :mod:`diffsusp.studies.design.study`)."""

from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np

from ...core.params import cylinder_labels
from ...io import files, report
from . import plots as P
from .optimiser import Evaluation, Outcome
from .section import CONSTRAINT_TEXT, CONSTRAINTS, OBJECTIVES, P_ATM_BAR, PRECHARGE, VOLUME
from .study import Problem

# ----------------------------------------------------------------------------------------------- reporting
def constraint_table(problem: Problem, e: Evaluation, lam=None) -> list[dict]:
    """Every constraint at a design: limit, smooth (guaranteed) value, hard value, g, active (a multiplier, or
    g within 10 x design.tolerance of 0), satisfied."""
    h = {k: np.asarray(v, dtype=float) for k, v in e.aux["hard"].items()}
    c, d = problem.consts, problem.design
    p0 = problem.precharge(e.z)
    groups = [list(g) for g in problem.spec.opts.groups]
    peak = np.array([np.max(h["peak_pressure_bar"][..., g]) for g in groups])
    low = np.array([np.min(h["min_pressure_bar"][..., g]) for g in groups])
    val = {k: np.asarray(v, dtype=float) for k, v in e.aux["value"].items()}
    hard = {
        "impact": float(np.max(h["impact_pressure_bar"])),
        "height": float(np.max(h["height_change_mm"])),
        "ratio": float(np.max(peak / p0)),
        "precharge": float(np.max(p0 / low)),
        "empty": float(np.max(h["empty_time_s"])),
        # absent (NaN) without a support: no vehicle.cg_z_m
        "stability": float(np.min(h["min_stability_angle_deg"])) if "min_stability_angle_deg" in h else math.nan,
        # absent (NaN) without lift or lower events
        "reconnect": float(np.max(h["reconnect_surge_bar"])) if "reconnect_surge_bar" in h else math.nan,
    }
    smooth = {"impact": float(np.max(val["impact_bar"])), "height": float(np.max(val["height_mm"])),
              "ratio": float(np.max(val["ratio"])), "precharge": float(np.max(val["precharge_over_pmin"])),
              "empty": float(np.max(val["empty_s"])), "stability": float(np.min(val["stability_deg"])),
              "reconnect": float(np.max(val["surge_bar"]))}
    limit = {"impact": float(c["impact_limit_bar"]), "height": float(c["height_limit_mm"]),
             "ratio": float(c["pressure_ratio_max"]), "precharge": float(c["precharge_fraction"]), "empty": 0.0,
             "stability": float(c["stability_limit_deg"]), "reconnect": float(c["reconnect_limit_bar"])}
    rows = []
    for i, name in enumerate(CONSTRAINTS):
        text, unit, op = CONSTRAINT_TEXT[name]
        enforced = name in d["constraints"]
        g = float(e.g[i])
        # an empty time below half a step is none: its smooth form leaves values like 1e-40 s, not a step
        ok = {"empty": lambda v: v <= 0.5 * problem.spec.opts.dt_s,
              "stability": lambda v: not v < limit[name],  # NaN (none to check): met
              "reconnect": lambda v: not v > limit[name]}.get(name, lambda v: v <= limit[name])(hard[name])
        lam_i = 0.0 if lam is None else float(lam[i])
        active = enforced and (lam_i > 0 or abs(g) <= 10 * d["tolerance"])
        rows.append({"name": name, "what": text, "unit": unit, "limit": limit[name], "relation": op,
                     "value": hard[name], "value_guaranteed": smooth[name], "g": g if enforced else None,
                     "multiplier": lam_i, "enforced": enforced, "active": bool(active), "satisfied": bool(ok)})
    # the box (catalogue bounds) of every free variable
    for i, f in enumerate(problem.free):
        lo, hi = d[f.bounds_key]
        x = float(np.exp(e.z[i]))
        at = "lower" if e.z[i] <= problem.lower[i] + 1e-9 else ("upper" if e.z[i] >= problem.upper[i] - 1e-9 else "")
        what = f"{f.label}{'' if f.group is None else f' of group {f.group + 1}'} within [{lo:g}, {hi:g}] {f.unit}"
        rows.append({"name": f"{f.title} bounds", "what": what, "unit": f.unit,
                     "limit": [lo, hi], "relation": "in", "value": x, "value_guaranteed": x, "g": None,
                     "multiplier": 0.0, "enforced": True, "active": bool(at), "bound": at,
                     "satisfied": bool(lo * (1 - 1e-12) <= x <= hi * (1 + 1e-12))})
    return rows


def degeneracy(problem: Problem, e: Evaluation, rows: list) -> Optional[dict]:
    """What fixes the answer along the flat direction V0 (p0 + p_atm) = const (docs/model.md section 4).

    In z = (log V0, log p0) the flat direction is u ~ (p0 / (p0 + p_atm), -1). Returns the objective's slope
    along u relative to its full slope, and the active bounds, constraints and costs whose gradient has a
    component along u (more than 5 % of its norm), i.e. what pins the answer on the hyperbola.
    """
    names = [f.name for f in problem.free]
    if VOLUME not in names or PRECHARGE not in names or any(f.group is not None for f in problem.free):
        return None  # per group there is a flat direction in each group: not analysed
    iv, ip = names.index(VOLUME), names.index(PRECHARGE)
    p0 = float(np.exp(e.z[ip]))
    u = np.zeros(len(names))
    u[iv], u[ip] = p0 / (p0 + P_ATM_BAR), -1.0
    u /= np.linalg.norm(u)
    v0 = float(np.exp(e.z[iv]))
    cost_grad = np.zeros(len(names))
    cost_grad[iv] = float(problem.consts["volume_cost_per_L"]) * v0  # d(c_V V0)/d log V0
    df = e.df - cost_grad  # the objective without the volume cost
    along = float(abs(df @ u) / max(np.linalg.norm(df), 1e-300))
    fixes = []
    if cost_grad[iv] > 0:
        fixes.append(f"the volume cost ({problem.consts['volume_cost_per_L']:g} per L)")
    for i, name in enumerate(CONSTRAINTS):
        if rows[i]["active"]:
            n = e.dg[i]
            if np.linalg.norm(n) > 0 and abs(n @ u) / np.linalg.norm(n) > 0.05:
                fixes.append(f"{rows[i]['what']} {rows[i]['relation']} {rows[i]['limit']:g} (active)")
    for row, f in zip(rows[len(CONSTRAINTS):], problem.free):
        if row["active"] and f.name in (VOLUME, PRECHARGE):
            fixes.append(f"{f.name} at its {row['bound']} bound {row['value']:g} {f.unit}")
    text = (f"V0 x p0 degeneracy: the objective's slope along V0 (p0 + p_atm) = const is {100 * along:.2g} % of its "
            f"full slope (flat, as predicted while the accumulator never empties); ")
    text += ("the answer on that line is fixed by: " + "; ".join(fixes)) if fixes else (
        "nothing active fixes the answer along it: it is not unique (add design.volume_cost_per_L or a bound)")
    return {"slope_along_flat_relative": along, "fixed_by": fixes, "text": text}


def _summary_metrics(aux) -> dict:
    """Every metric over the roads: mean and worst (max; min for min_pressure) per corner, hard and smooth."""
    out = {}
    for kind in ("hard", "smooth"):
        for k, v in aux[kind].items():
            v = np.asarray(v, dtype=float)
            worst = np.min(v, axis=0) if k.startswith("min_") else np.max(v, axis=0)
            out.setdefault(kind, {})[k] = {"mean": np.mean(v, axis=0), "worst": worst}
    return out


def answer_doc(problem: Problem, out: Outcome, timing: dict, rows, degen) -> dict:
    """The content of answer.json; arrays stay numpy (:func:`diffsusp.io.files.to_json` writes them as lists)."""
    e = out.best
    d = problem.design
    name, unit = OBJECTIVES[d["objective"]]
    return {
        "status": out.status,
        "message": out.message,
        "design": {f.title: float(np.exp(z)) for f, z in zip(problem.free, e.z)},
        "start": problem.values(problem.start),
        "objective": {"kind": d["objective"], "what": name, "unit": unit, "value": e.f,
                      "per_road": np.asarray(e.aux["per_road"], dtype=float), "volume_cost_per_L": d["volume_cost_per_L"]},
        "constraints": rows,
        "degeneracy": degen,
        "multipliers": dict(zip(CONSTRAINTS, out.lam)),
        "penalty": out.mu,
        "metrics": _summary_metrics(e.aux),
        "static_pressure_bar": problem.static_bar,  # of each hydraulic group
        "estimate": ("linear estimate: road spectrum, statistical linearisation of the orifice, Rice's expected band"
                     if problem.spec.spectrum is not None else "time domain: simulations of the road batch"),
        "roads": {"n": problem.n_roads, "class": problem.cfg["road"]["class"],
                  "speed_kmh": problem.cfg["road"]["speed_kmh"], "seed": problem.cfg["road"]["seed"],
                  "duration_s": problem.cfg["solver"]["duration_s"], "method": problem.spec.opts.method},
        "step": report.step_summary(problem.step, problem.spec.opts.dt_s),  # how the step and the method were chosen
        "run": timing,
        "design_config": d,
        "config": problem.core_config(),
        "cylinders": list(cylinder_labels(problem.spec.opts.n_lines)),
    }


def history_rows(problem: Problem, out: Outcome):
    """(header, rows) of the history CSV, one row per evaluation; units in the names."""
    unit = OBJECTIVES[problem.design["objective"]][1].replace("/", "_per_").replace("^", "")
    head = ["evaluation", "accepted", "simulations", "wall_s"] + [f.column for f in problem.free] + [
        f"objective_{unit}", "merit", "max_violation"] + [f"g_{c}" for c in CONSTRAINTS] + [
        f"lambda_{c}" for c in CONSTRAINTS] + ["penalty", "trust_radius_log", "step_log", "projected_gradient", "note"]
    rows = []
    for r in out.history:
        rows.append([r.k, int(r.accepted), (r.k + 1) * problem.n_roads, f"{r.wall_s:.3f}"]
                    + [f"{math.exp(v):.8g}" for v in r.z] + [f"{r.f:.8g}", f"{r.merit:.8g}",
                    f"{max(0.0, float(np.max(r.g))):.6g}"] + [f"{v:.6g}" for v in r.g]
                    + [f"{v:.6g}" for v in r.lam] + [f"{r.mu:g}", f"{r.radius:.4g}", f"{r.step:.4g}",
                    f"{r.pgrad:.4g}", r.note])
    return head, rows


def format_constraints(rows) -> str:
    """The constraint table as text: limit, value, guaranteed (smooth) value and state of every row."""
    lines = [f"  {'constraint':<44} {'limit':>12} {'value':>11} {'guaranteed':>11}  state"]
    for r in rows:
        lim = r["limit"]
        lim_t = f"[{lim[0]:g}, {lim[1]:g}]" if isinstance(lim, list) else f"{r['relation']} {lim:g}"
        state = ("ACTIVE" if r["active"] else "inactive") if r["enforced"] else "not enforced"
        if not r["satisfied"]:
            state += "  VIOLATED"
        value, sure = (f"{r[k]:11.4g}" if math.isfinite(r[k]) else f"{'-':>11}" for k in ("value", "value_guaranteed"))
        lines.append(f"  {r['what'][:44]:<44} {lim_t:>12} {value} {sure}  {state}")
    return "\n".join(lines)


def progress_line(problem: Problem, log: Callable[[str], None] = print):
    """A ``progress`` callback of :func:`run` that logs one line per evaluation (design, objective, violation)."""
    names = [f.column for f in problem.free]

    def show(r):
        design = "  ".join(f"{n} {math.exp(v):8.4g}" for n, v in zip(names, r.z))
        viol = float(np.max(r.g))
        worst = CONSTRAINTS[int(np.argmax(r.g))]
        v = f"viol {max(viol, 0):8.2e} ({worst:9s})" if viol > 0 else f"feasible (margin {-viol:.2e})".ljust(29)
        log(f"  {r.k:3d}  {design}  f {r.f:9.4f}  {v}  step {r.step:6.3f}  {'  ' if r.accepted else 'x '}"
            f"{r.note}  [{r.wall_s:6.1f} s]")

    return show


# ------------------------------------------------------------------------------------------------- outputs
def figure_title(problem: Problem) -> str:
    """The title of the figures: the road batch, the run and the objective."""
    road, sol = problem.cfg["road"], problem.cfg["solver"]
    return (f"{problem.n_roads} ISO 8608 class {road['class']} roads at {road['speed_kmh']:g} km/h, "
            f"{sol['duration_s']:g} s ({problem.spec.opts.method})\nobjective: {OBJECTIVES[problem.design['objective']][0]}")


def write_outputs(out_dir: str, problem: Problem, out: Outcome, timing: dict, rows, degen, axes=None,
                  values=None) -> list:
    """history.csv, answer.json (with the map when ``axes`` is given), path.png (two or more free variables)
    and history.png into ``out_dir``, all or none (:class:`diffsusp.io.files.Outputs`); returns their paths."""

    scan = timing.get("scan")
    doc = answer_doc(problem, out, timing, rows, degen)
    if axes is not None:
        doc["map"] = {"axes": axes, "objective": values[..., 0],
                      "g": {c: values[..., 1 + i] for i, c in enumerate(CONSTRAINTS)}}
    title = figure_title(problem)
    written = []
    with files.Outputs(out_dir) as o:
        written.append(o.csv("history.csv", *history_rows(problem, out)))
        written.append(o.json("answer.json", doc))
        if len(problem.free) >= 2:
            config_design = [(math.exp(problem.start[0]), math.exp(problem.start[1]), "config design", "o")] \
                if scan is not None else []
            written.append(o.figure("path.png", P.plot_map(problem, out, axes, values, extra_points=config_design,
                                                           title=title, scan=scan and scan["designs"]), P.DPI))
        written.append(o.figure("history.png", P.plot_history(problem, out, title=title), P.DPI))
    return written
