"""The files of one simulation: the content of summary.json and the columns of timeseries.csv.

``summary.json`` holds the metrics (per-cylinder lists in cylinder order, :data:`diffsusp.params.CORNERS`, and
scalars), their smooth versions, the resolved config, the unit of every metric and the run's facts;
``timeseries.csv`` the decimated trace, one column a quantity and cylinder, its unit in its name.
"""

from __future__ import annotations

import numpy as np

from .files import unit_of
from .params import CORNERS

_TRACE_ORDER = ("t_s", "pressure_bar", "height_mm", "roll_mrad", "pitch_mrad", "road_mm", "wheel_mm",
                "stroke_mm", "tyre_force_kN", "accumulator_oil_L")
_ALIAS = {"pressure": "p"}


def summary(metrics: dict, smooth: dict, cfg: dict, run: dict) -> dict:
    """The content of summary.json: metrics (per-corner lists FL FR RL RR, scalars), config, units."""
    return {
        "metrics": {**{k: np.asarray(v, dtype=float) for k, v in metrics.items()},
                    "smooth": {k: np.asarray(v, dtype=float) for k, v in smooth.items()}},
        "config": cfg,
        "units": {k: unit_of(k) for k in metrics},
        "corners": list(CORNERS),
        "run": run,
    }


def timeseries_columns(trace: dict):
    """(column names with units, 2-D array) of the decimated trace; per-corner quantities get _FL.. ."""
    names, cols = [], []
    keys = [k for k in _TRACE_ORDER if k in trace] + sorted(k for k in trace if k not in _TRACE_ORDER)
    for k in keys:
        v = np.asarray(trace[k], dtype=float)
        if v.ndim == 1:
            names.append(k)
            cols.append(v)
        elif v.ndim == 2 and v.shape[1] == len(CORNERS):
            quantity, unit = k.rsplit("_", 1)
            quantity = _ALIAS.get(quantity, quantity)
            names += [f"{quantity}_{c}_{unit}" for c in CORNERS]
            cols += list(v.T)
    return names, np.stack(cols, axis=1)


def write_timeseries(f, trace: dict):
    """timeseries.csv: time to 0.1 ms, every other column to 6 significant digits."""
    names, data = timeseries_columns(trace)
    f.write(",".join(names) + "\n")
    for row in data:
        f.write(f"{row[0]:.4f}," + ",".join(f"{x:.6g}" for x in row[1:]) + "\n")
