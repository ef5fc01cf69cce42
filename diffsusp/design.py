"""Accumulator sizing by gradient descent through the whole rollout, robust over a batch of random roads.

The seed sized its accumulator (volume V0, precharge p0) with a grid of co-simulations (seed section 4.4,
Figs. 11-12). Here the design variables (default ``accumulator.volume_L`` and ``accumulator.precharge_bar``;
optionally the orifice and line sizes) are moved by a constrained gradient method through
:func:`diffsusp.simulate.simulate`, run on a batch of ISO 8608 roads at once (``vmap``).

Problem, over the design z = log(x) (x in engineering units, so that one step is a relative change and
every variable has the same scale), inside the box lo <= x <= hi (catalogue bounds, kept by projection)::

    minimise   f(x) = E_roads[ J_road(x) ] + c_V * V0          (J: see OBJECTIVES; c_V: volume cost)
    subject to g_i(x) <= 0,  i in CONSTRAINTS (each a value over its limit minus 1, worst road)

Constraints (model spec sections 4 and 7; each is reported at the answer with its value and whether it is
active): impact pressure <= 20 bar; platform height change <= 50 mm; diaphragm pressure ratio
p_max / p0 <= 8 (gauge pressures); precharge <= 0.9 x the lowest working pressure; the accumulator never
empty while driving; the volume within its catalogue bounds (the box).

Every constraint is evaluated on the smooth metrics with a margin that makes it a guarantee for the hard
metrics: a mean-log-sum-exp soft maximum over n samples with temperature tau lies in [max - tau log n, max]
(:mod:`diffsusp.metrics`), so ``smooth + tau log n`` bounds the hard maximum from above (twice that for a
max - min). Over the roads the worst case is a log-sum-exp with a small temperature, again an upper bound.
So a design that satisfies the smooth constraints satisfies the hard ones.

Method: augmented Lagrangian (Powell-Hestenes-Rockafellar) for the inequality constraints, with the merit
(f normalised by its value at the start, f^ = f / f_0)::

    Phi(z; lam, mu) = f^(z) + sum_i ( max(0, lam_i + mu g_i(z))^2 - lam_i^2 ) / (2 mu)

minimised over the box by a projected quasi-Newton (damped BFGS) trust-region step, or by ``optax.adam``
(``design.method``). After each accepted step whose projected gradient is below the inner tolerance the
multipliers are updated ``lam_i <- max(0, lam_i + mu g_i)`` and mu grows tenfold when the violation did not
fall by 4x. Unlike a penalty (which stops outside the constraint) or a barrier (which stops inside it), the
method of multipliers converges to a point on the active constraint with the exact multiplier. mu starts
small (1e-4) so that the objective leads the first steps.

Start: the config's design, or (``design.start = "scan"``, default) the best of it and the cell centres of a
coarse grid of the box, evaluated forward (their simulations are counted): near the seed's design the band
and the worst-road impact pressure are rough in the design (local minima; docs/design.md), and a local
method started there stays there.

Derivatives: the number of design variables (<= 5) is smaller than the number of outputs (objective and
five constraints), so the whole Jacobian comes from forward mode (``jax.jacfwd``: one simulation of every
road carrying one tangent per variable), with no reverse pass and no checkpointed tape.

Degeneracy (model spec section 4): while an accumulator never empties, the gas volume at the working point
depends only on V0 (p0 + p_atm), so the objective is flat along that hyperbola. Its gradient has no
component there, so the iterates do not drift along it; what fixes the answer on it is an active bound or
constraint (volume bound, precharge rule, pressure ratio) or the volume cost. :func:`degeneracy` says which.

Config: the ``[design]`` section (:data:`KEYS`, parsed and validated here; ``diffsusp optimize --help``).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import os
import sys
import time
import tomllib
from typing import Any, Callable, NamedTuple, Optional, Sequence

import numpy as np

from . import config as C
from . import units as U
from .errors import ConfigError

EXIT_OK, EXIT_INPUT, EXIT_DIVERGED = 0, 2, 3
CORNERS = ("FL", "FR", "RL", "RR")
CONSTRAINTS = ("impact", "height", "ratio", "precharge", "empty")
OBJECTIVES = {
    "band": ("mean over the roads of the smooth pressure band of the worst cylinder", "bar"),
    "rms": ("mean over the roads of the RMS pressure fluctuation of the worst cylinder", "bar"),
    "wk_accel": ("mean over the roads of the ISO 2631-1 Wk-weighted RMS platform acceleration", "m/s^2"),
    "cvar": ("CVaR: mean smooth pressure band of the worst cylinder over the worst cvar_fraction of roads",
             "bar"),
}
METHODS = ("bfgs", "adam")
RMS_SAMPLE_EVERY = 5  # steps between the pressure samples of the rms objective (see _objective_per_road)
ROAD_TEMPERATURE = 2.5e-4  # log-sum-exp temperature of the worst road, in units of a constraint's limit


# ------------------------------------------------------------------------------------------- free variables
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
)}
VOLUME, PRECHARGE = "accumulator.volume_L", "accumulator.precharge_bar"


# ------------------------------------------------------------------------------------------ [design] config
@dataclasses.dataclass(frozen=True)
class Key:
    """One key of the [design] section (kinds: float, int, str, names, bounds)."""

    key: str
    kind: str
    default: Any
    unit: str
    allowed: str
    description: str
    ok: Optional[Callable[[Any], bool]] = None

    @property
    def name(self) -> str:
        return f"design.{self.key}"


def _bounds_key(f: Free) -> Key:
    return Key(f.bounds_key, "bounds", list(f.bounds), f.unit, "[lower, upper] with 0 < lower < upper",
               f"box of {f.name} ({f.label})")


KEYS: tuple[Key, ...] = (
    Key("free", "names", [VOLUME, PRECHARGE], "-", "a list of distinct names among " + ", ".join(FREE),
        "design variables (they start from the values of their config keys)"),
    *(_bounds_key(f) for f in FREE.values()),
    Key("n_roads", "int", 8, "-", "an integer in [1, 4096]",
        "roads in the batch: ISO 8608 roads of road.class at road.speed_kmh, keys split from road.seed",
        lambda v: 1 <= v <= 4096),
    Key("objective", "str", "band", "-", "one of " + ", ".join(OBJECTIVES), "what is minimised (see the list of objectives)",
        lambda v: v in OBJECTIVES),
    Key("cvar_fraction", "float", 0.1, "-", "in (0, 1]", "share of worst roads averaged by objective cvar",
        lambda v: 0 < v <= 1),
    Key("volume_cost_per_L", "float", 0.0, "objective unit per L", ">= 0",
        "cost added per litre of accumulator volume (mass, price); 0: none", lambda v: v >= 0),
    Key("constraints", "names", list(CONSTRAINTS), "-", "a list of distinct names among " + ", ".join(CONSTRAINTS),
        "constraints enforced (all are reported)"),
    Key("impact_limit_bar", "float", 20.0, "bar", "> 0", "impact pressure limit (every cylinder, every road)",
        lambda v: v > 0),
    Key("height_limit_mm", "float", 50.0, "mm", "> 0", "platform height change limit", lambda v: v > 0),
    Key("pressure_ratio_max", "float", 8.0, "-", "> 1", "diaphragm ratio p_max / p0 limit (gauge)", lambda v: v > 1),
    Key("precharge_fraction", "float", 0.9, "-", "in (0, 1]", "precharge <= this x the lowest working pressure",
        lambda v: 0 < v <= 1),
    Key("metrics_from_s", "float", 5.0, "s", ">= 0 and below solver.duration_s",
        "start of the window of pressure band, height change, Wk and rms", lambda v: v >= 0),
    Key("start", "str", "scan", "-", "one of scan, config",
        "scan: start from the best of the config's design and a scan_points^n grid of cell centres of the box "
        "(forward simulations, counted); config: start from the config's design", lambda v: v in ("scan", "config")),
    Key("scan_points", "int", 3, "-", "an integer in [1, 8] with scan_points^(free variables) <= 256",
        "points per variable of the start scan", lambda v: 1 <= v <= 8),
    Key("method", "str", "bfgs", "-", "one of bfgs, adam",
        "inner solver of the augmented Lagrangian: projected BFGS trust region, or optax.adam",
        lambda v: v in METHODS),
    Key("iterations", "int", 30, "-", "an integer in [1, 1000]",
        "evaluations at most (each simulates every road once, with derivatives)", lambda v: 1 <= v <= 1000),
    Key("max_step", "float", 0.5, "-", "in (0, 3]",
        "largest change of a variable's log per step (0.5: a factor 1.65); adam's learning rate is max_step / 5",
        lambda v: 0 < v <= 3),
    Key("penalty", "float", 1e-4, "-", "> 0",
        "initial augmented-Lagrangian penalty mu (small: the objective leads at first; grown tenfold as needed)",
        lambda v: v > 0),
    Key("tolerance", "float", 1e-3, "-", "in (0, 0.1]",
        "feasibility (relative to each limit) and stationarity tolerance", lambda v: 0 < v <= 0.1),
    Key("map_points", "int", 8, "-", "0 (no map) or an integer in [2, 64]",
        "points per axis of the objective map (map_points^2 designs x n_roads simulations, forward only)",
        lambda v: v == 0 or 2 <= v <= 64),
)
_KEYS = {k.key: k for k in KEYS}


def design_defaults() -> dict:
    return {k.key: (list(k.default) if isinstance(k.default, list) else k.default) for k in KEYS}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check(k: Key, v):
    unit = "" if k.unit == "-" else f" ({k.unit})"
    if k.kind == "float":
        if not _is_number(v) or not math.isfinite(float(v)):
            raise ConfigError(k.name, v, f"a finite number {k.allowed}{unit}")
        v = float(v)
    elif k.kind == "int":
        if not (isinstance(v, int) and not isinstance(v, bool)):
            raise ConfigError(k.name, v, k.allowed)
    elif k.kind == "str":
        if not isinstance(v, str):
            raise ConfigError(k.name, v, k.allowed)
    elif k.kind == "names":
        choices = list(FREE) if k.key == "free" else list(CONSTRAINTS)
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ConfigError(k.name, v, k.allowed)
        bad = [x for x in v if x not in choices]
        if bad or len(set(v)) != len(v) or (k.key == "free" and not v):
            what = f"unknown {bad[0]!r}" if bad else ("empty" if not v else "a name twice")
            raise ConfigError(k.name, v, f"{k.allowed} ({what})")
        return list(v)
    elif k.kind == "bounds":
        if not (isinstance(v, list) and len(v) == 2 and all(_is_number(x) and math.isfinite(x) for x in v)
                and 0 < v[0] < v[1]):
            raise ConfigError(k.name, v, f"{k.allowed}{unit}")
        return [float(v[0]), float(v[1])]
    if k.ok is not None and not k.ok(v):
        raise ConfigError(k.name, v, f"{k.allowed}{unit}")
    return v


def parse_design(table: dict, overrides: Sequence[tuple] = ()) -> dict:
    """The validated [design] section from a TOML table and (key, value) overrides (later wins)."""
    if not isinstance(table, dict):
        raise ConfigError("design", table, "a table: write it as [design] followed by its keys")
    out = design_defaults()
    for key, value in list(table.items()) + list(overrides):
        if key not in _KEYS:
            import difflib

            close = difflib.get_close_matches(key, list(_KEYS), n=1)
            hint = f"did you mean {close[0]}? " if close else ""
            raise ConfigError(f"design.{key}", value, f"unknown key of [design]; {hint}known: {', '.join(_KEYS)}")
        out[key] = _check(_KEYS[key], value)
    return out


def _toml_value(v, name: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x, name) for x in v) + "]"
    raise ConfigError(name, v, "a number, string, boolean or array (not a table or a date)")


_PATH_KEYS = {k.name for k in C.SCHEMA if k.kind == "path"}


def _warn(message: str):
    print("warning: " + " ".join(str(message).split()), file=sys.stderr)


def load(path=None, overrides: Sequence[str] = ()) -> tuple[dict, dict]:
    """(core config, design section) from an optional TOML file and ``section.key=value`` overrides.

    The ``[design]`` table and ``design.*`` overrides are validated here; everything else goes to
    :func:`diffsusp.config.load_config` (the file's keys as overrides before the command line's, so the
    precedence defaults < file < --set holds, with file paths resolved against the file's folder).
    """
    doc, base = {}, os.getcwd()
    if path is not None:
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except OSError as e:
            raise ConfigError("--config", str(path), f"a readable TOML file ({e.strerror or type(e).__name__})") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ConfigError("--config", str(path), f"valid UTF-8 TOML: {' '.join(str(e).split())}") from None
        base = os.path.dirname(os.path.abspath(path))
    table = doc.pop("design", {})
    core = []
    for section, values in doc.items():
        if section not in C.SECTIONS:
            raise ConfigError(section, f"[{section}]", "unknown section; known: " + ", ".join(C.SECTIONS + ("design",)))
        if not isinstance(values, dict):
            raise ConfigError(section, values, f"a table: write it as [{section}] followed by its keys")
        for key, value in values.items():
            name = f"{section}.{key}"
            if name in _PATH_KEYS and isinstance(value, str) and value:
                value = os.path.normpath(os.path.join(base, os.path.expanduser(value)))
            core.append(f"{name}={_toml_value(value, name)}")
    design_sets = []
    for text in overrides:
        section, key, value = C.parse_override(text)
        if section == "design":
            design_sets.append((key, value))
        else:
            core.append(text)
    cfg = C.load_config(None, core)
    return cfg, parse_design(table, design_sets)


# ------------------------------------------------------------------------------------------------- problem
class Spec(NamedTuple):
    """What changes the compiled evaluator (static)."""

    opts: Any  # diffsusp.params.Options
    fields: tuple  # Params fields of the free variables
    factors: tuple  # engineering -> SI
    objective: str
    cvar_fraction: float


@dataclasses.dataclass
class Problem:
    """A sizing problem: the static spec, the numbers it is evaluated with and the box (log space)."""

    spec: Spec
    free: tuple  # Free entries
    base: Any  # Params (SI) of the non-free values
    wheels: Any  # batched WheelInput (leading axis: road)
    consts: dict  # limits, mask, volume cost (arrays; no recompile when they change)
    lower: np.ndarray  # log of the bounds, engineering units
    upper: np.ndarray
    start: np.ndarray  # log of the start values
    design: dict  # the [design] section
    cfg: dict  # the core config
    static_bar: float

    @property
    def n_roads(self) -> int:
        return int(np.shape(self.wheels.h)[0])

    def values(self, z) -> dict:
        """{name: engineering value} of a log-space design."""
        return {f.name: float(np.exp(v)) for f, v in zip(self.free, np.asarray(z, dtype=float))}


def make_problem(cfg: dict, design: dict, warn: Callable[[str], None] = _warn) -> Problem:
    """A :class:`Problem` from a resolved config and a parsed [design] section; checks that need no run.

    Raises ConfigError for a start outside the box, disconnected accumulators, a road that cannot be
    batched, and for settings no design can satisfy (precharge rule or pressure ratio against the static
    pressure, which every run passes through at t = 0).
    """
    import jax

    from . import road as R
    from .model import static_pressure

    free = tuple(FREE[n] for n in design["free"])
    lower, upper, start = [], [], []
    for f in free:
        lo, hi = design[f.bounds_key]
        section, key = f.name.split(".")
        v = cfg[section][key]
        if not lo <= v <= hi:
            raise ConfigError(f.name, v, f"a start value within design.{f.bounds_key} = [{lo:g}, {hi:g}] ({f.unit})")
        lower.append(math.log(lo))
        upper.append(math.log(hi))
        start.append(math.log(v))
    if design["start"] == "scan" and design["scan_points"] ** len(free) > 256:
        raise ConfigError("design.scan_points", design["scan_points"],
                          f"an integer with scan_points^{len(free)} <= 256 ({len(free)} free variables)")
    if not cfg["accumulator"]["connected"]:
        raise ConfigError("accumulator.connected", False, "true: the accumulators must be connected to be sized")
    duration = cfg["solver"]["duration_s"]
    if not design["metrics_from_s"] < duration:
        raise ConfigError("design.metrics_from_s", design["metrics_from_s"],
                          f"a time (s) >= 0 and below solver.duration_s = {duration:g}")
    n = design["n_roads"]
    road = cfg["road"]
    if road["kind"] != "iso8608" and n != 1:
        raise ConfigError("design.n_roads", n, f"1 for road.kind = {road['kind']!r} (only ISO 8608 roads are batched)")
    static_bar = float(np.asarray(static_pressure(C.to_params(cfg)))) / U.BAR

    enforce = design["constraints"]
    frac, ratio = design["precharge_fraction"], design["pressure_ratio_max"]
    if "precharge" in enforce and "ratio" in enforce and frac * ratio < 1:
        raise ConfigError("design.precharge_fraction", frac,
                          f"a value with precharge_fraction x pressure_ratio_max >= 1 (now {frac * ratio:g}): the "
                          "working pressure must lie between p0 / fraction and ratio x p0")
    if PRECHARGE in design["free"]:
        (p_lo, p_hi), p_key, p_val = design["precharge_bounds_bar"], "design.precharge_bounds_bar", design["precharge_bounds_bar"]
    else:
        p_lo = p_hi = p_val = cfg["accumulator"]["precharge_bar"]
        p_key = "accumulator.precharge_bar"
    # Every run starts at the static pressure, so the lowest working pressure is at most, and the peak at
    # least, the static one: these two checks need no simulation.
    if "precharge" in enforce and p_lo > frac * static_bar:
        raise ConfigError(p_key, p_val, f"a lowest precharge <= {frac:g} x the static pressure {static_bar:.1f} bar = "
                          f"{frac * static_bar:.1f} bar: the lowest working pressure never exceeds the static one, "
                          "so no design in these bounds meets the precharge rule")
    if "ratio" in enforce and static_bar / p_hi > ratio:
        raise ConfigError(p_key, p_val, f"a highest precharge >= static pressure / pressure_ratio_max = "
                          f"{static_bar:.1f} / {ratio:g} = {static_bar / ratio:.1f} bar: the peak pressure is at least "
                          "the static one, so no design in these bounds meets the pressure-ratio limit")
    if "impact" in enforce and (cfg["impact"]["force_N"] == 0 or cfg["impact"]["time_s"] >= duration):
        warn("the impact constraint is enforced but no impact happens in the run (impact.force_N = 0 or "
             "impact.time_s beyond solver.duration_s): it is met trivially")

    def build_warn(text):  # the core's metric window (5 s) is replaced by design.metrics_from_s below
        if not (text.startswith("solver.duration_s") and "metric window" in text):
            warn(text)

    params, opts, wheel = C.build(cfg, build_warn)  # the checks that compile (time step) come last
    opts = dataclasses.replace(opts, metrics_from_s=design["metrics_from_s"],
                               save_every=RMS_SAMPLE_EVERY if design["objective"] == "rms" else 0)
    if road["kind"] == "iso8608":
        speed = road["speed_kmh"] * U.KMH
        keys = jax.random.split(jax.random.PRNGKey(road["seed"]), n)
        wheels = jax.vmap(lambda k: R.iso8608_road(
            k, road["class"], length_m=R.road_length_m(duration, speed), speed_mps=speed, ds_m=C.ROAD_DS_M,
            n_min_per_m=road["n_min_per_m"], n_max_per_m=road["n_max_per_m"]))(keys)
    else:
        wheels = jax.tree.map(lambda a: a[None], wheel)
    consts = {
        "impact_limit_bar": design["impact_limit_bar"], "height_limit_mm": design["height_limit_mm"],
        "pressure_ratio_max": ratio, "precharge_fraction": frac,
        "volume_cost_per_L": design["volume_cost_per_L"],
        "enforce": [1.0 if c in enforce else 0.0 for c in CONSTRAINTS],
    }
    consts = {k: np.asarray(v, dtype=float) for k, v in consts.items()}
    spec = Spec(opts, tuple(f.field for f in free), tuple(f.factor for f in free), design["objective"],
                float(design["cvar_fraction"]))
    return Problem(spec, free, params, wheels, consts, np.array(lower), np.array(upper), np.array(start),
                   design, cfg, static_bar)


# ----------------------------------------------------------------------------------------------- evaluation
def _logsumexp_max(v, tau, axis=0):
    """Smooth upper bound of max(v) along an axis: tau log sum exp(v / tau), in [max, max + tau log n]."""
    import jax

    return tau * jax.nn.logsumexp(v / tau, axis=axis)


def cvar(values, fraction):
    """Mean of the worst ``fraction`` of ``values`` (largest first), the fractional road weighted in part.

    CVaR_a = (1 / (a N)) (sum of the floor(a N) largest + (a N - floor(a N)) x the next one).
    """
    import jax.numpy as jnp

    n = values.shape[0]
    k = fraction * n
    ranked = -jnp.sort(-values)
    w = np.clip(k - np.arange(n), 0.0, 1.0)  # 1 for the floor(k) worst, the remainder for the next
    return jnp.sum(ranked * w) / k


def _objective_per_road(spec: Spec, res):
    """J per road (engineering units) from a batched Result."""
    import jax.numpy as jnp

    if spec.objective in ("band", "cvar"):
        return jnp.max(res.smooth["pressure_band_bar"], axis=-1)
    if spec.objective == "wk_accel":
        return res.smooth["wk_rms_accel_mps2"]
    # rms: the pressure sampled every RMS_SAMPLE_EVERY steps. The mean square of a stationary signal sampled
    # at any fixed interval is an unbiased estimate of its mean square (aliasing moves power between
    # frequencies but does not change it), so this needs no per-step reduction.
    opts = spec.opts
    t = res.trace["t_s"][0]
    w = (t >= opts.metrics_from_s - 1e-9).astype(float)[None, :, None]
    p = res.trace["pressure_bar"]
    mean = jnp.sum(w * p, axis=1, keepdims=True) / jnp.sum(w)
    rms = jnp.sqrt(jnp.sum(w * (p - mean) ** 2, axis=1) / jnp.sum(w))
    return jnp.max(rms, axis=-1)


def _outputs(z, base, wheels, consts, spec: Spec):
    """(out vector [f, g_1..g_5], aux) of one design z (log engineering units) over the road batch."""
    import jax
    import jax.numpy as jnp

    from . import params as P
    from .simulate import simulate

    x = jnp.exp(z)
    params = P.replace(base, **{f: x[i] * spec.factors[i] for i, f in enumerate(spec.fields)})
    res = simulate(params, wheels, spec.opts)  # the road batch as one native batch
    opts = spec.opts
    log_n = math.log(max(opts.n_steps, 2))
    tb, tm = opts.smooth_bar, opts.smooth_mm
    s, h = res.smooth, res.metrics

    per_road = _objective_per_road(spec, res)
    f = cvar(per_road, spec.cvar_fraction) if spec.objective == "cvar" else jnp.mean(per_road)
    v0_L = params.accumulator.volume_m3 / U.LITRE
    f = f + consts["volume_cost_per_L"] * v0_L
    p0_bar = params.accumulator.precharge_Pa / U.BAR

    # Per road: the smooth value plus the margin that bounds the hard metric (module docstring).
    impact = jnp.max(s["impact_pressure_bar"], axis=-1) + tb * log_n
    height = s["height_change_mm"] + 2 * tm * log_n
    ratio = (jnp.max(s["peak_pressure_bar"], axis=-1) + tb * log_n) / p0_bar
    p_low = jnp.maximum(jnp.min(s["min_pressure_bar"], axis=-1) - tb * log_n, 1.0)
    pre = p0_bar / p_low
    # A step with the oil below 1 % of V0 has a logistic indicator > 1/2, so a smooth empty time below half a
    # step means no empty step at all; log2 keeps the scale of a long emptiness moderate.
    empty = jnp.max(s["empty_time_s"], axis=-1)
    g_road = jnp.stack([
        impact / consts["impact_limit_bar"] - 1.0,
        height / consts["height_limit_mm"] - 1.0,
        ratio / consts["pressure_ratio_max"] - 1.0,
        pre / consts["precharge_fraction"] - 1.0,
        jnp.log2(1.0 + empty / (0.5 * opts.dt_s)) - 1.0,
    ])
    g = _logsumexp_max(g_road, ROAD_TEMPERATURE, axis=1)
    aux = {
        "per_road": per_road,
        "g_road": g_road,
        "diverged": jnp.max(res.diverged_step),
        "hard": {k: v for k, v in h.items()},
        "smooth": {k: v for k, v in s.items()},
        "value": {"impact_bar": impact, "height_mm": height, "ratio": ratio, "precharge_over_pmin": pre,
                  "empty_s": empty},
    }
    return jnp.concatenate([f[None], g]), aux


@functools.lru_cache(maxsize=16)
def _jitted(spec: Spec, derivatives: bool):
    import jax

    if derivatives:
        def fn(z, base, wheels, consts):
            def outputs(zz):
                out, aux = _outputs(zz, base, wheels, consts, spec)
                return out, (out, aux)

            jac, (out, aux) = jax.jacfwd(outputs, has_aux=True)(z)
            return out, jac, aux
    else:
        def fn(z, base, wheels, consts):
            return _outputs(z, base, wheels, consts, spec)
    return jax.jit(fn)


_COMPILED: dict = {}


def evaluator(problem: Problem, derivatives: bool = True, batch: int = 0):
    """A compiled function of z (or of a batch of ``batch`` z's, forward only) and its compile time (s).

    Compiled ahead of time once per spec, shapes and batch size, and kept, so that repeated problems (tests, the
    study) compile once.
    """
    import jax

    base, wheels, consts = problem.base, problem.wheels, {k: np.asarray(v) for k, v in problem.consts.items()}
    n = len(problem.free)
    key = (problem.spec, derivatives, batch, problem.n_roads, tuple(np.shape(wheels.h)))
    if key not in _COMPILED:
        t0 = time.perf_counter()
        if batch:
            single = _jitted(problem.spec, False)
            fn = jax.jit(jax.vmap(lambda z, b, w, c: single(z, b, w, c), in_axes=(0, None, None, None)))
            z = np.zeros((batch, n))
        else:
            fn = _jitted(problem.spec, derivatives)
            z = np.zeros(n)
        compiled = fn.lower(z, base, wheels, consts).compile()
        _COMPILED[key] = (compiled, time.perf_counter() - t0)
    compiled, seconds = _COMPILED[key]
    return (lambda z: compiled(np.asarray(z, dtype=float), base, wheels, consts)), seconds


# ------------------------------------------------------------------------------------------------ optimiser
class Evaluation(NamedTuple):
    """One design evaluated: objective f (engineering units), constraints g (relative), their Jacobian."""

    z: np.ndarray
    f: float
    g: np.ndarray
    df: np.ndarray  # (n,)
    dg: np.ndarray  # (m, n)
    aux: Any = None


class Record(NamedTuple):
    """One row of the history."""

    k: int
    z: np.ndarray
    f: float
    g: np.ndarray
    merit: float
    accepted: bool
    lam: np.ndarray
    mu: float
    radius: float
    step: float
    pgrad: float
    wall_s: float
    note: str


class Outcome(NamedTuple):
    best: Evaluation  # the answer (last accepted iterate, or the best feasible one)
    history: list  # Records, one per evaluation
    lam: np.ndarray
    mu: float
    status: str  # "converged", "iterations", "stalled", "infeasible"
    message: str
    evaluations: int


def project(z, lower, upper):
    """Box projection in log space (optax.projections.projection_box)."""
    import optax

    return np.asarray(optax.projections.projection_box(np.asarray(z, dtype=float), lower, upper))


def merit_and_grad(e: Evaluation, f_ref: float, lam, mu):
    """Phi(z; lam, mu) and its gradient (module docstring) from an evaluation's values and Jacobian."""
    w = np.maximum(0.0, lam + mu * e.g)
    phi = e.f / f_ref + float(np.sum(w**2 - lam**2)) / (2.0 * mu)
    return phi, e.df / f_ref + w @ e.dg


def _projected_gradient(z, grad, lower, upper):
    """z - P(z - grad): zero for a variable held at a bound by a gradient pushing out of the box."""
    return z - np.clip(z - grad, lower, upper)


def _free_set(z, grad, lower, upper, eps=1e-12):
    at_lo = (z <= lower + eps) & (grad > 0)
    at_hi = (z >= upper - eps) & (grad < 0)
    return ~(at_lo | at_hi)


def _bfgs_update(B, s, y):
    """Damped BFGS (Powell): keeps B positive definite when s.y is small or negative."""
    Bs = B @ s
    sBs = float(s @ Bs)
    if sBs <= 1e-300:
        return B
    sy = float(s @ y)
    theta = 1.0 if sy >= 0.2 * sBs else 0.8 * sBs / (sBs - sy)
    r = theta * y + (1.0 - theta) * Bs
    return B - np.outer(Bs, Bs) / sBs + np.outer(r, r) / float(s @ r)


def box_newton_step(z, grad, B, lower, upper, radius):
    """Quasi-Newton step of the model grad.s + s.B.s / 2 in the box and in |s|_inf <= radius.

    Variables held at a bound by the gradient are fixed; the Newton step of the others is scaled into the
    trust region; a variable it would carry out of the box is fixed on that bound and the step of the rest
    recomputed with it fixed (a small active-set iteration, at most n rounds), so that the projected step
    stays a descent step of the model (projecting a coupled Newton step can make it an ascent step).
    Falls back to the projected, scaled steepest-descent step if the model would not decrease.
    """
    n = z.shape[0]
    s = np.zeros(n)
    fixed = ~_free_set(z, grad, lower, upper)
    for _ in range(n + 1):
        free = ~fixed
        if not free.any():
            break
        rhs = grad[free] + B[np.ix_(free, fixed)] @ s[fixed]
        d = -np.linalg.solve(B[np.ix_(free, free)], rhs)
        big = float(np.max(np.abs(d)))
        if big > radius:
            d *= radius / big
        s[free] = d
        out = free & ((z + s < lower) | (z + s > upper))
        if not out.any():
            break
        s[out] = np.clip(z + s, lower, upper)[out] - z[out]
        fixed = fixed | out
    s = np.clip(z + s, lower, upper) - z
    if not float(grad @ s + 0.5 * s @ B @ s) < 0.0:
        d = -grad / np.maximum(np.diag(B), 1e-300)
        big = float(np.max(np.abs(d)))
        s = np.clip(z + d * (min(1.0, radius / big) if big > 0 else 0.0), lower, upper) - z
    return s


def minimise(evaluate: Callable[[np.ndarray], Evaluation], z0, lower, upper, *, iterations=30, max_step=0.5,
             penalty=1e-4, tolerance=1e-3, method="bfgs", enforce=None, progress=None) -> Outcome:
    """Augmented-Lagrangian minimisation of f subject to g <= 0 in the box [lower, upper] (module docstring).

    evaluate(z) -> :class:`Evaluation` (f, g and their gradients at z); z0 is projected into the box and every
    point evaluated lies in it. iterations: evaluations at most. max_step: trust-region radius cap (log
    units). tolerance: feasibility (g <= tolerance) and stationarity (projected gradient of the Lagrangian,
    infinity norm, relative to f at the start). method: "bfgs" (projected damped BFGS in a trust region;
    rejected steps shrink it) or "adam" (``optax.adam`` with learning rate max_step / 5, every step taken).
    enforce: mask of the constraints used (others are reported only). progress(record) is called per evaluation.
    """
    import optax

    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    t0 = time.perf_counter()
    z = project(z0, lower, upper)
    cur = evaluate(z)
    if not (np.isfinite(cur.f) and np.all(np.isfinite(cur.g))):
        raise FloatingPointError("the start design gives a non-finite objective or constraint")
    m, n = cur.g.shape[0], z.shape[0]
    mask = np.ones(m, bool) if enforce is None else np.asarray(enforce, bool)

    def masked(e: Evaluation) -> Evaluation:
        return e._replace(g=np.where(mask, e.g, -1.0), dg=np.where(mask[:, None], e.dg, 0.0))

    cur = masked(cur)
    f_ref = max(abs(cur.f), 1e-12)
    lam, mu = np.zeros(m), float(penalty)
    omega = 0.1  # inner stationarity tolerance, tightened at each multiplier update
    viol_prev = np.inf
    radius = min(0.25, max_step)
    B = None
    adam = optax.adam(max_step / 5.0) if method == "adam" else None
    adam_state = adam.init(z) if adam else None
    history, feasible = [], []
    status, message = "iterations", f"stopped after {iterations} evaluations"
    note = "start"
    step_len = 0.0

    def lagrangian_pg(e, lam_):
        grad = e.df / f_ref + lam_ @ e.dg
        return float(np.max(np.abs(_projected_gradient(e.z, grad, lower, upper)))) if n else 0.0

    def record(e, accepted, note_):
        phi, _ = merit_and_grad(e, f_ref, lam, mu)
        rec = Record(len(history), e.z.copy(), float(e.f), e.g.copy(), phi, accepted, lam.copy(), mu, radius,
                     step_len, lagrangian_pg(e, lam), time.perf_counter() - t0, note_)
        history.append(rec)
        if progress:
            progress(rec)

    if np.max(cur.g) <= tolerance:
        feasible.append(cur)
    record(cur, True, note)
    fresh = True  # cur is a new point: the multipliers may be updated there
    k = 1
    done = False
    while k < iterations and not done:
        phi, grad = merit_and_grad(cur, f_ref, lam, mu)
        viol = float(max(0.0, np.max(cur.g)))
        trial = None
        # Outer (multiplier) updates: once the inner problem is solved to omega at a new point (adam: every
        # third step), and again, without a new evaluation, while the box leaves no step to take (the point is
        # then an exact minimiser of Phi over the box). Since max(0, lam + mu g) are the weights of grad Phi,
        # the Lagrangian gradient with the new multipliers equals grad Phi with the old ones.
        for _ in range(40):
            pg = float(np.max(np.abs(_projected_gradient(cur.z, grad, lower, upper)))) if n else 0.0
            inner_done = pg <= omega if method == "bfgs" else (k % 3 == 0)
            if (fresh and inner_done) or pg <= 1e-12:
                lam = np.maximum(0.0, lam + mu * cur.g)
                if viol > tolerance and viol > 0.25 * viol_prev:
                    mu = min(10.0 * mu, 1e8)
                viol_prev = viol
                omega = max(omega / 3.0, tolerance)
                phi, grad = merit_and_grad(cur, f_ref, lam, mu)
                complementary = float(np.max(np.abs(lam * cur.g))) <= tolerance
                if viol <= tolerance and lagrangian_pg(cur, lam) <= tolerance and complementary:
                    status, message = "converged", f"converged after {k} evaluations (feasible and stationary)"
                    done = True
                    break
            fresh = False
            if method == "adam":
                upd, adam_state = adam.update(grad, adam_state, cur.z)
                trial = project(cur.z + np.asarray(upd), lower, upper)
            else:
                if B is None:
                    B = np.eye(n) * max(float(np.max(np.abs(grad))), 1e-12) / radius
                trial = cur.z + box_newton_step(cur.z, grad, B, lower, upper, radius)
            step_len = float(np.max(np.abs(trial - cur.z))) if n else 0.0
            if step_len >= 1e-10:
                break
        if done:
            break
        s = trial - cur.z
        if step_len < 1e-10:
            status, message = "stalled", f"stalled after {k} evaluations: no step in the box reduces the violation"
            break

        new = evaluate(trial)
        k += 1
        finite = bool(np.isfinite(new.f) and np.all(np.isfinite(new.g)) and np.all(np.isfinite(new.df))
                      and np.all(np.isfinite(new.dg)))
        if not finite:
            radius = max(0.25 * step_len, 1e-8)
            record(new._replace(f=float("nan")), False, "non-finite (diverged?): step rejected")
            continue
        new = masked(new)
        if method == "adam":
            cur, fresh = new, True
            if np.max(new.g) <= tolerance:
                feasible.append(new)
            record(new, True, "adam step")
            continue
        phi_new, grad_new = merit_and_grad(new, f_ref, lam, mu)
        predicted = -float(grad @ s + 0.5 * s @ B @ s)
        rho = (phi - phi_new) / predicted if predicted > 0 else -1.0
        if phi_new < phi and rho > 1e-4:
            B = _bfgs_update(B, s, grad_new - grad)
            if rho > 0.75 and step_len >= 0.99 * radius:
                radius = min(2.0 * radius, max_step)
            elif rho < 0.25:
                radius = max(0.5 * step_len, 1e-8)
            if rho > 1.5 and step_len < 0.99 * radius:
                # The merit fell more than twice as fast as the model predicted on a step short of the
                # trust radius: B overstates the curvature (the objective is concave in log space below the
                # knee of the band curve, where damped BFGS keeps B positive but too large). Halve it.
                B = 0.5 * B
            cur, fresh = new, True
            if np.max(new.g) <= tolerance:
                feasible.append(new)
            record(new, True, f"accepted (rho {rho:.2f})")
        else:
            radius = max(0.25 * step_len, 1e-8)
            record(new, False, f"rejected (rho {rho:.2f})")
            if radius < 1e-7:
                status, message = "stalled", f"stalled after {k} evaluations: the trust region collapsed"
                break

    best = cur
    if np.max(cur.g) > tolerance:
        if feasible:
            best = min(feasible, key=lambda e: e.f)
        else:
            worst = int(np.argmax(cur.g))
            status = "infeasible"
            message = (f"no design in the bounds met every constraint within {len(history)} evaluations; the least "
                       f"violated point violates {CONSTRAINTS[worst] if m == len(CONSTRAINTS) else worst} by "
                       f"{100 * cur.g[worst]:.3g} % of its limit")
    return Outcome(best, history, lam, mu, status, message, len(history))


# ------------------------------------------------------------------------------------------- running one
def evaluation_of(fn) -> Callable[[np.ndarray], Evaluation]:
    """Wrap a compiled evaluator (derivatives) into z -> Evaluation."""

    def evaluate(z):
        out, jac, aux = fn(z)
        out, jac = np.asarray(out, dtype=float), np.asarray(jac, dtype=float)
        return Evaluation(np.asarray(z, dtype=float).copy(), float(out[0]), out[1:], jac[0], jac[1:], aux)

    return evaluate


def scan_designs(problem: Problem) -> np.ndarray:
    """The config's design and the centres of a scan_points^n grid of cells of the box (log space)."""
    k, n = problem.design["scan_points"], len(problem.free)
    centres = [problem.lower[i] + (np.arange(k) + 0.5) / k * (problem.upper[i] - problem.lower[i]) for i in range(n)]
    mesh = np.stack(np.meshgrid(*centres, indexing="ij"), axis=-1).reshape(-1, n)
    return np.concatenate([problem.start[None], mesh])


def choose_start(problem: Problem, progress=None) -> tuple[np.ndarray, dict]:
    """Forward-evaluate :func:`scan_designs` on the road batch; the start is the feasible design with the lowest
    objective, or, if none is feasible, the least violated one. Returns (z, report)."""
    z = scan_designs(problem)
    out, seconds, compile_s = forward_batch(problem, z)
    enforce = problem.consts["enforce"] > 0
    f = out[:, 0]
    viol = np.max(np.where(enforce, out[:, 1:], -np.inf), axis=1) if enforce.any() else np.full(len(z), -1.0)
    ok = np.isfinite(f) & np.isfinite(viol)
    feasible = ok & (viol <= problem.design["tolerance"])
    if feasible.any():
        i = int(np.argmin(np.where(feasible, f, np.inf)))
    elif ok.any():
        i = int(np.argmin(np.where(ok, viol, np.inf)))
    else:
        i = 0
    report = {"designs": [problem.values(x) for x in z], "objective": f.tolist(), "max_violation": viol.tolist(),
              "chosen": i, "simulations": len(z) * problem.n_roads, "wall_s": seconds,
              "compile_s": compile_s, "z": z}
    if progress:
        progress(report)
    return z[i], report


def run(problem: Problem, progress=None, scan_progress=None) -> tuple[Outcome, dict]:
    """Optimise a problem; returns the outcome and timing ({compile_s, evaluation_s, simulations, scan}).

    With ``design.start = "scan"`` the start is chosen by :func:`choose_start` (its simulations are counted in
    ``simulations``). Raises :class:`diffsusp.simulate.SimulationError` if a road diverges at the start
    design; a diverged road at a later trial design rejects that step (the trust region shrinks).
    """
    from .simulate import SimulationError

    d = problem.design
    scan = None
    z0 = problem.start
    if d["start"] == "scan":
        z0, scan = choose_start(problem, scan_progress)
    fn, compile_s = evaluator(problem, derivatives=True)
    evaluate = evaluation_of(fn)

    diverged = []

    def checked(z):
        e = evaluate(z)
        if int(np.asarray(e.aux["diverged"])) >= 0:
            diverged.append(z)
            return e._replace(f=float("nan"))
        return e

    t0 = time.perf_counter()
    start = checked(z0)
    if not np.isfinite(start.f):
        raise SimulationError(
            "the simulation diverged at the start design on at least one road of the batch: halve solver.dt_s, "
            "use solver.method = 'rosenbrock', or change the start values")
    first = [start]

    def cached(z):  # the optimiser's first call is the start, already evaluated
        if first and np.array_equal(np.asarray(z, dtype=float), first[0].z):
            return first.pop()
        return checked(z)

    out = minimise(cached, z0, problem.lower, problem.upper, iterations=d["iterations"],
                   max_step=d["max_step"], penalty=d["penalty"], tolerance=d["tolerance"], method=d["method"],
                   enforce=problem.consts["enforce"] > 0, progress=progress)
    wall = time.perf_counter() - t0
    scan_sims = scan["simulations"] if scan else 0
    return out, {"compile_s": compile_s, "evaluation_s": wall, "evaluations": out.evaluations,
                 "simulations": out.evaluations * problem.n_roads + scan_sims, "scan_simulations": scan_sims,
                 "scan_s": scan["wall_s"] if scan else 0.0, "scan_compile_s": scan["compile_s"] if scan else 0.0,
                 "scan": None if scan is None else {k: v for k, v in scan.items() if k != "z"},
                 "scan_z": None if scan is None else scan["z"], "diverged_evaluations": len(diverged)}


BATCH_TRAJECTORIES = 64  # trajectories per call of the forward evaluator (designs x roads)


def forward_batch(problem: Problem, zs, progress=None, store=None):
    """Objective and constraints (N, 6) of N designs (log space), forward only, in chunks of
    ``BATCH_TRAJECTORIES // n_roads`` designs (one compiled evaluator, shared by the start scan and the map);
    a design on which a road diverged gives NaN. ``store(i, rows)`` keeps finished chunks; ``store(-1, None)``
    returns those already done (resume). Returns (out, seconds, compile seconds)."""
    zs = np.asarray(zs, dtype=float)
    chunk = max(1, BATCH_TRAJECTORIES // max(problem.n_roads, 1))
    fn, compile_s = evaluator(problem, derivatives=False, batch=chunk)
    out = np.full((len(zs), 1 + len(CONSTRAINTS)), np.nan)
    done = store(-1, None) if store else {}
    t0 = time.perf_counter()
    for i in range(0, len(zs), chunk):
        if i in done:
            out[i:i + chunk] = done[i]
            continue
        z = zs[i:i + chunk]
        pad = np.concatenate([z, np.repeat(z[-1:], chunk - len(z), axis=0)]) if len(z) < chunk else z
        o, aux = fn(pad)
        o = np.array(o, dtype=float)[:len(z)]
        o[np.asarray(aux["diverged"])[:len(z)] >= 0] = np.nan
        out[i:i + len(z)] = o
        if store:
            store(i, o)
        if progress:
            progress(min(i + chunk, len(zs)), len(zs), time.perf_counter() - t0)
    return out, time.perf_counter() - t0, compile_s


def grid(problem: Problem, points: int, progress=None, store=None):
    """Forward evaluation on a points x points grid of the first two free variables (log spaced over their box;
    others at their start values). Returns (axes (2, points) in engineering units, out (P, P, 6), seconds,
    compile seconds); constraints not enforced read -1. ``store``: see :func:`forward_batch`."""
    if len(problem.free) < 2:
        raise ValueError("the map needs two free variables")
    axes = [np.linspace(problem.lower[i], problem.upper[i], points) for i in range(2)]
    zz = np.array([[np.r_[a, b, problem.start[2:]] for b in axes[1]] for a in axes[0]])  # (P, P, n)
    out, seconds, compile_s = forward_batch(problem, zz.reshape(-1, zz.shape[-1]), progress, store)
    enforce = problem.consts["enforce"] > 0
    out[:, 1:][:, ~enforce] = -1.0
    return np.exp(np.array(axes)), out.reshape(points, points, -1), seconds, compile_s


# ----------------------------------------------------------------------------------------------- reporting
P_ATM_BAR = U.P_ATM / U.BAR
_CONSTRAINT_TEXT = {
    "impact": ("impact pressure", "bar", "<="),
    "height": ("platform height change", "mm", "<"),
    "ratio": ("diaphragm pressure ratio p_max / p0", "-", "<="),
    "precharge": ("precharge / lowest working pressure", "-", "<="),
    "empty": ("time with an empty accumulator", "s", "="),
}


def constraint_table(problem: Problem, e: Evaluation, lam=None, tolerance=1e-3) -> list[dict]:
    """Every constraint at a design: limit, smooth (guaranteed) value, hard value, g, active, satisfied."""
    h = {k: np.asarray(v, dtype=float) for k, v in e.aux["hard"].items()}
    c, d = problem.consts, problem.design
    p0 = problem.values(e.z).get(PRECHARGE, problem.cfg["accumulator"]["precharge_bar"])
    val = {k: np.asarray(v, dtype=float) for k, v in e.aux["value"].items()}
    hard = {
        "impact": float(np.max(h["impact_pressure_bar"])),
        "height": float(np.max(h["height_change_mm"])),
        "ratio": float(np.max(h["peak_pressure_bar"])) / p0,
        "precharge": p0 / float(np.min(h["min_pressure_bar"])),
        "empty": float(np.max(h["empty_time_s"])),
    }
    smooth = {"impact": float(np.max(val["impact_bar"])), "height": float(np.max(val["height_mm"])),
              "ratio": float(np.max(val["ratio"])), "precharge": float(np.max(val["precharge_over_pmin"])),
              "empty": float(np.max(val["empty_s"]))}
    limit = {"impact": float(c["impact_limit_bar"]), "height": float(c["height_limit_mm"]),
             "ratio": float(c["pressure_ratio_max"]), "precharge": float(c["precharge_fraction"]), "empty": 0.0}
    rows = []
    for i, name in enumerate(CONSTRAINTS):
        text, unit, op = _CONSTRAINT_TEXT[name]
        enforced = name in d["constraints"]
        g = float(e.g[i])
        ok = hard[name] <= limit[name] if name != "empty" else hard[name] == 0.0
        lam_i = 0.0 if lam is None else float(lam[i])
        active = enforced and (lam_i > 0 or abs(g) <= 10 * tolerance)
        rows.append({"name": name, "what": text, "unit": unit, "limit": limit[name], "relation": op,
                     "value": hard[name], "value_guaranteed": smooth[name], "g": g if enforced else None,
                     "multiplier": lam_i, "enforced": enforced, "active": bool(active), "satisfied": bool(ok)})
    # the box (catalogue bounds) of every free variable
    for i, f in enumerate(problem.free):
        lo, hi = d[f.bounds_key]
        x = float(np.exp(e.z[i]))
        at = "lower" if e.z[i] <= problem.lower[i] + 1e-9 else ("upper" if e.z[i] >= problem.upper[i] - 1e-9 else "")
        rows.append({"name": f"{f.name} bounds", "what": f"{f.label} within [{lo:g}, {hi:g}] {f.unit}", "unit": f.unit,
                     "limit": [lo, hi], "relation": "in", "value": x, "value_guaranteed": x, "g": None,
                     "multiplier": 0.0, "enforced": True, "active": bool(at), "bound": at,
                     "satisfied": bool(lo * (1 - 1e-12) <= x <= hi * (1 + 1e-12))})
    return rows


def degeneracy(problem: Problem, e: Evaluation, rows: list, lam) -> Optional[dict]:
    """What fixes the answer along the flat direction V0 (p0 + p_atm) = const (model spec section 4).

    In z = (log V0, log p0) the flat direction is u ~ (p0 / (p0 + p_atm), -1). Returns the objective's slope
    along u relative to its full slope, and the active bounds, constraints and costs whose gradient has a
    component along u (more than 5 % of its norm), i.e. what pins the answer on the hyperbola.
    """
    names = [f.name for f in problem.free]
    if VOLUME not in names or PRECHARGE not in names:
        return None
    iv, ip = names.index(VOLUME), names.index(PRECHARGE)
    p0 = float(np.exp(e.z[ip]))
    u = np.zeros(len(names))
    u[iv], u[ip] = p0 / (p0 + P_ATM_BAR), -1.0
    u /= np.linalg.norm(u)
    v0 = float(np.exp(e.z[iv]))
    cost_grad = np.zeros(len(names))
    cost_grad[iv] = float(problem.consts["volume_cost_per_L"]) * v0  # d(c_V V0)/d log V0
    df = e.df - cost_grad  # the objective without the volume cost
    along = float(abs(df @ u) / max(np.linalg.norm(df), 1e-300))
    fixes = []
    if cost_grad[iv] > 0:
        fixes.append(f"the volume cost ({problem.consts['volume_cost_per_L']:g} per L)")
    for i, name in enumerate(CONSTRAINTS):
        if rows[i]["active"]:
            n = e.dg[i]
            if np.linalg.norm(n) > 0 and abs(n @ u) / np.linalg.norm(n) > 0.05:
                fixes.append(f"{rows[i]['what']} {rows[i]['relation']} {rows[i]['limit']:g} (active)")
    for row, f in zip(rows[len(CONSTRAINTS):], problem.free):
        if row["active"] and f.name in (VOLUME, PRECHARGE):
            fixes.append(f"{f.name} at its {row['bound']} bound {row['value']:g} {f.unit}")
    text = (f"V0 x p0 degeneracy: the objective's slope along V0 (p0 + p_atm) = const is {100 * along:.2g} % of its "
            f"full slope (flat, as predicted while the accumulator never empties); ")
    text += ("the answer on that line is fixed by: " + "; ".join(fixes)) if fixes else (
        "nothing active fixes the answer along it: it is not unique (add design.volume_cost_per_L or a bound)")
    return {"slope_along_flat_relative": along, "fixed_by": fixes, "text": text}


def _summary_metrics(aux) -> dict:
    """Every metric over the roads: mean and worst (max; min for min_pressure) per corner, hard and smooth."""
    out = {}
    for kind in ("hard", "smooth"):
        for k, v in aux[kind].items():
            v = np.asarray(v, dtype=float)
            worst = np.min(v, axis=0) if k.startswith("min_") else np.max(v, axis=0)
            out.setdefault(kind, {})[k] = {"mean": _list(np.mean(v, axis=0)), "worst": _list(worst)}
    return out


def _list(v):
    v = np.asarray(v, dtype=float)
    return [float(x) for x in v.ravel()] if v.ndim else float(v)


def answer_doc(problem: Problem, out: Outcome, timing: dict, rows, degen) -> dict:
    e = out.best
    d = problem.design
    name, unit = OBJECTIVES[d["objective"]]
    return {
        "status": out.status,
        "message": out.message,
        "design": {f.name: float(np.exp(z)) for f, z in zip(problem.free, e.z)},
        "start": problem.values(problem.start),
        "objective": {"kind": d["objective"], "what": name, "unit": unit, "value": e.f,
                      "per_road": _list(e.aux["per_road"]), "volume_cost_per_L": d["volume_cost_per_L"]},
        "constraints": rows,
        "degeneracy": degen,
        "multipliers": dict(zip(CONSTRAINTS, _list(out.lam))),
        "penalty": out.mu,
        "metrics": _summary_metrics(e.aux),
        "static_pressure_bar": problem.static_bar,
        "roads": {"n": problem.n_roads, "class": problem.cfg["road"]["class"],
                  "speed_kmh": problem.cfg["road"]["speed_kmh"], "seed": problem.cfg["road"]["seed"],
                  "duration_s": problem.cfg["solver"]["duration_s"], "method": problem.cfg["solver"]["method"]},
        "run": timing,
        "design_config": d,
        "config": problem.cfg,
        "corners": list(CORNERS),
    }


def history_rows(problem: Problem, out: Outcome):
    """(header, rows) of the history CSV, one row per evaluation; units in the names."""
    unit = OBJECTIVES[problem.design["objective"]][1].replace("/", "_per_").replace("^", "")
    head = ["evaluation", "accepted", "simulations", "wall_s"] + [
        f"{f.name.split('.')[1]}" for f in problem.free] + [
        f"objective_{unit}", "merit", "max_violation"] + [f"g_{c}" for c in CONSTRAINTS] + [
        f"lambda_{c}" for c in CONSTRAINTS] + ["penalty", "trust_radius_log", "step_log", "projected_gradient", "note"]
    rows = []
    for r in out.history:
        rows.append([r.k, int(r.accepted), (r.k + 1) * problem.n_roads, f"{r.wall_s:.3f}"]
                    + [f"{math.exp(v):.8g}" for v in r.z] + [f"{r.f:.8g}", f"{r.merit:.8g}",
                    f"{max(0.0, float(np.max(r.g))):.6g}"] + [f"{v:.6g}" for v in r.g]
                    + [f"{v:.6g}" for v in r.lam] + [f"{r.mu:g}", f"{r.radius:.4g}", f"{r.step:.4g}",
                    f"{r.pgrad:.4g}", r.note])
    return head, rows


# ------------------------------------------------------------------------------------------------- figures
_COLOURS = {"impact": "#d62728", "height": "#9467bd", "ratio": "#8c564b", "precharge": "#1f77b4",
            "empty": "#e377c2"}


def plot_map(path, problem: Problem, out: Outcome, axes=None, values=None, extra_points=(), title="", scan=None):
    """Iterate path over the objective's contour map with the constraint boundaries (g = 0).

    extra_points: (x, y, label, marker) in engineering units; scan: log-space designs of the start scan."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.ticker import FixedLocator, FormatStrFormatter

    fig = Figure(figsize=(8.8, 7.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    fx, fy = problem.free[0], problem.free[1]
    name, unit = OBJECTIVES[problem.design["objective"]]
    handles = []
    if axes is not None:
        X, Y = np.meshgrid(axes[0], axes[1], indexing="ij")
        F = values[..., 0]
        finite = np.isfinite(F)
        if finite.any():
            levels = np.linspace(np.nanmin(F), np.nanmax(F), 21)
            cs = ax.contourf(X, Y, np.where(finite, F, np.nan), levels=levels, cmap="viridis_r")
            ax.contour(X, Y, np.where(finite, F, np.nan), levels=levels[::2], colors="k", linewidths=0.3, alpha=0.5)
            fig.colorbar(cs, ax=ax, label=f"objective [{unit}]")
        enforced = [1 + i for i, c in enumerate(CONSTRAINTS) if c in problem.design["constraints"]]
        worst = np.nanmax(values[..., enforced], axis=-1) if enforced else -np.ones_like(F)
        if np.nanmax(worst) > 0:
            ax.contourf(X, Y, worst, levels=[0.0, float(np.nanmax(worst)) + 1.0], colors="white", alpha=0.55)
            handles.append(Patch(facecolor="white", edgecolor="0.5", alpha=0.8,
                                 label="infeasible (some constraint violated)"))
        for i, c in enumerate(CONSTRAINTS):
            G = values[..., 1 + i]
            if c in problem.design["constraints"] and np.nanmin(G) < 0 < np.nanmax(G):
                ax.contour(X, Y, G, levels=[0.0], colors=_COLOURS[c], linewidths=2.2)
                handles.append(Line2D([], [], color=_COLOURS[c], lw=2.2, label=f"{_CONSTRAINT_TEXT[c][0]} limit"))
    if scan is not None and len(scan):
        sx = np.exp(np.asarray(scan))
        ax.plot(sx[:, 0], sx[:, 1], "P", color="0.85", mec="k", ms=7, ls="", zorder=4, clip_on=False)
        handles.append(Line2D([], [], marker="P", color="0.85", mec="k", ls="", label="start scan (forward only)"))
    zs = np.array([r.z for r in out.history])
    acc = np.array([r.accepted for r in out.history])
    ex = np.exp(zs)
    ax.plot(ex[acc, 0], ex[acc, 1], "-o", color="white", mec="k", ms=4, lw=1.4, zorder=5)
    if (~acc).any():
        ax.plot(ex[~acc, 0], ex[~acc, 1], "x", color="k", ms=6, zorder=5)
        handles.append(Line2D([], [], marker="x", color="k", ls="", label="rejected trial"))
    handles.append(Line2D([], [], marker="o", color="white", mec="k", lw=1.4, label="accepted iterates"))
    ax.plot(*ex[0, :2], "s", color="orange", mec="k", ms=9, zorder=6, clip_on=False)
    handles.append(Line2D([], [], marker="s", color="orange", mec="k", ls="", label="start"))
    b = np.exp(out.best.z)
    ax.plot(b[0], b[1], "*", color="red", mec="k", ms=16, zorder=7, clip_on=False)
    end = "answer" if out.status != "infeasible" else "end (no feasible design found)"
    handles.append(Line2D([], [], marker="*", color="red", mec="k", ls="", ms=12, label=end))
    for (x, y, label, marker) in extra_points:
        ax.plot(x, y, marker, color="cyan", mec="k", ms=10, zorder=6)
        handles.append(Line2D([], [], marker=marker, color="cyan", mec="k", ls="", label=label))
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis, i in ((ax.xaxis, 0), (ax.yaxis, 1)):  # plain numbers at 1, 2, 5 x 10^k and at the box bounds
        lo, hi = math.exp(problem.lower[i]), math.exp(problem.upper[i])
        nice = [m * 10.0**e for e in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1) for m in (1, 2, 5)]
        ticks = sorted({lo, hi, *(t for t in nice if lo * 1.15 < t < hi / 1.15)})
        axis.set_major_locator(FixedLocator(ticks))
        axis.set_major_formatter(FormatStrFormatter("%.3g"))
        axis.set_minor_formatter(FormatStrFormatter(""))
    ax.set_xlim(math.exp(problem.lower[0]), math.exp(problem.upper[0]))
    ax.set_ylim(math.exp(problem.lower[1]), math.exp(problem.upper[1]))
    ax.set_xlabel(f"{fx.label} [{fx.unit}]")
    ax.set_ylabel(f"{fy.label} [{fy.unit}]")
    ax.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.9)
    ax.set_title(title or f"{name} [{unit}]", fontsize=9, loc="left", wrap=True)
    fig.savefig(path, dpi=130)


def plot_history(path, problem: Problem, out: Outcome, title=""):
    """Objective and constraints (relative g, 0 = on the limit) against evaluation."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FormatStrFormatter

    fig = Figure(figsize=(9.5, 7.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax_f, ax_g, ax_x = fig.subplots(3, 1, sharex=True, height_ratios=(2, 2, 1.4))
    k = np.array([r.k for r in out.history])
    f = np.array([r.f for r in out.history])
    acc = np.array([r.accepted for r in out.history])
    name, unit = OBJECTIVES[problem.design["objective"]]
    ax_f.plot(k, f, "-", color="0.6", lw=0.8)
    ax_f.plot(k[acc], f[acc], "o-", color="#1f77b4", ms=4, label="accepted")
    if (~acc).any():
        ax_f.plot(k[~acc], f[~acc], "x", color="k", label="rejected trial")
    ax_f.set_ylabel(f"objective [{unit}]")
    ax_f.set_title(title or name, fontsize=10, loc="left")
    ax_f.legend(fontsize=8)
    g = np.array([r.g for r in out.history])
    for i, c in enumerate(CONSTRAINTS):
        if c in problem.design["constraints"]:
            ax_g.plot(k, g[:, i], "o-", ms=3, color=_COLOURS[c], label=_CONSTRAINT_TEXT[c][0])
    ax_g.axhline(0.0, color="k", lw=1.0)
    ax_g.set_yscale("symlog", linthresh=1e-2)
    ax_g.set_ylabel("constraint g = value / limit - 1 [-]\n(<= 0 feasible)")
    ax_g.legend(fontsize=7, ncol=2)
    z = np.array([r.z for r in out.history])
    for i, fr in enumerate(problem.free):
        ax_x.plot(k, np.exp(z[:, i]) / np.exp(problem.start[i]), "o-", ms=3,
                  label=f"{fr.label} (config: {math.exp(problem.start[i]):.4g} {fr.unit})")
    ax_x.set_yscale("log")
    ax_x.yaxis.set_major_formatter(FormatStrFormatter("%.3g"))
    ax_x.yaxis.set_minor_formatter(FormatStrFormatter(""))
    ax_x.set_ylabel("design / config's\ndesign [-]")
    ax_x.set_xlabel("evaluation (each: every road simulated once, with derivatives)")
    ax_x.legend(fontsize=8)
    fig.savefig(path, dpi=130)


# ------------------------------------------------------------------------------------------------------ CLI
_EPILOG = """\
[design] keys (TOML section, or --set design.key=value; every key optional):
{keys}

objectives (design.objective):
{objectives}

The start is the design in the config (default: the seed's 0.75 L at 30 bar). Method: augmented
Lagrangian in log space with box projection (module diffsusp.design, docs/design.md). Each evaluation
simulates every road once with forward-mode derivatives; the map evaluates map_points^2 designs forward.

outputs (in --out DIR, default results/optimize/):
  history.csv   one row per evaluation: design, objective, constraints g, multipliers, step, note
  answer.json   the answer in engineering units, every constraint (value, limit, active), every metric
                (mean and worst over the roads, per corner), the degeneracy note, timing, the config
  path.png      iterates over the contour map of the objective with the constraint boundaries
  history.png   objective, constraints and design against evaluation

exit codes: 0 ok; 2 bad input or no feasible design in the bounds (one line saying which constraint);
3 the simulation diverged at the start design

examples:
  diffsusp optimize --set design.n_roads=4 --set solver.duration_s=12 --out results/quick
  diffsusp optimize --set design.free='["accumulator.volume_L"]' --set design.volume_cost_per_L=2"""


def _epilog() -> str:
    keys = "\n".join(f"  {k.key} = {_toml_value(k.default, k.name)}" + ("" if k.unit == "-" else f"  [{k.unit}]")
                     + f"\n      {k.description}; {k.allowed}" for k in KEYS)
    objs = "\n".join(f"  {k:<9} {v[0]} [{v[1]}]" for k, v in OBJECTIVES.items())
    return _EPILOG.format(keys=keys, objectives=objs)


def register(subparsers, common):
    """Add ``diffsusp optimize`` to the CLI."""
    import argparse

    p = subparsers.add_parser(
        "optimize", help="size the accumulators (volume, precharge, ...) by gradient descent over a batch of roads",
        description="Size the accumulators by an augmented-Lagrangian gradient method through the simulation, "
                    "on a batch of random ISO 8608 roads, under the design constraints (impact, height, pressure "
                    "ratio, precharge rule, never empty, catalogue bounds).",
        epilog=_epilog(), formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--out", "-o", metavar="DIR", default=os.path.join("results", "optimize"),
                   help="output folder, created after validation (default: results/optimize/)")
    p.set_defaults(func=command)


def _check_out(out: str):
    path = os.path.abspath(out)
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError("--out", out, "a folder (this path is an existing file)")
    parent = path
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError("--out", out, f"a folder that can be created or written ({parent} is not writable)")


def _write(path, data, mode="w"):
    tmp = os.path.join(os.path.dirname(path) or ".", f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        with open(tmp, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _say(text=""):
    print(text, flush=True)


def progress_line(problem: Problem):
    names = [f"{f.name.split('.')[1]}" for f in problem.free]

    def show(r: Record):
        design = "  ".join(f"{n} {math.exp(v):8.4g}" for n, v in zip(names, r.z))
        viol = float(np.max(r.g))
        worst = CONSTRAINTS[int(np.argmax(r.g))]
        v = f"viol {max(viol, 0):8.2e} ({worst:9s})" if viol > 0 else f"feasible (margin {-viol:.2e})".ljust(29)
        _say(f"  {r.k:3d}  {design}  f {r.f:9.4f}  {v}  step {r.step:6.3f}  {'  ' if r.accepted else 'x '}"
             f"{r.note}  [{r.wall_s:6.1f} s]")

    return show


def format_constraints(rows) -> str:
    lines = [f"  {'constraint':<44} {'limit':>12} {'value':>11} {'guaranteed':>11}  state"]
    for r in rows:
        lim = r["limit"]
        lim_t = f"[{lim[0]:g}, {lim[1]:g}]" if isinstance(lim, list) else f"{r['relation']} {lim:g}"
        state = ("ACTIVE" if r["active"] else "inactive") if r["enforced"] else "not enforced"
        if not r["satisfied"]:
            state += "  VIOLATED"
        lines.append(f"  {r['what'][:44]:<44} {lim_t:>12} {r['value']:11.4g} {r['value_guaranteed']:11.4g}  {state}")
    return "\n".join(lines)


def command(args) -> int:
    """``diffsusp optimize``: returns 0, 2 (bad input, infeasible) or 3 (diverged at the start)."""
    from .simulate import SimulationError

    t_all = time.perf_counter()
    _say(f"[1/4] loading {args.config or 'defaults'}" + (f" + {len(args.set)} override(s)" if args.set else ""))
    _check_out(args.out)
    cfg, design = load(args.config, args.set)
    problem = make_problem(cfg, design)
    road = cfg["road"]
    names = ", ".join(f"{f.name} in [{design[f.bounds_key][0]:g}, {design[f.bounds_key][1]:g}] {f.unit}"
                      for f in problem.free)
    _say(f"      {problem.n_roads} road(s) ISO 8608 class {road['class']} at {road['speed_kmh']:g} km/h, "
         f"{cfg['solver']['duration_s']:g} s ({cfg['solver']['method']}); objective {design['objective']}; "
         f"free: {names}; constraints: {', '.join(design['constraints'])}")
    _say(f"[2/4] compiling the evaluator (objective, constraints and forward-mode derivatives) ...")
    fn, compile_s = evaluator(problem, derivatives=True)
    _say(f"      compiled in {compile_s:.1f} s; optimising ({design['method']}, at most {design['iterations']} "
         f"evaluations of {problem.n_roads} simulations each)")
    def scan_line(rep):
        i = rep["chosen"]
        chosen = ", ".join(f"{k.split('.')[1]} {v:.4g}" for k, v in rep["designs"][i].items())
        state = ("feasible" if rep["max_violation"][i] <= design["tolerance"]
                 else f"least violated, {rep['max_violation'][i]:.3g}")
        _say(f"      start scan: the config's design and {len(rep['designs']) - 1} cell centres x {problem.n_roads} "
             f"roads (forward) in {rep['wall_s']:.1f} s + compile {rep['compile_s']:.1f} s; start at {chosen} "
             f"(objective {rep['objective'][i]:.4g}, {state})")

    try:
        out, timing = run(problem, progress=progress_line(problem), scan_progress=scan_line)
    except SimulationError as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)
        return EXIT_DIVERGED
    _say(f"      {out.message}")
    rows = constraint_table(problem, out.best, out.lam, design["tolerance"])
    degen = degeneracy(problem, out.best, rows, out.lam)
    if out.status == "infeasible":
        blocked = [r["name"].replace(" bounds", "") for r in rows[len(CONSTRAINTS):] if r["active"]]
        hint = (f"; the search ended against the bounds of {', '.join(blocked)}: widen design."
                f"{'/'.join(FREE[b].bounds_key for b in blocked)}") if blocked else ""
        print(f"error: {out.message}{hint}, or relax the constraint (design.constraints, its limit)", file=sys.stderr)
        print(format_constraints(rows), file=sys.stderr)
        return EXIT_INPUT

    answer = problem.values(out.best.z)
    unit = OBJECTIVES[design["objective"]][1]
    _say("      answer: " + ", ".join(f"{k} = {v:.4g} {FREE[k].unit}" for k, v in answer.items())
         + f"; objective {out.best.f:.4g} {unit} (start {out.history[0].f:.4g} {unit})")
    _say(format_constraints(rows))
    if degen:
        _say("      " + degen["text"])

    axes = values = None
    map_s = map_compile = 0.0
    if design["map_points"] and len(problem.free) >= 2:
        P = design["map_points"]
        _say(f"[3/4] objective map: {P} x {P} designs x {problem.n_roads} roads (forward only) ...")

        def grid_progress(done, total, wall):
            _say(f"      {done}/{total} designs  [{wall:.1f} s]")

        axes, values, map_s, map_compile = grid(problem, P, progress=grid_progress)
    else:
        _say("[3/4] objective map skipped (design.map_points = 0 or a single free variable)")
    timing.update({"map_s": map_s, "map_compile_s": map_compile, "map_points": design["map_points"],
                   "total_s": time.perf_counter() - t_all})

    _say(f"[4/4] writing {args.out}{os.sep}")
    os.makedirs(args.out, exist_ok=True)
    head, hrows = history_rows(problem, out)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    w.writerows(hrows)
    _write(os.path.join(args.out, "history.csv"), buf.getvalue())
    from .files import to_json

    scan_z = timing.pop("scan_z", None)
    doc = answer_doc(problem, out, timing, rows, degen)
    if axes is not None:
        doc["map"] = {"axes": [_list(a) for a in axes], "objective": values[..., 0].tolist(),
                      "g": {c: values[..., 1 + i].tolist() for i, c in enumerate(CONSTRAINTS)}}
    _write(os.path.join(args.out, "answer.json"), to_json(_finite(doc)))
    title = (f"{problem.n_roads} ISO 8608 class {road['class']} roads at {road['speed_kmh']:g} km/h, "
             f"{cfg['solver']['duration_s']:g} s ({cfg['solver']['method']})\nobjective: "
             f"{OBJECTIVES[design['objective']][0]}")
    if len(problem.free) >= 2:
        buf = io.BytesIO()
        config_design = [(math.exp(problem.start[0]), math.exp(problem.start[1]), "config design", "o")] \
            if scan_z is not None else []
        plot_map(buf, problem, out, axes, values, extra_points=config_design, title=title, scan=scan_z)
        _write(os.path.join(args.out, "path.png"), buf.getvalue(), "wb")
    buf = io.BytesIO()
    plot_history(buf, problem, out, title=title)
    _write(os.path.join(args.out, "history.png"), buf.getvalue(), "wb")
    for name in ("history.csv", "answer.json", "path.png", "history.png"):
        if os.path.exists(os.path.join(args.out, name)):
            _say(f"      {os.path.join(args.out, name)}")
    _say(f"done in {time.perf_counter() - t_all:.1f} s")
    return EXIT_OK


def _finite(v):
    """JSON-safe copy: non-finite floats become None, numpy scalars plain floats."""
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.ndarray):
        return _finite(v.tolist())
    return v
