"""Calibration: fit model parameters to measurements by gradient descent (optax) through the simulation.

An engineer who has run a field test like the paper's (section 5: pressure of one cylinder, and platform
height, against time at 10 km/h) fits the parameters the drawings do not give: tyre stiffness, effective
bulk modulus, orifice diameter, damping. Each free parameter theta_k is bounded, lo_k <= theta_k <= hi_k
(engineering units, lo_k > 0), and optimised through an unconstrained u_k in log space::

    theta_k = exp(log lo_k + (log hi_k - log lo_k) sigmoid(u_k))

so that it never leaves its bounds and relative changes are what the step sees. The loss of a measured
trace (``t_s, pressure_bar[, height_mm]`` on the road that the config describes) is a least-squares misfit
normalised by the spread of the measurement::

    L(u) = mean_i ((p_sim(t_i) - p_i) / s_p)^2 [+ mean_i ((z_sim(t_i) - z_i) / s_z)^2]

with p the gauge pressure of one cylinder (bar), s_p the standard deviation of the measured pressure; z
the platform height (mm) after removing each signal's own mean (a height sensor has an unknown offset);
p_sim, z_sim the simulated outputs linearly interpolated at the measured times t_i. The simulated series is
saved at least as often as the trace is sampled. L-BFGS (``optax.lbfgs`` with a backtracking line search on
loss values) minimises L by default, Adam on request (:func:`optimizer`); the best iterate is kept.
The road must be the one the vehicle drove on (a measured profile, ``road.kind = "profile"``, or the
ISO 8608 road of a known random seed in a synthetic test): with an unknown random road only statistics can be
fitted (the study ``studies/calibrate.py`` fits the paper's reported bands that way).

Gradients: forward mode (``jax.jacfwd``) over the k free parameters, about k tangent passes carried
alongside one run and no reverse sweep through the checkpointed scan, which makes it the cheaper mode for
the few parameters of a calibration.

Configuration: the ``[calibrate]`` section (:data:`SECTION`, read by ``diffsusp calibrate``; every key
optional, listed in docs/config.md). Outputs (:data:`OUTPUTS`): ``calibration.json`` (rewritten after every
iteration with ``"status": "running"`` by :func:`write_progress`, so an interrupted fit keeps its
iterations), then :func:`write_outputs` writes the final ``calibration.json``, ``fit_trace.csv`` and
``calibration.png`` all or none. Computation, file content and figure live here; the command line is
:mod:`diffsusp.cli.calibrate`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, NamedTuple, Optional, Sequence

import numpy as np

from ...core.params import cylinder_labels
from ...errors import ConfigError
from ...setup import schema
from .report import trace_report
from .section import DEFAULT_BOUNDS, METHODS, MIN_TRACE_POINTS, ROUGHNESS_KEY, TRACE_COLUMNS, TRACE_KEY, TRACE_LIMITS

# The names of the study's section and report are the study's too (diffsusp.studies.calibration.study.SECTION, ...).
from .report import OUTPUTS, write_outputs, write_progress  # noqa: F401
from .section import LIMITS, MAX_STEPS, SECTION  # noqa: F401

# ------------------------------------------------------------------------------------ free parameters
@dataclasses.dataclass(frozen=True)
class Free:
    """One free parameter: config key, bounds and start (engineering units), and where it goes in SI."""

    key: str
    lo: float
    hi: float
    start: float
    target: Optional[tuple]  # ("params", section, field, factor to SI); None for road.roughness_scale


def free_parameters(keys: Sequence[str], cfg: dict, bounds: Optional[dict] = None) -> list:
    """:class:`Free` for config keys ``keys`` starting from the values in ``cfg``; ``bounds`` overrides."""
    from ...setup import config as C

    bounds = dict(bounds or {})
    if not keys:
        raise ConfigError("calibrate.free", list(keys), "at least one parameter to fit, e.g. "
                          "--free vehicle.tyre_stiffness_N_per_m accumulator.orifice_mm")
    out = []
    for key in keys:
        if key == ROUGHNESS_KEY:
            target, start = None, 1.0
        else:
            k = C.key(key)
            if k is None or k.kind != "float" or not k.target or k.target[0] != "params":
                raise ConfigError("calibrate.free", key, "a float config key of the model (e.g. "
                                  "vehicle.tyre_stiffness_N_per_m, accumulator.orifice_mm, oil.bulk_modulus_Pa) "
                                  f"or {ROUGHNESS_KEY}")
            section, name = key.split(".")
            target, start = k.target, float(cfg[section][name])
        lo, hi = bounds.pop(key, DEFAULT_BOUNDS.get(key, (start / 3.0, start * 3.0)))
        if not (start > 0 and 0 < lo < hi and math.isfinite(hi)):
            raise ConfigError(f"calibrate.bounds.{key}", [lo, hi], f"0 < lo < hi with a positive start value "
                              f"(start {start:g})")
        if not lo <= start <= hi:
            raise ConfigError(key, start, f"a start value within the bounds [{lo:g}, {hi:g}] of calibrate.bounds")
        out.append(Free(key, float(lo), float(hi), start, target))
    if len({f.key for f in out}) != len(out):
        raise ConfigError("calibrate.free", list(keys), "each key once")
    if bounds:
        raise ConfigError("calibrate.bounds", sorted(bounds), "bounds only for keys in calibrate.free")
    return out


def to_u(free: Sequence[Free], theta) -> np.ndarray:
    """Unconstrained coordinates of values theta (engineering units); values on a bound move just inside."""
    x = np.array([(math.log(v) - math.log(f.lo)) / (math.log(f.hi) - math.log(f.lo)) for f, v in zip(free, theta)])
    x = np.clip(x, 1e-4, 1 - 1e-4)
    return np.log(x) - np.log1p(-x)


def to_theta(free: Sequence[Free], u):
    """Values (engineering units, a jax array) of unconstrained coordinates u."""
    import jax
    import jax.numpy as jnp

    lo, hi = jnp.array([f.lo for f in free]), jnp.array([f.hi for f in free])
    theta = jnp.exp(jnp.log(lo) + (jnp.log(hi) - jnp.log(lo)) * jax.nn.sigmoid(u))
    return jnp.clip(theta, lo, hi)  # exp(log(hi)) may round above hi


def apply(free: Sequence[Free], theta, params, wheel):
    """(params, wheel) with the free values theta (engineering units) put in (SI)."""
    from ...core import params as P

    changes = {}
    for f, v in zip(free, theta):
        if f.target is None:  # Gd(n0) scales the elevation's variance: amplitude by sqrt
            amp = v ** 0.5
            wheel = dataclasses.replace(wheel, h=wheel.h * amp, dh=wheel.dh * amp)
        else:
            _, section, field, factor = f.target
            changes[f"{section}__{field}"] = v * factor
    return P.replace(params, **changes), wheel


# ----------------------------------------------------------------------------------------- optimiser
class Fit(NamedTuple):
    theta: np.ndarray  # best values found (engineering units)
    loss: float  # at theta
    history: list  # per iteration: {"iteration", "loss", "theta", "wall_s"}
    aux_start: object  # aux of the objective at the start
    aux_best: object  # aux at theta
    wall_s: float
    stopped: str  # why the iterations ended


def optimizer(method: str, steps: int, learning_rate: float):
    """The optax transformation of a fit.

    lbfgs: ``optax.lbfgs`` with a backtracking (Armijo) line search that needs loss values only, so the
    trial points cost one forward run each and no reverse-mode gradient; the quasi-Newton scaling copes
    with parameters whose sensitivities differ by orders of magnitude (a trace is 50 times more sensitive
    to the tyre than to the orifice). ``learning_rate`` is ignored. adam: ``optax.adam`` with its step
    decaying along a cosine to 5 % of ``learning_rate``, for noisy objectives (statistics over a few roads).
    """
    import optax

    if method == "lbfgs":
        return optax.lbfgs(memory_size=10, linesearch=optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=15, decrease_factor=0.5, increase_factor=2.0, store_grad=False))
    if method == "adam":
        return optax.adam(optax.cosine_decay_schedule(learning_rate, max(steps, 1), alpha=0.05))
    raise ConfigError("calibrate.method", method, "one of " + ", ".join(METHODS))


def fit(objective: Callable, free: Sequence[Free], u0, steps: int, method: str = "lbfgs",
        learning_rate: float = 0.1, log: Callable[[str], None] = print,
        on_step: Optional[Callable[[list], None]] = None, keep_aux: Optional[Callable] = None) -> Fit:
    """Minimise ``objective(u) -> (loss, aux)`` over the unconstrained u from u0 with :func:`optimizer`.

    Gradients by forward mode, the optimiser's update (and its line search) in the same jitted step.
    ``on_step(history)`` runs after each iteration (to save progress); ``keep_aux(aux)`` (a dict) is merged
    into each history entry. Stops after ``steps`` iterations,
    when u no longer moves (1e-9) or the gradient is not finite; the best evaluated iterate is returned.
    """
    import jax
    import jax.numpy as jnp
    import optax

    opt = optimizer(method, steps, learning_rate)

    def with_aux(u):
        loss, aux = objective(u)
        return loss, (loss, aux)

    def value(u):
        return objective(u)[0]

    @jax.jit
    def step(u, state):
        grad, (loss, aux) = jax.jacfwd(with_aux, has_aux=True)(u)
        extra = {"value": loss, "grad": grad, "value_fn": value} if method == "lbfgs" else {}
        updates, state = opt.update(grad, state, u, **extra)
        return loss, grad, aux, optax.apply_updates(u, updates), state

    u = jnp.asarray(u0, dtype=float)
    # strong dtypes: the state the step returns has them, so the second call does not recompile
    state = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), opt.init(u))
    history, best, aux_start, aux_best, stopped = [], (math.inf, None), None, None, "iterations done"
    t0 = time.perf_counter()
    for it in range(steps + 1):
        loss, grad, aux, u_next, state = step(u, state)
        loss, grad, aux = jax.device_get((loss, grad, aux))
        theta = np.asarray(to_theta(free, u))
        loss = float(loss)
        history.append({"iteration": it, "loss": loss, "theta": [float(v) for v in theta],
                        "wall_s": time.perf_counter() - t0, **(keep_aux(aux) if keep_aux else {})})
        if it == 0:
            aux_start = aux
        if math.isfinite(loss) and loss < best[0]:
            best, aux_best = (loss, theta), aux
        values = ", ".join(f"{f.key.split('.')[-1]} {v:.6g}" for f, v in zip(free, theta))
        log(f"      iteration {it:3d}/{steps}: loss {loss:.6g}  ({values})  {time.perf_counter() - t0:.0f} s")
        if on_step is not None:
            on_step(history)
        if not np.all(np.isfinite(grad)):
            stopped = "the gradient is not finite"
            break
        if it == steps:
            break
        if float(jnp.max(jnp.abs(u_next - u))) < 1e-9:
            stopped = "converged (the step no longer moves the parameters)"
            break
        u = u_next
    log(f"      stopped: {stopped}")
    return Fit(best[1], best[0], history, aux_start, aux_best, time.perf_counter() - t0, stopped)


# ------------------------------------------------------------------------------------------- traces
def read_trace(path) -> dict:
    """A measured trace ``t_s,pressure_bar[,height_mm]`` (header, then one row per sample) as arrays.

    Raises ConfigError naming ``calibrate.trace`` for an unreadable file, a wrong header, a row that is not
    numbers, non-finite values, times that do not increase, or fewer than 10 samples.
    """
    import csv

    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise ConfigError(TRACE_KEY, str(path), f"a readable CSV file ({e.strerror or type(e).__name__})") from None
    except UnicodeDecodeError as e:
        raise ConfigError(TRACE_KEY, str(path), f"a UTF-8 text file ({e.reason})") from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    expected = "a CSV file with header t_s,pressure_bar or t_s,pressure_bar,height_mm"
    if not rows:
        raise ConfigError(TRACE_KEY, str(path), f"{expected}; the file is empty")
    header = [c.strip() for c in rows[0]]
    if header not in (list(TRACE_COLUMNS[:2]), list(TRACE_COLUMNS)):
        raise ConfigError(TRACE_KEY, str(path), f"{expected}; got header {','.join(header)!r}")
    data = []
    for n, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise ConfigError(TRACE_KEY, str(path), f"{len(header)} values on every row; line {n} has {len(row)}")
        try:
            values = [float(c) for c in row]
        except ValueError:
            raise ConfigError(TRACE_KEY, str(path), f"numbers on every row; line {n} is {','.join(row)!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise ConfigError(TRACE_KEY, str(path), f"finite numbers; line {n} is {','.join(row)!r}")
        data.append(values)
    if len(data) < MIN_TRACE_POINTS:
        raise ConfigError(TRACE_KEY, str(path), f"at least {MIN_TRACE_POINTS} samples; got {len(data)}")
    a = np.array(data)
    t = a[:, 0]
    if t[0] < 0 or not np.all(np.diff(t) > 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 3 if t[0] >= 0 else 2
        raise ConfigError(TRACE_KEY, str(path), f"times t_s >= 0 that increase strictly; line {k} does not")
    if np.any(a[:, 1] <= -1.01325):
        raise ConfigError(TRACE_KEY, str(path), "gauge pressures above -1.01325 bar (absolute vacuum)")
    for j, column in enumerate(header):
        lo, hi = TRACE_LIMITS[column][0]
        bad = np.flatnonzero((a[:, j] < lo) | (a[:, j] > hi))
        if bad.size:
            raise ConfigError(TRACE_KEY, str(path), f"{column} within the physical bound "
                                                    f"{schema.interval((lo, hi))}; line {bad[0] + 2} is {a[bad[0], j]:g}")
    return {"t_s": t, "pressure_bar": a[:, 1], "height_mm": a[:, 2] if a.shape[1] == 3 else None}


def trace_warnings(trace: dict) -> list:
    """Warnings for a trace's columns outside their plausible ranges (:data:`TRACE_LIMITS`)."""
    out = []
    for column, (_, (lo, hi)) in TRACE_LIMITS.items():
        x = trace.get(column)
        if x is not None and (np.min(x) < lo or np.max(x) > hi):
            out.append(f"{TRACE_KEY}: {column} spans [{np.min(x):g}, {np.max(x):g}], outside the plausible range "
                       f"{schema.interval((lo, hi))} of the vehicles diffsusp is meant for: check the column's unit")
    return out


