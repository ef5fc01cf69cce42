"""The seed's study, reproduced as batched runs: volume and precharge sweeps, accumulator off and on.

The seed sizes its accumulator from two sweeps on one class B road at 10 km/h with the 1e4 N impact at
10 s (Fig. 11: volumes at 30 bar; Fig. 12: precharges at 0.75 L), then compares the accumulator isolated
and connected in cylinder pressure (Fig. 16) and platform height (Fig. 17), against the criteria impact
pressure <= 20 bar and platform height change < 50 mm (seed section 5). Here every design runs on a batch of
roads (the seed used one), and two stages are added that explain what the sweeps show:

====================  =============================================================================
stage                 designs (one accumulator per cylinder)
====================  =============================================================================
``volume``            V0 in ``volumes_L`` at the base precharge (seed Fig. 11: 30 bar)
``precharge``         p0 in ``precharges_bar`` at the base volume (seed Fig. 12: 0.75 L)
``offon``             accumulators isolated (2/2 valve closed) and the base design, on the same
                      roads plus a flat road (the flat road isolates the response to the impact alone)
``degeneracy``        V0 in ``volumes_L`` at the precharge that keeps V0 * p0_abs of the base design:
                      with isothermal charging the gas volume at the working point is
                      ``V_g = V0 p0_abs / p_abs`` (model spec section 4), so these designs are one and
                      the same gas spring until a diaphragm stop is reached
====================  =============================================================================

Batching: a stage's designs x roads go through one compiled program, ``jax.vmap`` over (design, road)
pairs, in chunks of ``batch`` trajectories (the last chunk padded), so that a single compilation serves
every stage and each finished chunk is saved at once (a rerun of the same study resumes from them).
Roads are the ISO 8608 roads of the config with seeds ``road.seed + i``, i < ``seeds``: road 0 is the one
``diffsusp simulate`` drives on. The metrics are the online ones of :mod:`diffsusp.metrics` (every 1 ms
step); the time series are decimated to 10 ms for the figures only.

Outputs in one folder: ``sweeps.csv`` (one row per design and road, every metric, units in the names),
``traces.csv`` (the time series of road 0 that the time figures show), ``summary.json`` (statistics over
the roads, the best design of each sweep, the criteria, off/on, the seed's numbers next to ours, the modes
of the model linearised at rest) and the figures. The figures are drawn from the CSV files as read back
from disk, so what is plotted is what is written.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import json
import math
import os
import shutil
import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import params as P
from .errors import ConfigError
from .units import BAR, LITRE, P_ATM

CORNERS = ("FL", "FR", "RL", "RR")
SEED_VOLUMES_L = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0)  # seed Fig. 11 (at 30 bar); at least these
SEED_PRECHARGES_BAR = (10.0, 20.0, 30.0, 50.0, 80.0, 120.0, 160.0)  # seed Fig. 12 (at 0.75 L)
IMPACT_LIMIT_BAR = 20.0  # seed section 5: impact pressure of the cylinder no more than 20 bar
HEIGHT_LIMIT_MM = 50.0  # seed section 5: platform height change less than 50 mm
SEED_REPORTED = {  # the seed's numbers (simulation: Figs. 11-12; field test: Figs. 16-17)
    "static_cylinder_force_kN": 382.52,
    "static_pressure_bar": 213.0,
    "band_off_bar": 20.0,  # 207..227 bar in the field, accumulator off
    "band_on_field_bar": 7.0,  # "within 7 bar" in the field, accumulator on
    "band_on_simulation_bar": 5.0,  # "within 5 bar" at 0.75 L / 30 bar in the co-simulation
    "impact_reduction_bar": 12.0,  # "the maximum reduction is 12 bar"
    "best_volume_L": 0.75,
    "best_precharge_bar": 30.0,
}
QUICK_SEEDS, QUICK_DURATION_S = 2, 12.0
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
_TRACE_COLUMNS = ["t_s"] + [f"p_{c}_bar" for c in CORNERS] + ["height_mm", "road_left_mm", "road_right_mm"]
_OUTPUT_FIGURES = ("fig11_volume_sweep.png", "fig12_precharge_sweep.png", "sweep_summary.png",
                   "fig16_pressure_off_on.png", "fig17_height_off_on.png", "impact_flat_road.png",
                   "degeneracy.png")


# ---------------------------------------------------------------------------------------------- the study
@dataclasses.dataclass(frozen=True)
class Design:
    """One accumulator design: V0 (L), p0 (bar, gauge at the wall temperature), valve connected or not."""

    volume_L: float
    precharge_bar: float
    connected: bool = True

    @property
    def label(self) -> str:
        return f"{self.volume_L:g} L at {self.precharge_bar:.3g} bar" if self.connected else "off"


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    title: str
    designs: tuple
    flat_road: bool = False  # also run every design on a flat road (the impact alone)


@dataclasses.dataclass(frozen=True)
class Study:
    """What to run: sweep values, number of roads, trajectories per compiled call, the cylinder of the
    figures; ``duration_s`` None: the config's solver.duration_s."""

    volumes_L: tuple = SEED_VOLUMES_L
    precharges_bar: tuple = SEED_PRECHARGES_BAR
    seeds: int = 16
    batch: int = 16
    corner: str = "FL"
    duration_s: Optional[float] = None
    metrics_from_s: Optional[float] = None  # start of the band / height windows; None: 5 s (the seed's)
    dpi: int = 120  # of the PNG figures


def degenerate_precharge_bar(volume_L, base_volume_L, base_precharge_bar):
    """Gauge precharge (bar) giving V0 * p0_abs of the base design: the same gas spring (model spec 4)."""
    p_atm = P_ATM / BAR
    return base_volume_L * (base_precharge_bar + p_atm) / volume_L - p_atm


