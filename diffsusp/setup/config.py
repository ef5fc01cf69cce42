"""Configuration files: one schema, engineering units, validation before anything runs.

A run is described by a TOML file whose sections and keys are listed in :data:`SCHEMA` (also printed by
``diffsusp config`` and :func:`schema_markdown`). Every key is optional: a missing key takes the value of
the default vehicle (docs/model.md section 8, i.e. the defaults of :class:`diffsusp.params.Params` and
:class:`diffsusp.params.Options` converted to engineering units). Every key name carries its unit
(``volume_L``, ``precharge_bar``, ``speed_kmh``); the model itself works in SI (:mod:`diffsusp.units`).

Loading, checking and printing; nothing here compiles or simulates. :func:`load_config` reads the file and
the ``section.key=value`` overrides, checks names, types, ranges and the cross-key rules that need no model
(groups partition the corners, n_min < n_max, dt divides the duration, the linkage geometry is valid) and
returns the resolved config (a dict of sections), raising :class:`diffsusp.errors.ConfigError` (one line naming
``section.key``, the value and what is allowed) on bad input. :func:`diffsusp.setup.build.run` then turns it
into the run every study takes, after the checks that need the model.

Precedence: defaults < file < overrides. Relative ``road.profile_csv`` paths resolve against the config
file's folder when they come from the file, against the working directory when they come from an override.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import tomllib
from typing import Optional, Sequence

from .. import units as U
from ..core import params as P
from ..errors import NO_VALUE, ConfigError
from . import schema as S
from .schema import Key, Section

GROUP_PRESETS = tuple(P.PRESETS)  # "3-point", "4-point": resolved for the number of axle lines
ROAD_KINDS = ("iso8608", "flat", "profile")
ROAD_CLASSES = tuple("ABCDEFGH")
METHODS = P.METHODS
SENSITIVITIES = P.SENSITIVITIES
ROAD_DS_M = 0.05  # spacing of the generated ISO 8608 road: its Nyquist wavenumber 10 /m bounds n_max
DT_TOLERANCE = 1e-9  # relative: duration / dt may differ from an integer by this much
MAX_LINES = 24  # axle lines: the layouts sized, benchmarked and tested (README: 2 to 24)
AUTO = "auto"  # solver.dt_s chosen from solver.tolerance_bar (diffsusp.stepsize)
TOLERANCE_BAR = 0.05  # the default tolerance: diffsusp.stepsize.TOLERANCE_BAR


# --------------------------------------------------------------------------------------------------- schema
def _si_default(section, field, factor=1.0):
    """Default of a Params field in engineering units, rounded to 12 digits (75.00000000000001 -> 75.0)."""
    value = getattr(getattr(P.Params(), section), field) / factor
    return float(f"{value:.12g}")


_OPT = P.Options()
_POS, _NONNEG = (lambda v: v > 0, "> 0"), (lambda v: v >= 0, ">= 0")


def _p(section, key, unit, rule, description, field=None, factor=1.0, psection=None):
    """A float key mapped to Params.<psection>.<field> = value * factor."""
    psection, field = psection or section, field or key
    ok, allowed = rule
    return Key(section, key, "float", _si_default(psection, field, factor), unit, allowed, description, ok,
               ("params", psection, field, factor))


SEGMENT_KEYS = {  # key: (default, unit, bound, plausible, what) of a route segment; None default: required
    "length_m": (None, "m", (0.0, 1e6), (0.5, 1e4), "> 0"),
    "grade_percent": (0.0, "%", (-30.0, 30.0), (-15.0, 15.0), "in [-30, 30]"),
    "cross_slope_percent": (0.0, "%", (-30.0, 30.0), (-15.0, 15.0), "in [-30, 30]"),
    "radius_m": (0.0, "m", (-1e6, 1e6), (-1e6, 1e6), "0 (straight) or |radius| >= vehicle.track_m"),
    "speed_kmh": (None, "km/h", (0.0, 300.0), (0.0, 80.0), ">= 0"),
}
_SEGMENTS_ALLOWED = ("a list of tables {length_m = ..., grade_percent = ..., cross_slope_percent = ..., radius_m = ..., "
                     "speed_kmh = ...}")


def _parse_rows(k: Key, v, keys: dict, allowed: str, required=(), excluded=None) -> list:
    """A list of tables (route.segments, operation.events): every table's keys among ``keys`` ({name: (default,
    unit, bound, plausible, rule)}), each number finite and within its bound, the ``required`` ones given (the
    others None where their default is None); ``excluded``: {name: a value refused beside the bound}. Errors
    name ``key[i].name``."""
    if not isinstance(v, list) or not all(isinstance(row, dict) for row in v):
        raise ConfigError(k.name, v, allowed)
    out = []
    for i, table in enumerate(v):
        where = f"{k.name}[{i}]"
        unknown = sorted(set(table) - set(keys))
        if unknown:
            raise ConfigError(f"{where}.{unknown[0]}", table[unknown[0]], "one of the keys " + ", ".join(keys))
        row = {}
        for name, (default, unit, bound, _, rule) in keys.items():
            value = table.get(name, default)
            if value is None and name in required:
                raise ConfigError(f"{where}.{name}", NO_VALUE, f"{rule} ({unit}), required")
            if value is not None:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ConfigError(f"{where}.{name}", value, f"a finite number, {rule} ({unit})")
                if value < bound[0] or value > bound[1] or (excluded or {}).get(name) == value:
                    raise ConfigError(f"{where}.{name}", value, f"{rule} ({unit})")
                value = float(value)
            row[name] = value
        out.append(row)
    return out


def _parse_segments(k: Key, v) -> list:
    """route.segments: every segment a table of SEGMENT_KEYS; a missing speed_kmh is None here (the previous
    segment's end speed, resolved in :func:`route_segments`)."""
    return _parse_rows(k, v, SEGMENT_KEYS, _SEGMENTS_ALLOWED, required=("length_m",), excluded={"length_m": 0.0})


def route_segments(cfg: dict) -> list:
    """The route's segments with every speed resolved (a missing one: the previous segment's end speed, the first's
    road.speed_kmh)."""
    speed, out = cfg["road"]["speed_kmh"], []
    for seg in cfg["route"]["segments"]:
        speed = speed if seg["speed_kmh"] is None else seg["speed_kmh"]
        out.append({**seg, "speed_kmh": speed})
    return out


def at_speed(cfg: dict, speed_kmh: float) -> dict:
    """A copy of a resolved config driven at ``speed_kmh``: road.speed_kmh set and a route's whole speed profile
    scaled with it (every segment's speed times speed_kmh / road.speed_kmh), as montecarlo.speeds_kmh asks."""
    out = S.copy(cfg)
    factor = speed_kmh / cfg["road"]["speed_kmh"]
    out["road"]["speed_kmh"] = float(speed_kmh)
    out["route"]["segments"] = [{**g, "speed_kmh": None if g["speed_kmh"] is None else g["speed_kmh"] * factor}
                                for g in cfg["route"]["segments"]]
    return out


EVENT_KEYS = {  # key: (default, unit, bound, plausible, rule) of a lift or lower event; all required
    "start_s": (None, "s", (0.0, 1e6), (0.0, 3600.0), ">= 0"),
    "height_mm": (None, "mm", (-2000.0, 2000.0), (-500.0, 500.0), "a height change other than 0 within +-2000, + raises"),
    "rate_mm_s": (None, "mm/s", (0.0, 1000.0), (1.0, 100.0), "> 0 and at most 1000"),
}
_EVENTS_ALLOWED = "a list of tables {start_s = ..., height_mm = ..., rate_mm_s = ...}"
ACCUMULATOR_MODES = ("connected", "isolated", "compensated")


def _parse_events(k: Key, v) -> list:
    """operation.events: every event a table of EVENT_KEYS, all given, a rate > 0 and a height change other than 0;
    in the order given (:func:`_check_events` checks their times)."""
    return _parse_rows(k, v, EVENT_KEYS, _EVENTS_ALLOWED, required=tuple(EVENT_KEYS),
                       excluded={"rate_mm_s": 0.0, "height_mm": 0.0})


def operation_active(cfg: dict) -> bool:
    """Whether the supply circuit is in the model (``Options.operation``): levelling on or an event given. Without
    either its valves stay shut and it is left out, so that today's runs are unchanged (docs/model.md section 11)."""
    op = cfg.get("operation", {})
    return bool(op.get("levelling")) or bool(op.get("events"))


def event_end_s(event: dict, blend_s: float) -> float:
    """When an event ends (s): its start, |height| / rate at full rate and the blend (docs/model.md section 11)."""
    return event["start_s"] + abs(event["height_mm"]) / event["rate_mm_s"] + blend_s


def _range(lo, hi, lo_open=True, hi_open=True):
    text = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    return (lambda v: (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)), f"in {text}"


SCHEMA: tuple[Key, ...] = (
    # vehicle: platform, unsprung masses, tyres (seed Eqs. 21-25)
    _p("vehicle", "sprung_mass_kg", "kg", _POS, "sprung mass M (platform + payload)"),
    _p("vehicle", "roll_inertia_kgm2", "kg m^2", _POS, "roll inertia I_x of the sprung mass"),
    _p("vehicle", "pitch_inertia_kgm2", "kg m^2", _POS, "pitch inertia I_y of the sprung mass"),
    _p("vehicle", "track_m", "m", _POS, "track: lateral distance between the left and right suspension points"),
    Key("vehicle", "axle_x_m", "any", [2.5, -2.5], "m", f"a list of 2 to {MAX_LINES} finite numbers, strictly "
        "decreasing (front first)", "x of each axle line from the vehicle's reference point (ISO 8855: + forward); "
        "two suspensions per line", None, ("params", "vehicle", "axle_x_m", 1.0),
        parse=lambda v, k: _check_axles(k, v)),
    _p("vehicle", "cg_x_m", "m", (math.isfinite, "a finite number"), "x of the sprung mass's centre of gravity "
       "(+ forward)"),
    _p("vehicle", "cg_y_m", "m", (math.isfinite, "a finite number"), "y of the sprung mass's centre of gravity "
       "(+ left)"),
    _p("vehicle", "cg_z_m", "m", _NONNEG, "height of the centre of gravity above the ground: the moments M h (a + "
       "g theta) of the dynamics (docs/model.md section 10) and the stability angles (0: at the ground, no angles)"),
    _p("vehicle", "unsprung_mass_kg", "kg", _POS, "unsprung mass per suspension (balance arm + wheels)"),
    _p("vehicle", "tyre_stiffness_N_per_m", "N/m", _POS, "tyre vertical stiffness per suspension"),
    _p("vehicle", "tyre_damping_Ns_per_m", "N s/m", _NONNEG, "tyre vertical damping per suspension"),
    _p("vehicle", "seal_damping_Ns_per_m", "N s/m", _NONNEG, "cylinder seal damping, referred to the wheel"),
    # linkage: balance arm geometry (seed Fig. 3, Eqs. 1-6)
    _p("linkage", "L_AB_m", "m", _POS, "frame pivot B to cylinder head A"),
    _p("linkage", "L_BC_m", "m", _POS, "pivot B to the rod eye C on the balance arm"),
    _p("linkage", "L_BD_m", "m", _POS, "pivot B to the wheel axle D"),
    _p("linkage", "a_deg", "deg", _range(0.0, 180.0), "angle ABC at rest, from the frame line BA",
       "a_rad", U.DEG),
    _p("linkage", "j_deg", "deg", _range(-180.0, 180.0), "angle of the arm BD in Eq. 5, L2 = L_BD cos(a - j)",
       "j_rad", U.DEG),
    _p("linkage", "b_deg", "deg", _range(-180.0, 180.0), "mounting offset b of the cylinder (Eqs. 1, 3, 4)",
       "b_rad", U.DEG),
    # cylinder
    _p("cylinder", "bore_mm", "mm", _POS, "plunger bore d, area A = pi d^2 / 4", "bore_m", U.MM),
    _p("cylinder", "oil_column_m", "m", _POS, "oil column length x0 in the cylinder at rest"),
    _p("cylinder", "dead_volume_L", "L", _POS, "line and port oil volume per cylinder", "dead_volume_m3",
       U.LITRE),
    # oil
    _p("oil", "density_kg_m3", "kg/m^3", _POS, "oil density rho"),
    _p("oil", "bulk_modulus_Pa", "Pa", _POS, "effective bulk modulus K_eff (oil + hose compliance)"),
    _p("oil", "viscosity_Pa_s", "Pa s", _POS, "dynamic viscosity mu (laminar line resistance)"),
    # accumulator: one per cylinder, on that cylinder's node
    Key("accumulator", "connected", "bool", P.Accumulator().connected > 0.5, "-", "true or false",
        "2/2 valve: true connects the accumulators, false isolates them", None,
        ("params", "accumulator", "connected", 1.0)),
    Key("accumulator", "volume_L", "any", _si_default("accumulator", "volume_m3", U.LITRE), "L",
        "a number > 0, or a list of one per hydraulic group", "gas volume V0 of each accumulator (one per "
        "cylinder); a list: the value of each group's accumulators", None,
        ("params", "accumulator", "volume_m3", U.LITRE), parse=lambda v, k: _check_per_group(k, v)),
    Key("accumulator", "precharge_bar", "any", _si_default("accumulator", "precharge_Pa", U.BAR), "bar",
        "a number > 0, or a list of one per hydraulic group", "gas precharge p0, gauge, at the wall temperature; "
        "a list: the value of each group's accumulators", None,
        ("params", "accumulator", "precharge_Pa", U.BAR), parse=lambda v, k: _check_per_group(k, v)),
    _p("accumulator", "line_length_m", "m", _POS, "line length l_a from cylinder to accumulator"),
    _p("accumulator", "line_bore_mm", "mm", _POS, "line bore d_a (inertance, laminar resistance)",
       "line_bore_m", U.MM),
    _p("accumulator", "orifice_mm", "mm", _POS, "throttle orifice diameter d", "orifice_m", U.MM),
    _p("accumulator", "discharge_coefficient", "-", _range(0.0, 1.0, hi_open=False),
       "orifice discharge coefficient Cd"),
    _p("accumulator", "gamma", "-", (lambda v: v > 1, "> 1"), "ratio of specific heats of the gas (N2: 1.4)"),
    _p("accumulator", "wall_temperature_K", "K", _POS, "wall temperature T_w (precharge temperature)"),
    _p("accumulator", "thermal_time_constant_s", "s", _POS,
       "gas-to-wall heat exchange time constant tau (large: adiabatic, small: isothermal)"),
    # hydraulics
    Key("hydraulics", "groups", "any", "3-point", "-",
        'a partition of the cylinders 1..2N into at least three groups, or "3-point" / "4-point"',
        "cylinders linked into one hydraulic group (cylinders numbered line by line from the front, left before "
        "right: 1 FL, 2 FR, 3 RL, 4 RR for two lines); 3-point: both sides of the front half of the lines, the "
        "left and the right of the rear half", None, ("options", "groups"), parse=lambda v, k: _check_groups(k, v)),
    Key("hydraulics", "link_length_m", "float", 0.0, "m", ">= 0 (0: no links)", "length of the line joining each "
        "cylinder to its group's manifold; 0: every group is one lumped pressure node", _NONNEG[0],
        ("params", "link", "length_m", 1.0)),
    _p("hydraulics", "link_bore_mm", "mm", _POS, "bore of the link lines (inertance, laminar resistance)", "bore_m",
       U.MM, "link"),
    _p("hydraulics", "manifold_volume_L", "L", _POS, "oil volume of each group's manifold (with links)",
       "manifold_volume_m3", U.LITRE, "link"),
    # road
    Key("road", "kind", "str", "iso8608", "-", "one of " + ", ".join(ROAD_KINDS),
        "iso8608: random road of road.class; flat: no road input; profile: road.profile_csv",
        lambda v: v in ROAD_KINDS),
    Key("road", "class", "str", "B", "-", "one of A, B, C, D, E, F, G, H (ISO 8608)",
        "ISO 8608 roughness class (class mean Gd(0.1 /m))", parse=lambda v, k: _check_class(k, v)),
    Key("road", "speed_kmh", "float", 10.0, "km/h", "> 0", "vehicle speed", _POS[0]),
    Key("road", "seed", "int", 0, "-", "an integer in [0, 2^32)", "random seed of the ISO 8608 road",
        lambda v: 0 <= v < 2**32),
    Key("road", "n_min_per_m", "float", 0.011, "1/m", "> 0 and < road.n_max_per_m",
        "lowest spatial frequency of the ISO 8608 band", _POS[0]),
    Key("road", "n_max_per_m", "float", 2.83, "1/m", f"in (0, {0.5 / ROAD_DS_M:g}]",
        f"highest spatial frequency of the band (road sampled every {ROAD_DS_M:g} m)",
        lambda v: 0 < v <= 0.5 / ROAD_DS_M),
    Key("road", "profile_csv", "path", "", "-", 'a CSV file "s_m,left_mm,right_mm", required for kind "profile"',
        "measured road profile (relative to the config file's folder)"),
    # route: grades, cross-slopes, bends and speed changes (docs/model.md section 10)
    Key("route", "segments", "any", [], "-", _SEGMENTS_ALLOWED, "the route, segment after segment along the "
        "distance of line 1: length_m, grade_percent (+ uphill), cross_slope_percent (+ left side higher), radius_m "
        "(+ left turn; 0 or absent: straight), speed_kmh (at the segment's end; absent: the previous speed); none: "
        "today's level, straight road at road.speed_kmh", parse=lambda v, k: _parse_segments(k, v)),
    Key("route", "transition_m", "float", 5.0, "m", ">= 0", "length of the raised-cosine change of grade, "
        "cross-slope and curvature, centred on each segment boundary (overlapping ones add)", _NONNEG[0]),
    Key("route", "stability_limit_deg", "float", 7.0, "deg", "in (0, 90)", "smallest stability angle of the "
        "support a run may reach before a warning (needs vehicle.cg_z_m)", lambda v: 0 < v < 90),
    # operation: lifting, lowering and levelling (docs/model.md section 11)
    Key("operation", "levelling", "bool", False, "-", "true or false", "closed-loop levelling per group on the "
        "platform's filtered tilt and mean height; false: lift and lower events run on their feed-forward alone"),
    Key("operation", "k_p_per_s", "float", round(1.0 / 3.0, 4), "1/s", ">= 0", "the levelling loop's proportional "
        "gain (default 1/(3 filter_s) for filter_s = 1 s)", _NONNEG[0]),
    Key("operation", "k_i_per_s2", "float", round(1.0 / 27.0, 4), "1/s^2", ">= 0", "its integral gain (default "
        "1/(27 filter_s^2))", _NONNEG[0]),
    _p("operation", "filter_s", "s", _POS, "time constant of the first-order filter on the levelling sensors "
       "(inclinometer, strokes) and the command"),
    _p("operation", "blend_s", "s", _POS, "raised-cosine blend of the command's velocity at each end of an event"),
    Key("operation", "accumulators", "str", "compensated", "-", "one of " + ", ".join(ACCUMULATOR_MODES),
        "the accumulators during an event: connected (2/2 valve open), isolated (closed), compensated (closed, "
        "their pressure kept at the cylinders' by a pilot flow: the seed's circuit)",
        lambda v: v in ACCUMULATOR_MODES),
    Key("operation", "events", "any", [], "-", _EVENTS_ALLOWED, "lift and lower events: start_s, height_mm "
        "(+ raises, - lowers), rate_mm_s; the commanded height holds after each", parse=lambda v, k: _parse_events(k, v)),
    _p("operation", "compensation_s", "s", _POS, "time constant of the compensated accumulators behind their "
       "cylinders' pressure"),
    _p("operation", "valve_flow_L_per_min", "L/min", _POS, "rated flow of each group's proportional valve section",
       "valve_flow_m3s", U.LITRE / 60.0),
    _p("operation", "valve_lag_s", "s", _POS, "first-order lag of a valve section behind its command"),
    _p("operation", "pump_flow_L_per_min", "L/min", _POS, "largest flow of the load-sensing pump, shared by the "
       "raising sections", "pump_flow_m3s", U.LITRE / 60.0),
    _p("operation", "pump_margin_bar", "bar", _POS, "load sensing: the pump runs at the highest group pressure "
       "plus this", "pump_margin_Pa", U.BAR),
    _p("operation", "pump_max_bar", "bar", _POS, "the pump's maximum pressure", "pump_max_Pa", U.BAR),
    _p("operation", "compensator_bar", "bar", _POS, "pressure drop a section's compensator needs to deliver its "
       "command (below the pump's margin)", "compensator_Pa", U.BAR),
    _p("operation", "lowering_min_bar", "bar", _POS, "group pressure down to which lowering is compensated",
       "lowering_min_Pa", U.BAR),
    _p("operation", "relief_bar", "bar", _POS, "set pressure of each group's relief valve", "relief_Pa", U.BAR),
    _p("operation", "relief_override_bar", "bar", _POS, "pressure above the set one at the relief valve's rated "
       "flow", "relief_override_Pa", U.BAR),
    _p("operation", "relief_flow_L_per_min", "L/min", _POS, "the relief valve's rated flow", "relief_flow_m3s",
       U.LITRE / 60.0),
    # impact: external load on the platform
    Key("impact", "force_N", "float", _si_default("impact", "force_N"), "N", "of any sign",
        "downward force on the platform (rectangular pulse); 0: none", None,
        ("params", "impact", "force_N", 1.0)),
    _p("impact", "longitudinal_m", "m", (math.isfinite, "a finite number"), "x of the point of application "
       "from the reference point (+ forward)"),
    _p("impact", "lateral_m", "m", (math.isfinite, "a finite number"), "y of the point of application from the "
       "reference point (+ left)"),
    Key("impact", "time_s", "float", _si_default("impact", "time_s"), "s", ">= 0",
        "start of the pulse (at or after the end of the run: no impact)", _NONNEG[0],
        ("params", "impact", "time_s", 1.0)),
    Key("impact", "duration_s", "float", _si_default("impact", "duration_s"), "s", ">= 0",
        "length of the pulse", _NONNEG[0], ("params", "impact", "duration_s", 1.0)),
    # solver
    Key("solver", "duration_s", "float", _OPT.duration_s, "s", "> 0", "simulated time", _POS[0],
        ("options", "duration_s")),
    Key("solver", "dt_s", "any", AUTO, "s", f'"{AUTO}", or a step > 0 that divides solver.duration_s, within the '
        "stability limit", f'fixed integration step; "{AUTO}": the largest that keeps the pressure band and peak within '
        "solver.tolerance_bar (chosen by a pilot run, reported in summary.json)", parse=lambda v, k: _parse_dt(v, k)),
    Key("solver", "tolerance_bar", "float", TOLERANCE_BAR, "bar", "> 0",
        f'error allowed on the pressure band and peak when solver.dt_s = "{AUTO}"', _POS[0]),
    Key("solver", "metrics_from_s", "float", _OPT.metrics_from_s, "s", ">= 0 and below solver.duration_s",
        "start of the window of the pressure band, height change, Wk RMS, tyre load and travel (seed: after "
        "5 s, once the start has settled)", _NONNEG[0], ("options", "metrics_from_s")),
    Key("solver", "method", "str", AUTO, "-", f'"{AUTO}", or one of ' + ", ".join(METHODS),
        f'"{AUTO}": with solver.dt_s = "{AUTO}", the cheapest method that meets solver.tolerance_bar (rosenbrock or '
        "rk4, chosen by the pilot with the step, reported in summary.json), rosenbrock with a given step; "
        "rosenbrock: linearly implicit in the hydraulics (stiff orifices, stops), explicit in the mechanics; "
        "rosenbrock-dense: the same with the full Jacobian (slower reference); rk4: explicit",
        lambda v: v == AUTO or v in METHODS),
    Key("solver", "sensitivity", "str", _OPT.sensitivity, "-", "one of " + ", ".join(SENSITIVITIES),
        "derivatives of the rosenbrock methods (sizing, calibration): exact: of the computed solution; "
        "w-method: the W-matrix held constant, the same order 3, about 3x cheaper in forward mode",
        lambda v: v in SENSITIVITIES, ("options", "sensitivity")),
)

SECTION_TITLES = {
    "vehicle": "platform, unsprung masses and tyres (seed Eqs. 21-25)",
    "linkage": "balance-arm geometry (seed Fig. 3, Eqs. 1-6)",
    "cylinder": "suspension cylinder",
    "oil": "hydraulic oil",
    "accumulator": "diaphragm gas accumulator, one per cylinder, behind a line and an orifice",
    "hydraulics": "hydraulic grouping of the cylinders, and the links within a group",
    "road": "road input",
    "route": "the route on top of the road: ramps, camber, bends, speed changes",
    "operation": "lifting, lowering and levelling: the pump, the valve sections, relief valves, events",
    "impact": "external load pressing down on the platform",
    "solver": "fixed-step integration",
}
# Physical bounds (refused beyond) and plausible ranges (a warning beyond) of every number, in the key's unit:
# (bound, plausible), (lower, upper) each, None for no limit that side (diffsusp.setup.schema; docs/config.md). The
# bounds are of a road vehicle on tyres: nothing longer or wider than 200 m, heavier than 10 000 t, or faster
# than 300 km/h; rated hydraulics up to 1 000 bar. The plausible ranges span the vehicles of this class.
LIMITS = {
    "vehicle.sprung_mass_kg": ((None, 1e7), (1e3, 2e6)),
    "vehicle.roll_inertia_kgm2": ((None, 1e10), (1e2, 1e8)),
    "vehicle.pitch_inertia_kgm2": ((None, 1e11), (1e3, 1e9)),
    "vehicle.track_m": ((None, 20.0), (0.5, 6.0)),
    "vehicle.axle_x_m": ((-200.0, 200.0), (-50.0, 50.0)),
    "vehicle.cg_x_m": ((-200.0, 200.0), (-50.0, 50.0)),
    "vehicle.cg_y_m": ((-20.0, 20.0), (-3.0, 3.0)),
    "vehicle.cg_z_m": ((None, 50.0), (0.0, 10.0)),
    "vehicle.unsprung_mass_kg": ((None, 1e5), (10.0, 1e4)),
    "vehicle.tyre_stiffness_N_per_m": ((None, 1e10), (1e5, 5e7)),
    "vehicle.tyre_damping_Ns_per_m": ((None, 1e8), (0.0, 1e6)),
    "vehicle.seal_damping_Ns_per_m": ((None, 1e8), (0.0, 1e6)),
    "linkage.L_AB_m": ((None, 10.0), (0.05, 3.0)),
    "linkage.L_BC_m": ((None, 10.0), (0.05, 3.0)),
    "linkage.L_BD_m": ((None, 10.0), (0.05, 3.0)),
    "linkage.a_deg": ((0.0, 180.0), (20.0, 160.0)),
    "linkage.j_deg": ((-180.0, 180.0), (-90.0, 90.0)),
    "linkage.b_deg": ((-180.0, 180.0), (-90.0, 90.0)),
    "cylinder.bore_mm": ((None, 2000.0), (20.0, 500.0)),
    "cylinder.oil_column_m": ((None, 10.0), (0.01, 2.0)),
    "cylinder.dead_volume_L": ((None, 1000.0), (0.01, 50.0)),
    "oil.density_kg_m3": ((None, 2e4), (700.0, 1100.0)),  # mercury is 13 600
    "oil.bulk_modulus_Pa": ((None, 1e10), (1e8, 2.5e9)),  # mineral oil alone is 1.4-2 GPa; hoses lower it
    "oil.viscosity_Pa_s": ((None, 100.0), (1e-3, 1.0)),
    "accumulator.volume_L": ((None, 1000.0), (0.05, 100.0)),
    "accumulator.precharge_bar": ((None, 1000.0), (1.0, 400.0)),  # accumulators are rated to 350-690 bar
    "accumulator.line_length_m": ((None, 200.0), (0.0, 10.0)),
    "accumulator.line_bore_mm": ((None, 500.0), (3.0, 100.0)),
    "accumulator.orifice_mm": ((None, 500.0), (0.5, 50.0)),
    "accumulator.discharge_coefficient": ((0.0, 1.0), (0.5, 1.0)),
    "accumulator.gamma": ((1.0, 3.0), (1.2, 1.8)),  # nitrogen: 1.4 ideal, up to about 1.8 at high pressure
    "accumulator.wall_temperature_K": ((None, 600.0), (230.0, 370.0)),  # -40 to +100 C
    "accumulator.thermal_time_constant_s": ((None, 1e6), (0.1, 1000.0)),
    "hydraulics.link_length_m": ((None, 200.0), (0.0, 30.0)),
    "hydraulics.link_bore_mm": ((None, 500.0), (5.0, 100.0)),
    "hydraulics.manifold_volume_L": ((None, 1000.0), (0.01, 100.0)),
    "road.speed_kmh": ((None, 300.0), (0.5, 80.0)),
    "road.seed": ((0, 2**32 - 1), (0, 2**32 - 1)),
    "road.n_min_per_m": ((None, 10.0), (0.005, 0.1)),
    "road.n_max_per_m": ((0.0, 0.5 / ROAD_DS_M), (0.5, 0.5 / ROAD_DS_M)),
    "route.transition_m": ((None, 1e4), (0.0, 200.0)),
    "route.stability_limit_deg": ((0.0, 90.0), (3.0, 20.0)),
    "operation.k_p_per_s": ((None, 1e3), (0.0, 5.0)),
    "operation.k_i_per_s2": ((None, 1e3), (0.0, 2.0)),
    "operation.filter_s": ((None, 1e3), (0.05, 10.0)),
    "operation.blend_s": ((None, 1e3), (0.1, 10.0)),
    "operation.compensation_s": ((None, 1e3), (0.05, 5.0)),
    "operation.valve_flow_L_per_min": ((None, 1e5), (5.0, 1000.0)),
    "operation.valve_lag_s": ((None, 10.0), (0.005, 0.5)),
    "operation.pump_flow_L_per_min": ((None, 1e5), (5.0, 2000.0)),
    "operation.pump_margin_bar": ((None, 1000.0), (5.0, 50.0)),
    "operation.pump_max_bar": ((None, 1000.0), (50.0, 700.0)),
    "operation.compensator_bar": ((None, 1000.0), (2.0, 30.0)),  # and below operation.pump_margin_bar
    "operation.lowering_min_bar": ((None, 1000.0), (1.0, 30.0)),
    "operation.relief_bar": ((None, 1000.0), (50.0, 700.0)),
    "operation.relief_override_bar": ((None, 1000.0), (1.0, 50.0)),
    "operation.relief_flow_L_per_min": ((None, 1e5), (5.0, 1000.0)),
    "impact.force_N": ((-1e8, 1e8), (-1e6, 1e6)),  # 1e6 N: 100 t dropped on the platform
    "impact.longitudinal_m": ((-200.0, 200.0), (-50.0, 50.0)),
    "impact.lateral_m": ((-20.0, 20.0), (-3.0, 3.0)),
    "impact.time_s": ((None, 1e6), (0.0, 3600.0)),
    "impact.duration_s": ((None, 1e6), (0.0, 10.0)),
    "solver.duration_s": ((None, 1e6), (0.1, 3600.0)),
    "solver.dt_s": ((None, 1.0), (1e-5, 0.01)),  # a tiny step is refused by the time budget (diffsusp.setup.budget)
    "solver.tolerance_bar": ((None, 1000.0), (1e-4, 1.0)),
    "solver.metrics_from_s": ((None, 1e6), (0.0, 3600.0)),
}
SCHEMA = S.with_limits(SCHEMA, LIMITS)

# The core sections, read by every command, in the order of the printed config.
CORE: tuple[Section, ...] = tuple(Section(name, title, tuple(k for k in SCHEMA if k.section == name))
                                  for name, title in SECTION_TITLES.items())
SECTIONS: tuple[str, ...] = tuple(s.name for s in CORE)
_BY_NAME = {k.name: k for k in SCHEMA}


def key(name: str) -> Optional[Key]:
    """The core key ``section.key``, or None."""
    return _BY_NAME.get(name)


def defaults() -> dict:
    """The default config, by section: the default vehicle in engineering units."""
    return {s.name: S.defaults(s) for s in CORE}


# ------------------------------------------------------------------------------------------------ loading
def read_toml(path) -> dict:
    """The TOML document of a config file; ConfigError naming --config if it cannot be read or parsed."""
    try:
        with open(path, "rb") as f:
            data = f.read()
        # A byte-order mark, as some Windows editors write, is no content (CSV files accept it too).
        return tomllib.loads(data.removeprefix(b"\xef\xbb\xbf").decode("utf-8"))
    except OSError as e:
        raise ConfigError("--config", str(path), f"a readable TOML file ({e.strerror or type(e).__name__})") from None
    except UnicodeDecodeError as e:
        raise ConfigError("--config", str(path), f"a UTF-8 text file ({e.reason})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("--config", str(path), f"valid TOML: {_one_line(str(e))}") from None
    except ValueError:  # Python's int() refuses more than 4300 digits
        raise ConfigError("--config", str(path), "valid TOML with integers of at most 4300 digits") from None


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def parse_override(text: str):
    """``"section.key=value"`` -> (section, key, value); the value is a TOML value, or a bare word as string."""
    if not isinstance(text, str) or "=" not in text:
        raise ConfigError("--set", text, 'section.key=value, e.g. accumulator.volume_L=1.0 or road.class="C"')
    name, raw = (s.strip() for s in text.split("=", 1))
    parts = name.split(".")
    if len(parts) != 2 or not all(parts):
        raise ConfigError("--set", text, 'section.key=value with one dot in the name, e.g. accumulator.volume_L=1.0')
    try:
        doc = tomllib.loads(f"v = {raw}")
        if set(doc) != {"v"}:
            raise ValueError
        value = doc["v"]
    except (tomllib.TOMLDecodeError, ValueError):
        value = raw  # a bare word (road.class=C, solver.method=rk4, a path): the type check judges it
    if isinstance(value, float) and math.isinf(value) and "inf" not in raw.lower():
        raise ConfigError(name, NO_VALUE, f"{raw} is beyond the float range (+-1.8e308); allowed: a finite number")
    return parts[0], parts[1], value


def _section_of(name: str, accepted: dict, value) -> Section:
    """The accepted section called ``name``; a one-line error for another command's section or a typo."""
    if name in accepted:
        return accepted[name]
    other = S.REGISTRY.get(name)
    if other is not None and other.command:
        raise ConfigError(f"[{name}]", NO_VALUE, f"a section of `diffsusp {other.command}`, which this command "
                                                 f"does not read; this one reads: {', '.join(accepted)}")
    S.unknown(name, list(accepted), "section", f"[{name}]")


# Keys that moved to another section: the old name gets the new one in its error.
MOVED = {"montecarlo.metrics_from_s": "solver.metrics_from_s", "design.metrics_from_s": "solver.metrics_from_s"}


def _place(raw: dict, accepted: dict, section: str, key: str, value, base_dir: str):
    if f"{section}.{key}" == "vehicle.wheelbase_m":
        half = f"{value / 2:g}" if S.is_number(value) else "w/2"
        raise ConfigError("vehicle.wheelbase_m", value, f"a key replaced by the axle lines' positions: write "
                                                        f"vehicle.axle_x_m = [{half}, -{half}] (front first)")
    if f"{section}.{key}" in MOVED:
        raise ConfigError(f"{section}.{key}", value, f"a key now named {MOVED[f'{section}.{key}']} (one window "
                                                     "for every command)")
    sec = _section_of(section, accepted, value)
    if key not in sec.names:
        S.unknown(f"{section}.{key}", sec.names, f"key of [{section}]", value)
    if sec.key(key).kind == "path" and isinstance(value, str) and value:
        value = os.path.normpath(os.path.join(base_dir, os.path.expanduser(value)))
    raw[section][key] = value


def load_config(path=None, overrides: Sequence[str] = (), sections: Sequence[Section] = ()) -> dict:
    """Resolved config (engineering units) from an optional TOML file and ``section.key=value`` overrides.

    The one loader of every section: the core sections (:data:`CORE`) always, and the ``sections`` of the
    command at hand (a study's ``[design]``, ``[montecarlo]``, ``[calibrate]``). Precedence: defaults < file <
    overrides. Returns ``{section: {key: value}}`` with every key; raises ConfigError on the first problem
    found. The checks that need the model (time step, precharge) run in :func:`diffsusp.setup.build.run`.
    """
    accepted = {s.name: s for s in CORE + tuple(sections)}
    raw = {name: {} for name in accepted}
    if path is not None:
        doc = read_toml(path)
        base = os.path.dirname(os.path.abspath(path))
        for section, table in doc.items():
            if not isinstance(table, dict):
                if section in accepted or section in S.REGISTRY:
                    raise ConfigError(section, table, f"a table: write it as [{section}] followed by its keys")
                owner = [name for name, sec in accepted.items() if section in sec.names]
                where = f"[{owner[0]}]" if owner else f"its [section] (sections: {', '.join(accepted)})"
                raise ConfigError(section, table, f"a key at the top level of the file, outside any section: write "
                                                  f"it under {where}")
            for k, value in table.items():
                _place(raw, accepted, section, k, value, base)
    for text in overrides:
        section, k, value = parse_override(text)
        _place(raw, accepted, section, k, value, os.getcwd())

    cfg = defaults()
    for k in SCHEMA:
        if k.key in raw[k.section]:
            cfg[k.section][k.key] = S.check_value(k, raw[k.section][k.key])
    _check_relations(cfg)
    for sec in sections:
        values = S.defaults(sec, cfg)
        for k in sec.keys:
            if k.key in raw[sec.name]:
                values[k.key] = S.check_value(k, raw[sec.name][k.key])
        cfg[sec.name] = sec.check(values, cfg) if sec.check else values
    return cfg


def with_values(cfg: dict, values: dict) -> dict:
    """A copy of a resolved config with ``{"section.key": value}`` applied (core keys; paths against the working
    directory) and checked as :func:`load_config` checks them, the rules between keys included."""
    accepted = {s.name: s for s in CORE}
    raw = {name: {} for name in accepted}
    for name, value in values.items():
        section, _, k = name.partition(".")
        _place(raw, accepted, section, k, value, os.getcwd())
    out = S.copy(cfg)
    for section, table in raw.items():
        for k, value in table.items():
            out[section][k] = S.check_value(accepted[section].key(k), value)
    _check_relations(out)
    return out


def _check_class(k: Key, v: str) -> str:
    c = v.strip().upper()
    if c not in ROAD_CLASSES:
        raise ConfigError(k.name, v, k.allowed)
    return c


def _check_axles(k: Key, v) -> list:
    if isinstance(v, list) and len(v) > MAX_LINES:  # before any work: the step's pilot on 400 cylinders takes minutes
        raise ConfigError(k.name, NO_VALUE, f"{len(v)} axle lines given; allowed: {k.allowed}, the layouts the "
                          "model is sized and tested for (docs/performance.md, larger layouts)")
    if not (isinstance(v, list) and len(v) >= 2 and all(S.is_number(x) and math.isfinite(x) for x in v)):
        raise ConfigError(k.name, v, k.allowed + " (m), e.g. [2.5, -2.5]; one axle line has no pitch support"
                          if isinstance(v, list) and len(v) == 1 else k.allowed + " (m), e.g. [2.5, -2.5]")
    v = [float(x) for x in v]
    for x in v:
        S.check_bound(k, x, shown=v)
    bad = next((i for i in range(1, len(v)) if not v[i] < v[i - 1]), None)
    if bad is not None:
        what = "repeated" if v[bad] == v[bad - 1] else "not below the one before"
        raise ConfigError(k.name, v, f"{k.allowed}: line {bad + 1} at {v[bad]:g} m is {what} ({v[bad - 1]:g} m)")
    return v


def _check_per_group(k: Key, v):
    """A positive number, or a list of positive numbers (one per group; its length is checked with the groups)."""
    values = v if isinstance(v, list) else [v]
    if not values or not all(S.is_number(x) and math.isfinite(x) and x > 0 for x in values):
        raise ConfigError(k.name, v, f"{k.allowed}, each finite and > 0 ({k.unit})")
    for x in values:
        S.check_bound(k, x, shown=v if isinstance(v, list) else None)
    return [float(x) for x in v] if isinstance(v, list) else float(v)


def _check_groups(k: Key, v):
    """A preset name, or a list of non-empty lists of cylinder numbers >= 1 (the partition of 1..2N is checked
    with the axle lines, :func:`groups_of`)."""
    if isinstance(v, str) and v in GROUP_PRESETS:
        return v
    if not (isinstance(v, list) and v and all(isinstance(g, list) for g in v)):
        raise ConfigError(k.name, v, k.allowed + ", e.g. [[1, 2], [3], [4]]")
    flat = [c for g in v for c in g]
    bad = [c for c in flat if not (isinstance(c, int) and not isinstance(c, bool) and c >= 1)]
    if bad:
        raise ConfigError(k.name, v, f"{k.allowed}: {bad[0]!r} is not a cylinder number")
    if any(len(g) == 0 for g in v):
        raise ConfigError(k.name, v, f"{k.allowed}: a group is empty")
    return [list(g) for g in v]


def groups_of(cfg: dict) -> list:
    """The hydraulic groups of a resolved config as lists of 1-based cylinders, presets resolved for its axle
    lines; ConfigError unless they partition 1..2N into at least three groups with centres not on one line."""
    from ..core import layout

    k, v = key("hydraulics.groups"), cfg["hydraulics"]["groups"]
    axles = cfg["vehicle"]["axle_x_m"]
    n = 2 * len(axles)
    if isinstance(v, str):
        groups = [[c + 1 for c in g] for g in P.PRESETS[v](len(axles))]
    else:
        groups = v
        flat = [c for g in v for c in g]
        twice = sorted({c for c in flat if flat.count(c) > 1})
        missing = [c for c in range(1, n + 1) if c not in flat]
        above = sorted(c for c in flat if c > n)
        if twice or missing or above:
            what = "; ".join(([f"cylinder {', '.join(map(str, above))} above 2N = {n}"] if above else [])
                             + ([f"cylinder {', '.join(map(str, twice))} in more than one group"] if twice else [])
                             + ([f"cylinder {', '.join(map(str, missing))} missing"] if missing else []))
            raise ConfigError(k.name, v, f"a partition of the cylinders 1..{n} ({len(axles)} axle lines): {what}")
    if len(groups) < 3:
        raise ConfigError(k.name, v, f"at least three groups (got {len(groups)}): a platform on fewer hydraulic "
                                     "groups has no static equilibrium in roll and pitch")
    centres = layout.group_centres(axles, cfg["vehicle"]["track_m"], [[c - 1 for c in g] for g in groups])
    if layout.collinear(centres):
        raise ConfigError(k.name, v, "groups whose load centres are not all on one line (these are: "
                                     + ", ".join(f"({x:g}, {y:g}) m" for x, y in centres)
                                     + "), or the platform cannot be held in roll or pitch")
    return groups


def _check_relations(cfg: dict):
    """Rules between keys that need no model."""
    road = cfg["road"]
    if not road["n_min_per_m"] < road["n_max_per_m"]:
        raise ConfigError("road.n_min_per_m", road["n_min_per_m"],
                          f"a value below road.n_max_per_m = {road['n_max_per_m']:g} (1/m)")
    if road["kind"] == "profile" and not road["profile_csv"]:
        raise ConfigError("road.profile_csv", road["profile_csv"],
                          'a CSV file "s_m,left_mm,right_mm", required when road.kind = "profile"')

    sol = cfg["solver"]
    dur, dt = sol["duration_s"], sol["dt_s"]
    if dt == AUTO:
        pass
    elif dt > dur * (1 + DT_TOLERANCE):
        raise ConfigError("solver.dt_s", dt, f"a step (s) at most solver.duration_s = {dur:g} s")
    elif abs(dur / dt - round(dur / dt)) > DT_TOLERANCE * dur / dt:
        n = dur / dt
        raise ConfigError("solver.dt_s", dt, f"a step (s) that divides solver.duration_s = {dur:g} s "
                                             f"(within {DT_TOLERANCE:g} relative), e.g. {dur / math.ceil(n):.6g}")

    if not sol["metrics_from_s"] < dur:
        raise ConfigError("solver.metrics_from_s", sol["metrics_from_s"],
                          f"a window start (s) below solver.duration_s = {dur:g} s, or the windowed metrics (pressure "
                          f"band, height change) would be empty; e.g. --set solver.metrics_from_s={0.25 * dur:g}")

    track = cfg["vehicle"]["track_m"]
    for i, seg in enumerate(cfg["route"]["segments"]):
        if seg["radius_m"] != 0 and abs(seg["radius_m"]) < track:
            raise ConfigError(f"route.segments[{i}].radius_m", seg["radius_m"],
                              f"0 (straight) or a radius (m) of at least the track vehicle.track_m = {track:g} m")

    _check_events(cfg)
    _check_geometry(cfg["linkage"])
    n_groups = len(groups_of(cfg))
    for name in ("accumulator.volume_L", "accumulator.precharge_bar"):
        section, k = name.split(".")
        v = cfg[section][k]
        if isinstance(v, list) and len(v) != n_groups:
            raise ConfigError(name, v, f"one number, or a list of one per hydraulic group ({n_groups} groups, "
                                       f"got {len(v)})")


def _check_events(cfg: dict):
    """The events inside the run, in time order and apart, and the pump's pressures in their order."""
    op, dur = cfg["operation"], cfg["solver"]["duration_s"]
    previous_end = -math.inf
    for i, event in enumerate(op["events"]):
        end = event_end_s(event, op["blend_s"])
        if event["start_s"] < previous_end:
            raise ConfigError(f"operation.events[{i}].start_s", event["start_s"],
                              f"a start (s) at or after the end of the event before it, {previous_end:g} s (events "
                              "in time order, none overlapping another)")
        length = end - event["start_s"]
        if length > dur * (1 + DT_TOLERANCE):
            raise ConfigError(f"operation.events[{i}].rate_mm_s", event["rate_mm_s"],
                              f"a rate (mm/s) at which the event fits in the run: |height| / rate + operation.blend_s"
                              f" = {length:g} s is longer than solver.duration_s = {dur:g} s")
        if end > dur * (1 + DT_TOLERANCE):
            raise ConfigError(f"operation.events[{i}].start_s", event["start_s"],
                              f"a start (s) at most {dur - length:g} s, so that the event (|height| / rate + "
                              f"operation.blend_s = {length:g} s) ends inside the run of solver.duration_s = {dur:g} s")
        previous_end = end
    if not op["compensator_bar"] < op["pump_margin_bar"]:
        raise ConfigError("operation.compensator_bar", op["compensator_bar"],
                          f"a drop (bar) below operation.pump_margin_bar = {op['pump_margin_bar']:g} bar, or the "
                          "highest group is throttled by construction")


def _check_geometry(link: dict):
    """The balance arm's static position must exist and carry load: |sin(a - j)| < 1, L1 > 0, L2 > 0."""
    a, j, b = (link[k] * U.DEG for k in ("a_deg", "j_deg", "b_deg"))
    ab, bc = link["L_AB_m"], link["L_BC_m"]
    s = math.sin(a - j)
    if not -1.0 < s < 1.0:
        raise ConfigError("linkage.j_deg", link["j_deg"],
                          f"an angle with |sin(a - j)| < 1 (a_deg = {link['a_deg']:g}): the arm has no wheel travel")
    if not math.cos(a - j) > 0:
        raise ConfigError("linkage.j_deg", link["j_deg"],
                          f"an angle with cos(a - j) > 0 (a_deg = {link['a_deg']:g}): the wheel lever arm "
                          "L2 = L_BD cos(a - j) must be positive at rest")
    ac = math.sqrt(max(ab**2 + bc**2 - 2 * ab * bc * math.cos(a - b), 0.0))
    if not (ac > 0 and ab * bc * math.sin(a - b) / ac > 0):
        raise ConfigError("linkage.a_deg", link["a_deg"],
                          f"an angle with sin(a - b) > 0 and a cylinder length AC > 0 at rest (b_deg = "
                          f"{link['b_deg']:g}): the cylinder lever arm L1 = L_AB L_BC sin(a - b) / AC must be positive")


def implausible(cfg: dict) -> list:
    """The warnings of a resolved config's numbers outside their plausible ranges (every section it holds that
    is declared); a key that defaults to another's value is left to that key."""
    out = []
    for name, values in cfg.items():
        section = S.REGISTRY.get(name)
        for k in section.keys if section else ():
            src = k.default_from.split(".") if k.default_from else None
            if src and values[k.key] in (cfg[src[0]][src[1]], [cfg[src[0]][src[1]]]):
                continue
            text = S.implausible(k, values[k.key]) if k.key in values else None
            if text:
                out.append(text)
    for key, rows, keys in (("route.segments", cfg.get("route", {}).get("segments", []), SEGMENT_KEYS),
                            ("operation.events", cfg.get("operation", {}).get("events", []), EVENT_KEYS)):
        for i, row in enumerate(rows):
            for name, (_, unit, _, plausible, _) in keys.items():
                value = row[name]
                if value is not None and not plausible[0] <= value <= plausible[1]:
                    what = " (the small-angle model's range)" if unit == "%" else ""
                    out.append(f"{key}[{i}].{name} = {value:g} {unit} is outside the plausible range "
                               f"[{plausible[0]:g}, {plausible[1]:g}] {unit}{what}; the run goes on")
    return out


# ------------------------------------------------------------------------------------------------ building
def warn(message: str):
    """The default warning of every check: one ``warning: ...`` line on stderr."""
    print(f"warning: {_one_line(message)}", file=sys.stderr)


def _parse_dt(v, k: Key):
    """solver.dt_s: "auto" or a positive finite number of seconds."""
    if v == AUTO:
        return AUTO
    if isinstance(v, str):
        raise ConfigError(k.name, v, f'"{AUTO}" or a step > 0 (s)')
    return S.check_value(dataclasses.replace(k, kind="float", parse=None, ok=_POS[0], allowed=f'> 0 or "{AUTO}"'), v)



# ------------------------------------------------------------------------------------------------ printing
def to_toml(cfg: Optional[dict] = None, sections: Sequence[Section] = ()) -> str:
    """A resolved config as TOML, one commented line per key (unit, allowed values, meaning)."""
    cfg = defaults() if cfg is None else cfg
    header = ["# diffsusp configuration (engineering units; every key is optional, a missing key takes the",
              "# default vehicle's value). Run it with: diffsusp simulate --config FILE"]
    return S.to_toml(CORE + tuple(sections), cfg, header)


MARKDOWN_HEADER = """# Configuration keys

Every key of every section of a diffsusp config file (TOML), with its type, default, unit and allowed
values. Every key is optional: a missing key takes the default vehicle's value. Precedence: defaults <
`--config FILE` < `--set section.key=value`. The core sections are read by every command; a study's
section only by its command. Pressures are gauge. Axes ISO 8855 from the vehicle's reference point: x
forward, y left, z up. Cylinders are numbered 1..2N line by line from the front, left before right (two
lines: 1 FL, 2 FR, 3 RL, 4 RR; more: 1L, 1R, 2L, ...).

Every number has a **physical bound** (inclusive; in lists, each element): beyond it no vehicle of this class
exists (nothing longer than 200 m, heavier than 10 000 t or rated above 1 000 bar), and the value is refused in
one line naming the key, with nothing run. Within it, the **plausible** range spans the vehicles diffsusp is
meant for; a value beyond it (often a value in the wrong unit) runs, with one warning line naming the key. A
measured trace (`[calibrate]`) is checked the same way: gauge pressure within [-1.01325, 1000] bar (plausible
[0, 400]), height within 10 m (plausible 1 m), time within [0, 1e6] s.

This file is generated from the schema (`diffsusp config --markdown > docs/config.md`); a test keeps the two
the same.

"""


def schema_markdown(sections: Sequence[Section] = ()) -> str:
    """The keys of the core sections and of ``sections`` as Markdown tables (docs/config.md)."""
    return MARKDOWN_HEADER + S.markdown(CORE + tuple(sections))


def help_text() -> str:
    """Compact list of the core keys for ``--help``."""
    return S.help_text(CORE)