def check_trace_in_run(trace: dict, cfg: dict):
    """The trace must end within the simulated time (ConfigError naming calibrate.trace)."""
    duration = cfg["solver"]["duration_s"]
    if trace["t_s"][-1] > duration * (1 + 1e-9):
        raise ConfigError(TRACE_KEY, f"t_s up to {trace['t_s'][-1]:g} s",
                          f"times within the run, solver.duration_s = {duration:g} s (set it longer)")


def trace_objective(params, wheel, opts, free: Sequence[Free], trace: dict, corner: str):
    """``u -> (loss, aux)`` of a measured trace (see the module docstring); aux holds the simulated
    pressure and height at the measured times and the divergence step."""
    import jax.numpy as jnp

    from ...core.simulate import simulate

    i = cylinder_labels(opts.n_lines).index(corner)
    t_meas = jnp.asarray(trace["t_s"])
    p_meas = jnp.asarray(trace["pressure_bar"])
    s_p = max(float(np.std(trace["pressure_bar"])), 1e-3)
    z_meas = None if trace["height_mm"] is None else jnp.asarray(trace["height_mm"])
    s_z = None if z_meas is None else max(float(np.std(trace["height_mm"])), 1e-3)

    def objective(u):
        p, w = apply(free, to_theta(free, u), params, wheel)
        res = simulate(p, w, opts)
        t = res.trace["t_s"]
        p_sim = jnp.interp(t_meas, t, res.trace["pressure_bar"][:, i])
        z_sim = jnp.interp(t_meas, t, res.trace["height_mm"])
        loss = jnp.mean(((p_sim - p_meas) / s_p) ** 2)
        if z_meas is not None:
            loss = loss + jnp.mean((((z_sim - jnp.mean(z_sim)) - (z_meas - jnp.mean(z_meas))) / s_z) ** 2)
        loss = jnp.where(res.diverged_step >= 0, jnp.inf, loss)  # the line search backs off
        return loss, {"pressure_bar": p_sim, "height_mm": z_sim, "diverged_step": res.diverged_step}

    return objective