def stages(cfg: dict, study: Study) -> list:
    """The study's stages for a resolved config: sweeps around the config's accumulator (the seed's
    0.75 L / 30 bar by default), off/on, and the V0 p0 degeneracy."""
    v0, p0 = cfg["accumulator"]["volume_L"], cfg["accumulator"]["precharge_bar"]
    base = Design(v0, p0)
    degenerate = tuple(Design(v, degenerate_precharge_bar(v, v0, p0)) for v in study.volumes_L
                       if degenerate_precharge_bar(v, v0, p0) > 0)
    return [
        Stage("volume", f"volume sweep at {p0:g} bar", tuple(Design(v, p0) for v in study.volumes_L)),
        Stage("precharge", f"precharge sweep at {v0:g} L", tuple(Design(v0, p) for p in study.precharges_bar)),
        Stage("offon", "accumulator off / on", (Design(v0, p0, False), base), flat_road=True),
        Stage("degeneracy", f"equal V0 x p0_abs ({v0:g} L at {p0:g} bar)", degenerate),
    ]


# ------------------------------------------------------------------------------------------------ running
def road_batch(cfg: dict, seeds: int):
    """(wheels, seeds): the config's road for seeds road.seed + i stacked on a leading axis, plus one
    flat road (zeros, same grid) at index ``seeds``; ``seeds`` (list of int) is [] for a non-random road."""
    from . import config as C

    road = cfg["road"]
    if road["kind"] == "iso8608":
        numbers = [road["seed"] + i for i in range(seeds)]
        if numbers[-1] >= 2**32:
            raise ConfigError("road.seed", road["seed"], f"a seed with road.seed + {seeds - 1} < 2^32")
        wheels = [C.wheel_input({**cfg, "road": {**road, "seed": s}}) for s in numbers]
    else:  # a flat road or a measured profile: one road, the spread over roads is not defined
        numbers, wheels = [], [C.wheel_input(cfg)]
    wheels.append(dataclasses.replace(wheels[0], h=jnp.zeros_like(wheels[0].h), dh=jnp.zeros_like(wheels[0].dh)))
    return jax.tree.map(lambda *a: jnp.stack(a), *wheels), numbers


def _one_run(base, volume_m3, precharge_Pa, connected, wheel, opts):
    from .simulate import simulate

    params = P.replace(base, accumulator__volume_m3=volume_m3, accumulator__precharge_Pa=precharge_Pa,
                       accumulator__connected=connected)
    res = simulate(params, wheel, opts)
    trace = {"t_s": res.trace["t_s"], "pressure_bar": res.trace["pressure_bar"], "height_mm": res.trace["height_mm"],
             "road_mm": res.trace["road_mm"][..., :2]}
    return res.metrics, trace, res.diverged_step


@functools.partial(jax.jit, static_argnames=("opts",))
def run_chunk(base, volume_m3, precharge_Pa, connected, wheels, road_index, opts):
    """One compiled batch: trajectory b runs design (volume_m3[b], precharge_Pa[b],
    connected[b]) (SI) on road ``road_index[b]`` of the stacked ``wheels``; ``base`` gives the rest."""

    # One native batch (simulate with a batch of wheel inputs and per-trajectory design parameters).
    wheel = jax.tree.map(lambda a: a[road_index], wheels)
    return _one_run(base, volume_m3, precharge_Pa, connected, wheel, opts)


def _jobs(stage: Stage, n_roads: int):
    """(design index, road index) of every trajectory of a stage; road index n_roads is the flat road."""
    roads = list(range(n_roads))
    if stage.flat_road:
        roads.append(n_roads)
    return [(d, r) for d in range(len(stage.designs)) for r in roads]


def _study_key(cfg, study, opts, stage_list) -> str:
    from . import __version__

    text = json.dumps({"version": __version__, "cfg": cfg, "study": dataclasses.asdict(study), "opts": repr(opts),
                       "stages": [repr(s) for s in stage_list]}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_stage(stage: Stage, base, wheels, n_roads: int, opts, batch: int, work: Optional[str] = None,
              log: Callable[[str], None] = print):
    """Run every (design, road) of a stage; returns (jobs, metrics, traces, diverged) as numpy arrays
    with a leading job axis. Chunks already in ``work`` (a folder) are loaded instead of run."""
    jobs = _jobs(stage, n_roads)
    n_chunks = math.ceil(len(jobs) / batch)
    parts = []
    for c in range(n_chunks):
        path = os.path.join(work, f"{stage.name}-{c:03d}.npz") if work else None
        if path and os.path.exists(path):
            with np.load(path) as z:
                parts.append({k: z[k] for k in z.files})
            log(f"      chunk {c + 1}/{n_chunks}: loaded from an earlier run")
            continue
        chunk = jobs[c * batch:(c + 1) * batch]
        chunk = chunk + [chunk[-1]] * (batch - len(chunk))  # pad: one compiled shape for every chunk
        ds = [stage.designs[d] for d, _ in chunk]
        t0 = time.perf_counter()
        out = run_chunk(base, jnp.array([d.volume_L * LITRE for d in ds]),
                        jnp.array([d.precharge_bar * BAR for d in ds]),
                        jnp.array([1.0 if d.connected else 0.0 for d in ds]), wheels,
                        jnp.array([r for _, r in chunk], dtype=jnp.int32), opts)
        metrics, trace, diverged = jax.device_get(out)
        flat = {f"m:{k}": np.asarray(v) for k, v in metrics.items()}
        flat.update({f"t:{k}": np.asarray(v) for k, v in trace.items()})
        flat["diverged_step"] = np.asarray(diverged)
        parts.append(flat)
        if path:
            _atomic_npz(path, flat)
        log(f"      chunk {c + 1}/{n_chunks}: {len(set(chunk))} runs in {time.perf_counter() - t0:.1f} s")
    n = len(jobs)
    cat = {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}
    metrics = {k[2:]: v for k, v in cat.items() if k.startswith("m:")}
    traces = {k[2:]: v for k, v in cat.items() if k.startswith("t:")}
    return jobs, metrics, traces, cat["diverged_step"]


def _atomic_npz(path, arrays):
    tmp = f"{path}.{os.getpid()}.tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------- CSV files
def sweep_columns() -> list:
    """Column names of sweeps.csv (units in the names: bar, s, mm, m/s^2)."""
    cols = ["stage", "design", "volume_L", "precharge_bar", "accumulator", "road", "road_seed"]
    for _, stem, unit in _METRICS_PER_CORNER:
        cols += [f"{stem}_{c}_{unit}" for c in CORNERS]
    cols += [name for _, name in _METRICS_SCALAR]
    return cols + ["diverged_at_s"]


def _road_name(cfg, flat: bool) -> str:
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
               "road": _road_name(cfg, flat), "road_seed": "" if flat or not seeds else seeds[r]}
        for key, stem, unit in _METRICS_PER_CORNER:
            for i, c in enumerate(CORNERS):
                row[f"{stem}_{c}_{unit}"] = float(metrics[key][j][i])
        for key, name in _METRICS_SCALAR:
            row[name] = float(metrics[key][j])
        step = int(diverged[j])
        row["diverged_at_s"] = "" if step < 0 else step * opts.dt_s
        rows.append(row)
    return rows


