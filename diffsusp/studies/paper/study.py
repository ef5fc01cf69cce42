"""The paper's study, reproduced as batched runs: volume and precharge sweeps, accumulator off and on.

The paper sizes its accumulator from two sweeps on one class B road at 10 km/h with the 1e4 N impact at
10 s (Fig. 11: volumes at 30 bar; Fig. 12: precharges at 0.75 L), then compares the accumulator isolated
and connected in cylinder pressure (Fig. 16) and platform height (Fig. 17), against the criteria impact
pressure <= 20 bar and platform height change < 50 mm (the paper's section 5). Here every design runs on a
batch of roads (the paper used one), and two stages are added that explain what the sweeps show:

====================  =============================================================================
stage                 designs (one accumulator per cylinder)
====================  =============================================================================
``volume``            V0 in ``volumes_L`` at the base precharge (the paper's Fig. 11: 30 bar)
``precharge``         p0 in ``precharges_bar`` at the base volume (the paper's Fig. 12: 0.75 L)
``offon``             accumulators isolated (2/2 valve closed) and the base design, on the same
                      roads plus a flat road (the flat road isolates the response to the impact alone)
``degeneracy``        V0 in ``volumes_L`` at the precharge that keeps V0 * p0_abs of the base design:
                      with isothermal charging the gas volume at the working point is
                      ``V_g = V0 p0_abs / p_abs`` (docs/model.md section 4), so these designs are one and
                      the same gas spring until a diaphragm stop is reached
====================  =============================================================================

Batching: a stage's designs x roads are cut into chunks of ``batch`` (design, road) pairs; each chunk is one
call of :func:`diffsusp.batch.run` (one native batch of :func:`diffsusp.simulate.simulate` on the
pre-generated, stacked roads, the last chunk padded), so a single compilation serves every stage. Each
finished chunk is kept in a :class:`diffsusp.store.ChunkStore` under ``out/.paper-partial/<stage>-<plan>``
(``<plan>``: a hash of the stage's designs, roads, parameters, options, chunk size and the model's
sources): a killed run resumes from its chunks, a run with another plan computes its own, and the folder
is removed once the outputs are written. Roads are the ISO 8608 roads of the config with seeds
``road.seed + i``, i < ``seeds``: road 0 is the one ``diffsusp simulate`` drives on. The metrics are the
online ones of :mod:`diffsusp.metrics` (every 1 ms step); the time series are decimated to 10 ms for the
figures only.

Outputs in one folder, all or none (:class:`diffsusp.files.Outputs`): ``sweeps.csv`` (one row per design
and road, every metric, units in the names), ``traces.csv`` (the time series of road 0 that the time
figures show), ``summary.json`` (statistics over the roads, the best design of each sweep, the criteria,
off/on, the paper's numbers next to ours, the modes of the model linearised at rest) and the figures of
:mod:`diffsusp.paper_plots`, drawn from the CSV files as read back, so what is plotted is what is written.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import shutil
import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ...io import batch as B
from ...io import files
from ...io import store
from ...core import params as P
from ...errors import ConfigError
from ...core.params import cylinder_labels
from ...core.stepsize import REFERENCE_DT_S
from ...units import BAR, LITRE, P_ATM

PAPER_VOLUMES_L = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0)  # the paper's Fig. 11 (at 30 bar); at least these
PAPER_PRECHARGES_BAR = (10.0, 20.0, 30.0, 50.0, 80.0, 120.0, 160.0)  # the paper's Fig. 12 (at 0.75 L)
IMPACT_LIMIT_BAR = 20.0  # the paper's section 5: impact pressure of the cylinder no more than 20 bar
HEIGHT_LIMIT_MM = 50.0  # the paper's section 5: platform height change less than 50 mm
PAPER_REPORTED = {  # the paper's numbers (simulation: Figs. 11-12; field test: Figs. 16-17)
    "static_cylinder_force_kN": 382.52,
    "static_pressure_bar": 213.0,
    "band_off_bar": 20.0,  # 207..227 bar in the field, accumulator off
    "band_on_field_bar": 7.0,  # "within 7 bar" in the field, accumulator on
    "band_on_simulation_bar": 5.0,  # "within 5 bar" at 0.75 L / 30 bar in the co-simulation
    "impact_reduction_bar": 12.0,  # "the maximum reduction is 12 bar"
    "best_volume_L": 0.75,
    "best_precharge_bar": 30.0,
}
TRACE_DIGITS = 7  # traces.csv: 0.0001 bar at 213 bar; sweeps.csv keeps every digit of the metrics
TABLES = ("sweeps.csv", "traces.csv", "summary.json")
WORK = ".paper-partial"  # the chunk stores of an unfinished run, inside the output folder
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
    """What to run: sweep values, number of roads, (design, road) runs per chunk (one compiled call), the
    cylinder of the figures; ``duration_s`` None: the config's solver.duration_s."""

    volumes_L: tuple = PAPER_VOLUMES_L
    precharges_bar: tuple = PAPER_PRECHARGES_BAR
    seeds: int = 16
    batch: int = 16
    corner: str = "FL"
    duration_s: Optional[float] = None
    metrics_from_s: Optional[float] = None  # start of the band / height windows; None: solver.metrics_from_s
    dpi: int = 120  # of the PNG figures


