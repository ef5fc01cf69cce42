"""The paper study's tables: the sweep and trace rows and columns, the CSV read back, the statistics over roads
and the summary (summary.json, linear_summary.json)."""

from __future__ import annotations

import csv
import os

import numpy as np

from ...core.params import cylinder_labels
from .section import HEIGHT_LIMIT_MM, IMPACT_LIMIT_BAR, PAPER_REPORTED, Stage, Study

TRACE_DIGITS = 7  # traces.csv: 0.0001 bar at 213 bar; sweeps.csv keeps every digit of the metrics

_METRICS_PER_CORNER = (  # (Result.metrics key, CSV column stem, unit)
    ("pressure_band_bar", "pressure_band", "bar"),
    ("impact_pressure_bar", "impact_pressure", "bar"),
    ("min_pressure_bar", "min_pressure", "bar"),
    ("peak_pressure_bar", "peak_pressure", "bar"),
    ("empty_time_s", "empty_time", "s"),
    ("suspension_travel_mm", "suspension_travel", "mm"),
)

_METRICS_SCALAR = (("height_change_mm", "height_change_mm"), ("wk_rms_accel_mps2", "wk_rms_accel_mps2"))


def trace_columns(labels) -> list:
    """Column names of traces.csv for cylinders ``labels``."""
    return ["t_s"] + [f"p_{c}_bar" for c in labels] + ["height_mm", "road_left_mm", "road_right_mm"]


def labels_in(table: dict) -> list:
    """The cylinder labels of a sweeps table, from its pressure-band columns (in cylinder order)."""
    return [k[len("pressure_band_"):-len("_bar")] for k in table if k.startswith("pressure_band_")]


def sweep_columns(labels) -> list:
    """Column names of sweeps.csv for cylinders ``labels`` (units in the names: bar, s, mm, m/s^2)."""
    cols = ["stage", "design", "volume_L", "precharge_bar", "accumulator", "road", "road_seed"]
    for _, stem, unit in _METRICS_PER_CORNER:
        cols += [f"{stem}_{c}_{unit}" for c in labels]
    cols += [name for _, name in _METRICS_SCALAR]
    return cols + ["diverged_at_s"]


def road_name(cfg, flat: bool) -> str:
    """The road of a row in words: the config's road, or "flat" for the flat road of off/on."""
    road = cfg["road"]
    if flat:
        return "flat"
    return {"iso8608": f"ISO 8608 class {road['class']}", "flat": "flat",
            "profile": f"profile {os.path.basename(str(road['profile_csv']))}"}[road["kind"]]


def sweep_rows(stage: Stage, jobs, metrics, diverged, cfg, seeds, n_roads, opts) -> list:
    """One dict per (design, road) of a stage, keyed by :func:`sweep_columns`."""
    rows = []
    for j, (d, r) in enumerate(jobs):
        design, flat = stage.designs[d], r == n_roads
        row = {"stage": stage.name, "design": design.label, "volume_L": design.volume_L,
               "precharge_bar": design.precharge_bar, "accumulator": "on" if design.connected else "off",
               "road": road_name(cfg, flat), "road_seed": "" if flat or not seeds else seeds[r]}
        for key, stem, unit in _METRICS_PER_CORNER:
            for i, c in enumerate(cylinder_labels(opts.n_lines)):
                row[f"{stem}_{c}_{unit}"] = float(metrics[key][j][i])
        for key, name in _METRICS_SCALAR:
            row[name] = float(metrics[key][j])
        step = int(diverged[j])
        row["diverged_at_s"] = "" if step < 0 else step * opts.dt_s
        rows.append(row)
    return rows

_TEXT_COLUMNS = {"stage", "design", "accumulator", "road"}