def _fmt(v, digits) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return ""
        return repr(v) if digits is None else f"{v:.{digits}g}"
    return str(v)


def write_csv(f, columns, rows, digits=None):
    """Rows (dicts) under a header; floats exact (``repr``) or to ``digits`` significant digits, NaN empty."""
    w = csv.writer(f, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([_fmt(row[c], digits) for c in columns])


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


def trace_rows(stage: Stage, jobs, traces, n_roads) -> list:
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
            row.update({f"p_{c}_bar": float(p[k, i]) for i, c in enumerate(CORNERS)})
            rows.append(row)
    return rows


def _select(table: dict, **match) -> dict:
    keep = np.ones(len(next(iter(table.values()))), dtype=bool)
    for k, v in match.items():
        keep &= table[k] == v
    return {k: v[keep] for k, v in table.items()}


def _in_order(values):
    seen = []
    for v in values:
        if v not in seen:
            seen.append(v)
    return seen


# ----------------------------------------------------------------------------------------------- summary
def _stats(x) -> dict:
    x = np.asarray(x, dtype=float)
    return {"median": float(np.median(x)), "mean": float(np.mean(x)), "min": float(np.min(x)),
            "max": float(np.max(x)), "std": float(np.std(x))}


def design_stats(sweeps: dict, stage: str, corner: str, road: str = "random") -> list:
    """Per design of a stage: statistics over the roads of every metric, the criteria pass fractions."""
    t = _select(sweeps, stage=stage)
    keep = (t["road"] == "flat") if road == "flat" else (t["road"] != "flat")
    t = {k: v[keep] for k, v in t.items()}
    out = []
    for label in _in_order(list(t["design"])):
        d = _select(t, design=label)
        entry = {"design": label, "volume_L": float(d["volume_L"][0]), "precharge_bar": float(d["precharge_bar"][0]),
                 "accumulator": str(d["accumulator"][0]), "roads": int(len(d["design"]))}
        for _, stem, unit in _METRICS_PER_CORNER:
            entry[f"{stem}_{unit}"] = {c: _stats(d[f"{stem}_{c}_{unit}"]) for c in CORNERS}
        for _, name in _METRICS_SCALAR:
            entry[name] = _stats(d[name])
        worst_impact = np.max(np.stack([d[f"impact_pressure_{c}_bar"] for c in CORNERS]), axis=0)
        entry["impact_ok_fraction"] = float(np.mean(worst_impact <= IMPACT_LIMIT_BAR))
        entry[f"impact_ok_fraction_{corner}"] = float(np.mean(d[f"impact_pressure_{corner}_bar"] <= IMPACT_LIMIT_BAR))
        entry["height_ok_fraction"] = float(np.mean(d["height_change_mm"] < HEIGHT_LIMIT_MM))
        entry["diverged_runs"] = int(np.sum(np.isfinite(d["diverged_at_s"])))
        out.append(entry)
    return out


def _best(entries, corner, key):
    band = [e["pressure_band_bar"][corner]["mean"] for e in entries]
    worst = [max(e["pressure_band_bar"][c]["mean"] for c in CORNERS) for e in entries]
    i, k = int(np.argmin(band)), int(np.argmin(worst))
    return {f"{key}_min_mean_band_{corner}": entries[i][key], f"{key}_min_mean_band_{corner}_band_bar": band[i],
            f"{key}_min_mean_band_worst_corner": entries[k][key],
            f"{key}_min_mean_band_worst_corner_band_bar": worst[k]}


def summarise(sweeps: dict, cfg: dict, study: Study, static: dict) -> dict:
    """summary.json's statistics and the comparison with the seed's numbers, from sweeps.csv's table."""
    c = study.corner
    per_stage = {s: design_stats(sweeps, s, c) for s in _in_order(list(sweeps["stage"]))}
    flat = design_stats(sweeps, "offon", c, road="flat")
    off, on = per_stage["offon"]
    t = _select(sweeps, stage="offon")
    t = {k: v[t["road"] != "flat"] for k, v in t.items()}
    t_off, t_on = _select(t, accumulator="off"), _select(t, accumulator="on")
    assert np.array_equal(t_off["road_seed"], t_on["road_seed"], equal_nan=True)  # paired: the same roads, in order
    reduction = {k: t_off[f"impact_pressure_{k}_bar"] - t_on[f"impact_pressure_{k}_bar"] for k in CORNERS}
    band_ratio = {k: t_on[f"pressure_band_{k}_bar"] / t_off[f"pressure_band_{k}_bar"] for k in CORNERS}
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
    return {"stages": per_stage, "offon_flat_road": flat, "seed_reported": SEED_REPORTED, "ours": ours,
            "criteria": {"impact_pressure_max_bar": IMPACT_LIMIT_BAR, "height_change_max_mm": HEIGHT_LIMIT_MM}}


def off_on_table(summary: dict, corner: str) -> str:
    """Printed table: accumulator off and on, medians over the roads (and the flat road)."""
    off, on = summary["stages"]["offon"]
    foff, fon = summary["offon_flat_road"]
    lines = [f"      {'median over roads':<34}{'off':>10}{'on':>10}{'on - off':>10}"]

    def row(label, a, b):
        lines.append(f"      {label:<34}{a:10.2f}{b:10.2f}{b - a:10.2f}")

    for cc in CORNERS:
        row(f"pressure band {cc} [bar]", off["pressure_band_bar"][cc]["median"], on["pressure_band_bar"][cc]["median"])
    for cc in CORNERS:
        row(f"impact pressure {cc} [bar]", off["impact_pressure_bar"][cc]["median"],
            on["impact_pressure_bar"][cc]["median"])
    row(f"impact pressure {corner}, flat road [bar]", foff["impact_pressure_bar"][corner]["median"],
        fon["impact_pressure_bar"][corner]["median"])
    row("height change [mm]", off["height_change_mm"]["median"], on["height_change_mm"]["median"])
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- figures
def _figure(w, h, rows=1, cols=1, **kw):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False, **kw)


