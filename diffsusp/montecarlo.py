"""Monte-Carlo road studies: many random ISO 8608 roads per case, batched, sharded, resumable, with statistics.

A study is a grid of *cases*, design x road class x speed, each run on the same ``n_roads`` random roads
(``diffsusp montecarlo``, section ``[montecarlo]`` of the config file). Every simulation is the ordinary
:func:`diffsusp.simulate.simulate` of the configured vehicle; this module only organises many of them.

Roads and seeds
    Road ``r`` (0-based) of every case is drawn from the key ``fold_in(PRNGKey(seed), r)``: the key depends
    on the base seed and the road's index only, never on the chunk, the batch or the device that computes it,
    so the same seeds give the same numbers whatever the chunk size or device count. All cases share the
    roads (common random numbers): road ``r`` of class C is road ``r`` of class B scaled by
    ``sqrt(Gd_C / Gd_B) = 2`` (the class enters only as the amplitude ``Gd(n0)``, seed Sec. 2 / ISO 8608),
    and every speed and design drives over the same profile. Each case's statistics are those of independent
    roads; differences between cases are paired, so they are far less noisy than the per-case intervals
    suggest. Roads are generated for the longest distance any case travels (the FFT grid is set by the
    lowest wavenumber, ``4 / n_min``, not by the length, so a road does not change with the speed).

Work units
    The (case, road) pairs are numbered road-major, ``item = road * n_cases + case``, and cut into chunks of
    ``chunk_size`` items (the last one shorter). One chunk is one jitted call: ``simulate`` on its items as one
    native batch (per-item roads and design parameters) inside
    ``jax.shard_map`` over a one-axis :class:`jax.sharding.Mesh` of all devices (``jax.devices()``), items
    split along the batch axis (the chunk is padded to a multiple of the device count; padding is computed
    and dropped). It runs unchanged on one CPU, on several GPUs, and on several hosts.

Chunk files and ``--resume``
    Each finished chunk is written to ``DIR/chunks/chunk_<start>-<stop>.npz`` under a temporary name, then
    renamed (``os.replace`` is atomic), so a killed run leaves only whole chunks. Each file holds its item
    range, the SHA-256 of the study specification (config, designs, cases, seed, kept metrics, road length:
    everything that sets a road's numbers, not chunk size nor road count), the SHA-256 of the model's
    source code, and the SHA-256 of its own arrays. ``--resume`` reuses a chunk only when all of these
    match; a corrupt, truncated, foreign (other study), stale (other model code) or misaligned (other
    chunk size) file stops the run with one line naming it: nothing is silently used or overwritten.

Statistics (per case, per metric; a per-corner metric is reduced to its worst cylinder, the max over the four
corners, the min for ``min_pressure_bar``)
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
with Wilson bands), and ``plan.json`` (the specification the chunks are checked against).

Several hosts
    Start one process per host, each with the same command line and the same DIR on a shared file system,
    and call ``jax.distributed.initialize()`` before the study runs (``diffsusp montecarlo`` does it when
    ``--distributed`` is given; on SLURM or TPU pods the coordinator address, process count and id are
    found automatically, otherwise set ``JAX_COORDINATOR_ADDRESS=host0:1234``, ``JAX_NUM_PROCESSES`` and
    ``JAX_PROCESS_ID``)::

        # on each of the N hosts (process id i = 0..N-1)
        JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=N JAX_PROCESS_ID=i \\
            diffsusp montecarlo --distributed --config study.toml --out /shared/mc

    ``jax.devices()`` then lists every device of every host, the mesh spans them all, each process feeds
    its own devices' share of a chunk (``jax.make_array_from_callback``), the results are gathered
    (``multihost_utils.process_allgather``), and process 0 alone writes files; which chunks are done is
    decided by process 0 and broadcast, so the hosts never disagree.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import glob
import hashlib
import json
import math
import os
import re
import statistics as _stats
import sys
import time
import tomllib
from typing import Any, Optional, Sequence

import numpy as np

from . import config as C
from . import units as U
from .errors import ConfigError

SECTION = "montecarlo"
CORNERS = ("FL", "FR", "RL", "RR")
CONFIDENCE = 0.95
Z95 = _stats.NormalDist().inv_cdf(0.5 + CONFIDENCE / 2)  # 1.959963984540054
PERCENTILES = (5, 50, 95, 99)
CHUNK_FORMAT = "diffsusp-montecarlo-chunk/1"
STATS_FORMAT = "diffsusp-montecarlo-stats/1"
AXIS = "roads"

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
_UNITS = (("_bar", "bar"), ("_mm", "mm"), ("_mps2", "m/s^2"), ("_s", "s"))

# Physics sources whose change changes a road's numbers: chunks record their hash (stale-chunk check).
_MODEL_MODULES = ("params", "units", "road", "kinematics", "hydraulics", "vehicle", "model", "integrate",
                  "simulate", "metrics")


def metric_unit(name: str) -> str:
    """Unit of a metric from its name's suffix ("-" for a dimensionless one)."""
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return unit
    return "-"


def _quantity(name: str) -> str:
    unit = metric_unit(name)
    suffix = next((s for s, u in _UNITS if u == unit), "")
    return name[: -len(suffix)] if suffix and name.endswith(suffix) else name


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

# key -> (default or None for "from the config", allowed in words, description)
KEYS = {
    "n_roads": (100, "an integer >= 1", "random roads per case"),
    "chunk_size": (64, "an integer >= 1", "simulations per chunk (one sharded call; one chunk file)"),
    "seed": (None, "an integer in [0, 2^32)", "base seed: road r of every case uses fold_in(PRNGKey(seed), r); "
             "default road.seed"),
    "classes": (None, "a non-empty list of ISO 8608 classes A..H, each once", "road classes; default [road.class]"),
    "speeds_kmh": (None, "a non-empty list of distinct speeds > 0 (km/h)", "speeds; default [road.speed_kmh]"),
    "designs": ([{"name": "as configured"}],
                'a non-empty list of tables {name = "...", "section.key" = value, ...} with distinct names and '
                "keys of the vehicle, linkage, cylinder, oil, accumulator or impact sections",
                "designs: config overrides applied on top of the configured vehicle"),
    "metrics": (["peak_pressure_bar", "impact_pressure_bar", "pressure_band_bar", "height_change_mm"],
                "a non-empty list of metric names: " + ", ".join(METRICS), "metrics kept per road"),
    "criteria": (["impact_pressure_bar > 20", "height_change_mm > 50"],
                 'a list of "metric > value" or "metric < value" strings (value in the metric\'s unit)',
                 "exceedance criteria (seed: impact pressure <= 20 bar, height change < 50 mm)"),
    "metrics_from_s": (5.0, ">= 0 and < solver.duration_s (s)",
                       "start of the window of the pressure band, height change and other windowed metrics"),
    "precision_probability": (0.01, "a number in (0, 0.5]",
                              "wanted half-width of the 95% interval of each exceedance probability"),
    "precision_mean_rel": (0.01, "a number in (0, 1)",
                           "wanted half-width of the 95% interval of each mean, relative to the mean"),
    "fallback_method": ("", "one of " + ", ".join(C.METHODS) + ', or "" (none)',
                        "integrator that recomputes the roads on which solver.method diverged (e.g. rosenbrock "
                        "behind rk4); without one, diverged roads are excluded from the statistics"),
    "figures": (True, "true or false", "write the PNG figures"),
}