def degenerate_precharge_bar(volume_L, base_volume_L, base_precharge_bar):
    """Gauge precharge (bar) giving V0 * p0_abs of the base design: the same gas spring (docs/model.md section 4)."""
    p_atm = P_ATM / BAR
    return base_volume_L * (base_precharge_bar + p_atm) / volume_L - p_atm


def stages(cfg: dict, study: Study) -> list:
    """The study's stages for a resolved config: sweeps around the config's accumulator (the paper's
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


def step_variants(cfg: dict, study: Study) -> list:
    """The designs an "auto" step is chosen on: the ends of both sweeps and the accumulators off, so that every
    design of the study is run at one step that keeps the tolerance."""
    from ...setup import config as C

    v0, p0 = cfg["accumulator"]["volume_L"], cfg["accumulator"]["precharge_bar"]
    ends = {(v, p0) for v in (min(study.volumes_L), max(study.volumes_L))}
    ends |= {(v0, p) for p in (min(study.precharges_bar), max(study.precharges_bar))}
    out = [C.with_values(cfg, {"accumulator.volume_L": v, "accumulator.precharge_bar": p}) for v, p in sorted(ends)]
    return out + [C.with_values(cfg, {"accumulator.connected": False})]


# ------------------------------------------------------------------------------------------------ running
def road_batch(cfg: dict, seeds: int):
    """(wheels, seeds): the config's road for seeds road.seed + i stacked on a leading axis, plus one
    flat road (zeros, same grid) at index ``seeds``; ``seeds`` (list of int) is [] for a non-random road."""
    from ...setup import config as C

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


def design_runs(opts, volume_m3, precharge_Pa, connected, road_index, base, wheels) -> dict:
    """The local program of :func:`diffsusp.batch.run`: item b runs design (volume_m3[b], precharge_Pa[b],
    connected[b]) (SI) on road ``road_index[b]`` of the stacked ``wheels``, ``base`` giving the rest, as one
    native batch of ``simulate``."""
    from ...core.simulate import simulate

    params = P.replace(base, accumulator__volume_m3=volume_m3, accumulator__precharge_Pa=precharge_Pa,
                       accumulator__connected=connected)
    res = simulate(params, B.take(wheels, road_index), opts)
    trace = {"t_s": res.trace["t_s"], "pressure_bar": res.trace["pressure_bar"], "height_mm": res.trace["height_mm"],
             "road_mm": res.trace["road_mm"][..., :2]}
    return {"metrics": res.metrics, "trace": trace, "diverged_step": res.diverged_step}


def run_chunk(base, volume_m3, precharge_Pa, connected, wheels, road_index, opts, batch: Optional[int] = None):
    """(metrics, trace, diverged_step) as numpy arrays with a leading item axis: :func:`design_runs` of the
    given items through :func:`diffsusp.batch.run`, padded to ``batch`` items (default: the item count
    rounded up to the device count)."""
    out = B.run(design_runs, (volume_m3, precharge_Pa, connected, road_index), (base, wheels), opts, batch=batch)
    return out["metrics"], out["trace"], out["diverged_step"]


def _jobs(stage: Stage, n_roads: int):
    """(design index, road index) of every trajectory of a stage; road index n_roads is the flat road."""
    roads = list(range(n_roads))
    if stage.flat_road:
        roads.append(n_roads)
    return [(d, r) for d in range(len(stage.designs)) for r in roads]


def _leaves(tree) -> dict:
    return {str(i): np.asarray(a) for i, a in enumerate(jax.tree.leaves(tree))}


def stage_store(stage: Stage, base, wheels, n_roads: int, opts, batch: int, work: str) -> store.ChunkStore:
    """The chunk store of a stage in ``work``: its spec is everything that sets a run's numbers (designs, jobs,
    the base parameters, the roads, the options); its folder is named after the spec, the chunk size and the
    model's sources, so a run with another plan or other model code never meets these chunks."""
    spec = {"stage": stage.name, "designs": [dataclasses.asdict(d) for d in stage.designs],
            "jobs": _jobs(stage, n_roads), "options": repr(opts), "params_sha256": store.data_hash(_leaves(base)),
            "roads_sha256": store.data_hash(_leaves(wheels))}
    plan = store.digest({"spec": spec, "batch": batch, "code": store.code_hash()})[:16]
    folder = os.path.join(work, f"{stage.name}-{plan}")
    return store.ChunkStore(folder, "paper", spec, len(spec["jobs"]), batch, key="--out",
                            remedy=f"delete {folder} (its runs are recomputed)",
                            differs="other designs, roads, parameters or options", plan_hint="--batch")