def _grid(ax):
    ax.grid(True, which="major", alpha=0.35)
    ax.minorticks_on()
    ax.grid(True, which="minor", alpha=0.12)


def _impact_marks(ax, cfg, t_end):
    imp = cfg["impact"]
    if imp["force_N"] != 0 and 0 <= imp["time_s"] <= t_end:
        ax.axvspan(imp["time_s"], imp["time_s"] + imp["duration_s"], color="#7b3294", alpha=0.15, linewidth=0)
        ax.axvline(imp["time_s"], color="#7b3294", linewidth=0.9, linestyle="--")


def _band_of(sweeps, stage, design, corner, road="0"):
    t = _select(sweeps, stage=stage, design=design)
    if road == "flat":
        return float(t[f"pressure_band_{corner}_bar"][t["road"] == "flat"][0])
    return float(t[f"pressure_band_{corner}_bar"][t["road"] != "flat"][0])


def plot_sweep_traces(traces: dict, sweeps: dict, stage: str, corner: str, cfg: dict, title: str, cmap: str):
    """The seed's Figs. 11-12: pressure of one cylinder against time on road 0, one colour per design,
    with a zoom on the impact. Lines carry ``gid = "<stage>|<design>"``."""
    import matplotlib

    t = _select(traces, stage=stage, road="0")
    designs = _in_order(list(t["design"]))
    colours = matplotlib.colormaps[cmap](np.linspace(0.0, 0.85, len(designs)))
    fig, ax = _figure(12.0, 7.4, 2, 1, height_ratios=(3, 2))
    ax_full, ax_zoom = ax[0, 0], ax[1, 0]
    imp = cfg["impact"]
    t_end = float(np.max(t["t_s"]))
    zoom = (max(0.0, imp["time_s"] - 1.0), min(t_end, imp["time_s"] + 2.0))
    for colour, label in zip(colours, designs):
        d = _select(t, design=label)
        band = _band_of(sweeps, stage, label, corner)
        for a in (ax_full, ax_zoom):
            (line,) = a.plot(d["t_s"], d[f"p_{corner}_bar"], color=colour, linewidth=1.0,
                             label=f"{label}  (band {band:.1f} bar)" if a is ax_full else None)
            line.set_gid(f"{stage}|{label}")
    ax_full.set_title(f"{title}: cylinder {corner}, road 0", loc="left", fontsize=10)
    ax_zoom.set_xlim(*zoom)
    ax_zoom.set_title(f"around the {imp['force_N']:g} N impact at {imp['time_s']:g} s", loc="left", fontsize=10)
    for a in (ax_full, ax_zoom):
        _grid(a)
        _impact_marks(a, cfg, t_end)
        a.set_ylabel(f"pressure {corner} [bar]")
    ax_full.set_xlim(0, t_end)
    ax_zoom.set_xlabel("time [s]")
    ax_full.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8.5, title="V0 at p0 (band t >= 5 s)",
                   title_fontsize=8.5)
    fig.suptitle(_scenario(cfg), fontsize=11)
    return fig


_IN_TITLE = {("road", "class"), ("road", "speed_kmh"), ("road", "kind"), ("road", "profile_csv"),
             ("accumulator", "orifice_mm"), ("accumulator", "volume_L"), ("accumulator", "precharge_bar"),
             ("solver", "duration_s"), ("solver", "method")}


def _scenario(cfg) -> str:
    """One line for the figure titles: road, speed, orifice, duration, method and every other config key
    that differs from the default vehicle."""
    from . import config as C

    road, acc = cfg["road"], cfg["accumulator"]
    base = C.defaults()
    changed = [f"{sec}.{k} = {v:g}" if isinstance(v, float) else f"{sec}.{k} = {v}"
               for sec in cfg for k, v in cfg[sec].items()
               if (sec, k) not in _IN_TITLE and sec in base and base[sec].get(k) != v]
    return (f"{_road_name(cfg, False)} at {road['speed_kmh']:g} km/h, orifice {acc['orifice_mm']:g} mm, "
            f"{cfg['solver']['duration_s']:g} s, {cfg['solver']['method']}"
            + (f"; {', '.join(changed)}" if changed else ""))