_DESIGN_SECTIONS = ("vehicle", "linkage", "cylinder", "oil", "accumulator", "impact")


def _type_name(v) -> str:
    return {bool: "a boolean", str: "a string", int: "an integer", float: "a float", list: "an array",
            dict: "a table"}.get(type(v), type(v).__name__)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _key(name: str) -> str:
    return f"{SECTION}.{name}"


def parse_section(raw: dict, cfg: dict) -> dict:
    """Validated ``[montecarlo]`` section (every key filled in) from its raw table and the resolved config.

    Raises ConfigError naming ``montecarlo.<key>``, the value and what is allowed.
    """
    if not isinstance(raw, dict):
        raise ConfigError(SECTION, raw, f"a table: write it as [{SECTION}] followed by its keys")
    for k in raw:
        if k not in KEYS:
            close = difflib.get_close_matches(k, list(KEYS), n=1)
            hint = f"did you mean {close[0]}? " if close else ""
            raise ConfigError(_key(k), raw[k], f"unknown key of [{SECTION}]; {hint}known: {', '.join(KEYS)}")
    road, duration = cfg["road"], cfg["solver"]["duration_s"]
    defaults = {k: v[0] for k, v in KEYS.items()}
    defaults.update(seed=road["seed"], classes=[road["class"]], speeds_kmh=[road["speed_kmh"]])
    mc = {k: raw.get(k, defaults[k]) for k in KEYS}
    allowed = {k: v[1] for k, v in KEYS.items()}

    for k in ("n_roads", "chunk_size"):
        if not (_is_int(mc[k]) and mc[k] >= 1):
            raise ConfigError(_key(k), mc[k], allowed[k])
    if not (_is_int(mc["seed"]) and 0 <= mc["seed"] < 2**32):
        raise ConfigError(_key("seed"), mc["seed"], allowed["seed"])

    classes = mc["classes"]
    if isinstance(classes, str):
        classes = [classes]
    if not (isinstance(classes, list) and classes and all(isinstance(c, str) for c in classes)):
        raise ConfigError(_key("classes"), mc["classes"], allowed["classes"])
    classes = [c.strip().upper() for c in classes]
    bad = [c for c in classes if c not in C.ROAD_CLASSES]
    if bad or len(set(classes)) != len(classes):
        raise ConfigError(_key("classes"), mc["classes"], allowed["classes"])
    mc["classes"] = classes

    speeds = mc["speeds_kmh"]
    if _is_number(speeds):
        speeds = [speeds]
    if not (isinstance(speeds, list) and speeds and all(_is_number(v) and v > 0 for v in speeds)
            and len(set(float(v) for v in speeds)) == len(speeds)):
        raise ConfigError(_key("speeds_kmh"), mc["speeds_kmh"], allowed["speeds_kmh"])
    mc["speeds_kmh"] = [float(v) for v in speeds]

    metrics = mc["metrics"]
    if not (isinstance(metrics, list) and metrics and all(isinstance(m, str) for m in metrics)):
        raise ConfigError(_key("metrics"), metrics, allowed["metrics"])
    for m in metrics:
        if m not in METRICS:
            close = difflib.get_close_matches(m, list(METRICS), n=1)
            raise ConfigError(_key("metrics"), m, (f"did you mean {close[0]}? " if close else "")
                              + allowed["metrics"])
    if len(set(metrics)) != len(metrics):
        raise ConfigError(_key("metrics"), metrics, "each metric once")

    crit = mc["criteria"]
    if not (isinstance(crit, list) and all(isinstance(c, str) for c in crit)):
        raise ConfigError(_key("criteria"), crit, allowed["criteria"])
    parsed = []
    for i, text in enumerate(crit):
        m = _CRITERION.match(text)
        if not m:
            raise ConfigError(f"{_key('criteria')}[{i}]", text,
                              allowed["criteria"] + ', e.g. "impact_pressure_bar > 20"')
        if m.group(1) not in METRICS:
            raise ConfigError(f"{_key('criteria')}[{i}]", text, "a metric among: " + ", ".join(METRICS))
        c = Criterion(m.group(1), m.group(2), float(m.group(3)))
        if c.text in (p.text for p in parsed):
            raise ConfigError(f"{_key('criteria')}[{i}]", text, "each criterion once")
        parsed.append(c)
    # a criterion's metric is kept even if montecarlo.metrics does not list it
    mc["metrics"] = list(metrics) + [c.metric for c in parsed if c.metric not in metrics]
    mc["criteria"] = [c.text for c in parsed]

    t0 = mc["metrics_from_s"]
    if not (_is_number(t0) and 0 <= t0 < duration):
        raise ConfigError(_key("metrics_from_s"), t0, f">= 0 and < solver.duration_s = {duration:g} (s)")
    mc["metrics_from_s"] = float(t0)
    hp = mc["precision_probability"]
    if not (_is_number(hp) and 0 < hp <= 0.5):
        raise ConfigError(_key("precision_probability"), hp, allowed["precision_probability"])
    hm = mc["precision_mean_rel"]
    if not (_is_number(hm) and 0 < hm < 1):
        raise ConfigError(_key("precision_mean_rel"), hm, allowed["precision_mean_rel"])
    mc["precision_probability"], mc["precision_mean_rel"] = float(hp), float(hm)
    if not isinstance(mc["figures"], bool):
        raise ConfigError(_key("figures"), mc["figures"], allowed["figures"])
    fb = mc["fallback_method"]
    if not (isinstance(fb, str) and (fb == "" or fb in C.METHODS)):
        raise ConfigError(_key("fallback_method"), fb, allowed["fallback_method"])
    if fb == cfg["solver"]["method"]:
        raise ConfigError(_key("fallback_method"), fb, f"a method other than solver.method = {fb!r}, or \"\"")
    mc["designs"] = _parse_designs(mc["designs"])
    return mc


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


def _parse_designs(designs) -> list:
    """[{"name": str, "set": {"section.key": value}}], names distinct, keys of the numeric sections."""
    where = _key("designs")
    if isinstance(designs, dict):
        designs = [designs]
    if not (isinstance(designs, list) and designs and all(isinstance(d, dict) for d in designs)):
        raise ConfigError(where, designs, KEYS["designs"][1])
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


