"""The [montecarlo] config section (its keys, bounds and checks), the hard metrics a study reports and the worst of each,
and the exceedance criteria (docs/montecarlo.md)."""

from __future__ import annotations

import dataclasses
import difflib
import math
import re

import numpy as np

from ...errors import ConfigError
from ...io import files
from ...setup import build
from ...setup import config as C
from ...setup import schema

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
    "min_stability_angle_deg": (False, "min", "smallest stability angle"),  # needs vehicle.cg_z_m (docs/model.md 10)
    # the lift and lower events' (docs/model.md section 11): need [operation] events
    "event_attitude_error_mrad": (False, "max", "event attitude error"),
    "event_height_error_mm": (False, "max", "event height error"),
    "event_settle_s": (False, "max", "time to settle"),
    "reconnect_step_bar": (True, "absmax", "reconnection step"),  # p_acc - p_node as the 2/2 valve reopens
    "reconnect_surge_bar": (True, "max", "reconnection surge"),
}
EVENT_METRICS = tuple(m for m in METRICS if m.startswith(("event_", "reconnect_")))


def _quantity(name: str) -> str:
    """A metric's name without its unit suffix (:data:`diffsusp.io.files.UNIT_SUFFIXES`)."""
    suffix = next((s for s, _ in files.UNIT_SUFFIXES if name.endswith(s)), "")
    return name[: len(name) - len(suffix)]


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

_DESIGN_SECTIONS = ("vehicle", "linkage", "cylinder", "oil", "accumulator", "impact", "route", "operation")

_DESIGNS_ALLOWED = ('a non-empty list of tables {name = "...", "section.key" = value, ...} with distinct names and '
                    "keys of the vehicle, linkage, cylinder, oil, accumulator, impact, route or operation sections")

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
    fb, sol = mc["fallback_method"], cfg["solver"]
    # The run's method: solver.method, where it is "auto" with a given step the provisional one (an "auto"
    # step's choice leaves the fallback out, build.step_choice).
    method = build.PROVISIONAL_METHOD if sol["method"] == C.AUTO and sol["dt_s"] != C.AUTO else sol["method"]
    if fb == method:
        which = f"solver.method = {fb!r}" + ("" if method == sol["method"] else f' ("{C.AUTO}" with a given step)')
        raise ConfigError("montecarlo.fallback_method", fb, f'a method other than {which}, or ""')
    mc["designs"] = _parse_designs(mc["designs"], "montecarlo.designs")
    return mc


def _mc(key, kind, default, unit, allowed, description, ok=None, parse=None, default_from=""):
    return schema.Key("montecarlo", key, kind, default, unit, allowed, description, ok, parse=parse,
                      default_from=default_from)

# (bound, plausible) of each number (diffsusp.setup.schema): a speed as road.speed_kmh; counts within what the memory
# and time budgets (diffsusp.setup.budget) then size.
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
    # 256: two CPU devices' native blocks of 128 (Options.batch_block); on 2 cores 64, 256 and 512 ran the default
    # study at 221, 252 and 245 roads/s (docs/performance.md). A fixed number, so that a study resumed on
    # another machine cuts the same chunks.
    _mc("chunk_size", "int", 256, "-", "an integer >= 1", "simulations per chunk (one sharded call; one chunk file)",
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
    # float32 ran the default study's roads about 1.7 times as fast as float64, its bands within about 1e-3 bar of
    # float64's (docs/performance.md); "auto" asks the step's pilot for that difference first.
    _mc("arithmetic", "str", "auto", "-", '"auto", "float64" or "float32"',
        'floating-point arithmetic of the roads\' runs: "auto" is float32 where the step\'s pilot (solver.dt_s = '
        '"auto") finds its band and peak within a tenth of solver.tolerance_bar of float64, else float64',
        lambda v: v in ("auto", "float64", "float32")),
    _mc("figures", "bool", True, "-", "true or false", "write the PNG figures"),
), LIMITS), command="montecarlo", check=_check)


def parse_criterion(text: str, key: str = "montecarlo.criteria") -> Criterion:
    """The criterion of a text such as "impact_pressure_bar > 20"; ConfigError naming ``key`` otherwise."""
    m = _CRITERION.match(text)
    if not m:
        raise ConfigError(key, text, _CRITERIA_ALLOWED + ', e.g. "impact_pressure_bar > 20"')
    if m.group(1) not in METRICS:
        raise ConfigError(key, text, "a metric among: " + ", ".join(METRICS))
    return Criterion(m.group(1), m.group(2), float(m.group(3)))


def worst(name: str, values) -> np.ndarray:
    """Worst-cylinder value of a metric (max over the cylinders, min for min_pressure_bar, the signed value of the
    largest magnitude for reconnect_step_bar); scalars as they are."""
    per_corner, how, _ = METRICS[name]
    v = np.asarray(values, dtype=float)
    if not per_corner:
        return v
    if how == "absmax":
        return np.take_along_axis(v, np.argmax(np.abs(v), axis=-1)[..., None], axis=-1)[..., 0]
    return v.min(axis=-1) if how == "min" else v.max(axis=-1)