def plot_summary(sweeps: dict, corner: str, cfg: dict):
    """Pressure band, impact pressure and height change against the swept parameter: every road (dots),
    the median (line) and the min-max range (shaded), the accumulator-off median and the criteria.
    Median lines carry ``gid = "<stage>|median|<metric column>"``."""
    metrics = [(f"pressure_band_{corner}_bar", f"pressure band {corner} [bar]", None, None),
               (f"impact_pressure_{corner}_bar", f"impact pressure {corner} [bar]", IMPACT_LIMIT_BAR,
                f"criterion <= {IMPACT_LIMIT_BAR:g} bar"),
               ("height_change_mm", "platform height change [mm]", HEIGHT_LIMIT_MM,
                f"criterion < {HEIGHT_LIMIT_MM:g} mm")]
    panels = [("volume", "volume_L", "accumulator volume V0 [L]", SEED_REPORTED["best_volume_L"]),
              ("precharge", "precharge_bar", "precharge p0 [bar]", SEED_REPORTED["best_precharge_bar"])]
    fig, ax = _figure(12.5, 10.0, 3, 2, sharey="row")
    off = _select(sweeps, stage="offon", accumulator="off")
    off = {k: v[off["road"] != "flat"] for k, v in off.items()}
    for col, (stage, xkey, xlabel, seed_choice) in enumerate(panels):
        t = _select(sweeps, stage=stage)
        t = {k: v[t["road"] != "flat"] for k, v in t.items()}
        xs = np.array(sorted(set(t[xkey].tolist())))
        for row, (key, ylabel, limit, limit_text) in enumerate(metrics):
            a = ax[row, col]
            per = [t[key][t[xkey] == x] for x in xs]
            a.fill_between(xs, [np.min(v) for v in per], [np.max(v) for v in per], color="#1f77b4", alpha=0.15,
                           linewidth=0, label="min-max over roads")
            a.scatter(np.repeat(xs, [len(v) for v in per]), np.concatenate(per), s=9, color="#1f77b4", alpha=0.45,
                      linewidth=0, label="one road")
            (line,) = a.plot(xs, [np.median(v) for v in per], "o-", color="#1f77b4", linewidth=1.8, markersize=4,
                             label="median over roads")
            line.set_gid(f"{stage}|median|{key}")
            a.axhline(float(np.median(off[key])), color="#d62728", linestyle="--", linewidth=1.2,
                      label="accumulator off (median)")
            if limit is not None:
                a.axhline(limit, color="k", linestyle="-.", linewidth=1.2, label=limit_text)
            if row == 0:
                a.axhline(SEED_REPORTED["band_on_simulation_bar"], color="0.4", linestyle=":", linewidth=1.2,
                          label="seed: within 5 bar at 0.75 L, 30 bar")
            a.axvline(seed_choice, color="0.5", linestyle=":", linewidth=1.0)
            a.set_ylim(bottom=0)
            _grid(a)
            if col == 0:
                a.set_ylabel(ylabel)
            if row == 2:
                a.set_xlabel(xlabel)
            if col == 1:
                a.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
        other = "precharge" if stage == "volume" else "volume"
        fixed = t["precharge_bar" if stage == "volume" else "volume_L"][0]
        ax[0, col].set_title(f"{stage} sweep at {other} {fixed:g} {'bar' if stage == 'volume' else 'L'} "
                             f"(dotted: the seed's choice)", loc="left", fontsize=10)
    n = len(set(off["road_seed"].tolist()))
    fig.suptitle(f"{_scenario(cfg)}; {n} roads", fontsize=11)
    return fig


def plot_off_on(traces: dict, sweeps: dict, quantity: str, corner: str, cfg: dict):
    """The seed's Fig. 16 (quantity "pressure": cylinder ``corner``) or Fig. 17 ("height": platform),
    (a) accumulator off, (b) on, road 0, same axes. Lines carry ``gid = "offon|<design>"``."""
    t = _select(traces, stage="offon", road="0")
    designs = _in_order(list(t["design"]))
    col = f"p_{corner}_bar" if quantity == "pressure" else "height_mm"
    ylabel = f"pressure {corner} [bar]" if quantity == "pressure" else "platform height [mm]"
    fig, ax = _figure(12.0, 6.8, 2, 1, sharex=True, sharey=True)
    t_end = float(np.max(t["t_s"]))
    for a, label, letter in zip(ax[:, 0], designs, "ab"):
        d = _select(t, design=label)
        s = _select(sweeps, stage="offon", design=label)
        s = {k: v[s["road"] != "flat"][0] for k, v in s.items()}
        if quantity == "pressure":
            note = (f"band {s[f'pressure_band_{corner}_bar']:.1f} bar, impact pressure "
                    f"{s[f'impact_pressure_{corner}_bar']:.1f} bar")
        else:
            note = f"height change {s['height_change_mm']:.1f} mm (t >= 5 s)"
        name = "accumulator off" if label == "off" else f"accumulator on ({label})"
        (line,) = a.plot(d["t_s"], d[col], color="#d62728" if label == "off" else "#1f77b4", linewidth=1.1)
        line.set_gid(f"offon|{label}")
        a.set_title(f"({letter}) {name}: {note}", loc="left", fontsize=10)
        a.set_ylabel(ylabel)
        _grid(a)
        _impact_marks(a, cfg, t_end)
    if quantity == "height":
        for a in ax[:, 0]:
            a.axhline(0.0, color="0.4", linestyle=":", linewidth=0.8)
    ax[1, 0].set_xlim(0, t_end)
    ax[1, 0].set_xlabel("time [s]")
    what = f"pressure of cylinder {corner}" if quantity == "pressure" else "platform height (heave Z)"
    fig.suptitle(f"{what}, road 0; {_scenario(cfg)}", fontsize=11)
    return fig