# ----------------------------------------------------------------------------------------- loading a study
def _toml_literal(v) -> str:
    """A TOML literal for a value read from TOML (for config.load_config's override syntax)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_literal(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_literal(x)}" for k, x in v.items()) + "}"
    if hasattr(v, "isoformat"):
        return v.isoformat()
    raise ConfigError("--config", v, "TOML values of the supported types")


def _read_toml(path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise ConfigError("--config", str(path), f"a readable TOML file ({e.strerror or type(e).__name__})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("--config", str(path), "valid TOML: " + " ".join(str(e).split())) from None
    except UnicodeDecodeError as e:
        raise ConfigError("--config", str(path), f"a UTF-8 text file ({e.reason})") from None


_PATH_KEYS = {k.name for k in C.SCHEMA if k.kind == "path"}


def split_config(path=None, overrides: Sequence[str] = ()):
    """(overrides for config.load_config, raw [montecarlo] table) from a TOML file and ``--set`` strings.

    The vehicle sections go through the package's own loader, as ``section.key=value`` overrides in the
    order file then ``--set`` (so the precedence is defaults < file < --set, as everywhere); relative paths
    of the file resolve against its folder.
    """
    base, raw = [], {}
    if path is not None:
        doc = _read_toml(path)
        folder = os.path.dirname(os.path.abspath(path))
        for section, table in doc.items():
            if section == SECTION:
                if not isinstance(table, dict):
                    raise ConfigError(SECTION, table, f"a table: write it as [{SECTION}] followed by its keys")
                raw.update(table)
                continue
            if not isinstance(table, dict):
                raise ConfigError(section, table, f"a table: write it as [{section}] followed by its keys")
            for key, value in table.items():
                if f"{section}.{key}" in _PATH_KEYS and isinstance(value, str) and value:
                    value = os.path.normpath(os.path.join(folder, os.path.expanduser(value)))
                base.append(f"{section}.{key}={_toml_literal(value)}")
    for text in overrides:
        section, key, value = C.parse_override(text)
        if section == SECTION:
            raw[key] = value
        else:
            base.append(text)
    return base, raw


def _warn(message: str):
    print("warning: " + " ".join(str(message).split()), file=sys.stderr)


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
    spec: dict
    spec_hash: str
    code_hash: str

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
    def criteria(self) -> tuple:
        return tuple(parse_criterion(t) for t in self.mc["criteria"])

    def chunks(self) -> list:
        """[(start, stop)] item ranges of the chunks."""
        cs = self.mc["chunk_size"]
        return [(a, min(a + cs, self.n_items)) for a in range(0, self.n_items, cs)]


def parse_criterion(text: str) -> Criterion:
    m = _CRITERION.match(text)
    if not m or m.group(1) not in METRICS:
        raise ConfigError(_key("criteria"), text, KEYS["criteria"][1])
    return Criterion(m.group(1), m.group(2), float(m.group(3)))


@functools.lru_cache(maxsize=1)
def code_hash() -> str:
    """SHA-256 of the sources of the model modules (a chunk computed by other model code is stale).

    Read once per process, close to when those modules were imported: it describes the code that runs.
    """
    h = hashlib.sha256()
    folder = os.path.dirname(os.path.abspath(__file__))
    for name in _MODEL_MODULES:
        with open(os.path.join(folder, f"{name}.py"), "rb") as f:
            h.update(name.encode() + b"\0" + f.read() + b"\0")
    return h.hexdigest()


def _digest(doc) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def load(path=None, overrides: Sequence[str] = (), warn=_warn) -> Study:
    """The study of a TOML file and ``section.key=value`` overrides (``montecarlo.*`` ones included).

    Validates everything before anything runs (ConfigError naming the key): the vehicle sections with the
    package's config loader, ``[montecarlo]`` here, every design's overrides (errors name
    ``montecarlo.designs[i].section.key``), and the time step of every design against the stability limit.
    """
    import jax

    from . import model
    from . import road as R

    base, raw = split_config(path, overrides)
    cfg = C.load_config(None, base)
    mc = parse_section(raw, cfg)
    if cfg["road"]["kind"] != "iso8608":
        raise ConfigError("road.kind", cfg["road"]["kind"],
                          '"iso8608": a Monte-Carlo study draws random ISO 8608 roads')

    opts = dataclasses.replace(C.to_options(cfg), save_every=0, metrics_from_s=mc["metrics_from_s"])
    fallback = dataclasses.replace(opts, method=mc["fallback_method"]) if mc["fallback_method"] else None
    params, resolved = [], []
    for i, d in enumerate(mc["designs"]):
        where = f"{_key('designs')}[{i}]"
        try:
            dcfg = C.load_config(None, base + [f"{k}={_toml_literal(v)}" for k, v in d["set"].items()])
        except ConfigError as e:
            raise ConfigError(f"{where}.{e.key}" if e.key.count(".") == 1 else where, e.value, e.allowed) from None
        p = C.to_params(dcfg)
        for o in (opts, fallback) if fallback else (opts,):
            try:
                C.step_check(p, o, warn)
            except ConfigError as e:
                raise ConfigError(e.key, e.value, f"{e.allowed} (design {d['name']!r}, method {o.method})") from None
        static_bar = float(np.asarray(model.static_pressure(p))) / U.BAR
        acc = dcfg["accumulator"]
        if acc["connected"] and acc["precharge_bar"] >= static_bar:
            warn(f"design {d['name']!r}: accumulator.precharge_bar = {acc['precharge_bar']:g} bar is not below the "
                 f"static cylinder pressure {static_bar:.1f} bar: the accumulators stay empty at rest")
        imp = dcfg["impact"]
        if "impact_pressure_bar" in mc["metrics"] and (imp["force_N"] == 0 or imp["time_s"] >= opts.duration_s):
            warn(f"design {d['name']!r}: no impact within the run (impact.force_N = {imp['force_N']:g} N at "
                 f"impact.time_s = {imp['time_s']:g} s, solver.duration_s = {opts.duration_s:g} s): "
                 "impact_pressure_bar is 0")
        params.append(jax.tree.map(lambda a: np.asarray(a, dtype=float), p))
        resolved.append({k: dcfg[k.split(".")[0]][k.split(".")[1]] for k in d["set"]})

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
        "metrics_from_s": mc["metrics_from_s"],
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
        opts=opts, fallback_opts=fallback, road_length_m=length, spec=spec, spec_hash=_digest(spec),
        code_hash=code_hash(),
    )


# -------------------------------------------------------------------------------------- sharded computation
@functools.lru_cache(maxsize=16)
def _program(opts, road_length_m: float, ds_m: float, n_min: float, n_max: float, metrics: tuple,
             devices: tuple):
    """(jitted sharded function, mesh, batch sharding, replicated sharding) for one study structure.

    Cached, so that every chunk (and every study with the same structure) reuses one compilation.
    """
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    from . import road as R
    from .simulate import simulate

    mesh = Mesh(np.array(devices, dtype=object), (AXIS,))

    def road(road_idx, case, key, gd, speed):
        return R.iso8608_road(jax.random.fold_in(key, road_idx), length_m=road_length_m, speed_mps=speed[case],
                              ds_m=ds_m, n_min_per_m=n_min, n_max_per_m=n_max, gd_n0_m3=gd[case])

    def local(road_idx, case, key, gd, speed, design_of_case, params):  # this device's share of the chunk
        wheels = jax.vmap(road, in_axes=(0, 0, None, None, None))(road_idx, case, key, gd, speed)
        p = jax.tree.map(lambda a: a[design_of_case[case]], params)  # per-item design: (items,) leaves
        res = simulate(p, wheels, opts)  # one native batch (trajectories on the trailing axis of the state)
        out = {m: res.metrics[m] for m in metrics}
        out["diverged_step"] = res.diverged_step
        return out

    batch, rep = P(AXIS), P()
    # check_vma off: the model's scans start from constants (zeros) that the type check would call replicated
    # while their updates vary along the roads axis; every item is independent, so nothing is communicated.
    fn = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(batch, batch, rep, rep, rep, rep, rep), out_specs=batch,
                               check_vma=False))
    return fn, mesh, NamedSharding(mesh, batch), NamedSharding(mesh, rep)


def _global(x, sharding):
    """A global jax.Array from a host array that every process holds whole (works on one or many hosts)."""
    import jax

    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def _to_host(tree):
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(np.asarray, tree)


def padded_batch(chunk_size: int, n_devices: int) -> int:
    """Items per call: the chunk size rounded up to a multiple of the device count."""
    return -(-chunk_size // n_devices) * n_devices


def fallback_batch(n: int, n_devices: int) -> int:
    """Items per fallback call: a power of two per device, so that few distinct shapes are compiled."""
    per_device = -(-n // n_devices)
    return n_devices * (1 << (per_device - 1).bit_length())


def _call(study: Study, opts, items: np.ndarray, batch: int) -> dict:
    """One sharded call of the program for ``opts`` on ``items`` padded to ``batch`` (the padding is dropped)."""
    import jax

    devices = tuple(jax.devices())
    if batch < len(items) or batch % len(devices):
        raise ValueError(f"batch {batch} must hold {len(items)} items and be a multiple of {len(devices)} devices")
    road_cfg = study.cfg["road"]
    fn, mesh, b_shard, r_shard = _program(opts, study.road_length_m, C.ROAD_DS_M, road_cfg["n_min_per_m"],
                                          road_cfg["n_max_per_m"], study.metrics, devices)
    full = np.concatenate([items, np.full(batch - len(items), items[-1], dtype=np.int64)])
    road_idx = (full // study.n_cases).astype(np.int32)
    case = (full % study.n_cases).astype(np.int32)
    key = np.asarray(jax.random.PRNGKey(study.mc["seed"]))  # raw uint32 key data, the same on every host
    tables = (key, study.gd_of_case, study.speed_of_case, study.design_of_case)
    args = ([_global(road_idx, b_shard), _global(case, b_shard)] + [_global(t, r_shard) for t in tables]
            + [jax.tree.map(lambda a: _global(a, r_shard), study.params)])
    out = _to_host(fn(*args))
    return {k: np.array(v[: len(items)]) for k, v in out.items()}


def compute_items(study: Study, items, batch: Optional[int] = None) -> dict:
    """Metrics of the given global items (1-D ints), in one call padded to ``batch`` items.

    Items on which ``solver.method`` diverged are recomputed with ``montecarlo.fallback_method`` if one is
    set (a second, smaller call). Returns {metric: (n,) or (n, 4), "diverged_step": (n,) (-1: finite),
    "fallback": (n,) 1 where the fallback method gave the numbers}, numpy, in the metrics' units.
    """
    import jax

    items = np.asarray(items, dtype=np.int64)
    n_dev = len(jax.devices())
    batch = padded_batch(len(items), n_dev) if batch is None else batch
    out = _call(study, study.opts, items, batch)
    out["fallback"] = np.zeros(len(items), dtype=np.int8)
    bad = np.flatnonzero(out["diverged_step"] >= 0)
    if study.fallback_opts is not None and bad.size:
        again = _call(study, study.fallback_opts, items[bad], fallback_batch(bad.size, n_dev))
        for k, v in again.items():
            out[k][bad] = v
        out["fallback"][bad] = 1
    return out


# ------------------------------------------------------------------------------------------- chunk files
def _data_hash(arrays: dict) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode() + a.tobytes())
    return h.hexdigest()


def chunk_path(out_dir: str, start: int, stop: int) -> str:
    return os.path.join(out_dir, "chunks", f"chunk_{start:09d}-{stop:09d}.npz")


def _atomic(path: str, write, mode: str = "wb"):
    """Write through ``write(file)`` under a temporary name in the same folder, then rename over ``path``."""
    folder = os.path.dirname(path) or "."
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        with open(tmp, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_chunk(study: Study, out_dir: str, start: int, stop: int, arrays: dict) -> str:
    """Write one finished chunk atomically; returns its path."""
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    arrays["item"] = np.arange(start, stop, dtype=np.int64)
    meta = {"format": CHUNK_FORMAT, "spec_hash": study.spec_hash, "code_hash": study.code_hash, "start": start,
            "stop": stop, "data_sha256": _data_hash(arrays)}
    path = chunk_path(out_dir, start, stop)
    _atomic(path, lambda f: np.savez(f, meta=np.array(json.dumps(meta)), **arrays))
    return path


_REMEDY = "delete it (its roads are recomputed) or choose another --out"


def read_chunk(study: Study, path: str) -> tuple:
    """((start, stop), arrays) of a chunk file after every check; ConfigError naming the file otherwise."""
    import zipfile

    key = "--resume"
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise ConfigError(key, path, f"a readable chunk file: it is corrupt or truncated ({type(e).__name__}: "
                                     f"{' '.join(str(e).split())[:80]}); {_REMEDY}") from None
    try:
        meta = json.loads(str(arrays.pop("meta")[()]))
        assert isinstance(meta, dict) and meta.get("format") == CHUNK_FORMAT
    except Exception:
        raise ConfigError(key, path, f"a chunk file of diffsusp montecarlo ({CHUNK_FORMAT}): it has no valid header; "
                                     f"{_REMEDY}") from None
    if _data_hash(arrays) != meta.get("data_sha256"):
        raise ConfigError(key, path, "a chunk file whose arrays match their recorded SHA-256: they do not (the file "
                                     f"is corrupt); {_REMEDY}")
    if meta.get("spec_hash") != study.spec_hash:
        raise ConfigError(key, path, "a chunk of this study: it belongs to another study (different config, "
                                     "designs, cases, seed, metrics or road length; spec hash "
                                     f"{str(meta.get('spec_hash'))[:12]} != {study.spec_hash[:12]}); {_REMEDY}")
    if meta.get("code_hash") != study.code_hash:
        raise ConfigError(key, path, "a chunk computed by this version of the model code: it was computed by another "
                                     "(the sources of the model modules changed since); " + _REMEDY)
    start, stop = int(meta["start"]), int(meta["stop"])
    if (start, stop) not in set(study.chunks()):
        raise ConfigError(key, path, f"a chunk of this plan: items {start}..{stop - 1} are not one of its chunks "
                                     f"(montecarlo.chunk_size = {study.mc['chunk_size']} or montecarlo.n_roads = "
                                     f"{study.n_roads} changed since it was written); restore them, or " + _REMEDY)
    expected = set(study.metrics) | {"diverged_step", "fallback", "item"}
    n = stop - start
    if set(arrays) != expected or any(len(a) != n for a in arrays.values()) or not np.array_equal(
            arrays["item"], np.arange(start, stop)):
        raise ConfigError(key, path, "a chunk with the arrays of this study: its arrays differ; " + _REMEDY)
    if os.path.basename(path) != os.path.basename(chunk_path("", start, stop)):
        name = os.path.basename(chunk_path("", start, stop))
        raise ConfigError(key, path, f"a chunk file named after its items ({name}); " + _REMEDY)
    return (start, stop), arrays


def existing_chunks(out_dir: str) -> list:
    return sorted(glob.glob(os.path.join(out_dir, "chunks", "*.npz")))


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


def _is_writer() -> bool:
    import jax

    return jax.process_index() == 0


def _reusable(study: Study, out_dir: str, resume: bool) -> dict:
    """{(start, stop): arrays} of the chunk files in DIR, each checked (any bad file raises ConfigError)."""
    files = existing_chunks(out_dir)
    if files and not resume:
        raise ConfigError("--out", out_dir, f"a folder without chunks of an earlier run ({len(files)} chunk file(s) "
                                            f"in {os.path.join(out_dir, 'chunks')}): pass --resume to continue that "
                                            "run, or choose another --out")
    reused = {}
    for path in files:
        rng, arrays = read_chunk(study, path)
        reused[rng] = arrays
    return reused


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
    chunks = study.chunks()
    reused = _reusable(study, out_dir, resume)
    if jax.process_count() > 1:  # every process must agree on what is done: process 0's view wins
        from jax.experimental import multihost_utils

        mask = np.array([c in reused for c in chunks], dtype=np.int32)
        mask = np.asarray(multihost_utils.broadcast_one_to_all(mask))
        reused = {c: reused[c] for c, m in zip(chunks, mask) if m and c in reused}
        if len(reused) != int(mask.sum()):
            raise ConfigError("--out", out_dir, "the same chunk files on every host (a folder on a shared file system)")
    todo = [c for c in chunks if c not in reused]
    devices = jax.devices()
    batch = padded_batch(study.mc["chunk_size"], len(devices))
    if _is_writer():
        os.makedirs(os.path.join(out_dir, "chunks"), exist_ok=True)
        for tmp in glob.glob(os.path.join(out_dir, "chunks", ".*.tmp")):  # left by a run killed mid-write
            os.remove(tmp)
        _atomic(os.path.join(out_dir, "plan.json"), lambda f: f.write(_json(
            {"spec_hash": study.spec_hash, "code_hash": study.code_hash, "spec": study.spec,
             "montecarlo": study.mc})), "w")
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
        if _is_writer():
            write_chunk(study, out_dir, start, stop, arrays)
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

    results = assemble(study, done)
    stats = statistics(study, results)
    run_info["total_wall_s"] = time.perf_counter() - t_start
    if _is_writer():
        log(f"writing {out_dir}{os.sep}")
        write_outputs(study, results, stats, run_info, out_dir, log)
    return Outcome(True, results, stats, computed, len(reused), run_info)


def assemble(study: Study, done: dict) -> dict:
    """Chunk arrays -> {name: (n_cases, n_roads[, 4])} in case and road order."""
    out = {}
    for name in list(study.metrics) + ["diverged_step", "fallback"]:
        parts = [done[c][name] for c in study.chunks()]
        flat = np.concatenate(parts)
        assert len(flat) == study.n_items
        rest = flat.shape[1:]
        out[name] = np.ascontiguousarray(np.swapaxes(flat.reshape((study.n_roads, study.n_cases) + rest), 0, 1))
    return out


# ---------------------------------------------------------------------------------------------- statistics
def wilson_interval(k, n, z: float = Z95):
    """Wilson score interval (lo, hi) of a binomial proportion k / n at the normal quantile z (arrays ok)."""
    k, n = np.asarray(k, dtype=float), np.asarray(n, dtype=float)
    p = k / n
    centre = (k + z * z / 2) / (n + z * z)
    half = z * np.sqrt(n) / (n + z * z) * np.sqrt(p * (1 - p) + z * z / (4 * n))
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


def wilson_halfwidth(p, n, z: float = Z95):
    """Half-width of the Wilson interval at observed proportion p with n trials."""
    p, n = float(p), np.asarray(n, dtype=float)
    return z * np.sqrt(n) / (n + z * z) * np.sqrt(p * (1 - p) + z * z / (4 * n))


def roads_for_probability(p: float, halfwidth: float, z: float = Z95) -> int:
    """Smallest n whose Wilson half-width at proportion p is <= halfwidth (it decreases with n)."""
    if wilson_halfwidth(p, 1, z) <= halfwidth:
        return 1
    lo, hi = 1, 2
    while wilson_halfwidth(p, hi, z) > halfwidth:
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if wilson_halfwidth(p, mid, z) > halfwidth else (lo, mid)
    return hi


def roads_for_mean(mean: float, std: float, rel: float, z: float = Z95) -> Optional[int]:
    """Roads for the 95% interval of the mean to be within +/- rel |mean|: ceil((z s / (rel |mean|))^2)."""
    if not (math.isfinite(mean) and math.isfinite(std)) or mean == 0:
        return None
    return max(int(math.ceil((z * std / (rel * abs(mean))) ** 2)), 2)


def worst(name: str, values) -> np.ndarray:
    """Worst-cylinder value of a metric (max over the corners, min for min_pressure_bar); scalars as they are."""
    per_corner, how, _ = METRICS[name]
    v = np.asarray(values, dtype=float)
    if not per_corner:
        return v
    return v.min(axis=-1) if how == "min" else v.max(axis=-1)


def describe(x, rel: float) -> dict:
    """mean, std, 95% interval of the mean, percentiles, min, max, roads needed for the mean's precision."""
    x = np.asarray(x, dtype=float)
    n = x.size
    if n == 0:
        return {"n": 0}
    mean = float(np.mean(x))
    std = float(np.std(x, ddof=1)) if n > 1 else float("nan")
    half = Z95 * std / math.sqrt(n) if n > 1 else float("nan")
    out = {"n": n, "mean": mean, "std": std, "mean_ci95": [mean - half, mean + half]}
    for q, v in zip(PERCENTILES, np.percentile(x, PERCENTILES)):
        out[f"p{q}"] = float(v)
    out.update(min=float(np.min(x)), max=float(np.max(x)), roads_for_mean_precision=roads_for_mean(mean, std, rel))
    return out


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
        "fallback_method": study.mc["fallback_method"] or None,
        "confidence": CONFIDENCE,
        "z": Z95,
        "interval_of_probability": "Wilson score",
        "precision_probability": mc["precision_probability"],
        "precision_mean_rel": mc["precision_mean_rel"],
        "units": {m: metric_unit(m) for m in study.metrics},
        "cases": cases,
        "config": {**study.cfg, SECTION: mc},
    }


