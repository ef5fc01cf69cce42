"""The files of a calibration: calibration.json, the fitted trace beside the measured one (CSV), the progress file
and the figure, all or none."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from ...io import files
from .plots import fit_figure

OUTPUTS = ("calibration.json", "fit_trace.csv", "calibration.png")

SERIES_COLUMNS = ("t_s", "measured_pressure_bar", "start_pressure_bar", "fitted_pressure_bar",
                  "measured_height_mm", "start_height_mm", "fitted_height_mm")


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def trace_report(result, free, trace, corner, opts) -> dict:
    def residuals(aux):
        r = {"pressure_rms_bar": _rms(aux["pressure_bar"] - trace["pressure_bar"])}
        if trace["height_mm"] is not None:
            dz = (aux["height_mm"] - np.mean(aux["height_mm"])) - (trace["height_mm"] - np.mean(trace["height_mm"]))
            r["height_rms_mm"] = _rms(dz)
        r["diverged_at_s"] = None if int(aux["diverged_step"]) < 0 else int(aux["diverged_step"]) * opts.dt_s
        return r

    return {
        "parameters": [{"key": f.key, "start": f.start, "fitted": float(v), "lower_bound": f.lo, "upper_bound": f.hi,
                        "at_bound": bool(min(v / f.lo, f.hi / v) < 1.001)}
                       for f, v in zip(free, result.theta)],
        "loss_start": result.history[0]["loss"], "loss_fitted": result.loss,
        "residuals_start": residuals(result.aux_start), "residuals_fitted": residuals(result.aux_best),
        "measured_pressure_std_bar": float(np.std(trace["pressure_bar"])),
        "corner": corner, "samples": int(len(trace["t_s"])), "iterations": len(result.history) - 1,
        "stopped": result.stopped,
        "history": result.history, "wall_time_s": result.wall_s,
        "series": {"t_s": trace["t_s"], "measured_pressure_bar": trace["pressure_bar"],
                   "start_pressure_bar": np.asarray(result.aux_start["pressure_bar"]),
                   "fitted_pressure_bar": np.asarray(result.aux_best["pressure_bar"]),
                   **({} if trace["height_mm"] is None else {
                       "measured_height_mm": trace["height_mm"],
                       "start_height_mm": np.asarray(result.aux_start["height_mm"]),
                       "fitted_height_mm": np.asarray(result.aux_best["height_mm"])})},
    }


def write_progress(out: str, history: list, free_keys: Sequence[str], trace_csv: str, cfg: dict) -> str:
    """``calibration.json`` with the iterations so far (``"status": "running"``): an interrupted fit keeps them."""
    doc = {"status": "running", "free": list(free_keys), "history": history, "trace_csv": trace_csv, "config": cfg}
    path = os.path.join(out, OUTPUTS[0])
    files.write_text(path, files.to_json(doc))
    return path


def write_outputs(out: str, report: dict, trace_csv: str, cfg: dict) -> list:
    """The final :data:`OUTPUTS` of :func:`calibrate_trace`'s report, all or none (the final
    ``calibration.json`` replaces :func:`write_progress`'s); returns their paths."""
    doc = {"status": "done", **{k: v for k, v in report.items() if k != "series"}, "trace_csv": trace_csv,
           "config": cfg}
    series = report["series"]
    names = [k for k in SERIES_COLUMNS if k in series]
    title = f"calibration to {os.path.basename(trace_csv)}: cylinder {report['corner']}"
    with files.Outputs(out) as o:
        paths = [o.json(OUTPUTS[0], doc),
                 o.csv(OUTPUTS[1], names, zip(*(np.asarray(series[k], dtype=float) for k in names))),
                 o.figure(OUTPUTS[2], fit_figure(report, title), dpi=120)]
    return paths

