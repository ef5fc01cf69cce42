"""Monte-Carlo road studies: many random ISO 8608 roads per case, batched, sharded, resumable, with statistics.

A study is a grid of *cases*, design x road class x speed, each run on the same ``n_roads`` random roads
(``diffsusp montecarlo``, :mod:`diffsusp.cli.montecarlo`). Its config section ``[montecarlo]`` is
:data:`SECTION`, read with the other sections by :func:`diffsusp.config.load_config`; :func:`load` turns the
resolved config into a :class:`Study`. Every simulation is the ordinary :func:`diffsusp.simulate.simulate` of
the configured vehicle; this module only organises many of them. The figures are in
:mod:`diffsusp.montecarlo_plots`.

Roads and seeds
    Road ``r`` (0-based) of every case is drawn from the key ``fold_in(PRNGKey(seed), r)``: the key depends
    on the base seed and the road's index only, never on the chunk, the batch or the device that computes it,
    so the same seeds give the same numbers whatever the chunk size or device count. All cases share the
    roads (common random numbers): road ``r`` of class C is road ``r`` of class B scaled by
    ``sqrt(Gd_C / Gd_B) = 2`` (the class enters only as the amplitude ``Gd(n0)``, the paper's Sec. 2 / ISO 8608),
    and every speed and design drives over the same profile. Each case's statistics are those of independent
    roads; differences between cases are paired, so they are far less noisy than the per-case intervals
    suggest. Roads are generated for the longest distance any case travels (the FFT grid is set by the
    lowest wavenumber, ``4 / n_min``, not by the length, so a road does not change with the speed).

Work units
    The (case, road) pairs are numbered road-major, ``item = road * n_cases + case``, and cut into chunks of
    ``chunk_size`` items (the last one shorter). One chunk is one call of :func:`diffsusp.batch.run` on
    :class:`RoadProgram`: each device draws its share of the roads from their keys and runs ``simulate`` on
    them as one native batch (per-item roads and design parameters), the items split over a one-axis mesh
    of all devices (``jax.devices()``; the chunk is padded to a multiple of the device count, the padding
    computed and dropped). It runs unchanged on one CPU, on several GPUs, and on several hosts.

Chunk files and ``--resume``
    Each finished chunk is written atomically to ``DIR/chunks/chunk_<start>-<stop>.npz``
    (:class:`diffsusp.store.ChunkStore`), so a killed run leaves only whole chunks. Each file holds its item
    range, the SHA-256 of the study specification (config, designs, cases, seed, kept metrics, road length:
    everything that sets a road's numbers, not chunk size nor road count), the SHA-256 of the model's
    source code, and the SHA-256 of its own arrays. ``--resume`` reuses a chunk only when all of these
    match; a corrupt, truncated, foreign (other study), stale (other model code) or misaligned (other
    chunk size) file stops the run with one line naming it: nothing is silently used or overwritten.

Statistics (per case, per metric; a per-cylinder metric is reduced to its worst cylinder, the max over all
the cylinders, the min for ``min_pressure_bar``)
    mean, standard deviation (n - 1), the 95% interval of the mean ``mean +/- z s / sqrt(n)``, percentiles
    5/50/95/99 (linear interpolation), and for each criterion ``metric > threshold`` (or ``<``) the
    exceedance probability ``k / n`` with its Wilson score interval (Wilson 1927)::

        (k + z^2/2) / (n + z^2)  +/-  z sqrt(n) / (n + z^2) * sqrt(p (1 - p) + z^2 / (4 n)),   z = 1.95996

    which, unlike the normal interval, stays inside [0, 1] and keeps its coverage near 95% for small k.
    Roads needed for a stated precision: the smallest n whose Wilson half-width at the observed p is at most
    ``precision_probability`` (about ``z^2 p (1 - p) / h^2``), and ``(z s / (rel |mean|))^2`` for the mean
    to within ``precision_mean_rel`` of itself.

Outputs in DIR: ``roads.csv`` (one row per case and road, per-corner and worst values, units in the column
names), ``roads.npz`` (the same as arrays (case, road[, corner])), ``stats.json`` (the statistics and the
resolved config; identical for a resumed and an uninterrupted run), ``run.json`` (devices, wall times,
throughput of this session), figures ``hist_<metric>.png`` (histograms per case), ``exceedance.png``,
``speed.png`` (metrics against speed with 95% bands), ``speed_exceedance.png`` (probabilities against speed
with Wilson bands), all written together when every chunk is done, or none; and ``plan.json`` (the
specification the chunks are checked against).

Several hosts
    Start one process per host, each with the same command line and the same DIR on a shared file system,
    and call ``jax.distributed.initialize(coordinator_address, num_processes, process_id)`` before anything
    is computed. ``diffsusp montecarlo --distributed`` does it with ``--coordinator HOST:PORT``,
    ``--num-processes N`` and ``--process-id I``, each defaulting to ``JAX_COORDINATOR_ADDRESS``,
    ``JAX_NUM_PROCESSES`` or ``JAX_PROCESS_ID`` (JAX itself reads only the first); what neither gives is left
    to JAX's cluster detection, which reads SLURM's variables under ``srun`` (one task per node)::

        # on each of the N hosts (process id i = 0..N-1)
        diffsusp montecarlo --distributed --coordinator host0:1234 --num-processes N --process-id i \\
            --config study.toml --out /shared/mc
        # under SLURM
        srun --nodes=N --ntasks-per-node=1 diffsusp montecarlo --distributed --config study.toml --out /shared/mc

    ``jax.devices()`` then lists every device of every host, the mesh spans them all, each process feeds
    its own devices' share of a chunk (``jax.make_array_from_callback``), the results are gathered
    (``multihost_utils.process_allgather``), and process 0 alone writes files; which chunks are done is
    decided by process 0 and broadcast, so the hosts never disagree. Tested with two processes on one
    machine (tests/test_distributed.py); several hosts and SLURM are untested.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import re
import sys
import time
from typing import Any, Optional, Sequence

import numpy as np

from ...io import batch as B
from ...setup import budget
from ...setup import config as C
from ...io import files
from ...io import report
from ...setup import schema
from ... import units as U
from ...errors import ConfigError
from .estimators import CONFIDENCE, Z95, describe, roads_for_probability, wilson_interval
from ...core.params import cylinder_labels
from ...io.store import ChunkStore, chunk_format, code_hash, digest, is_writer

FALLBACK_FOR = {"rk4": "rosenbrock", "rosenbrock": "rosenbrock-dense"}  # the next more robust method
CHUNK_FORMAT = chunk_format("montecarlo")  # "diffsusp-montecarlo-chunk/1": existing studies resume
STATS_FORMAT = "diffsusp-montecarlo-stats/1"

# name -> (per corner, worst-cylinder reduction, label) of the hard metrics of diffsusp.metrics.finish
METRICS = {
    "peak_pressure_bar": (True, "max", "peak pressure"),
    "impact_pressure_bar": (True, "max", "impact pressure"),
    "pressure_band_bar": (True, "max", "pressure band"),
    "min_pressure_bar": (True, "min", "minimum pressure"),
    "static_pressure_bar": (True, "max", "static pressure"),
    "height_change_mm": (False, "max", "platform height change"),
    "suspension_travel_mm": (True, "max", "suspension travel"),
    "wk_rms_accel_mps2": (False, "max", "Wk-weighted RMS acceleration"),
    "dynamic_tyre_load": (True, "max", "dynamic tyre load coefficient"),
    "empty_time_s": (True, "max", "time with an empty accumulator"),
}


def _quantity(name: str) -> str:
    """A metric's name without its unit suffix (:data:`diffsusp.files.UNIT_SUFFIXES`)."""
    suffix = next((s for s, _ in files.UNIT_SUFFIXES if name.endswith(s)), "")
    return name[: len(name) - len(suffix)]