# ------------------------------------------------------------------------------------------------- outputs
def _clean(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.generic):
        return _clean(v.item())
    return v


def _json(doc) -> str:
    text = json.dumps(_clean(doc), indent=2, allow_nan=False)
    return re.sub(r"\[\s*([-+0-9.eE,\s]*?|null)\s*\]",
                  lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text) + "\n"


def road_columns(study: Study) -> list:
    """Column names of roads.csv (units in the names)."""
    cols = ["case", "design", "road_class", "speed_kmh", "road", "diverged", "fallback"]
    for m in study.metrics:
        q = _quantity(m)
        tail = m[len(q):]  # the unit suffix of the name: _bar, _mm, _mps2, _s, or none
        if METRICS[m][0]:
            cols += [f"{q}_worst{tail}"] + [f"{q}_{c}{tail}" for c in CORNERS]
        else:
            cols.append(f"{q}{tail}")
    return cols


def write_roads_csv(f, study: Study, results: dict):
    """One row per case and road: the case, the road index, whether it diverged, worst and per-corner values."""
    import csv

    w = csv.writer(f, lineterminator="\n")
    w.writerow(road_columns(study))
    for i, case in enumerate(study.cases):
        for r in range(study.n_roads):
            row = [i, case.design, case.road_class, f"{case.speed_kmh:g}", r, int(results["diverged_step"][i, r] >= 0),
                   int(results["fallback"][i, r])]
            for m in study.metrics:
                v = np.asarray(results[m][i, r], dtype=float)
                vals = [worst(m, v)] + list(v) if METRICS[m][0] else [v]
                row += [repr(float(x)) for x in vals]
            w.writerow(row)