def plot_flat_impact(traces: dict, sweeps: dict, corner: str, cfg: dict):
    """The impact alone: cylinder pressure and platform height on a flat road, off and on overlaid."""
    t = _select(traces, stage="offon", road="flat")
    fig, ax = _figure(12.5, 6.4, 2, 1, sharex=True)
    imp = cfg["impact"]
    t_end = float(np.max(t["t_s"]))
    for label in _in_order(list(t["design"])):
        d = _select(t, design=label)
        s = _select(sweeps, stage="offon", design=label, road="flat")
        colour = "#d62728" if label == "off" else "#1f77b4"
        name = "off" if label == "off" else f"on ({label})"
        (lp,) = ax[0, 0].plot(d["t_s"], d[f"p_{corner}_bar"], color=colour, linewidth=1.3,
                              label=f"{name}: impact pressure {s[f'impact_pressure_{corner}_bar'][0]:.2f} bar")
        (lz,) = ax[1, 0].plot(d["t_s"], d["height_mm"], color=colour, linewidth=1.3, label=name)
        lp.set_gid(f"flat|{label}|p")
        lz.set_gid(f"flat|{label}|z")
    for a in ax[:, 0]:
        _grid(a)
        _impact_marks(a, cfg, t_end)
        a.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8.5)
    ax[1, 0].set_xlim(max(0.0, imp["time_s"] - 0.5), min(t_end, imp["time_s"] + 2.5))
    ax[0, 0].set_ylabel(f"pressure {corner} [bar]")
    ax[1, 0].set_ylabel("platform height [mm]")
    ax[1, 0].set_xlabel("time [s]")
    fig.suptitle(f"the {imp['force_N']:g} N, {imp['duration_s']:g} s impact alone (flat road), accumulator off and on",
                 fontsize=11)
    return fig


def _per_design(sweeps, stage, key):
    """(V0 L, p0 bar, mean, min, max over the random roads) per design of a stage, in design order."""
    t = _select(sweeps, stage=stage)
    t = {k: v[t["road"] != "flat"] for k, v in t.items()}
    rows = []
    for label in _in_order(list(t["design"])):
        d = _select(t, design=label)
        rows.append((float(d["volume_L"][0]), float(d["precharge_bar"][0]), float(np.mean(d[key])),
                     float(np.min(d[key])), float(np.max(d[key]))))
    return np.array(rows)


def plot_degeneracy(sweeps: dict, corner: str, cfg: dict):
    """(a) Mean pressure band over the roads against V0 p0_abs (L bar) for the volume and the precharge
    sweeps; (b) the equal-product designs against V0. While the accumulators neither empty nor reach the
    full stop, both sweeps lie on one curve and (b) is flat. Error bars: min-max over roads. Lines carry
    ``gid = "<stage>|mean|<column>"``."""
    fig, ax = _figure(12.5, 5.4, 1, 2, width_ratios=(1.7, 1))
    a, b = ax[0, 0], ax[0, 1]
    key = f"pressure_band_{corner}_bar"
    p_atm = P_ATM / BAR
    for stage, colour, marker, dx in (("volume", "#1f77b4", "o", 0.985), ("precharge", "#ff7f0e", "s", 1.015)):
        r = _per_design(sweeps, stage, key)
        x = r[:, 0] * (r[:, 1] + p_atm)
        k = np.argsort(x)
        fixed = f"p0 = {r[0, 1]:g} bar" if stage == "volume" else f"V0 = {r[0, 0]:g} L"
        cont = a.errorbar(x[k] * dx, r[k, 2], yerr=[r[k, 2] - r[k, 3], r[k, 4] - r[k, 2]], fmt=marker + "-",
                          color=colour, markersize=5, linewidth=1.3, capsize=2.5, elinewidth=0.8,
                          label=f"{stage} sweep at {fixed}")
        cont.lines[0].set_gid(f"{stage}|mean|{key}")
    a.set_xscale("log")
    a.set_xlabel("V0 x p0_abs: gas volume times absolute precharge [L bar]")
    a.set_ylabel(f"pressure band {corner} [bar] (mean, min-max over roads)")
    a.set_title("(a) both sweeps against V0 x p0_abs (x offset 1.5 % for legibility)", loc="left", fontsize=10)
    r = _per_design(sweeps, "degeneracy", key)
    cont = b.errorbar(r[:, 0], r[:, 2], yerr=[r[:, 2] - r[:, 3], r[:, 4] - r[:, 2]], fmt="^-", color="#2ca02c",
                      markersize=5, linewidth=1.3, capsize=2.5, elinewidth=0.8)
    cont.lines[0].set_gid(f"degeneracy|mean|{key}")
    for v, p0, m, _, _ in r:
        b.annotate(f"{p0:.3g} bar", (v, m), textcoords="offset points", xytext=(0, 7), ha="center", fontsize=7.5)
    b.set_xlabel("accumulator volume V0 [L] (precharge annotated)")
    product = r[0, 0] * (r[0, 1] + p_atm) if len(r) else float("nan")
    b.set_title(f"(b) equal V0 x p0_abs = {product:.1f} L bar", loc="left", fontsize=10)
    for c in (a, b):
        c.set_ylim(bottom=0)
        _grid(c)
    a.legend(loc="upper right", fontsize=8.5)
    fig.suptitle(f"isothermal charging: only V0 x p0_abs matters until a diaphragm stop is reached; {_scenario(cfg)}",
                 fontsize=10.5)
    return fig


# -------------------------------------------------------------------------------------------------- study
def _static(params) -> dict:
    from . import hydraulics as H
    from . import model

    p = float(model.static_pressure(params))
    return {"pressure_bar": p / BAR, "force_kN": p * float(H.piston_area(params.cylinder)) / 1e3}


