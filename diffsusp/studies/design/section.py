"""The [design] config section of the accumulator sizing: its free variables, objectives, constraints and search
settings, their bounds and the checks across them (docs/design.md)."""

from __future__ import annotations

import dataclasses
from typing import Optional

from ... import units as U
from ...errors import ConfigError
from ...setup import config as C
from ...setup import schema

CONSTRAINTS = ("impact", "height", "ratio", "precharge", "empty", "stability", "reconnect")
# Enforced unless design.constraints says otherwise; "stability" needs vehicle.cg_z_m, "reconnect" lift or lower
# events ([operation], docs/model.md section 11): both only asked for.
DEFAULT_CONSTRAINTS = ("impact", "height", "ratio", "precharge", "empty")

OBJECTIVES = {
    "band": ("mean over the roads of the smooth pressure band of the worst cylinder", "bar"),
    "rms": ("mean over the roads of the RMS pressure fluctuation of the worst cylinder", "bar"),
    "wk_accel": ("mean over the roads of the ISO 2631-1 Wk-weighted RMS platform acceleration", "m/s^2"),
    "cvar": ("CVaR: mean smooth pressure band of the worst cylinder over the worst cvar_fraction of roads",
             "bar"),
    "event_attitude": ("mean over the roads of the smooth largest attitude error in a lift or lower event (needs "
                       "operation.events)", "mrad"),
}

METHODS = ("bfgs", "lbfgs", "adam")


@dataclasses.dataclass(frozen=True)
class Free:
    """A design variable: its config key, the Params field it sets and its box."""

    name: str  # config key of the start value, e.g. "accumulator.volume_L"
    field: str  # Params field, e.g. "accumulator__volume_m3"
    factor: float  # engineering unit -> SI
    unit: str
    bounds_key: str  # key of its bounds in [design]
    bounds: tuple  # default bounds, engineering units
    label: str  # axis label
    group: Optional[int] = None  # 0-based hydraulic group of a per-group variable (design.per_group), else None

    @property
    def title(self) -> str:
        """The variable's name in outputs: its config key, with ``[g]`` (1-based group) when per group."""
        return self.name if self.group is None else f"{self.name}[{self.group + 1}]"

    @property
    def column(self) -> str:
        """Its CSV column and progress name: the key without its section, ``_group<g>`` when per group."""
        key = self.name.split(".")[1]
        return key if self.group is None else f"{key}_group{self.group + 1}"

FREE = {f.name: f for f in (
    Free("accumulator.volume_L", "accumulator__volume_m3", U.LITRE, "L", "volume_bounds_L", (0.1, 4.0),
         "accumulator volume V0"),
    Free("accumulator.precharge_bar", "accumulator__precharge_Pa", U.BAR, "bar", "precharge_bounds_bar",
         (5.0, 200.0), "precharge p0 (gauge)"),
    Free("accumulator.orifice_mm", "accumulator__orifice_m", U.MM, "mm", "orifice_bounds_mm", (1.0, 10.0),
         "orifice diameter"),
    Free("accumulator.line_bore_mm", "accumulator__line_bore_m", U.MM, "mm", "line_bore_bounds_mm", (6.0, 25.0),
         "line bore"),
    Free("accumulator.line_length_m", "accumulator__line_length_m", 1.0, "m", "line_length_bounds_m", (0.2, 3.0),
         "line length"),
    # the supply circuit's (docs/model.md section 11): the levelling loop's gains need operation.levelling = true
    Free("operation.k_p_per_s", "operation__k_p_per_s", 1.0, "1/s", "k_p_bounds_per_s", (0.05, 5.0),
         "levelling gain k_p"),
    Free("operation.k_i_per_s2", "operation__k_i_per_s2", 1.0, "1/s^2", "k_i_bounds_per_s2", (0.005, 2.0),
         "levelling gain k_i"),
    Free("operation.valve_flow_L_per_min", "operation__valve_flow_m3s", U.LITRE / 60.0, "L/min",
         "valve_flow_bounds_L_per_min", (10.0, 400.0), "rated valve flow"),
)}

VOLUME, PRECHARGE = "accumulator.volume_L", "accumulator.precharge_bar"

PER_GROUP = (VOLUME, PRECHARGE)  # the free variables that may be one per hydraulic group


def _key(key, kind, default, unit, allowed, description, ok=None, choices=()) -> schema.Key:
    return schema.Key("design", key, kind, default, unit, allowed, description, ok, choices=tuple(choices))