def run_stage(stage: Stage, base, wheels, n_roads: int, opts, batch: int, work: str,
              log: Callable[[str], None] = print):
    """Run every (design, road) of a stage; returns (jobs, metrics, traces, diverged) as numpy arrays
    with a leading job axis. Every finished chunk is kept in the stage's :func:`stage_store` in ``work``
    (a folder), and chunks already there are loaded instead of run."""
    jobs = _jobs(stage, n_roads)
    calls = B.padded_batch(batch, len(jax.devices()))  # one compiled shape for every chunk
    chunk_store = stage_store(stage, base, wheels, n_roads, opts, batch, work)
    chunks = chunk_store.chunks
    done = chunk_store.done()
    chunk_store.prepare(batch=batch)
    for c, (start, stop) in enumerate(chunks):
        if (start, stop) in done:
            log(f"      chunk {c + 1}/{len(chunks)}: loaded from an earlier run")
            continue
        ds = [stage.designs[d] for d, _ in jobs[start:stop]]
        t0 = time.perf_counter()
        metrics, trace, diverged = run_chunk(base, np.array([d.volume_L * LITRE for d in ds]),
                                             np.array([d.precharge_bar * BAR for d in ds]),
                                             np.array([1.0 if d.connected else 0.0 for d in ds]), wheels,
                                             np.array([r for _, r in jobs[start:stop]], dtype=np.int32), opts, calls)
        flat = {f"m:{k}": v for k, v in metrics.items()}
        flat.update({f"t:{k}": v for k, v in trace.items()})
        flat["diverged_step"] = diverged
        done[(start, stop)] = flat
        chunk_store.write(start, stop, flat)
        log(f"      chunk {c + 1}/{len(chunks)}: {stop - start} runs in {time.perf_counter() - t0:.1f} s")
    cat = chunk_store.concatenate(done)
    metrics = {k[2:]: v for k, v in cat.items() if k.startswith("m:")}
    traces = {k[2:]: v for k, v in cat.items() if k.startswith("t:")}
    return jobs, metrics, traces, cat["diverged_step"]


# ---------------------------------------------------------------------------------------------- CSV files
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


# ----------------------------------------------------------------------------------------------- summary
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


# -------------------------------------------------------------------------------------------------- study
def _static(params, opts, cylinder: int) -> dict:
    """The static pressure and cylinder force of the studied cylinder, and the pressure of every cylinder."""
    from ...core import hydraulics as H
    from ...core import model

    p = np.asarray(model.static_pressure(params, opts), dtype=float)
    return {"pressure_bar": float(p[cylinder]) / BAR, "force_kN": float(p[cylinder] * H.piston_area(params.cylinder)) / 1e3,
            "by_cylinder_bar": dict(zip(cylinder_labels(opts.n_lines), (p / BAR).tolist()))}


