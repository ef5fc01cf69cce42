"""The files of a Monte-Carlo study: the per-road table (CSV and NPZ), the summary table printed and written, and
the figures (:mod:), all or none."""

from __future__ import annotations

import json
import os

import numpy as np

from ...core.params import cylinder_labels
from ...io import files
from . import plots
from .section import METRICS, _quantity, worst

FALLBACK_FOR = {"rk4": "rosenbrock", "rosenbrock": "rosenbrock-dense"}  # the next more robust method


def road_columns(study) -> list:
    """Column names of roads.csv (units in the names)."""
    cols = ["case", "design", "road_class", "speed_kmh", "road", "diverged", "fallback"]
    for m in study.metrics:
        q = _quantity(m)
        tail = m[len(q):]  # the unit suffix of the name: _bar, _mm, _mps2, _s, or none
        if METRICS[m][0]:
            cols += [f"{q}_worst{tail}"] + [f"{q}_{c}{tail}" for c in cylinder_labels(study.opts.n_lines)]
        else:
            cols.append(f"{q}{tail}")
    return cols


def road_rows(study, results: dict):
    """The rows of roads.csv, one per case and road: the case, the road index, whether it diverged, worst and
    per-corner values (every digit, and ``nan`` written as such)."""
    for i, case in enumerate(study.cases):
        for r in range(study.n_roads):
            row = [i, case.design, case.road_class, f"{case.speed_kmh:g}", r, int(results["diverged_step"][i, r] >= 0),
                   int(results["fallback"][i, r])]
            for m in study.metrics:
                v = np.asarray(results[m][i, r], dtype=float)
                vals = [worst(m, v)] + list(v) if METRICS[m][0] else [v]
                row += [repr(float(x)) for x in vals]
            yield row


def write_roads_npz(f, study, results: dict):
    np.savez(f, **{m: results[m] for m in study.metrics},
             **{f"{m}_worst": worst(m, results[m]) for m in study.metrics},
             diverged_step=results["diverged_step"], fallback=results["fallback"],
             case_design=np.array([c.design for c in study.cases]),
             case_road_class=np.array([c.road_class for c in study.cases]),
             case_speed_kmh=np.array([c.speed_kmh for c in study.cases]),
             road=np.arange(study.n_roads), cylinders=np.array(cylinder_labels(study.opts.n_lines)),
             units=np.array(json.dumps({m: files.unit_of(m) for m in study.metrics})))


def summary_table(study, stats: dict) -> str:
    """Terminal tables per case: metric statistics (worst cylinder) and exceedance probabilities."""
    cases = stats["cases"]
    labels = [f"{c['design']} | {c['road_class']} | {c['speed_kmh']:g}" for c in cases]
    lw = max(len(x) for x in labels + ["design | class | km/h"]) + 2
    lines = ["metrics, worst cylinder: mean +/- half-width of its 95% interval, and 95th percentile"]
    w = 32
    lines.append(f"{'':<{lw}}{'':>6}" + "".join(f"{(METRICS[m][2][:w - 8] + ' [' + files.unit_of(m) + ']'):>{w}}"
                                              for m in study.metrics))
    lines.append(f"{'design | class | km/h':<{lw}}{'n':>6}" + "".join(f"{'mean    +/-     p95':>{w}}"
                                                                      for _ in study.metrics))
    for label, c in zip(labels, cases):
        row = f"{label:<{lw}}{c['n_roads'] - c['n_diverged']:>6}"
        for m in study.metrics:
            s = c["metrics"][m]
            if s.get("n", 0) > 1:
                half = 0.5 * (s["mean_ci95"][1] - s["mean_ci95"][0])
                row += f"{s['mean']:>{w - 16}.4g} {half:>7.2g} {s['p95']:>7.4g}"
            else:
                row += f"{'-':>{w}}"
        lines.append(row)
    if study.criteria:
        h = study.mc["precision_probability"]
        lines += ["", f"exceedance probability [95% Wilson interval], and roads needed for +/- {100 * h:g} "
                      "percentage points"]
        w = max(36, *(len(c.text) + 2 for c in study.criteria))
        lines.append(f"{'design | class | km/h':<{lw}}{'n':>6}" + "".join(f"{c.text:>{w}}" for c in study.criteria))
        for label, c in zip(labels, cases):
            row = f"{label:<{lw}}{c['n_roads'] - c['n_diverged']:>6}"
            for cr in study.criteria:
                e = c["criteria"][cr.text]
                cell = (f"{100 * e['probability']:5.1f}% [{100 * e['ci95'][0]:4.1f}, {100 * e['ci95'][1]:5.1f}]  "
                        f"n {e['roads_for_precision']:>6}" if e["n"] else "-")
                row += f"{cell:>{w}}"
            lines.append(row)
    fb = study.mc["fallback_method"]
    for c in cases:
        if c["n_fallback"]:
            lines.append(f"note: {c['n_fallback']} road(s) of {c['design']}, class {c['road_class']}, "
                         f"{c['speed_kmh']:g} km/h diverged with {study.opts.method} and were recomputed with {fb}")
        if c["n_diverged"]:
            other = FALLBACK_FOR.get(study.opts.method)
            hint = "" if fb or not other else f' (set montecarlo.fallback_method = "{other}" to recompute them)'
            lines.append(f"warning: {c['n_diverged']} road(s) diverged in {c['design']}, class {c['road_class']}, "
                         f"{c['speed_kmh']:g} km/h and are excluded from its statistics, which are biased low{hint}")
    return "\n".join(lines)


def write_outputs(study, results: dict, stats: dict, run_info: dict, out_dir: str, log=print):
    """roads.csv, roads.npz, stats.json, run.json and the figures, all or none (:class:`diffsusp.io.files.Outputs`)."""

    with files.Outputs(out_dir) as o:
        o.csv("roads.csv", road_columns(study), road_rows(study, results))
        o.write("roads.npz", lambda f: write_roads_npz(f, study, results), "wb")
        o.json("stats.json", stats)
        if study.mc["figures"]:
            for m in study.metrics:
                o.figure(f"hist_{m}.png", plots.plot_histograms(study, results, stats, m), dpi=plots.DPI)
            for name, fn in (("exceedance.png", plots.plot_exceedance), ("speed.png", plots.plot_speed),
                             ("speed_exceedance.png", plots.plot_speed_exceedance)):
                if fn is plots.plot_speed_exceedance and not study.criteria:
                    continue
                o.figure(name, fn(study, results, stats), dpi=plots.DPI)
        o.json("run.json", run_info)
    log(summary_table(study, stats))
    for name in o.names:
        log(f"  {os.path.join(out_dir, name)}")