def modes(params, opts, connected: bool, min_hz: float = 0.05, max_hz: float = 15.0) -> list:
    """Oscillatory modes of the model linearised at rest (``model.linearise``) between ``min_hz`` and
    ``max_hz``: natural frequency f_n = |lambda| / 2 pi (Hz), damping ratio zeta = -Re(lambda) / |lambda|,
    and the platform motion with the largest share at the suspension points (heave, roll, pitch; "wheel
    hop" where the wheels move more than twice as much), accumulators isolated or connected."""
    from . import config as C

    p = P.replace(params, accumulator__connected=jnp.asarray(1.0 if connected else 0.0))
    J = C.jacobian_at_rest(p, opts.groups)  # the step check's compiled linearisation
    lam, vec = np.linalg.eig(J)
    veh = params.vehicle
    half = np.array([1.0, float(veh.track_m) / 2, float(veh.wheelbase_m) / 2])  # mrad -> mm at the corners
    out = []
    for k in np.argsort(np.abs(lam)):
        lk = lam[k]
        f_n = abs(lk) / (2 * np.pi)
        if lk.imag <= 0 or f_n > max_hz or f_n < min_hz:  # below min_hz: the neutral modes of linked groups
            continue
        platform = np.abs(vec[:3, k]) * half  # scaled state: mm, mrad
        wheel = np.max(np.abs(vec[3:7, k]))
        motion = "wheel hop" if wheel > 2 * np.max(platform) else ("heave", "roll", "pitch")[int(np.argmax(platform))]
        out.append({"natural_frequency_hz": float(f_n), "damping_ratio": float(-lk.real / abs(lk)), "motion": motion})
    return out


def run_study(cfg: dict, study: Study, out: str, log: Callable[[str], None] = print) -> "StudyResult":
    """Run the study for a resolved config, write everything under ``out`` and return summary.json's
    content and the figures. Chunks are kept in ``out/.paper-partial`` until the end, so an interrupted
    run resumes from them."""
    from . import cli, files
    from . import config as C

    t_start = time.perf_counter()
    if study.corner not in CORNERS:
        raise ConfigError("--corner", study.corner, "one of " + ", ".join(CORNERS))
    if cfg["road"]["kind"] != "iso8608" and study.seeds != 1:
        log(f"      note: road.kind = {cfg['road']['kind']} is one road; the spread over roads is not defined")
    cfg = json.loads(json.dumps(cfg))  # a private copy
    if study.duration_s is not None:
        cfg["solver"]["duration_s"] = float(study.duration_s)
    n_stage = 6
    log(f"[1/{n_stage}] building the vehicle and {study.seeds} roads")
    params, opts, _ = C.build(cfg)
    opts = dataclasses.replace(opts, save_every=max(1, int(round(0.01 / opts.dt_s))))
    if study.metrics_from_s is not None:
        opts = dataclasses.replace(opts, metrics_from_s=float(study.metrics_from_s))
    wheels, seeds = road_batch(cfg, study.seeds)
    n_roads = len(seeds) if seeds else 1
    stage_list = stages(cfg, study)
    static = _static(params)
    work = os.path.join(out, ".paper-partial", _study_key(cfg, study, opts, stage_list))
    os.makedirs(work, exist_ok=True)
    log(f"      static {static['pressure_bar']:.1f} bar ({static['force_kN']:.1f} kN per cylinder); "
        f"{opts.duration_s:g} s at dt {opts.dt_s:g} s ({opts.method}), batches of {study.batch}")

    rows, trows, timing = [], [], {}
    for k, stage in enumerate(stage_list):
        n_jobs = len(_jobs(stage, n_roads))
        log(f"[{k + 2}/{n_stage}] {stage.title}: {len(stage.designs)} designs x {n_roads} roads"
            f"{' + flat road' if stage.flat_road else ''} = {n_jobs} runs")
        t0 = time.perf_counter()
        jobs, metrics, traces, diverged = run_stage(stage, params, wheels, n_roads, opts, study.batch, work, log)
        timing[stage.name] = time.perf_counter() - t0
        bad = int(np.sum(diverged >= 0))
        if bad:
            log(f"      warning: {bad} run(s) diverged (diverged_at_s in sweeps.csv); their metrics are of the "
                "state frozen at the last good step")
        rows += sweep_rows(stage, jobs, metrics, diverged, cfg, seeds, n_roads, opts)
        if stage.name != "degeneracy":
            trows += trace_rows(stage, jobs, traces, n_roads)
        log(f"      done in {timing[stage.name]:.1f} s ({timing[stage.name] / n_jobs:.2f} s per run incl. compile)")

    log(f"[{n_stage}/{n_stage}] writing {out}{os.sep}")
    sweeps_path, traces_path = os.path.join(out, "sweeps.csv"), os.path.join(out, "traces.csv")
    files.atomic_write(sweeps_path, lambda f: write_csv(f, sweep_columns(), rows), "w")
    files.atomic_write(traces_path, lambda f: write_csv(f, ["stage", "design", "road"] + _TRACE_COLUMNS, trows,
                                                       digits=TRACE_DIGITS), "w")
    sweeps, traces = read_csv(sweeps_path), read_csv(traces_path)  # figures and summary from what was written
    summary = summarise(sweeps, cfg, study, static)
    summary["modes_at_rest"] = {"off": modes(params, opts, False), "on": modes(params, opts, True)}
    summary.update({
        "study": {**dataclasses.asdict(study), "road_seeds": seeds, "duration_s": opts.duration_s, "dt_s": opts.dt_s,
                  "method": opts.method, "metrics_from_s": opts.metrics_from_s,
                  "stages": {s.name: [d.label for d in s.designs] for s in stage_list}},
        "config": cfg,
        "units": {"pressure": "bar (gauge)", "volume": "L", "height": "mm", "time": "s"},
        "corners": list(CORNERS),
        "run": {"wall_time_s": time.perf_counter() - t_start, "stage_wall_time_s": timing},
    })
    c = study.corner
    figures = {
        "fig11_volume_sweep.png": lambda: plot_sweep_traces(traces, sweeps, "volume", c, cfg,
                                                            stage_list[0].title, "viridis"),
        "fig12_precharge_sweep.png": lambda: plot_sweep_traces(traces, sweeps, "precharge", c, cfg,
                                                               stage_list[1].title, "plasma"),
        "sweep_summary.png": lambda: plot_summary(sweeps, c, cfg),
        "fig16_pressure_off_on.png": lambda: plot_off_on(traces, sweeps, "pressure", c, cfg),
        "fig17_height_off_on.png": lambda: plot_off_on(traces, sweeps, "height", c, cfg),
        "impact_flat_road.png": lambda: plot_flat_impact(traces, sweeps, c, cfg),
        "degeneracy.png": lambda: plot_degeneracy(sweeps, c, cfg),
    }
    drawn = {}
    for name, make in figures.items():
        fig = drawn[name] = make()
        files.atomic_write(os.path.join(out, name), lambda f: fig.savefig(f, format="png", dpi=study.dpi), "wb")
    summary["run"]["wall_time_s"] = time.perf_counter() - t_start
    files.atomic_write(os.path.join(out, "summary.json"), lambda f: f.write(files.to_json(summary)), "w")
    shutil.rmtree(os.path.join(out, ".paper-partial"), ignore_errors=True)
    log(off_on_table(summary, c))
    o = summary["ours"]
    log(f"      best volume (min mean band {c}): {o[f'volume_L_min_mean_band_{c}']:g} L; best precharge: "
        f"{o[f'precharge_bar_min_mean_band_{c}']:g} bar")
    for name in ("sweeps.csv", "traces.csv", "summary.json") + _OUTPUT_FIGURES:
        log(f"      {os.path.join(out, name)}")
    log(f"done in {summary['run']['wall_time_s']:.1f} s")
    return StudyResult(summary, drawn)