# --------------------------------------------------------------------------------------- [montecarlo] keys
@dataclasses.dataclass(frozen=True)
class Criterion:
    """``metric > threshold`` (or ``<``, ``>=``, ``<=``) on the worst cylinder's value, in the metric's unit."""

    metric: str
    op: str
    threshold: float

    @property
    def text(self) -> str:
        return f"{self.metric} {self.op} {self.threshold:g}"

    def exceeds(self, x):
        x = np.asarray(x, dtype=float)
        return {">": x > self.threshold, ">=": x >= self.threshold, "<": x < self.threshold,
                "<=": x <= self.threshold}[self.op]


_CRITERION = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(>=|<=|>|<)\s*([-+]?[0-9.]+(?:[eE][-+]?[0-9]+)?)\s*$")
_DESIGN_SECTIONS = ("vehicle", "linkage", "cylinder", "oil", "accumulator", "impact")
_DESIGNS_ALLOWED = ('a non-empty list of tables {name = "...", "section.key" = value, ...} with distinct names and '
                    "keys of the vehicle, linkage, cylinder, oil, accumulator or impact sections")
_CRITERIA_ALLOWED = 'a list of "metric > value" or "metric < value" strings (value in the metric\'s unit)'


def _parse_classes(v, k):
    classes = [v] if isinstance(v, str) else v
    if not (isinstance(classes, list) and classes and all(isinstance(c, str) for c in classes)):
        raise ConfigError(k.name, v, k.allowed)
    classes = [c.strip().upper() for c in classes]
    if any(c not in C.ROAD_CLASSES for c in classes) or len(set(classes)) != len(classes):
        raise ConfigError(k.name, v, k.allowed)
    return classes


def _parse_speeds(v, k):
    speeds = [v] if schema.is_number(v) else v
    if not (isinstance(speeds, list) and speeds
            and all(schema.is_number(x) and math.isfinite(x) and x > 0 for x in speeds)
            and len(set(float(x) for x in speeds)) == len(speeds)):
        raise ConfigError(k.name, v, k.allowed)
    for x in speeds:
        schema.check_bound(k, x, shown=v)
    return [float(x) for x in speeds]


def _parse_metrics(v, k):
    if not (isinstance(v, list) and v and all(isinstance(m, str) for m in v)):
        raise ConfigError(k.name, v, k.allowed)
    for m in v:
        if m not in METRICS:
            close = difflib.get_close_matches(m, list(METRICS), n=1)
            raise ConfigError(k.name, m, (f"did you mean {close[0]}? " if close else "") + k.allowed)
    if len(set(v)) != len(v):
        raise ConfigError(k.name, v, "each metric once")
    return list(v)