def save_interval_steps(trace_t, dt_s) -> int:
    """Decimation (steps) so that the simulated series is saved at least as often as the trace."""
    spacing = float(np.min(np.diff(trace_t)))
    return max(1, int(math.floor(spacing / dt_s + 1e-9)))


def calibrate_trace(cfg: dict, trace: dict, free_keys: Sequence[str], corner: str = "FL", steps: int = 30,
                    method: str = "lbfgs", learning_rate: float = 0.1, bounds: Optional[dict] = None,
                    log: Callable[[str], None] = print, on_step: Optional[Callable[[list], None]] = None) -> dict:
    """Fit ``free_keys`` of the config ``cfg`` to a measured ``trace`` (:func:`read_trace`); returns the
    report (start and fitted values, bounds, residuals, history) and the series for the figure."""
    from ...setup import build

    labels = cylinder_labels(len(cfg["vehicle"]["axle_x_m"]))
    if corner not in labels:
        raise ConfigError("calibrate.corner", corner, "one of " + ", ".join(labels))
    check_trace_in_run(trace, cfg)
    run = build.run(cfg, save_every=lambda dt: save_interval_steps(trace["t_s"], dt))
    params, opts, wheel = run.params, run.opts, run.wheel
    free = free_parameters(free_keys, cfg, bounds)
    u0 = to_u(free, [f.start for f in free])
    log(f"      {len(trace['t_s'])} samples over {trace['t_s'][0]:g}..{trace['t_s'][-1]:g} s, cylinder {corner}"
        f"{', with height' if trace['height_mm'] is not None else ''}; free: "
        + ", ".join(f"{f.key} in [{f.lo:g}, {f.hi:g}] from {f.start:g}" for f in free))
    result = fit(trace_objective(params, wheel, opts, free, trace, corner), free, u0, steps, method,
                 learning_rate, log=log, on_step=on_step)
    return trace_report(result, free, trace, corner, opts)


