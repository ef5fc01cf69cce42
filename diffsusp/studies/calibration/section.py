"""The [calibrate] config section: the free parameters and their bounds, the corner, the optimiser's settings, the
measured trace's file and the limits its numbers are checked against."""

from __future__ import annotations

import re

from ...core.params import CORNERS
from ...errors import ConfigError
from ...setup import schema
from ...setup.schema import Key

TRACE_KEY = "calibrate.trace"

TRACE_COLUMNS = ("t_s", "pressure_bar", "height_mm")

MIN_TRACE_POINTS = 10

ROUGHNESS_KEY = "road.roughness_scale"

# Physically plausible ranges (engineering units of the config keys); any other float key of the model
# gets [start / 3, start * 3] unless [calibrate.bounds] says otherwise.
DEFAULT_BOUNDS = {
    "vehicle.tyre_stiffness_N_per_m": (1.0e6, 1.2e7),  # one to a pair of heavy tyres per suspension
    "vehicle.tyre_damping_Ns_per_m": (2.0e2, 2.0e4),
    "vehicle.seal_damping_Ns_per_m": (5.0e2, 5.0e4),
    "accumulator.orifice_mm": (1.5, 10.0),  # below the 12 mm line bore
    "oil.bulk_modulus_Pa": (3.0e8, 1.8e9),  # mineral oil 1.4-1.8 GPa, less with hoses and entrained air
    ROUGHNESS_KEY: (0.125, 8.0),  # ISO 8608 class A lower bound .. class C upper bound, over class B mean
}

# A measured trace is checked like a config value (diffsusp.setup.schema): each column's physical bound (refused beyond)
# and plausible range (a warning beyond), in its unit. Gauge pressure: not below vacuum, nor above the 1 000 bar
# bound of the accumulators' precharge; height: within 10 m.
TRACE_LIMITS = {"t_s": ((0.0, 1e6), (0.0, 3600.0)), "pressure_bar": ((-1.01325, 1000.0), (0.0, 400.0)),
                "height_mm": ((-1e4, 1e4), (-1000.0, 1000.0))}

METHODS = ("lbfgs", "adam")

MAX_STEPS = 10000


def _parse_free(v, k: Key) -> list:
    if not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
        raise ConfigError(k.name, v, k.allowed)
    return list(v)


def _parse_corner(v: str, k: Key) -> str:
    """A cylinder label (FL, FR, RL, RR, or 1L, 1R, ... for more than two lines; checked against the layout in
    :func:`calibrate_trace`)."""
    c = v.strip().upper()
    if c not in CORNERS and not re.fullmatch(r"[1-9][0-9]*[LR]", c):
        raise ConfigError(k.name, v, k.allowed)
    return c


def _parse_bounds(v, k: Key) -> dict:
    """``{"section.key": [lo, hi]}`` -> ``{"section.key": (lo, hi)}``; an entry's error names
    ``calibrate.bounds.section.key``."""
    if not isinstance(v, dict):
        raise ConfigError(k.name, v, k.allowed)
    out = {}
    for name, b in v.items():
        from ...setup import config as C

        own = C.key(name)  # a box lies within the key's own physical bound
        entry = Key(k.section, f"{k.key}.{name}", "bounds", None, own.unit if own else "-",
                    "[lo, hi], two numbers with 0 < lo < hi", "", bound=own.bound if own else ())
        out[name] = tuple(schema.check_value(entry, b))
    return out

# (bound, plausible) of each number (diffsusp.setup.schema).
LIMITS = {"calibrate.steps": ((0, MAX_STEPS), (0, 1000)), "calibrate.learning_rate": ((0.0, 10.0), (1e-4, 1.0))}

SECTION = schema.Section("calibrate", "fitting parameters to a measured trace", schema.with_limits((
    Key("calibrate", "trace_csv", "path", "", "-", "a CSV file t_s,pressure_bar[,height_mm]",
        "the measured trace (relative to the config file's folder)"),
    Key("calibrate", "free", "any", [], "-", 'a list of config keys, e.g. ["vehicle.tyre_stiffness_N_per_m"]',
        f"keys to fit: float keys of the model, or {ROUGHNESS_KEY} (a factor on the road's Gd(n0))",
        parse=_parse_free),
    Key("calibrate", "corner", "str", "FL", "-", "a cylinder label: " + ", ".join(CORNERS) + " for two axle lines, "
        "1L, 1R, 2L, ... for more", "the measured cylinder",
        parse=_parse_corner),
    Key("calibrate", "steps", "int", 30, "-", f"an integer in [0, {MAX_STEPS}]", "iterations at most",
        lambda v: 0 <= v <= MAX_STEPS),
    Key("calibrate", "method", "str", "lbfgs", "-", "one of " + ", ".join(METHODS),
        "lbfgs: quasi-Newton, line search on loss values; adam: for noisy objectives",
        lambda v: v in METHODS),
    Key("calibrate", "learning_rate", "float", 0.1, "-", "in (0, 10]", "adam only: step in the log-sigmoid "
        "coordinates", lambda v: 0 < v <= 10),
    Key("calibrate", "bounds", "any", {}, "-", 'a table "section.key" = [lo, hi]',
        "bounds of free keys (their units), instead of the plausible defaults", parse=_parse_bounds),
), LIMITS), command="calibrate")