def _parse_criteria(v, k):
    """The criteria as their normalised texts ("impact_pressure_bar > 20"); errors name ``criteria[i]``."""
    if not (isinstance(v, list) and all(isinstance(c, str) for c in v)):
        raise ConfigError(k.name, v, k.allowed)
    parsed = []
    for i, text in enumerate(v):
        c = parse_criterion(text, f"{k.name}[{i}]")
        if c.text in (p.text for p in parsed):
            raise ConfigError(f"{k.name}[{i}]", text, "each criterion once")
        parsed.append(c)
    return [c.text for c in parsed]


def _flatten(table: dict, where: str) -> dict:
    """{"accumulator": {"volume_L": 1}} or {"accumulator.volume_L": 1} -> {"accumulator.volume_L": 1}."""
    out = {}
    for k, v in table.items():
        if k == "name":
            continue
        if isinstance(v, dict):
            for k2, v2 in v.items():
                if isinstance(v2, dict):
                    raise ConfigError(f"{where}.{k}.{k2}", v2, "a value, not a table")
                out[f"{k}.{k2}"] = v2
        else:
            out[k] = v
    return out


def _parse_designs(designs, where: str) -> list:
    """[{"name": str, "set": {"section.key": value}}], names distinct, keys of the numeric sections."""
    if isinstance(designs, dict):
        designs = [designs]
    if not (isinstance(designs, list) and designs and all(isinstance(d, dict) for d in designs)):
        raise ConfigError(where, designs, _DESIGNS_ALLOWED)
    out, names = [], set()
    for i, d in enumerate(designs):
        at = f"{where}[{i}]"
        name = d.get("name", f"design {i + 1}")
        if not (isinstance(name, str) and name.strip()):
            raise ConfigError(f"{at}.name", name, "a non-empty string")
        if name in names:
            raise ConfigError(f"{at}.name", name, "a name not used by another design")
        names.add(name)
        changes = _flatten(d, at)
        for k in changes:
            parts = k.split(".")
            if len(parts) != 2:
                raise ConfigError(f"{at}.{k}", changes[k], 'a key "section.key", e.g. "accumulator.volume_L"')
            if parts[0] not in _DESIGN_SECTIONS:
                raise ConfigError(f"{at}.{k}", changes[k],
                                  f"a key of the sections {', '.join(_DESIGN_SECTIONS)} (road and solver keys are "
                                  "shared by all cases: set them in their own sections or in montecarlo.classes/"
                                  "speeds_kmh)")
        out.append({"name": name, "set": changes})
    return out


def _check(mc: dict, cfg: dict) -> dict:
    """The rules between the keys and with the core config; the designs parsed (their default included)."""
    # classes and speeds default to the core road's single value
    for k in ("classes", "speeds_kmh"):
        if not isinstance(mc[k], list):
            mc[k] = [mc[k]]
    # a criterion's metric is kept even if montecarlo.metrics does not list it
    mc["metrics"] = mc["metrics"] + [c.metric for c in map(parse_criterion, mc["criteria"])
                                     if c.metric not in mc["metrics"]]
    fb = mc["fallback_method"]
    if fb == cfg["solver"]["method"]:
        raise ConfigError("montecarlo.fallback_method", fb, f"a method other than solver.method = {fb!r}, or \"\"")
    mc["designs"] = _parse_designs(mc["designs"], "montecarlo.designs")
    return mc


def _mc(key, kind, default, unit, allowed, description, ok=None, parse=None, default_from=""):
    return schema.Key("montecarlo", key, kind, default, unit, allowed, description, ok, parse=parse,
                      default_from=default_from)


# (bound, plausible) of each number (diffsusp.schema): a speed as road.speed_kmh; counts within what the memory
# and time budgets (diffsusp.budget) then size.
LIMITS = {
    "montecarlo.n_roads": ((1, 10**9), (1, 10**6)),
    "montecarlo.chunk_size": ((1, 10**6), (1, 65536)),
    "montecarlo.seed": C.LIMITS["road.seed"],
    "montecarlo.speeds_kmh": C.LIMITS["road.speed_kmh"],
    "montecarlo.precision_probability": ((0.0, 0.5), (1e-4, 0.1)),
    "montecarlo.precision_mean_rel": ((0.0, 1.0), (1e-4, 0.2)),
}
SECTION = schema.Section("montecarlo", "Monte-Carlo road study: cases design x road class x speed, many random "
                         "ISO 8608 roads each", schema.with_limits((
    _mc("n_roads", "int", 100, "-", "an integer >= 1", "random roads per case", lambda v: v >= 1),
    _mc("chunk_size", "int", 64, "-", "an integer >= 1", "simulations per chunk (one sharded call; one chunk file)",
        lambda v: v >= 1),
    _mc("seed", "int", None, "-", "an integer in [0, 2^32)",
        "base random seed: road r of every case uses fold_in(PRNGKey(seed), r)", lambda v: 0 <= v < 2**32,
        default_from="road.seed"),
    _mc("classes", "any", None, "-", "a non-empty list of ISO 8608 classes A..H, each once",
        "road classes; default [road.class]", parse=_parse_classes, default_from="road.class"),
    _mc("speeds_kmh", "any", None, "km/h", "a non-empty list of distinct speeds > 0 (km/h)",
        "speeds; default [road.speed_kmh]", parse=_parse_speeds, default_from="road.speed_kmh"),
    _mc("designs", "any", [{"name": "as configured"}], "-", _DESIGNS_ALLOWED,
        "designs: config overrides applied on top of the configured vehicle"),
    _mc("metrics", "any", ["peak_pressure_bar", "impact_pressure_bar", "pressure_band_bar", "height_change_mm"], "-",
        "a non-empty list of metric names: " + ", ".join(METRICS), "metrics kept per road", parse=_parse_metrics),
    _mc("criteria", "any", ["impact_pressure_bar > 20", "height_change_mm > 50"], "-", _CRITERIA_ALLOWED,
        "exceedance criteria (the paper's: impact pressure <= 20 bar, height change < 50 mm)",
        parse=_parse_criteria),
    _mc("precision_probability", "float", 0.01, "-", "in (0, 0.5]",
        "wanted half-width of the 95% interval of each exceedance probability", lambda v: 0 < v <= 0.5),
    _mc("precision_mean_rel", "float", 0.01, "-", "in (0, 1)",
        "wanted half-width of the 95% interval of each mean, relative to the mean", lambda v: 0 < v < 1),
    _mc("fallback_method", "str", "", "-", "one of " + ", ".join(C.METHODS) + ', or "" (none)',
        "integrator that recomputes the roads on which solver.method diverged (e.g. rosenbrock behind rk4); "
        "without one, diverged roads are excluded from the statistics", lambda v: v == "" or v in C.METHODS),
    _mc("figures", "bool", True, "-", "true or false", "write the PNG figures"),
), LIMITS), command="montecarlo", check=_check)