class StudyResult(NamedTuple):
    summary: dict  # the content of summary.json
    figures: dict  # file name -> matplotlib Figure, as saved


# -------------------------------------------------------------------------------------------------- CLI
_EPILOG = """\
stages (each one compiled program, vmapped over designs x roads, in chunks of --batch runs):
  volume      V0 = 0.25 0.5 0.75 1.0 1.5 2.0 L at the config's precharge (seed Fig. 11: 30 bar)
  precharge   p0 = 10 20 30 50 80 120 160 bar at the config's volume (seed Fig. 12: 0.75 L)
  offon       accumulators isolated vs the config's design, on the same roads and a flat road
  degeneracy  V0 as above at the precharge keeping V0 x p0_abs (equal gas springs)
roads: ISO 8608 seeds road.seed .. road.seed + N - 1 (road 0 is the road of `diffsusp simulate`).

outputs (in --out DIR, default results/paper/):
  sweeps.csv     one row per design and road: pressure band, impact, min, peak pressure per corner (bar),
                 empty time (s), suspension travel (mm), height change (mm), Wk RMS acceleration (m/s^2)
  traces.csv     the time series of road 0 (and the flat road) plotted in the time figures, 10 ms
  summary.json   statistics over roads per design, best design per sweep, criteria (impact <= 20 bar,
                 height change < 50 mm), off/on, the seed's numbers next to ours
  fig11_volume_sweep.png, fig12_precharge_sweep.png, sweep_summary.png, fig16_pressure_off_on.png,
  fig17_height_off_on.png, impact_flat_road.png, degeneracy.png

examples:
  diffsusp paper
  diffsusp paper --quick --out results/paper-quick
  diffsusp paper --seeds 4 --set vehicle.tyre_stiffness_N_per_m=3e7 --out results/paper-stiff-tyre"""


def register(subparsers, common):
    import argparse

    p = subparsers.add_parser(
        "paper", help="reproduce the seed's study: volume and precharge sweeps, accumulator off/on",
        description="Reproduce the seed's accumulator study (Figs. 11, 12, 16, 17) as batched runs over designs\n"
        "and ISO 8608 roads, with the seed's criteria (impact pressure <= 20 bar, height change < 50 mm).\n"
        "The sweeps centre on the config's accumulator (default 0.75 L at 30 bar). The comparison with\n"
        "the seed's numbers is in docs/validation.md.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--out", "-o", metavar="DIR", default=os.path.join("results", "paper"),
                   help="output folder (default: results/paper/); files of the same names are replaced")
    p.add_argument("--seeds", type=int, default=None, metavar="N",
                   help=f"number of random roads per design (default 16; --quick: {QUICK_SEEDS})")
    p.add_argument("--quick", action="store_true",
                   help=f"a short check: {QUICK_SEEDS} roads and {QUICK_DURATION_S:g} s runs (impact still at the "
                        "config's time)")
    p.add_argument("--batch", type=int, default=16, metavar="B",
                   help="trajectories per compiled call (default 16); memory grows with it")
    p.add_argument("--cylinder", default="FL", metavar="CORNER", help="the cylinder of the time figures and the "
                   "summary (FL, FR, RL, RR; default FL, linked with FR in the 3-point default)")
    p.set_defaults(func=_cmd_paper)


def _cmd_paper(args) -> int:
    from . import cli, files
    from . import config as C

    seeds = args.seeds if args.seeds is not None else (QUICK_SEEDS if args.quick else 16)
    if seeds < 1:
        raise ConfigError("--seeds", seeds, "an integer >= 1")
    if args.batch < 1:
        raise ConfigError("--batch", args.batch, "an integer >= 1")
    corner = args.cylinder.strip().upper()
    if corner not in CORNERS:
        raise ConfigError("--cylinder", args.cylinder, "one of " + ", ".join(CORNERS))
    cli.check_out(args.out)
    cfg = C.load_config(args.config, args.set)
    duration = QUICK_DURATION_S if args.quick else None
    if duration is not None and cfg["impact"]["time_s"] + 1.0 > duration:
        duration = cfg["impact"]["time_s"] + 2.0
    run_study(cfg, Study(seeds=seeds, batch=args.batch, corner=corner, duration_s=duration), args.out,
              log=cli.stage)
    return 0