def modes(params, opts, connected: bool, min_hz: float = 0.05, max_hz: float = 15.0) -> list:
    """Oscillatory modes of the model linearised at rest (``model.linearise``) between ``min_hz`` and
    ``max_hz``: natural frequency f_n = |lambda| / 2 pi (Hz), damping ratio zeta = -Re(lambda) / |lambda|,
    and the platform motion with the largest share at the suspension points (heave, roll, pitch; "wheel
    hop" where the wheels move more than twice as much), accumulators isolated or connected."""
    from ...setup import config as C

    p = P.replace(params, accumulator__connected=jnp.asarray(1.0 if connected else 0.0))
    J = C.jacobian_at_rest(p, opts)  # the step check's compiled linearisation
    lam, vec = np.linalg.eig(J)
    veh = params.vehicle
    n = opts.n_cylinders
    # mrad -> mm at the outermost suspension points
    half = np.array([1.0, float(veh.track_m) / 2, float(np.max(np.abs(np.asarray(veh.axle_x_m) - veh.cg_x_m)))])
    out = []
    for k in np.argsort(np.abs(lam)):
        lk = lam[k]
        f_n = abs(lk) / (2 * np.pi)
        if lk.imag <= 0 or f_n > max_hz or f_n < min_hz:  # below min_hz: the neutral modes of linked groups
            continue
        platform = np.abs(vec[:3, k]) * half  # scaled state: mm, mrad
        wheel = np.max(np.abs(vec[3:3 + n, k]))
        motion = "wheel hop" if wheel > 2 * np.max(platform) else ("heave", "roll", "pitch")[int(np.argmax(platform))]
        out.append({"natural_frequency_hz": float(f_n), "damping_ratio": float(-lk.real / abs(lk)), "motion": motion})
    return out


def run_study(cfg: dict, study: Study, out: str, log: Callable[[str], None] = print) -> "StudyResult":
    """Run the study for a resolved config, write everything under ``out`` (all or none) and return
    summary.json's content, the figures and the paths written. Finished chunks are kept in ``out/.paper-partial``
    until the outputs are written, so an interrupted run resumes from them."""
    from ...setup import config as C
    from . import plots as paper_plots

    t_start = time.perf_counter()
    labels = cylinder_labels(len(cfg["vehicle"]["axle_x_m"]))
    if study.corner not in labels:
        raise ConfigError("--corner", study.corner, "one of " + ", ".join(labels))
    if cfg["road"]["kind"] != "iso8608" and study.seeds != 1:
        log(f"      note: road.kind = {cfg['road']['kind']} is one road; the spread over roads is not defined")
    changes = {name: float(v) for name, v in (("solver.duration_s", study.duration_s),
                                              ("solver.metrics_from_s", study.metrics_from_s)) if v is not None}
    if changes:
        cfg = C.with_values(cfg, changes)
    stage_list = stages(cfg, study)
    n_stage = len(stage_list) + 2  # building, the stages, writing
    log(f"[1/{n_stage}] building the vehicle and {study.seeds} roads")
    params, opts, _ = C.build(cfg, log=log, variants=step_variants(cfg, study))
    wheels, seeds = road_batch(cfg, study.seeds)
    n_roads = len(seeds) if seeds else 1
    static = _static(params, opts, labels.index(study.corner))
    work = os.path.join(out, WORK)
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
            trows += trace_rows(stage, jobs, traces, n_roads, cylinder_labels(opts.n_lines))
        log(f"      done in {timing[stage.name]:.1f} s ({timing[stage.name] / n_jobs:.2f} s per run incl. compile)")

    log(f"[{n_stage}/{n_stage}] writing {out}{os.sep}")
    with files.Outputs(out) as o:
        labels = cylinder_labels(opts.n_lines)
        written = [o.csv("sweeps.csv", sweep_columns(labels), rows),
                   o.csv("traces.csv", ["stage", "design", "road"] + trace_columns(labels), trows, digits=TRACE_DIGITS)]
        # the figures and the summary from what was written
        sweeps, traces = read_csv(o.path("sweeps.csv")), read_csv(o.path("traces.csv"))
        summary = summarise(sweeps, cfg, study, static)
        summary["modes_at_rest"] = {"off": modes(params, opts, False), "on": modes(params, opts, True)}
        summary.update({
            "study": {**dataclasses.asdict(study), "road_seeds": seeds, "duration_s": opts.duration_s,
                      "dt_s": opts.dt_s, "method": opts.method, "metrics_from_s": opts.metrics_from_s,
                      "stages": {s.name: [d.label for d in s.designs] for s in stage_list}},
            "config": cfg,
            "units": {"pressure": "bar (gauge)", "volume": "L", "height": "mm", "time": "s"},
            "cylinders": list(labels),
        })
        drawn = paper_plots.draw(traces, sweeps, study.corner, cfg, stage_list)
        figures = [o.figure(name, fig, study.dpi) for name, fig in drawn.items()]
        summary["run"] = {"wall_time_s": time.perf_counter() - t_start, "stage_wall_time_s": timing}
        written.append(o.json("summary.json", summary))
    shutil.rmtree(work, ignore_errors=True)
    return StudyResult(summary, drawn, written + figures)