@dataclasses.dataclass(frozen=True)
class Case:
    design: str
    road_class: str
    speed_kmh: float

    @property
    def label(self) -> str:
        return f"{self.design}, class {self.road_class}, {self.speed_kmh:g} km/h"


@dataclasses.dataclass(frozen=True, eq=False)
class Study:
    """A resolved study: what to simulate (cases, roads, SI parameters) and how it is checked and chunked."""

    cfg: dict  # resolved vehicle config (engineering units)
    mc: dict  # resolved [montecarlo] section
    cases: tuple  # of Case; item = road * n_cases + case
    params: Any  # Params pytree, leaves stacked over designs (numpy, SI)
    design_of_case: np.ndarray
    gd_of_case: np.ndarray  # ISO 8608 Gd(n0), m^3
    speed_of_case: np.ndarray  # m/s
    opts: Any  # Options (static)
    fallback_opts: Any  # Options with montecarlo.fallback_method, or None
    road_length_m: float
    spec: dict  # everything that sets a road's numbers (the chunks' specification)
    step: Any = None  # the StepChoice of solver.dt_s = "auto", None for a given step

    @property
    def n_cases(self) -> int:
        return len(self.cases)

    @property
    def n_roads(self) -> int:
        return self.mc["n_roads"]

    @property
    def n_items(self) -> int:
        return self.n_roads * self.n_cases

    @property
    def metrics(self) -> tuple:
        return tuple(self.mc["metrics"])

    @property
    def kept(self) -> tuple:
        """The metrics every road keeps: the study's, and those of the range-of-validity checks."""
        return self.metrics + tuple(m for m in report.VALIDITY_METRICS if m not in self.metrics)

    @property
    def arrays(self) -> tuple:
        """The arrays of every chunk and of the results: the kept metrics, diverged_step and fallback."""
        return self.kept + ("diverged_step", "fallback")

    @property
    def criteria(self) -> tuple:
        return tuple(parse_criterion(t) for t in self.mc["criteria"])

    @property
    def spec_hash(self) -> str:
        return digest(self.spec)

    @property
    def code_hash(self) -> str:
        return code_hash()


def parse_criterion(text: str, key: str = "montecarlo.criteria") -> Criterion:
    """The criterion of a text such as "impact_pressure_bar > 20"; ConfigError naming ``key`` otherwise."""
    m = _CRITERION.match(text)
    if not m:
        raise ConfigError(key, text, _CRITERIA_ALLOWED + ', e.g. "impact_pressure_bar > 20"')
    if m.group(1) not in METRICS:
        raise ConfigError(key, text, "a metric among: " + ", ".join(METRICS))
    return Criterion(m.group(1), m.group(2), float(m.group(3)))


def size(cfg: dict, mc: dict):
    """The study's size (:func:`diffsusp.budget.size`): every case's roads, a chunk in memory at once."""
    n_cases = len(mc["designs"]) * len(mc["classes"]) * len(mc["speeds_kmh"])
    return budget.size(cfg, runs=mc["n_roads"] * n_cases, batch=mc["chunk_size"], trace=False,
                       speed_kmh=max(mc["speeds_kmh"]), speed_key="montecarlo.speeds_kmh",
                       runs_key="montecarlo.n_roads", batch_key="montecarlo.chunk_size")


def _design_config(cfg: dict, design: dict, where: str) -> dict:
    """The config of one design: its values on top of the study's config, checked as the loader checks them."""
    try:
        return C.with_values(cfg, design["set"])
    except ConfigError as e:
        raise ConfigError(f"{where}.{e.key}" if e.key.count(".") == 1 else where, e.value, e.allowed) from None