def read_csv(path) -> dict:
    """A CSV written by this module as {column: array}: text columns as str arrays, the rest float
    (an empty cell is NaN: no seed for the flat road, no divergence)."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader)
        data = list(reader)
    out = {}
    for i, name in enumerate(header):
        col = [row[i] for row in data]
        out[name] = (np.array(col, dtype=str) if name in _TEXT_COLUMNS
                     else np.array([float(x) if x != "" else np.nan for x in col]))
    return out


def trace_rows(stage: Stage, jobs, traces, n_roads, labels) -> list:
    """Rows of traces.csv for road 0 and the flat road of each design of a stage."""
    rows = []
    for j, (d, r) in enumerate(jobs):
        if r not in (0, n_roads):
            continue
        t_s, p, z, y = traces["t_s"][j], traces["pressure_bar"][j], traces["height_mm"][j], traces["road_mm"][j]
        for k in range(len(t_s)):
            row = {"stage": stage.name, "design": stage.designs[d].label, "road": "flat" if r == n_roads else "0",
                   "t_s": float(t_s[k]), "height_mm": float(z[k]), "road_left_mm": float(y[k, 0]),
                   "road_right_mm": float(y[k, 1])}
            row.update({f"p_{c}_bar": float(p[k, i]) for i, c in enumerate(labels)})
            rows.append(row)
    return rows


def select(table: dict, **match) -> dict:
    """The rows of a table ({column: array}) whose columns equal the given values."""
    keep = np.ones(len(next(iter(table.values()))), dtype=bool)
    for k, v in match.items():
        keep &= table[k] == v
    return {k: v[keep] for k, v in table.items()}


def in_order(values):
    """The distinct values in order of first appearance (the designs of a stage, in design order)."""
    seen = []
    for v in values:
        if v not in seen:
            seen.append(v)
    return seen


def _stats(x) -> dict:
    x = np.asarray(x, dtype=float)
    return {"median": float(np.median(x)), "mean": float(np.mean(x)), "min": float(np.min(x)),
            "max": float(np.max(x)), "std": float(np.std(x))}


def design_stats(sweeps: dict, stage: str, corner: str, road: str = "random") -> list:
    """Per design of a stage: statistics over the roads of every metric, the criteria pass fractions."""
    t = select(sweeps, stage=stage)
    keep = (t["road"] == "flat") if road == "flat" else (t["road"] != "flat")
    t = {k: v[keep] for k, v in t.items()}
    labels = labels_in(t)
    out = []
    for label in in_order(list(t["design"])):
        d = select(t, design=label)
        entry = {"design": label, "volume_L": float(d["volume_L"][0]), "precharge_bar": float(d["precharge_bar"][0]),
                 "accumulator": str(d["accumulator"][0]), "roads": int(len(d["design"]))}
        for _, stem, unit in _METRICS_PER_CORNER:
            entry[f"{stem}_{unit}"] = {c: _stats(d[f"{stem}_{c}_{unit}"]) for c in labels}
        for _, name in _METRICS_SCALAR:
            entry[name] = _stats(d[name])
        worst_impact = np.max(np.stack([d[f"impact_pressure_{c}_bar"] for c in labels]), axis=0)
        entry["impact_ok_fraction"] = float(np.mean(worst_impact <= IMPACT_LIMIT_BAR))
        entry[f"impact_ok_fraction_{corner}"] = float(np.mean(d[f"impact_pressure_{corner}_bar"] <= IMPACT_LIMIT_BAR))
        entry["height_ok_fraction"] = float(np.mean(d["height_change_mm"] < HEIGHT_LIMIT_MM))
        entry["diverged_runs"] = int(np.sum(np.isfinite(d["diverged_at_s"])))
        out.append(entry)
    return out


def _best(entries, corner, key):
    band = [e["pressure_band_bar"][corner]["mean"] for e in entries]
    worst = [max(band["mean"] for band in e["pressure_band_bar"].values()) for e in entries]
    i, k = int(np.argmin(band)), int(np.argmin(worst))
    return {f"{key}_min_mean_band_{corner}": entries[i][key], f"{key}_min_mean_band_{corner}_band_bar": band[i],
            f"{key}_min_mean_band_worst_corner": entries[k][key],
            f"{key}_min_mean_band_worst_corner_band_bar": worst[k]}


def summarise(sweeps: dict, cfg: dict, study: Study, static: dict) -> dict:
    """summary.json's statistics and the comparison with the paper's numbers, from sweeps.csv's table."""
    c = study.corner
    per_stage = {s: design_stats(sweeps, s, c) for s in in_order(list(sweeps["stage"]))}
    flat = design_stats(sweeps, "offon", c, road="flat")
    off, on = per_stage["offon"]
    t = select(sweeps, stage="offon")
    t = {k: v[t["road"] != "flat"] for k, v in t.items()}
    t_off, t_on = select(t, accumulator="off"), select(t, accumulator="on")
    assert np.array_equal(t_off["road_seed"], t_on["road_seed"], equal_nan=True)  # paired: the same roads, in order
    labels = labels_in(t)
    reduction = {k: t_off[f"impact_pressure_{k}_bar"] - t_on[f"impact_pressure_{k}_bar"] for k in labels}
    band_ratio = {k: t_on[f"pressure_band_{k}_bar"] / t_off[f"pressure_band_{k}_bar"] for k in labels}
    degenerate = per_stage.get("degeneracy", [])
    deg_bands = [e["pressure_band_bar"][c]["mean"] for e in degenerate]
    ours = {
        "static_cylinder_force_kN": static["force_kN"],
        "static_pressure_bar": static["pressure_bar"],
        f"band_off_{c}_bar": off["pressure_band_bar"][c],
        f"band_on_{c}_bar": on["pressure_band_bar"][c],
        f"band_on_over_off_{c}": _stats(band_ratio[c]),
        f"impact_off_{c}_bar": off["impact_pressure_bar"][c],
        f"impact_on_{c}_bar": on["impact_pressure_bar"][c],
        f"impact_reduction_{c}_bar": _stats(reduction[c]),
        "impact_reduction_any_corner_max_bar": float(max(np.max(v) for v in reduction.values())),
        f"impact_reduction_flat_road_{c}_bar": flat[0]["impact_pressure_bar"][c]["median"]
        - flat[1]["impact_pressure_bar"][c]["median"],
        f"impact_flat_road_off_{c}_bar": flat[0]["impact_pressure_bar"][c]["median"],
        f"impact_flat_road_on_{c}_bar": flat[1]["impact_pressure_bar"][c]["median"],
        "height_change_off_mm": off["height_change_mm"],
        "height_change_on_mm": on["height_change_mm"],
        **_best(per_stage["volume"], c, "volume_L"),
        **_best(per_stage["precharge"], c, "precharge_bar"),
        f"degenerate_designs_mean_band_{c}_bar": dict(zip([e["design"] for e in degenerate], deg_bands)),
    }
    return {"stages": per_stage, "offon_flat_road": flat, "paper_reported": PAPER_REPORTED, "ours": ours,
            "criteria": {"impact_pressure_max_bar": IMPACT_LIMIT_BAR, "height_change_max_mm": HEIGHT_LIMIT_MM}}