class StudyResult(NamedTuple):
    summary: dict  # the content of summary.json
    figures: dict  # file name -> matplotlib Figure, as saved
    files: list  # the paths written: the tables (sweeps.csv, traces.csv, summary.json), then the figures


# ------------------------------------------------------------------------------------ the linear estimate
LINEAR_METHOD = ("linear estimate: the model linearised at rest, ISO 8608 road spectrum (both tracks, each axle "
                 "line delayed), the orifice statistically linearised, Rice's expected band (docs/model.md)")
LINEAR_FILES = ("linear_sweeps.csv", "linear_summary.json", "linear_sweeps.png")
_LINEAR_PER_CYLINDER = ("pressure_band_bar", "pressure_rms_bar", "impact_pressure_bar", "peak_pressure_bar",
                        "min_pressure_bar", "empty_time_s")
_LINEAR_SCALAR = ("height_change_mm", "wk_rms_accel_mps2")


def linear_columns(labels) -> list:
    return (["stage", "design", "volume_L", "precharge_bar", "accumulator"]
            + [f"{k}_{c}" for k in _LINEAR_PER_CYLINDER for c in labels] + list(_LINEAR_SCALAR))


def linear_sweeps(cfg: dict, study: Study) -> tuple:
    """Every design of the study's stages on the linear estimate (one compiled call, the designs one after
    another so that no LAPACK call is batched: docs/model.md, "Linear analysis"; no roads, no time stepping): (rows, seconds of the evaluation after compilation, seconds of the compilation)."""
    from ...setup import config as C
    from ...core import linear as L

    params, opts = C.to_params(cfg), C.to_options(cfg, dt_s=REFERENCE_DT_S)  # the estimate has no step
    spectrum = C.road_spectrum(cfg)
    designs = [(stage, d) for stage in stages(cfg, study) for d in stage.designs]
    v = jnp.asarray([d.volume_L * LITRE for _, d in designs])
    p = jnp.asarray([d.precharge_bar * BAR for _, d in designs])
    on = jnp.asarray([1.0 if d.connected else 0.0 for _, d in designs])

    def one(v, p, on):
        q = P.replace(params, accumulator__volume_m3=v, accumulator__precharge_Pa=p, accumulator__connected=on)
        return L.estimate(q, opts, spectrum)

    t0 = time.perf_counter()
    fn = jax.jit(lambda *a: jax.lax.map(lambda x: one(*x), a)).lower(v, p, on).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    est = jax.tree.map(np.asarray, fn(v, p, on))
    eval_s = time.perf_counter() - t0
    labels = cylinder_labels(opts.n_lines)
    rows = []
    for i, (stage, d) in enumerate(designs):
        row = [stage.name, d.label, d.volume_L, d.precharge_bar, "on" if d.connected else "off"]
        row += [float(est[k][i][j]) for k in _LINEAR_PER_CYLINDER for j in range(len(labels))]
        row += [float(est[k][i]) for k in _LINEAR_SCALAR]
        rows.append(row)
    return rows, eval_s, compile_s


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


def run_linear(cfg: dict, study: Study, out: str, log: Callable[[str], None] = print) -> "StudyResult":
    """The study's sweeps on the linear estimate, written under ``out`` (linear_sweeps.csv,
    linear_summary.json, linear_sweeps.png; all or none), labelled as such."""
    from . import plots as paper_plots

    if study.corner not in cylinder_labels(len(cfg["vehicle"]["axle_x_m"])):
        raise ConfigError("--cylinder", study.corner, "one of " + ", ".join(cylinder_labels(len(cfg["vehicle"]["axle_x_m"]))))
    log("[linear] the sweeps on the linear estimate (road spectrum, no time stepping)")
    rows, eval_s, compile_s = linear_sweeps(cfg, study)
    log(f"      {len(rows)} designs in {eval_s:.2f} s after {compile_s:.1f} s of compilation")
    labels = cylinder_labels(len(cfg["vehicle"]["axle_x_m"]))
    with files.Outputs(out) as o:
        written = [o.csv("linear_sweeps.csv", linear_columns(labels), rows)]
        table = read_csv(o.path("linear_sweeps.csv"))
        summary = linear_summary(table, cfg, study, eval_s, compile_s)
        fig = paper_plots.plot_linear_sweeps(table, study.corner, cfg)
        written.append(o.json("linear_summary.json", summary))
        written.append(o.figure("linear_sweeps.png", fig, study.dpi))
    return StudyResult(summary, {"linear_sweeps.png": fig}, written)