def load(path=None, overrides: Sequence[str] = (), warn=C.warn, log=None, yes: bool = True) -> Study:
    """The study of a TOML file and ``section.key=value`` overrides (``montecarlo.*`` ones included).

    Validates everything before anything runs (ConfigError naming the key): every section with the
    package's config loader (``[montecarlo]`` is :data:`SECTION`), every design's overrides (errors name
    ``montecarlo.designs[i].section.key``), the size (``yes``: a long run is allowed), and the time step of
    every design against the stability limit; then chooses an "auto" step (its trials through ``log``).
    """
    import jax

    from ...core import model
    from ...core import road as R

    cfg = C.load_config(path, overrides, sections=(SECTION,))
    mc = cfg.pop(SECTION.name)
    if cfg["road"]["kind"] != "iso8608":
        raise ConfigError("road.kind", cfg["road"]["kind"],
                          '"iso8608": a Monte-Carlo study draws random ISO 8608 roads')

    budget.check({**cfg, SECTION.name: mc}, size(cfg, mc), yes=yes)  # before any road or compilation (the step's pilot)
    designs = [_design_config(cfg, d, f"montecarlo.designs[{i}]") for i, d in enumerate(mc["designs"])]
    auto = cfg["solver"]["dt_s"] == C.AUTO  # the step is chosen once every design has passed its checks
    opts = dataclasses.replace(C.to_options(cfg, dt_s=1e-3 if auto else None), save_every=0)
    fallback = dataclasses.replace(opts, method=mc["fallback_method"]) if mc["fallback_method"] else None
    params, resolved = [], []
    pending = C.implausible({**cfg, SECTION.name: mc})  # printed once every design has passed its checks
    for d, dcfg in zip(mc["designs"], designs):
        pending += [f"design {d['name']!r}: {text}" for text in C.implausible(dcfg) if text not in pending]
        p = C.to_params(dcfg)
        for o in (opts, fallback) if fallback else (opts,):
            try:
                C.unstable_check(p, o) if auto else C.step_check(p, o, pending.append)
            except ConfigError as e:
                raise ConfigError(e.key, e.value, f"{e.allowed} (design {d['name']!r}, method {o.method})") from None
        group_bar = np.asarray(model.statics(p, opts).group_pressure, dtype=float) / U.BAR
        acc = dcfg["accumulator"]
        precharge = np.broadcast_to(np.asarray(acc["precharge_bar"], dtype=float), group_bar.shape)
        if acc["connected"] and np.any(precharge >= group_bar):
            pending.append(f"design {d['name']!r}: accumulator.precharge_bar = {acc['precharge_bar']} bar is not "
                           f"below the static cylinder pressure {np.round(group_bar, 1).tolist()} bar of every group: "
                           "those accumulators stay empty at rest")
        imp = dcfg["impact"]
        if "impact_pressure_bar" in mc["metrics"] and (imp["force_N"] == 0 or imp["time_s"] >= opts.duration_s):
            pending.append(f"design {d['name']!r}: no impact within the run (impact.force_N = {imp['force_N']:g} N "
                           f"at impact.time_s = {imp['time_s']:g} s, solver.duration_s = {opts.duration_s:g} s): "
                           "impact_pressure_bar is 0")
        params.append(jax.tree.map(lambda a: np.asarray(a, dtype=float), p))
        resolved.append({k: dcfg[k.split(".")[0]][k.split(".")[1]] for k in d["set"]})

    # An "auto" step: every design on the roughest class at the fastest speed, whose roads excite the fastest content.
    worst = {"road.class": max(mc["classes"], key=R.class_roughness), "road.speed_kmh": float(max(mc["speeds_kmh"]))}
    choice = C.step_choice(cfg, [C.with_values(d, worst) for d in designs], log)  # None for a given step
    if choice:
        opts, fallback = (o and dataclasses.replace(o, dt_s=choice.dt_s) for o in (opts, fallback))
        pending += [text] if (text := C.unmet_tolerance(choice)) else []
        for p in params if fallback else ():  # the fallback method runs at the same step: stable there too
            C.step_check(p, fallback, pending.append, chosen=True)
    for text in pending:
        warn(text)
    cases = tuple(Case(d["name"], c, v) for d in mc["designs"] for c in mc["classes"] for v in mc["speeds_kmh"])
    names = [d["name"] for d in mc["designs"]]
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *params)
    length = R.road_length_m(opts.duration_s, max(mc["speeds_kmh"]) * U.KMH)
    spec = {
        "format": CHUNK_FORMAT,
        "config": cfg,
        "designs": [{"name": d["name"], "set": r} for d, r in zip(mc["designs"], resolved)],
        "cases": [dataclasses.asdict(c) for c in cases],
        "seed": mc["seed"],
        "metrics": list(mc["metrics"]),
        "metrics_from_s": cfg["solver"]["metrics_from_s"],
        "dt_s": opts.dt_s,
        "fallback_method": mc["fallback_method"],
        "road_length_m": length,
        "road_ds_m": C.ROAD_DS_M,
        "key_derivation": "fold_in(PRNGKey(seed), road)",
    }
    return Study(
        cfg=cfg, mc=mc, cases=cases, params=stacked,
        design_of_case=np.array([names.index(c.design) for c in cases], dtype=np.int32),
        gd_of_case=np.array([R.class_roughness(c.road_class) for c in cases]),
        speed_of_case=np.array([c.speed_kmh * U.KMH for c in cases]),
        opts=opts, fallback_opts=fallback, road_length_m=length, spec=spec, step=choice,
    )