KEYS: tuple[schema.Key, ...] = (
    _key("free", "names", [VOLUME, PRECHARGE], "-", "a list of distinct names among " + ", ".join(FREE),
         "design variables (they start from the values of their config keys)", choices=FREE),
    *(_key(f.bounds_key, "bounds", list(f.bounds), f.unit, "[lower, upper] with 0 < lower < upper",
           f"box of {f.name} ({f.label})") for f in FREE.values()),
    _key("n_roads", "int", 8, "-", "an integer in [1, 4096]",
         "roads in the batch: ISO 8608 roads of road.class at road.speed_kmh, keys split from road.seed",
         lambda v: 1 <= v <= 4096),
    _key("per_group", "bool", False, "-", "true or false",
         "true: a free accumulator.volume_L / precharge_bar is one variable per hydraulic group (their start "
         "values a number or a list of one per group), with the precharge constraints per group"),
    _key("objective", "str", "band", "-", "one of " + ", ".join(OBJECTIVES),
         "what is minimised (see the list of objectives)", lambda v: v in OBJECTIVES),
    _key("cvar_fraction", "float", 0.1, "-", "in (0, 1]", "share of worst roads averaged by objective cvar",
         lambda v: 0 < v <= 1),
    _key("volume_cost_per_L", "float", 0.0, "objective unit per L", ">= 0",
         "cost added per litre of accumulator volume (mass, price); 0: none", lambda v: v >= 0),
    _key("constraints", "names", list(DEFAULT_CONSTRAINTS), "-", "a list of distinct names among "
         + ", ".join(CONSTRAINTS), "constraints enforced (all are reported; stability, the smallest stability angle "
         "at least route.stability_limit_deg, needs vehicle.cg_z_m; reconnect, the surge as the 2/2 valves reopen "
         "after an event at most reconnect_limit_bar, needs operation.events)", choices=CONSTRAINTS),
    _key("reconnect_limit_bar", "float", 1.0, "bar", "> 0", "limit of the pressure surge in the second after the "
         "2/2 valves reopen at an event's end (every cylinder, every road)", lambda v: v > 0),
    _key("impact_limit_bar", "float", 20.0, "bar", "> 0", "impact pressure limit (every cylinder, every road)",
         lambda v: v > 0),
    _key("height_limit_mm", "float", 50.0, "mm", "> 0", "platform height change limit", lambda v: v > 0),
    _key("pressure_ratio_max", "float", 8.0, "-", "> 1", "diaphragm ratio p_max / p0 limit (gauge)",
         lambda v: v > 1),
    _key("precharge_fraction", "float", 0.9, "-", "in (0, 1]", "precharge <= this x the lowest working pressure",
         lambda v: 0 < v <= 1),
    _key("start", "str", "scan", "-", "one of scan, config",
         "scan: start from the best of the config's design and a scan_points^n grid of cell centres of the box "
         "(forward simulations, counted); config: start from the config's design", lambda v: v in ("scan", "config")),
    _key("scan_points", "int", 3, "-", "an integer in [1, 8] with scan_points^(free variables) <= 256",
         "points per variable of the start scan", lambda v: 1 <= v <= 8),
    _key("method", "str", "bfgs", "-", "one of " + ", ".join(METHODS),
         "inner solver of the augmented Lagrangian: bfgs, projected damped BFGS in a trust region; lbfgs, "
         "optax.scale_by_lbfgs directions on the free variables with a projected backtracking line search; "
         "adam, optax.adam", lambda v: v in METHODS),
    _key("iterations", "int", 30, "-", "an integer in [1, 1000]",
         "evaluations at most (each simulates every road once, with derivatives)", lambda v: 1 <= v <= 1000),
    _key("max_step", "float", 0.5, "-", "in (0, 3]",
         "largest change of a variable's log per step (0.5: a factor 1.65); adam's learning rate is max_step / 5",
         lambda v: 0 < v <= 3),
    _key("penalty", "float", 1e-4, "-", "> 0",
         "initial augmented-Lagrangian penalty mu (small: the objective leads at first; grown tenfold as needed)",
         lambda v: v > 0),
    _key("tolerance", "float", 1e-3, "-", "in (0, 0.1]",
         "feasibility (relative to each limit) and stationarity tolerance", lambda v: 0 < v <= 0.1),
    _key("map_points", "int", 8, "-", "0 (no map) or an integer in [2, 64]",
         "points per axis of the objective map (map_points^2 designs x n_roads simulations, forward only)",
         lambda v: v == 0 or 2 <= v <= 64),
)

# (bound, plausible) of each number (diffsusp.setup.schema); a box lies within its variable's own (diffsusp.setup.config.LIMITS).
LIMITS = {
    **{f"design.{f.bounds_key}": C.LIMITS[f.name] for f in FREE.values()},
    "design.n_roads": ((1, 4096), (1, 1024)),
    "design.cvar_fraction": ((0.0, 1.0), (0.01, 1.0)),
    "design.volume_cost_per_L": ((None, 1e6), (0.0, 1e3)),
    "design.impact_limit_bar": ((None, 1000.0), (1.0, 200.0)),
    "design.height_limit_mm": ((None, 1e4), (1.0, 500.0)),
    "design.reconnect_limit_bar": ((None, 1000.0), (0.01, 50.0)),
    "design.pressure_ratio_max": ((None, 1000.0), (2.0, 20.0)),
    "design.precharge_fraction": ((0.0, 1.0), (0.5, 1.0)),
    "design.scan_points": ((1, 8), (1, 8)),
    "design.iterations": ((1, 1000), (1, 1000)),
    "design.max_step": ((0.0, 3.0), (0.05, 3.0)),
    "design.penalty": ((None, 1e6), (1e-8, 1.0)),
    "design.tolerance": ((0.0, 0.1), (1e-6, 0.1)),
    "design.map_points": ((0, 64), (0, 64)),
}