LINEAR_METHOD = ("linear estimate: the model linearised at rest, ISO 8608 road spectrum (both tracks, each axle "
                 "line delayed), the orifice statistically linearised, Rice's expected band (docs/model.md)")
_LINEAR_PER_CYLINDER = ("pressure_band_bar", "pressure_rms_bar", "impact_pressure_bar", "peak_pressure_bar",
                        "min_pressure_bar", "empty_time_s")

_LINEAR_SCALAR = ("height_change_mm", "wk_rms_accel_mps2")


def linear_columns(labels) -> list:
    return (["stage", "design", "volume_L", "precharge_bar", "accumulator"]
            + [f"{k}_{c}" for k in _LINEAR_PER_CYLINDER for c in labels] + list(_LINEAR_SCALAR))


def linear_summary(table: dict, cfg: dict, study: Study, eval_s: float, compile_s: float) -> dict:
    """linear_sweeps.csv's content (as read back) summarised: each stage's designs, the best of each sweep for
    the study's cylinder, off/on, the criteria, and how fast it ran."""
    corner = study.corner
    band = f"pressure_band_bar_{corner}"
    out = {"method": LINEAR_METHOD, "cylinder": corner, "stages": {}}
    for name in ("volume", "precharge", "offon", "degeneracy"):
        rows = select(table, stage=name)
        out["stages"][name] = [{k: rows[k][i] for k in rows} for i in range(len(rows["stage"]))]
    for name, key in (("volume", "volume_L"), ("precharge", "precharge_bar")):
        rows = select(table, stage=name)
        if len(rows["stage"]):
            i = int(np.argmin(rows[band]))
            out[f"{key}_min_band_{corner}"] = rows[key][i]
    offon = select(table, stage="offon")
    off, on = (offon["accumulator"] == "off"), (offon["accumulator"] == "on")
    labels = cylinder_labels(len(cfg["vehicle"]["axle_x_m"]))
    out["band_off_on_bar"] = {c: [float(offon[f"pressure_band_bar_{c}"][off][0]), float(offon[f"pressure_band_bar_{c}"][on][0])]
                              for c in labels}
    out["criteria"] = {"impact_limit_bar": IMPACT_LIMIT_BAR, "height_limit_mm": HEIGHT_LIMIT_MM,
                       "impact_met_on": bool(np.max([offon[f"impact_pressure_bar_{c}"][on][0] for c in labels])
                                             <= IMPACT_LIMIT_BAR),
                       "height_met_on": bool(offon["height_change_mm"][on][0] < HEIGHT_LIMIT_MM)}
    n = len(table["stage"])
    out["run"] = {"designs": n, "evaluation_s": eval_s, "compile_s": compile_s,
                  "designs_per_s": n / eval_s if eval_s > 0 else None}
    out["road"] = {"class": cfg["road"]["class"], "speed_kmh": cfg["road"]["speed_kmh"],
                   "duration_s": cfg["solver"]["duration_s"], "metrics_from_s": cfg["solver"]["metrics_from_s"]}
    return out