def write_roads_npz(f, study: Study, results: dict):
    np.savez(f, **{m: results[m] for m in study.metrics},
             **{f"{m}_worst": worst(m, results[m]) for m in study.metrics},
             diverged_step=results["diverged_step"], fallback=results["fallback"],
             case_design=np.array([c.design for c in study.cases]),
             case_road_class=np.array([c.road_class for c in study.cases]),
             case_speed_kmh=np.array([c.speed_kmh for c in study.cases]),
             road=np.arange(study.n_roads), corners=np.array(CORNERS),
             units=np.array(json.dumps({m: metric_unit(m) for m in study.metrics})))


def summary_table(study: Study, stats: dict) -> str:
    """Terminal tables per case: metric statistics (worst cylinder) and exceedance probabilities."""
    cases = stats["cases"]
    labels = [f"{c['design']} | {c['road_class']} | {c['speed_kmh']:g}" for c in cases]
    lw = max(len(x) for x in labels + ["design | class | km/h"]) + 2
    lines = ["metrics, worst cylinder: mean +/- half-width of its 95% interval, and 95th percentile"]
    w = 32
    lines.append(f"{'':<{lw}}{'':>6}" + "".join(f"{(METRICS[m][2][:w - 8] + ' [' + metric_unit(m) + ']'):>{w}}"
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
            hint = "" if fb else ' (set montecarlo.fallback_method = "rosenbrock" to recompute them)'
            lines.append(f"warning: {c['n_diverged']} road(s) diverged in {c['design']}, class {c['road_class']}, "
                         f"{c['speed_kmh']:g} km/h and are excluded from its statistics, which are biased low{hint}")
    return "\n".join(lines)


def write_outputs(study: Study, results: dict, stats: dict, run_info: dict, out_dir: str, log=print):
    """roads.csv, roads.npz, stats.json, run.json and the figures, each written atomically."""
    files = [("roads.csv", lambda f: write_roads_csv(f, study, results), "w"),
             ("roads.npz", lambda f: write_roads_npz(f, study, results), "wb"),
             ("stats.json", lambda f: f.write(_json(stats)), "w")]
    if study.mc["figures"]:
        for m in study.metrics:
            files.append((f"hist_{m}.png", functools.partial(_fig_write, plot_histograms, study, results, stats, m),
                          "wb"))
        for name, fn in (("exceedance.png", plot_exceedance), ("speed.png", plot_speed),
                         ("speed_exceedance.png", plot_speed_exceedance)):
            if fn is plot_speed_exceedance and not study.criteria:
                continue
            files.append((name, functools.partial(_fig_write, fn, study, results, stats), "wb"))
    for name, write, mode in files:
        _atomic(os.path.join(out_dir, name), write, mode)
    _atomic(os.path.join(out_dir, "run.json"), lambda f: f.write(_json(run_info)), "w")
    log(summary_table(study, stats))
    for name, _, _ in files + [("run.json", None, None)]:
        log(f"  {os.path.join(out_dir, name)}")


# ------------------------------------------------------------------------------------------------- figures
_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f")
_DASHES = ("-", (0, (5, 2)), (0, (1.5, 1.5)), (0, (6, 2, 1.5, 2)), (0, (3, 3)))


def _fig_write(fn, study, results, stats, *rest):
    f = rest[-1]
    fig = fn(study, results, stats, *rest[:-1])
    fig.savefig(f, format="png", dpi=110)


def _figure(rows, cols, w=4.3, h=3.1, **kw):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(max(w * cols, 7.0), h * rows + 0.9), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_2d(np.asarray(fig.subplots(rows, cols, squeeze=False, **kw)))
    return fig, axes


def _axis_label(m: str) -> str:
    unit = metric_unit(m)
    return f"{METRICS[m][2]}, worst cylinder [{unit}]" if METRICS[m][0] else f"{METRICS[m][2]} [{unit}]"


def _designs(study):
    return [d["name"] for d in study.mc["designs"]]


def _case_index(study):
    return {(c.design, c.road_class, c.speed_kmh): i for i, c in enumerate(study.cases)}


def _valid(results, i, m):
    return worst(m, results[m][i])[results["diverged_step"][i] < 0]


def _thresholds(study, m):
    return [c for c in study.criteria if c.metric == m]


def _subtitle(study) -> str:
    o = study.opts
    return (f"{study.n_roads} ISO 8608 roads per case (seed {study.mc['seed']}), {o.duration_s:g} s each, "
            f"{o.method} dt {o.dt_s:g} s;\nwindowed metrics from t = {o.metrics_from_s:g} s")


def _mark_diverged(ax, speeds, ys, entries, colour):
    """Label points whose case lost roads to divergence: their statistics exclude them (biased low)."""
    for v, y, e in zip(speeds, ys, entries):
        if e["n_diverged"]:
            ax.annotate(f"{e['n_diverged']} diverged,\nexcluded", (v, y), textcoords="offset points", xytext=(-6, 8),
                        ha="right", fontsize=7, color=colour)


def plot_histograms(study, results, stats, m):
    """Histograms of one metric: a panel per design (rows) and class (columns), one outline per speed."""
    designs, classes, speeds = _designs(study), study.mc["classes"], study.mc["speeds_kmh"]
    idx = _case_index(study)
    fig, axes = _figure(len(designs), len(classes), sharex="col")
    fig.suptitle(f"{_axis_label(m)}: histograms per case\n{_subtitle(study)}", fontsize=10)
    for j, cls in enumerate(classes):
        col = np.concatenate([_valid(results, idx[(d, cls, v)], m) for d in designs for v in speeds])
        lo, hi = (float(np.min(col)), float(np.max(col))) if col.size else (0.0, 1.0)
        if hi <= lo:
            lo, hi = lo - 0.5, hi + 0.5
        bins = np.linspace(lo, hi, int(np.clip(np.sqrt(study.n_roads) * 1.5, 8, 60)) + 1)
        for r, d in enumerate(designs):
            ax = axes[r, j]
            for s, v in enumerate(speeds):
                x = _valid(results, idx[(d, cls, v)], m)
                ax.hist(x, bins=bins, histtype="step", linewidth=1.4, color=_COLOURS[s % len(_COLOURS)],
                        label=f"{v:g} km/h (mean {np.mean(x):.3g})" if x.size else f"{v:g} km/h")
            for c in _thresholds(study, m):
                if lo <= c.threshold <= hi:
                    ax.axvline(c.threshold, color="k", linestyle=":", linewidth=1.0,
                               label=f"criterion {c.op} {c.threshold:g}")
            ax.set_title(f"{d}, class {cls}", fontsize=9, loc="left")
            ax.set_ylabel("roads per bin")
            ax.legend(fontsize=7, frameon=False)
            if r == len(designs) - 1:
                ax.set_xlabel(_axis_label(m))
    return fig


def plot_exceedance(study, results, stats):
    """Empirical exceedance curves P(X > x) (P(X < x) for a metric whose criterion is '<'), log scale."""
    designs, classes, speeds, metrics = _designs(study), study.mc["classes"], study.mc["speeds_kmh"], study.metrics
    idx = _case_index(study)
    fig, axes = _figure(len(metrics), len(classes), h=3.0)
    fig.suptitle(f"exceedance curves, worst cylinder\n{_subtitle(study)}", fontsize=10)
    for r, m in enumerate(metrics):
        crit = _thresholds(study, m)
        below = any(c.op in ("<", "<=") for c in crit) or (METRICS[m][1] == "min" and not crit)
        for j, cls in enumerate(classes):
            ax = axes[r, j]
            for a, d in enumerate(designs):
                for s, v in enumerate(speeds):
                    x = np.sort(_valid(results, idx[(d, cls, v)], m))
                    n = x.size
                    if not n:
                        continue
                    if below:  # P(X < x) just above each sorted value: k / n
                        prob = np.arange(1, n + 1) / n
                    else:  # P(X > x) just below each sorted value: (n - k) / n for the k-th (0-based)
                        prob = (n - np.arange(n)) / n
                    ax.step(x, prob, where="post" if below else "pre", color=_COLOURS[a % len(_COLOURS)],
                            linestyle=_DASHES[s % len(_DASHES)], linewidth=1.2,
                            label=f"{d}, {v:g} km/h" if (r == 0 and j == 0) else None)
            for c in _thresholds(study, m):
                ax.axvline(c.threshold, color="k", linestyle=":", linewidth=1.0)
            ax.set_yscale("log")
            ax.set_ylim(0.5 / study.n_roads, 1.3)
            ax.set_xlabel(_axis_label(m), fontsize=8)
            ax.set_ylabel("P(X < x)" if below else "P(X > x)")
            ax.set_title(f"class {cls}", fontsize=9, loc="left")
            ax.grid(True, which="both", alpha=0.25)
    fig.legend(loc="outside lower center", ncol=len(designs), fontsize=8, frameon=False)  # a column per design
    return fig


def plot_speed(study, results, stats, *_):
    """Each metric against speed: mean with its 95% confidence band, and the 95th percentile."""
    designs, classes, speeds, metrics = _designs(study), study.mc["classes"], study.mc["speeds_kmh"], study.metrics
    idx = _case_index(study)
    cases = stats["cases"]
    fig, axes = _figure(len(metrics), len(classes), h=2.9, sharex=True)
    fig.suptitle("metrics against speed, worst cylinder: mean (shaded: its 95% confidence interval)\n"
                 f"and 95th percentile (dashed)\n{_subtitle(study)}", fontsize=10)
    v = np.array(speeds)
    for r, m in enumerate(metrics):
        for j, cls in enumerate(classes):
            ax = axes[r, j]
            for a, d in enumerate(designs):
                s = [cases[idx[(d, cls, sp)]]["metrics"][m] for sp in speeds]
                if any(x.get("n", 0) < 2 for x in s):
                    continue
                mean = np.array([x["mean"] for x in s])
                lo, hi = np.array([x["mean_ci95"][0] for x in s]), np.array([x["mean_ci95"][1] for x in s])
                col = _COLOURS[a % len(_COLOURS)]
                ax.fill_between(v, lo, hi, color=col, alpha=0.25, linewidth=0)
                ax.plot(v, mean, "o-", color=col, linewidth=1.5, markersize=3.5,
                        label=f"{d}: mean" if (r == 0 and j == 0) else None)
                _mark_diverged(ax, v, mean, [cases[idx[(d, cls, sp)]] for sp in speeds], col)
                ax.plot(v, [x["p95"] for x in s], "^--", color=col, linewidth=1.0, markersize=3,
                        label=f"{d}: 95th percentile" if (r == 0 and j == 0) else None)
            for c in _thresholds(study, m):
                ax.axhline(c.threshold, color="k", linestyle=":", linewidth=1.0)
            ax.set_title(f"class {cls}", fontsize=9, loc="left")
            ax.set_ylabel(_axis_label(m), fontsize=8)
            ax.grid(True, alpha=0.25)
            if r == len(metrics) - 1:
                ax.set_xlabel("speed [km/h]")
            ax.set_xticks(v)
    fig.legend(loc="outside lower center", ncol=len(designs), fontsize=8, frameon=False)  # a column per design
    return fig


def plot_speed_exceedance(study, results, stats, *_):
    """Exceedance probability of each criterion against speed, with its 95% Wilson band."""
    designs, classes, speeds = _designs(study), study.mc["classes"], study.mc["speeds_kmh"]
    idx = _case_index(study)
    cases = stats["cases"]
    crit = study.criteria
    fig, axes = _figure(len(crit), len(classes), h=2.9, sharex=True)
    fig.suptitle(f"exceedance probability against speed (shaded: 95% Wilson interval)\n{_subtitle(study)}",
                 fontsize=10)
    v = np.array(speeds)
    for r, c in enumerate(crit):
        for j, cls in enumerate(classes):
            ax = axes[r, j]
            for a, d in enumerate(designs):
                e = [cases[idx[(d, cls, sp)]]["criteria"][c.text] for sp in speeds]
                if any(x["n"] == 0 for x in e):
                    continue
                col = _COLOURS[a % len(_COLOURS)]
                ax.fill_between(v, [100 * x["ci95"][0] for x in e], [100 * x["ci95"][1] for x in e], color=col,
                                alpha=0.25, linewidth=0)
                ax.plot(v, [100 * x["probability"] for x in e], "o-", color=col, linewidth=1.5, markersize=3.5,
                        label=d if (r == 0 and j == 0) else None)
                _mark_diverged(ax, v, [100 * x["probability"] for x in e], [cases[idx[(d, cls, sp)]] for sp in speeds],
                               col)
            ax.set_ylim(-3, 103)
            ax.set_title(f"class {cls}", fontsize=9, loc="left")
            ax.set_ylabel(f"P({c.metric} {c.op} {c.threshold:g} {metric_unit(c.metric)}) [%]", fontsize=8)
            ax.grid(True, alpha=0.25)
            ax.set_xticks(v)
            if r == len(crit) - 1:
                ax.set_xlabel("speed [km/h]")
    fig.legend(loc="outside lower center", ncol=min(len(designs), 4), fontsize=8, frameon=False)
    return fig


# ------------------------------------------------------------------------------------------------ throughput
def throughput(study: Study, batch_sizes: Sequence[int], repeats: int = 1, log=print) -> list:
    """Roads per second at each batch size (simulations per call), compilation excluded.

    For each size: one call to compile (timed apart), then ``repeats`` timed calls on the study's first items.
    """
    import jax

    rows = []
    n_dev = len(jax.devices())
    for b in batch_sizes:
        b_pad = padded_batch(b, n_dev)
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


# --------------------------------------------------------------------------------------------------- CLI
_EPILOG = """\
[montecarlo] keys (all optional):
{keys}

A design is a table of config overrides, e.g. in the config file:
  [[montecarlo.designs]]
  name = "accumulator off"
  "accumulator.connected" = false
  [[montecarlo.designs]]
  name = "0.75 L / 30 bar"
  "accumulator.volume_L" = 0.75

or on the command line:
  --set 'montecarlo.designs=[{{name="off", "accumulator.connected"=false}}, {{name="on"}}]'

Road r of every case uses the key fold_in(PRNGKey(montecarlo.seed), r): the same numbers whatever the chunk
size, the device count or the number of hosts. Each finished chunk is written to DIR/chunks/ atomically;
--resume continues a killed run (chunks are checked: a corrupt or foreign file stops the run, exit 2).

outputs (in --out DIR): roads.csv, roads.npz (per road, per corner), stats.json (mean, std, percentiles
5/50/95/99, exceedance probability with 95% Wilson interval and roads needed, per case), run.json,
hist_<metric>.png, exceedance.png, speed.png, speed_exceedance.png

several hosts: one process per host, same command with --distributed and a shared DIR (see docs/montecarlo.md)

examples:
  diffsusp montecarlo --set montecarlo.n_roads=200 --set 'montecarlo.speeds_kmh=[5, 10, 15]' --out runs/mc
  diffsusp montecarlo --config study.toml --out runs/mc --resume"""


def _keys_text() -> str:
    return "\n".join(f"  {k:<22} {('(from the config)' if v[0] is None else _toml_literal(v[0]))[:40]:<42} {v[2]}"
                     for k, v in KEYS.items())


def register(subparsers, common):
    """Add ``diffsusp montecarlo [--config FILE] [--out DIR] [--resume] [--max-chunks N] [--set ...]``."""
    import argparse

    p = subparsers.add_parser(
        "montecarlo", help="Monte-Carlo road study: statistics over many random roads per design, class and speed",
        description="Run the configured vehicle over many random ISO 8608 roads for every design x road class x "
                    "speed of the [montecarlo] section, in chunks of vmapped simulations sharded over all devices, "
                    "and write per-road metrics, statistics and figures.",
        epilog=_EPILOG.format(keys=_keys_text()), formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--out", "-o", metavar="DIR", default="results/montecarlo",
                   help="output folder (default: results/montecarlo); its chunks/ subfolder holds the finished chunks")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in DIR: reuse its checked chunk files, compute the rest")
    p.add_argument("--max-chunks", type=int, metavar="N", default=None,
                   help="compute at most N chunks in this session, then stop (continue later with --resume)")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (one process per host; see docs/montecarlo.md)")
    p.set_defaults(func=_cmd_montecarlo)


def _cmd_montecarlo(args) -> int:
    if args.max_chunks is not None and args.max_chunks < 1:
        raise ConfigError("--max-chunks", args.max_chunks, "an integer >= 1")
    out = os.path.abspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ConfigError("--out", args.out, "a folder (this path is an existing file)")
    print(f"[1/2] loading {args.config or 'defaults'}" + (f" + {len(args.set)} override(s)" if args.set else ""),
          flush=True)
    if args.distributed:
        import jax

        jax.distributed.initialize()
    study = load(args.config, args.set)
    print(f"      {study.n_cases} case(s): {len(study.mc['designs'])} design(s) x classes "
          f"{' '.join(study.mc['classes'])} x speeds {' '.join(f'{v:g}' for v in study.mc['speeds_kmh'])} km/h; "
          f"{study.n_roads} roads per case", flush=True)
    print("[2/2] simulating (the first chunk includes compilation) ...", flush=True)
    run(study, args.out, resume=args.resume, max_chunks=args.max_chunks)
    return 0