# The keys that steer the search, not the value of a design (left out of a map's chunk specification).
KEYS = schema.with_limits(KEYS, LIMITS)

SEARCH_KEYS = ("start", "scan_points", "method", "iterations", "max_step", "penalty", "tolerance", "map_points")


def _check(values: dict, cfg: dict) -> dict:
    """The rules between [design] keys and with the core config; those that need the model: make_problem."""
    free = values["free"]
    if not free:
        k = SECTION.key("free")
        raise ConfigError(k.name, free, f"{k.allowed} (empty)")
    for f in (FREE[n] for n in free):
        lo, hi = values[f.bounds_key]
        section, key = f.name.split(".")
        v = cfg[section][key]
        if isinstance(v, list) and not values["per_group"]:
            raise ConfigError(f.name, v, "one number to free it as one variable, or design.per_group = true to free "
                                         "one per hydraulic group")
        if not all(lo <= x <= hi for x in (v if isinstance(v, list) else [v])):
            raise ConfigError(f.name, v, f"a start value within design.{f.bounds_key} = [{lo:g}, {hi:g}] ({f.unit})")
    n_free = free_count(values, cfg)
    if values["start"] == "scan" and values["scan_points"] ** n_free > 256:
        raise ConfigError("design.scan_points", values["scan_points"],
                          f"an integer with scan_points^{n_free} <= 256 ({n_free} free variables)")
    if not cfg["accumulator"]["connected"]:
        raise ConfigError("accumulator.connected", False, "true: the accumulators must be connected to be sized")
    gains = [n for n in free if n in ("operation.k_p_per_s", "operation.k_i_per_s2")]
    if gains and not cfg["operation"]["levelling"]:
        raise ConfigError("operation.levelling", False, f"true to free {gains[0]} (design.free): with levelling off "
                          "the loop's gains are 0")
    if values["objective"] == "event_attitude" and not cfg["operation"]["events"]:
        raise ConfigError("operation.events", [], "at least one lift or lower event for design.objective = "
                          "event_attitude")
    if "reconnect" in values["constraints"] and not cfg["operation"]["events"]:
        raise ConfigError("operation.events", [], "at least one lift or lower event for the constraint reconnect in "
                          "design.constraints")
    kind = cfg["road"]["kind"]
    if kind != "iso8608" and values["n_roads"] != 1:
        raise ConfigError("design.n_roads", values["n_roads"],
                          f"1 for road.kind = {kind!r} (only ISO 8608 roads are batched)")
    frac, ratio = values["precharge_fraction"], values["pressure_ratio_max"]
    if "precharge" in values["constraints"] and "ratio" in values["constraints"] and frac * ratio < 1:
        raise ConfigError("design.precharge_fraction", frac,
                          f"a value with precharge_fraction x pressure_ratio_max >= 1 (now {frac * ratio:g}): the "
                          "working pressure must lie between p0 / fraction and ratio x p0")
    return values


def free_count(design: dict, cfg: dict) -> int:
    """The number of design variables: one per free key, one per group for a per-group one."""
    groups = len(C.groups_of(cfg)) if design["per_group"] else 1
    return sum(groups if n in PER_GROUP else 1 for n in design["free"])


def _free_variables(design: dict, cfg: dict) -> tuple:
    """The :class:`Free` variables of a problem, per group where ``design.per_group`` says so."""
    n_groups = len(C.groups_of(cfg))
    out = []
    for n in design["free"]:
        f = FREE[n]
        per = design["per_group"] and n in PER_GROUP
        out += [dataclasses.replace(f, group=g) for g in range(n_groups)] if per else [f]
    return tuple(out)


def _start_value(f: Free, cfg: dict) -> float:
    section, key = f.name.split(".")
    v = cfg[section][key]
    return v[f.group or 0] if isinstance(v, list) else v

SECTION = schema.Section("design", "accumulator sizing: design variables, objective, constraints and search",
                         KEYS, command="optimize", check=_check)

ESTIMATES = ("time", "linear", "both")  # optimize --estimate: time-domain runs, the linear estimate, or both


P_ATM_BAR = U.P_ATM / U.BAR

CONSTRAINT_TEXT = {
    "impact": ("impact pressure", "bar", "<="),
    "height": ("platform height change", "mm", "<"),
    "ratio": ("diaphragm pressure ratio p_max / p0", "-", "<="),
    "precharge": ("precharge / lowest working pressure", "-", "<="),
    "empty": ("time with an empty accumulator", "s", "="),
    "stability": ("smallest stability angle of the support", "deg", ">="),
    "reconnect": ("surge as the 2/2 valves reopen", "bar", "<="),
}