# ------------------------------------------------------------------------------------- batched computation
@dataclasses.dataclass(frozen=True)
class RoadProgram:
    """One device's share of a chunk (the local program of :func:`diffsusp.batch.run`): its roads drawn from
    their keys, its designs taken from the stacked ones, and ``simulate`` on them as one native batch.

    Its fields are the study's static road settings and kept metrics; equal instances are equal programs,
    so every chunk (and every study with the same structure) reuses one compilation.
    """

    road_length_m: float
    ds_m: float
    n_min_per_m: float
    n_max_per_m: float
    metrics: tuple

    def road(self, road_idx, case, key, gd, speed):
        import jax

        from ...core import road as R

        return R.iso8608_road(jax.random.fold_in(key, road_idx), length_m=self.road_length_m,
                              speed_mps=speed[case], ds_m=self.ds_m, n_min_per_m=self.n_min_per_m,
                              n_max_per_m=self.n_max_per_m, gd_n0_m3=gd[case])

    def __call__(self, opts, road_idx, case, key, gd, speed, design_of_case, params) -> dict:
        import jax

        from ...core.simulate import simulate

        wheels = jax.vmap(self.road, in_axes=(0, 0, None, None, None))(road_idx, case, key, gd, speed)
        p = B.take(params, design_of_case[case])  # per-item design: (items,) leaves
        res = simulate(p, wheels, opts)  # one native batch (trajectories on the trailing axis of the state)
        out = {m: res.metrics[m] for m in self.metrics}
        out["diverged_step"] = res.diverged_step
        return out


def diagnose_item(study: Study, item: int):
    """Simulate one item alone and raise the SimulationError of :func:`diffsusp.simulate.check`: when, which
    state, the cause and the advice that fits it (for a study in which every road diverged)."""
    import jax

    from ...core.simulate import SimulationError, check, simulate

    case, road_idx = item % study.n_cases, item // study.n_cases
    key = np.asarray(jax.random.PRNGKey(study.mc["seed"]))
    wheel = road_program(study).road(road_idx, case, key, study.gd_of_case, study.speed_of_case)
    params = B.take(study.params, study.design_of_case[case])
    result = simulate(params, wheel, study.opts)
    c = study.cases[case]
    try:
        check(result, study.opts, params, wheel)
    except SimulationError as e:
        raise SimulationError(f"no road gave a result: all {study.n_items} simulations diverged with "
                              f"{study.opts.method}" + (f" and {study.mc['fallback_method']}" if study.fallback_opts
                                                        else "") + f"; road {road_idx} of {c.label}: {e}") from None
    raise SimulationError(f"no road gave a result: all {study.n_items} simulations diverged with {study.opts.method}, "
                          f"though road {road_idx} of {c.label} alone did not: report this")


def road_program(study: Study) -> RoadProgram:
    road = study.cfg["road"]
    return RoadProgram(study.road_length_m, C.ROAD_DS_M, road["n_min_per_m"], road["n_max_per_m"], study.kept)


def compute_items(study: Study, items, batch: Optional[int] = None) -> dict:
    """Metrics of the given global items (1-D ints), in one call padded to ``batch`` items.

    Items on which ``solver.method`` diverged are recomputed with ``montecarlo.fallback_method`` if one is
    set (a second, smaller call). Returns {metric: (n,) or (n, 4), "diverged_step": (n,) (-1: finite),
    "fallback": (n,) 1 where the fallback method gave the numbers}, numpy, in the metrics' units.
    """
    import jax

    items = np.asarray(items, dtype=np.int64)
    road_idx = (items // study.n_cases).astype(np.int32)
    case = (items % study.n_cases).astype(np.int32)
    key = np.asarray(jax.random.PRNGKey(study.mc["seed"]))  # raw uint32 key data, the same on every host
    shared = (key, study.gd_of_case, study.speed_of_case, study.design_of_case, study.params)
    return B.run(road_program(study), (road_idx, case), shared, study.opts, fallback_opts=study.fallback_opts,
                 batch=batch)


# ------------------------------------------------------------------------------------------- chunk files
def chunk_store(study: Study, out_dir: str) -> ChunkStore:
    """The study's chunk files in ``out_dir/chunks`` and its ``out_dir/plan.json``, checked against its spec."""
    return ChunkStore(out_dir, SECTION.name, study.spec, study.n_items, study.mc["chunk_size"],
                      names=study.arrays,
                      remedy="delete it (its roads are recomputed) or choose another --out",
                      differs="different config, designs, cases, seed, metrics or road length",
                      plan_hint=f"montecarlo.chunk_size = {study.mc['chunk_size']} or montecarlo.n_roads = "
                                f"{study.n_roads}")


# ------------------------------------------------------------------------------------------------ progress
def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else (f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s")


class Progress:
    """A progress bar with roads per second and the estimated time to finish (stderr).

    The rate counts only simulations run in this session, and from the end of the first chunk on (the first
    includes the compilation); on a terminal the bar redraws in place, otherwise a line at most every 10 s.
    """

    def __init__(self, total: int, done: int, stream=None, width: int = 24):
        self.total, self.done, self.width = total, done, width
        self.stream = sys.stderr if stream is None else stream
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()
        self.t_first, self.n_first, self.last = None, 0, -math.inf

    def rate(self) -> float:
        now = time.perf_counter()
        if self.t_first is not None and self.done > self.n_first and now > self.t_first:
            return (self.done - self.n_first) / (now - self.t_first)
        return math.nan

    def update(self, n_new: int, chunks_text: str):
        self.done += n_new
        now = time.perf_counter()
        first = self.t_first is None
        if first:
            self.t_first, self.n_first = now, self.done
            rate = n_new / max(now - self.t0, 1e-9)  # includes compilation
        else:
            rate = self.rate()
        frac = self.done / max(self.total, 1)
        bar = "#" * int(round(frac * self.width))
        eta = (self.total - self.done) / rate if rate > 0 else math.inf
        line = (f"  [{bar:<{self.width}}] {100 * frac:5.1f}%  {chunks_text}  {self.done}/{self.total} roads  "
                f"{rate:.2f} roads/s{' (incl. compile)' if first else ''}  ETA {_clock(eta)}")
        finished = self.done >= self.total
        if self.tty:
            self.stream.write("\r" + line + ("\n" if finished else ""))
        elif first or finished or now - self.last >= 10.0:
            self.stream.write(line + "\n")
            self.last = now
        self.stream.flush()


# --------------------------------------------------------------------------------------------- running it
@dataclasses.dataclass
class Outcome:
    complete: bool
    results: Optional[dict]  # {metric: (n_cases, n_roads[, 4])}, "diverged_step": (n_cases, n_roads)
    stats: Optional[dict]
    computed_chunks: int
    reused_chunks: int
    run: dict


def run(study: Study, out_dir: str, *, resume: bool = False, max_chunks: Optional[int] = None, stream=None,
        log=None) -> Outcome:
    """Run (or continue) the study into ``out_dir``; writes the outputs when every chunk is done.

    resume: reuse the chunk files already in ``out_dir/chunks`` (each checked; any bad file raises
    ConfigError); without it a folder holding chunk files is refused. max_chunks: compute at most this many
    chunks in this session, then return (``Outcome.complete`` False; continue with ``resume=True``).
    """
    import jax

    log = (lambda text: print(text, flush=True)) if log is None else log
    t_start = time.perf_counter()
    store = chunk_store(study, out_dir)
    chunks = store.chunks
    reused = store.done(resume)
    todo = store.todo(reused)
    devices = jax.devices()
    batch = B.padded_batch(study.mc["chunk_size"], len(devices))
    store.prepare(montecarlo=study.mc)
    log(f"montecarlo: {study.n_cases} case(s) x {study.n_roads} road(s) = {study.n_items} simulations of "
        f"{study.opts.duration_s:g} s ({study.opts.method}, dt {study.opts.dt_s:g} s); {len(chunks)} chunk(s) of "
        f"{study.mc['chunk_size']}, {len(reused)} already done; {len(devices)} device(s) "
        f"({devices[0].platform}), {batch // len(devices)} simulation(s) per device per call")

    progress = Progress(study.n_items, sum(b - a for a, b in reused), stream)
    computed, new = 0, {}
    t_compute = time.perf_counter()
    for start, stop in todo:
        if max_chunks is not None and computed >= max_chunks:
            break
        arrays = compute_items(study, np.arange(start, stop), batch)
        store.write(start, stop, arrays)
        new[(start, stop)] = arrays
        computed += 1
        progress.update(stop - start, f"{len(reused) + computed}/{len(chunks)} chunks")
    compute_s = time.perf_counter() - t_compute
    run_info = {"devices": [str(d) for d in devices], "device_count": len(devices),
                "process_count": jax.process_count(),
                "platform": devices[0].platform, "padded_batch": batch,
                "roads_recomputed_with_fallback": int(sum(int(a["fallback"].sum()) for a in new.values())),
                "chunks_computed": computed, "chunks_reused": len(reused), "compute_wall_s": compute_s,
                "simulations_computed": sum(b - a for a, b in new),
                "roads_per_s_after_first_chunk": progress.rate() if computed > 1 else None}
    done = {**reused, **new}
    if len(done) < len(chunks):
        log(f"stopped after {computed} chunk(s) this session ({len(done)}/{len(chunks)} done); continue with --resume")
        return Outcome(False, None, None, computed, len(reused), run_info)

    results = assemble(study, store.concatenate(done, study.arrays))
    if not np.any(results["diverged_step"] < 0):
        diagnose_item(study, 0)  # raises: a study without a single result is no study (its chunks are kept)
    stats = statistics(study, results)
    for text in stats["warnings"]:
        C.warn(text)
    run_info["total_wall_s"] = time.perf_counter() - t_start
    if is_writer():
        log(f"writing {out_dir}{os.sep}")
        write_outputs(study, results, stats, run_info, out_dir, log)
    return Outcome(True, results, stats, computed, len(reused), run_info)


def assemble(study: Study, items: dict) -> dict:
    """The chunks' arrays joined in item order (:meth:`ChunkStore.concatenate`) -> {name: (n_cases, n_roads[, 4])}
    in case and road order (items are road-major)."""
    out = {}
    for name in study.arrays:
        flat = items[name]
        out[name] = np.ascontiguousarray(np.swapaxes(flat.reshape((study.n_roads, study.n_cases) + flat.shape[1:]),
                                                     0, 1))
    return out


# ---------------------------------------------------------------------------------------------- statistics
def validity(study: Study, results: dict) -> list:
    """The range-of-validity warnings of every case (:func:`diffsusp.report.validity` over its valid roads)."""
    lines = []
    for i, case in enumerate(study.cases):
        ok = results["diverged_step"][i] < 0
        if not ok.any():
            continue
        params = B.take(study.params, study.design_of_case[i])
        found = report.validity({m: results[m][i][ok] for m in report.VALIDITY_METRICS if m in results}, params,
                                study.cfg)
        lines += [f"{case.label}: {text}" for text in found]
    return lines


def worst(name: str, values) -> np.ndarray:
    """Worst-cylinder value of a metric (max over the cylinders, min for min_pressure_bar); scalars as they are."""
    per_corner, how, _ = METRICS[name]
    v = np.asarray(values, dtype=float)
    if not per_corner:
        return v
    return v.min(axis=-1) if how == "min" else v.max(axis=-1)


def statistics(study: Study, results: dict) -> dict:
    """The content of stats.json: per case, per metric (worst cylinder) and per criterion."""
    mc = study.mc
    cases = []
    for i, case in enumerate(study.cases):
        ok = results["diverged_step"][i] < 0
        n = int(ok.sum())
        entry = {**dataclasses.asdict(case), "n_roads": study.n_roads, "n_diverged": int((~ok).sum()),
                 "n_fallback": int(results["fallback"][i].sum()), "metrics": {}, "criteria": {}}
        for m in study.metrics:
            entry["metrics"][m] = describe(worst(m, results[m][i])[ok], mc["precision_mean_rel"])
        for c in study.criteria:
            k = int(c.exceeds(worst(c.metric, results[c.metric][i])[ok]).sum())
            if n:
                p = k / n
                lo, hi = wilson_interval(k, n)
                need = roads_for_probability(p, mc["precision_probability"])
            else:
                p, lo, hi, need = float("nan"), float("nan"), float("nan"), None
            entry["criteria"][c.text] = {"metric": c.metric, "op": c.op, "threshold": c.threshold, "count": k, "n": n,
                                         "probability": p, "ci95": [float(lo), float(hi)],
                                         "roads_for_precision": need}
        cases.append(entry)
    return {
        "format": STATS_FORMAT,
        "spec_hash": study.spec_hash,
        "code_hash": study.code_hash,
        "n_roads": study.n_roads,
        "seed": mc["seed"],
        "statistic": "per-corner metrics reduced to the worst cylinder: max over FL FR RL RR (min for "
                     "min_pressure_bar); roads that diverged (also with the fallback method, if any) excluded "
                     "(n_diverged); n_fallback roads computed with the fallback method",
        "method": study.opts.method,
        "dt_s": study.opts.dt_s,
        "step": report.step_summary(study.step, study.opts.dt_s),
        "fallback_method": study.mc["fallback_method"] or None,
        "confidence": CONFIDENCE,
        "z": Z95,
        "interval_of_probability": "Wilson score",
        "precision_probability": mc["precision_probability"],
        "precision_mean_rel": mc["precision_mean_rel"],
        "units": {m: files.unit_of(m) for m in study.metrics},
        "cases": cases,
        "warnings": validity(study, results),
        "config": {**study.cfg, SECTION.name: mc},
    }


# ------------------------------------------------------------------------------------------------- outputs
def road_columns(study: Study) -> list:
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


def road_rows(study: Study, results: dict):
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


def write_roads_npz(f, study: Study, results: dict):
    np.savez(f, **{m: results[m] for m in study.metrics},
             **{f"{m}_worst": worst(m, results[m]) for m in study.metrics},
             diverged_step=results["diverged_step"], fallback=results["fallback"],
             case_design=np.array([c.design for c in study.cases]),
             case_road_class=np.array([c.road_class for c in study.cases]),
             case_speed_kmh=np.array([c.speed_kmh for c in study.cases]),
             road=np.arange(study.n_roads), cylinders=np.array(cylinder_labels(study.opts.n_lines)),
             units=np.array(json.dumps({m: files.unit_of(m) for m in study.metrics})))


def summary_table(study: Study, stats: dict) -> str:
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


def write_outputs(study: Study, results: dict, stats: dict, run_info: dict, out_dir: str, log=print):
    """roads.csv, roads.npz, stats.json, run.json and the figures, all or none (:class:`diffsusp.files.Outputs`)."""
    from . import plots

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


# ------------------------------------------------------------------------------------------------ throughput
def throughput(study: Study, batch_sizes: Sequence[int], repeats: int = 1, log=print) -> list:
    """Roads per second at each batch size (simulations per call), compilation excluded.

    For each size: one call to compile (timed apart), then ``repeats`` timed calls on the study's first items.
    """
    import jax

    rows = []
    n_dev = len(jax.devices())
    for b in batch_sizes:
        b_pad = B.padded_batch(b, n_dev)
        items = np.arange(min(b, study.n_items))
        t = time.perf_counter()
        compute_items(study, items, b_pad)
        first = time.perf_counter() - t
        t, cpu = time.perf_counter(), time.process_time()
        for _ in range(repeats):
            compute_items(study, items, b_pad)
        wall = (time.perf_counter() - t) / repeats
        cpu = (time.process_time() - cpu) / repeats  # all threads of this process: less sensitive to other load
        rows.append({"batch": b_pad, "devices": n_dev, "first_call_s": first, "call_s": wall, "call_cpu_s": cpu,
                     "roads_per_s": b_pad / wall, "s_per_road": wall / b_pad, "cpu_s_per_road": cpu / b_pad})
        log(f"  batch {b_pad:5d}: first call (compile + run) {first:7.1f} s, then {wall:7.2f} s per call = "
            f"{b_pad / wall:7.2f} roads/s ({wall / b_pad * 1e3:.1f} ms wall, {cpu / b_pad * 1e3:.1f} ms CPU per road)")
    return rows
