"""The one built run of a checked config: the step of solver.dt_s = "auto" chosen (the pilot, run once per
process and kept here), the checks that need the model, and everything a study runs from.

:func:`run` turns a config that :func:`diffsusp.setup.config.load_config` has loaded and checked into a
:class:`Run`: ``Params`` and ``Options`` in SI (the step chosen or given), the wheel input, the step choice
with its evidence, and the warnings it printed. Every study takes a ``Run`` whole. The pieces are public for
the studies that build many designs at once (Monte-Carlo, the sizing's corners): :func:`to_params`,
:func:`to_options`, :func:`wheel_input`, :func:`step_check`, :func:`unstable_check`, :func:`step_choice`.

It raises :class:`diffsusp.errors.ConfigError` for a run that cannot fit in memory, a design unstable at rest
(an eigenvalue of the model linearised at rest with a positive real part), a step beyond the stability limit
of the linearised model (refused beyond ``integrate.STABILITY_LIMIT``, warned within a factor 2 of it) or a
bad road profile; it warns for a precharge that keeps the accumulators empty and an impact after the run.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from typing import Any, Callable, Optional, Sequence

from .. import units as U
from ..core import params as P
from ..errors import NO_VALUE, ConfigError
from ..runtime import kept_jit
from . import config as C

WARN_FACTOR = 2.0  # warn when |lambda| dt is within this factor of the method's stability limit
# solver.method = "auto": the methods it chooses from, in the order their pilots run (rosenbrock-dense, A-stable
# but about 30x the cost of a step, is never the cheapest within the chooser's largest step, 20 ms).
AUTO_METHODS = ("rosenbrock", "rk4")
PROVISIONAL_METHOD = "rosenbrock"  # "auto" before the pilot, and with a given step (no pilot measures a method)
PILOT_ROADS = 8  # roads of the step chooser's pilot: the configured one and as many more of its class
UNSTABLE_RATE = 1e-3  # 1/s: a positive real part beyond this (e-fold in under 1000 s) is an unstable design


def jacobian_at_rest(params, opts):
    """The Jacobian of the model linearised at rest (``model.linearise``, one compiled program) for the structure
    of ``opts`` (groups, links, the supply circuit): the program the rosenbrock step check runs too."""
    import numpy as np

    from ..core import model

    return np.asarray(model.linearise(params, opts))


def _linearised(params, opts, flow_L_per_min=()):
    """Eigenvalues (1/s) of the linearised model at rest; given each cylinder's throttle flow |Q| (L/min), with
    the throttles' tangent at that flow (:func:`throttle_tangent`) in place of the rest's zero."""
    import numpy as np

    J = jacobian_at_rest(params, opts)
    if len(flow_L_per_min):
        J = J + np.diag(throttle_tangent(params, opts, flow_L_per_min))
    if not np.all(np.isfinite(J)):
        raise ConfigError("vehicle", "non-finite Jacobian", "parameters whose model is finite at rest")
    return np.linalg.eigvals(J)


def throttle_tangent(params, opts, flow_L_per_min):
    """The diagonal (1/s) that each throttle's drop k Q |Q| adds to the Jacobian at rest at a flow |Q| through
    its accumulator's line (L/min, per cylinder, or one for all): -2 k |Q| / I
    (:func:`diffsusp.hydraulics.throttle_stiffness`) on the line's flow, where the accumulator is connected
    (docs/model.md section 6). At rest Q = 0 and the tangent vanishes, which leaves
    out the mode that bounds an explicit method's step on a road (on the default vehicle 867 1/s at the rear
    left's 17.8 L/min, against 421 1/s, the fastest mode at rest)."""
    import numpy as np

    from ..core import model

    lay = model.layout(opts)
    flow = np.broadcast_to(np.asarray(flow_L_per_min, float) * U.LITRE / 60.0, (opts.n_cylinders,))
    diagonal = np.zeros(lay.size)
    diagonal[np.arange(lay.size)[lay.flow]] = -np.asarray(_throttle_program()(params, flow, opts))
    return diagonal


@functools.lru_cache(maxsize=1)
def _throttle_program():
    """Each cylinder's connected throttle stiffness at a flow, (params, flow m^3/s, opts) -> 1/s, as one compiled
    program (operation by operation it compiles a program per operation: 0.3 s of a command's start)."""
    import jax

    from ..core import hydraulics as H
    from ..core import model

    def stiffness(params, flow, opts):
        acc = model.cylinder_accumulator(params.accumulator, opts)  # per-group values spread
        return acc.connected * H.throttle_stiffness(flow, acc, params.oil)

    return jax.jit(stiffness, static_argnums=(2,))


def step_check(params, opts, warn: Callable[[str], None] = C.warn, chosen: bool = False) -> float:
    """|lambda| dt of the fastest relevant mode over the method's limit (1 at the limit).

    One rule refuses a step, given or chosen (``chosen``: by :func:`step_choice` from a tolerance): its
    stability. rk4: every mode, |lambda| dt <= 2.78; rosenbrock: its step must not amplify the linearised
    model (its mechanical part is explicit); rosenbrock-dense is A-stable. A given step then warns within a
    factor 2 of rk4's limit or rosenbrock's amplification, and, for both rosenbrock methods, where an
    oscillatory mode (|Im| > |Re|) has |lambda| dt > 1 (fewer than 2 pi steps a period: the method damps it
    instead of following it, stably; the "limit" of their ratio) or within a factor 2 of that. Left out: the
    modes of the links within a group (most of the eigenvector in the cylinders' own pressures, the link
    flows and the manifolds: a short link's kilohertz ringing, which both integrate implicitly and which the
    metrics do not resolve). A chosen step gets no warning: the pilot measured the metrics' error at it.
    """
    import numpy as np

    from ..core import model
    from ..core.integrate import STABILITY_LIMIT

    if _isolates(params, opts):  # an event shuts the accumulators: the step must also hold the stiffer oil columns
        step_check(P.replace(params, accumulator__connected=0.0 * params.accumulator.connected), opts,
                   lambda text: warn(f"with the accumulators shut for an event (operation.accumulators): {text}"),
                   chosen)
    lam = _linearised(params, opts)
    unstable_check(params, opts, lam)
    limit = STABILITY_LIMIT[opts.method]
    if opts.method == "rosenbrock":
        _amplification_check(params, opts, warn, margin=not chosen)
    if chosen and opts.method.startswith("rosenbrock"):
        return 0.0
    if opts.method.startswith("rosenbrock"):
        oscillatory = np.abs(lam.imag) > np.abs(lam.real)
        what = "oscillatory mode"
        if opts.links:
            lam, vectors = np.linalg.eig(jacobian_at_rest(params, opts))
            lay = model.layout(opts)
            link = np.r_[lay.pressure, lay.cylinder_pressure, lay.link_flow]
            share = np.sum(np.abs(vectors[link]) ** 2, axis=0) / np.sum(np.abs(vectors) ** 2, axis=0)
            oscillatory = (np.abs(lam.imag) > np.abs(lam.real)) & (share < 0.5)
            what = "oscillatory mode (but the links')"
        lam = lam[oscillatory]
    else:
        what = "mode"
    if lam.size == 0:
        return 0.0
    fastest = lam[np.argmax(np.abs(lam))]
    rate = float(np.abs(fastest))
    ratio = rate * opts.dt_s / limit
    detail = (f"the fastest {what} of the linearised model has |lambda| = {rate:.4g} 1/s "
              f"({abs(fastest.imag) / (2 * math.pi):.3g} Hz)")
    if ratio > 1.0 and opts.method == "rk4":
        raise ConfigError("solver.dt_s", opts.dt_s,
                          f"|lambda| dt <= {limit:g} for method {opts.method}: {detail}, so dt_s <= "
                          f"{limit / rate:.3g} s")
    if ratio > 1.0:  # a rosenbrock method: stable, but it damps that mode rather than following it
        warn(f"solver.dt_s = {opts.dt_s:g} s gives |lambda| dt = {rate * opts.dt_s:.3g} > 1 ({detail}): "
             f"{opts.method} damps that mode instead of following it, and the metrics' error at this step is not "
             f"measured; set solver.dt_s = \"{C.AUTO}\" to have it measured against solver.tolerance_bar, or dt_s <= "
             f"{limit / rate:.2g} s to resolve it")
    elif ratio * WARN_FACTOR > 1.0 and not chosen:
        warn(f"solver.dt_s = {opts.dt_s:g} s gives |lambda| dt = {rate * opts.dt_s:.3g}, within a factor "
             f"{WARN_FACTOR:g} of the {opts.method} limit {limit:g} ({detail}); consider dt_s <= "
             f"{limit / (WARN_FACTOR * rate):.2g} s")
    return ratio


def _isolates(params, opts) -> bool:
    """Whether some event of the supply circuit closes the connected accumulators' 2/2 valves."""
    op = params.operation
    return bool(opts.operation and float(params.accumulator.connected) > 0 and float(op.isolate) > 0
                and op.event_start_s.shape[-1] > 0)


def unstable_check(params, opts, lam=None):
    """Refuse a design that is unstable at rest (an eigenvalue of the linearised model with a positive real
    part): it departs from rest by itself, so no time step can follow it and no metric means anything."""
    import numpy as np

    from ..core import model

    lam = _linearised(params, opts) if lam is None else lam
    growth = float(np.max(lam.real))
    if growth <= max(UNSTABLE_RATE, 1e-9 * float(np.max(np.abs(lam)))):
        return
    J = jacobian_at_rest(params, opts)
    values, vectors = np.linalg.eig(J)
    mode = np.abs(vectors[:, int(np.argmax(values.real))])
    names = model.layout(opts).names()
    main = [names[i].split(" [")[0] for i in np.argsort(mode)[::-1][:3] if mode[i] > 0.3 * mode.max()]
    kind = "a static divergence" if abs(lam[np.argmax(lam.real)].imag) < 1e-9 * growth else "a growing oscillation"
    if opts.operation and float(params.operation.k_p_per_s) + float(params.operation.k_i_per_s2) > 0:
        open_loop = P.replace(params, operation__k_p_per_s=0.0 * params.operation.k_p_per_s,
                              operation__k_i_per_s2=0.0 * params.operation.k_i_per_s2)
        if float(np.max(_linearised(open_loop, opts).real)) <= UNSTABLE_RATE:  # the loop makes it unstable
            op = params.operation
            raise ConfigError("operation.k_p_per_s", float(op.k_p_per_s),
                              f"gains that keep the levelling loop stable: with k_p = {float(op.k_p_per_s):g} /s, "
                              f"k_i = {float(op.k_i_per_s2):g} /s^2 and operation.filter_s = {float(op.filter_s):g} s "
                              f"the loop's linearisation grows at +{growth:.3g} 1/s ({kind}); lower the gains "
                              "(operation.k_p_per_s, k_i_per_s2) or filter the sensors more (a longer filter_s)")
    raise ConfigError("the design", NO_VALUE,
                      f"unstable at rest: the linearised model has an eigenvalue with real part +{growth:.3g} 1/s "
                      f"({kind}, mostly {', '.join(main)}), so any disturbance grows e-fold every {1 / growth:.3g} s "
                      f"whatever the time step; change the vehicle (e.g. stiffer tyres, vehicle.tyre_stiffness_N_per_m,"
                      f" or a lighter load) or the linkage geometry")


def lift_range_mm(params):
    """(lowest, highest) height change of the platform above its wheels (mm) that keeps every stroke inside the
    margins the validity checks use (:func:`diffsusp.io.report.validity`: 10 % of the linkage's stroke range from
    either end, 10 % of the oil column from the cylinder's bottom), from the static position."""
    import numpy as np

    from ..core import kinematics as K

    LINKAGE_MARGIN, CYLINDER_MARGIN = K.LINKAGE_MARGIN, K.CYLINDER_MARGIN
    link, x0 = params.linkage, float(params.cylinder.oil_column_m)
    lo, hi = (float(v) for v in K.travel_range(link))
    x_min, x_max = (float(v) for v in K.stroke_range(link))
    margin = LINKAGE_MARGIN * (x_max - x_min)
    u = np.linspace(lo, hi, 4001)[1:-1]
    x = np.asarray(K.stroke_and_ratio(u, link)[0], dtype=float)
    ok = (x > x_min + margin) & (x < x_max - margin) & (x > -(1.0 - CYLINDER_MARGIN) * x0)
    rest = int(np.argmin(np.abs(u)))
    left, right = rest, rest  # the connected stretch of allowed wheel travel around rest
    while left > 0 and ok[left - 1]:
        left -= 1
    while right < len(u) - 1 and ok[right + 1]:
        right += 1
    # the platform rising by h moves each wheel down by h relative to it: u = -h
    return -u[right] / U.MM, -u[left] / U.MM


def operation_check(cfg, params, group_bar, warn: Callable[[str], None] = C.warn):
    """Refuse a supply circuit that cannot work (docs/model.md section 11): a relief valve set at or below a
    group's static pressure (the vehicle would sink onto it), or events whose commanded height takes a stroke
    beyond the margins the validity checks use; warn where levelling on a route's slopes would (the platform
    kept level, each wheel's stroke takes its ground's height under the vehicle's mean plane)."""
    import numpy as np

    from ..core import layout

    op = cfg["operation"]
    if op["relief_bar"] <= np.max(group_bar):
        g = int(np.argmax(group_bar))
        raise ConfigError("operation.relief_bar", op["relief_bar"],
                          f"a set pressure (bar) above every group's static pressure: group G{g + 1} carries "
                          f"{group_bar[g]:.1f} bar at rest, so its relief valve would open and the vehicle sink")
    low, high = lift_range_mm(params)
    height = 0.0
    for i, event in enumerate(op["events"]):
        height += event["height_mm"]
        if not low <= height <= high:
            raise ConfigError(f"operation.events[{i}].height_mm", event["height_mm"],
                              f"a height change that keeps the commanded height ({height:+.1f} mm after this "
                              f"event) within {low:+.1f} .. {high:+.1f} mm of the static position, where the "
                              "strokes stay clear of the linkage's limits and the cylinder's bottom")
    if not op["levelling"]:
        return
    x, y = (np.asarray(v, dtype=float) for v in layout.cylinder_positions(cfg["vehicle"]["axle_x_m"],
                                                                          cfg["vehicle"]["track_m"]))
    heights = [0.0] + list(np.cumsum([e["height_mm"] for e in op["events"]]))
    for i, seg in enumerate(cfg["route"]["segments"]):
        # a wheel's ground above the vehicle's mean plane, mm: the platform's lift above it is the command less it
        ground = (seg["grade_percent"] * (x - x.mean()) + seg["cross_slope_percent"] * (y - y.mean())) * 10.0
        need = [h - g for h in heights for g in (ground.min(), ground.max())]
        if min(need) < low or max(need) > high:
            warn(f"route.segments[{i}]: levelling on its {seg['grade_percent']:g} % grade and "
                 f"{seg['cross_slope_percent']:g} % cross-slope needs each suspension's lift between "
                 f"{min(need):+.0f} and {max(need):+.0f} mm, beyond the {low:+.0f} .. {high:+.0f} mm the strokes "
                 "have inside the validity checks' margins: the loop will run a cylinder to its limit there")


def _amplification_check(params, opts, warn, margin=True):
    """The default method's explicit part: its step on the linearised model must not amplify (radius <= 1);
    warn when twice the step would (``margin``)."""
    from ..core.model import step_amplification

    import numpy as np

    structure = _structure(opts)
    radius = step_amplification(params, structure, opts.dt_s)
    # A group's conserved oil volume is an eigenvalue 1 of every step: in float32 its rounding alone is 1e-7
    slack = max(1e-9, 100.0 * float(np.finfo(np.asarray(radius).dtype).eps))
    rho = float(radius)
    if rho > 1.0 + slack:
        raise ConfigError("solver.dt_s", opts.dt_s, f"a step that does not amplify the linearised model for method "
                          f"rosenbrock (spectral radius {rho:.6f} > 1): halve dt_s or use method rosenbrock-dense")
    if margin and float(step_amplification(params, structure, WARN_FACTOR * opts.dt_s)) > 1.0 + slack:
        warn(f"solver.dt_s = {opts.dt_s:g} s is within a factor {WARN_FACTOR:g} of the rosenbrock stability limit "
             f"of the linearised model")


def _structure(opts):
    """The options the step check's programs depend on (the model's structure and the method), so that they are
    compiled once for every run length and step (the step is an argument of theirs)."""
    from ..core import model

    return dataclasses.replace(model.structure(opts), method=opts.method)


def to_params(cfg: dict):
    """``Params`` (SI, float64 leaves like ``default_params()``) from a resolved config."""
    import jax.numpy as jnp
    import numpy as np

    changes = {}
    for k in C.SCHEMA:
        if k.target and k.target[0] == "params":
            _, section, field, factor = k.target
            value = cfg[k.section][k.key]
            if k.name == "hydraulics.link_length_m" and value == 0:
                continue  # no links: the library's default link stays (Options.links is off)
            changes[f"{section}__{field}"] = jnp.asarray(np.asarray(value, dtype=float) * factor, dtype=float)
    changes.update(_operation_changes(cfg["operation"]))
    return P.replace(P.default_params(), **changes)


def _operation_changes(op: dict) -> dict:
    """The ``Params.operation`` entries of the [operation] section that are no plain number: the gains (0 with
    levelling off), the accumulators' mode and the events' arrays, SI."""
    import jax.numpy as jnp

    from .. import units as U

    on = 1.0 if op["levelling"] else 0.0
    mode = op["accumulators"]
    column = lambda key, factor: jnp.asarray([e[key] * factor for e in op["events"]], dtype=float)  # noqa: E731
    return {"operation__k_p_per_s": jnp.asarray(on * op["k_p_per_s"]),
            "operation__k_i_per_s2": jnp.asarray(on * op["k_i_per_s2"]),
            "operation__isolate": jnp.asarray(0.0 if mode == "connected" else 1.0),
            "operation__compensate": jnp.asarray(1.0 if mode == "compensated" else 0.0),
            "operation__event_start_s": column("start_s", 1.0),
            "operation__event_height_m": column("height_mm", U.MM),
            "operation__event_rate_mps": column("rate_mm_s", U.MM)}


def to_options(cfg: dict, dt_s: Optional[float] = None, method: Optional[str] = None) -> P.Options:
    """``Options`` from a resolved config; outputs are saved about every 10 ms of simulated time. ``dt_s``: the
    step, in place of the config's (default: its number, or the chosen one where it is "auto",
    :func:`step_of`); ``method`` likewise (default: :func:`method_of`, or with a ``dt_s`` given, the config's
    method, :data:`PROVISIONAL_METHOD` where that is "auto": a study replaces it with the choice's)."""
    sol = cfg["solver"]
    dt = step_of(cfg) if dt_s is None else dt_s
    if method is None:
        method = method_of(cfg) if dt_s is None else (PROVISIONAL_METHOD if sol["method"] == C.AUTO else sol["method"])
    groups = tuple(tuple(c - 1 for c in g) for g in C.groups_of(cfg))
    save_every = max(1, int(round(0.01 / dt)))
    return P.Options(groups=groups, links=cfg["hydraulics"]["link_length_m"] > 0, duration_s=sol["duration_s"],
                     dt_s=dt, method=method,
                     save_every=save_every, sensitivity=sol["sensitivity"], metrics_from_s=sol["metrics_from_s"],
                     cubic_extremes=True if sol["dt_s"] == C.AUTO else None,  # a chosen step: as its pilot measured
                     support=support_of(cfg, groups), operation=C.operation_active(cfg))


def support_of(cfg: dict, groups) -> tuple:
    """The groups at the corners of the support polygon, counter-clockwise (``Options.support``), where the
    centre of gravity's height is given (vehicle.cg_z_m > 0: the run reports its stability); () otherwise."""
    from ..core import layout

    veh = cfg["vehicle"]
    if not veh["cg_z_m"] > 0:
        return ()
    return tuple(int(g) for g in layout.hull_order(layout.group_centres(veh["axle_x_m"], veh["track_m"], groups)))


def step_of(cfg: dict) -> float:
    """The step of a resolved config, s: solver.dt_s, or where it is "auto" the step :func:`step_choice` chose."""
    dt = cfg["solver"]["dt_s"]
    return step_choice(cfg).dt_s if dt == C.AUTO else dt


def method_of(cfg: dict) -> str:
    """The method of a resolved config: solver.method, or where it is "auto" the method :func:`step_choice`
    chose with the step (:data:`PROVISIONAL_METHOD` where the step is a number: no pilot measures a method)."""
    method = cfg["solver"]["method"]
    if method != C.AUTO:
        return method
    return step_choice(cfg).method if cfg["solver"]["dt_s"] == C.AUTO else PROVISIONAL_METHOD


def pilot_roads(cfg: dict):
    """The step chooser's roads for a config, as a batch: the configured road and, for a random road,
    ``PILOT_ROADS - 1`` more of its class and speed (keys folded from road.seed's)."""
    import jax
    import numpy as np

    quiet = lambda m: None  # noqa: E731 (the run itself reports on its road)
    if cfg["road"]["kind"] != "iso8608":
        return jax.tree.map(lambda a: a[None], wheel_input(cfg, quiet))
    base = jax.random.PRNGKey(cfg["road"]["seed"])
    keys = [base] + [jax.random.fold_in(base, i) for i in range(1, PILOT_ROADS)]
    # One road at a time through the run's own generator (one program for both, kept), stacked on the host.
    roads = [wheel_input(cfg, quiet, key=k) for k in keys]
    return jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *roads)


_CHOICES: dict = {}


def step_choice(cfg: dict, variants: Optional[Sequence[dict]] = None, log: Optional[Callable[[str], None]] = None,
                exclude: Sequence[str] = (), outputs: bool = False, float32: bool = False):
    """The step that solver.dt_s = "auto" stands for (a :class:`diffsusp.stepsize.StepChoice`), None where it
    is a number: :func:`diffsusp.stepsize.choose_step` on :func:`pilot_roads` of each config of ``variants``
    (default: ``cfg`` alone; a study passes the designs and roads of its range), the smallest of their steps,
    each within the stability limit of the linearised model. Where solver.method is "auto" too, the method
    is chosen with it (:func:`_auto_method`), from :data:`AUTO_METHODS` but those in ``exclude`` (a
    Monte-Carlo study's fallback method). ``outputs``: the pilot's program records a run's whole outputs, so
    that a single run at the chosen step calls it (:func:`diffsusp.stepsize.program_options`). Kept per process
    for the same configs, and on disk beside the compiled programs (:func:`diffsusp.runtime.step_cache_dir`)
    for the same configs and model code: a second command with the same vehicle and road reads the step
    instead of running the pilot. ``float32``: the choice also holds the pilot's difference between float32 and
    float64 runs at the chosen step (:func:`float32_difference`), kept with it."""
    if cfg["solver"]["dt_s"] != C.AUTO:
        return None
    variants = [cfg] if variants is None else list(variants)
    exclude = tuple(exclude) if cfg["solver"]["method"] == C.AUTO else ()  # a given method is run as given
    key, path, best = _known_choice(variants, exclude)
    made = best is None
    if not made:
        if log is not None and key not in _CHOICES:
            log(f"      step {best.dt_s * 1e3:.4g} ms: chosen by an earlier run of this config and model code "
                f"(kept in {os.path.dirname(path)})")
    else:
        method = cfg["solver"]["method"]
        if float32:  # its program compiles on a thread while the pilot's compiles and runs
            import jax

            one = jax.tree.map(lambda a: a[0], pilot_roads(variants[0]))  # a road's shapes: the program's
            _compile_pilot_ahead(variants[0], to_params(variants[0]), one, variants, False, float32=True)
        best = (_auto_method(variants, log, exclude, outputs) if method == C.AUTO
                else _smallest_step(variants, method, log, outputs=outputs))
    if float32 and best.float32_difference_bar is None:  # a choice made without it (diffsusp simulate's) gains it
        best, made = best._replace(float32_difference_bar=float32_difference(variants, best, log)), True
    _CHOICES[key] = best
    if made:
        best.write(path or _kept_choice_path(key, variants))
    return best


def float32_difference(variants, choice, log: Optional[Callable[[str], None]] = None) -> float:
    """The largest difference of the band and peak, bar, between float32 and float64 runs of each config's pilot
    roads at the chosen step and method (:func:`diffsusp.stepsize.float32_difference`)."""
    from ..core import stepsize

    worst = max(stepsize.float32_difference(to_params(v), pilot_roads(v), to_options(
        v, dt_s=stepsize.REFERENCE_DT_S, method=choice.method), choice.dt_s) for v in variants)
    if log:
        log(f"      float32 at {choice.dt_s * 1e3:.4g} ms: band and peak within {worst:.2g} bar of float64")
    return worst


def _known_choice(variants, exclude=()):
    """(key, file, choice) of a step choice: the choice made already in this process or kept on disk, else None."""
    import json

    key = json.dumps([[v[name] for name in C.SECTIONS] for v in variants] + [list(exclude)], sort_keys=True,
                     default=str)
    if key in _CHOICES:
        return key, None, _CHOICES[key]
    from ..core.stepsize import StepChoice

    path = _kept_choice_path(key, variants)
    return key, path, StepChoice.read(path)


def _compile_pilot_ahead(cfg: dict, params, wheel, variants, outputs: bool, float32: bool = False):
    """Start compiling the first pilot's program (:func:`diffsusp.stepsize.precompile`; ``float32``: that of its
    float32 runs, :func:`float32_difference`) on a thread while other work runs, for the method the pilot most
    likely chooses; nothing where the step is known already (chosen in this process or kept)."""
    from ..core import stepsize

    if _known_choice([cfg] if variants is None else list(variants))[2] is not None:
        return
    method = AUTO_METHODS[0] if cfg["solver"]["method"] == C.AUTO else cfg["solver"]["method"]
    stepsize.precompile(params, wheel, to_options(cfg, dt_s=stepsize.REFERENCE_DT_S, method=method),
                        outputs=outputs, float32=float32)


def _smallest_step(variants, method: str, log, max_dt_s: Optional[float] = None, stability_margin: float = 1.0,
                   outputs: bool = False):
    """The smallest of the steps :func:`stable_choice` chooses for ``method`` on each config of ``variants``, with
    the largest of their peak throttle flows."""
    import numpy as np

    from ..core import stepsize

    best, flows = None, []
    for v in variants:
        params, opts = to_params(v), to_options(v, dt_s=stepsize.REFERENCE_DT_S, method=method)
        choice = stable_choice(params, pilot_roads(v), opts, v["solver"]["tolerance_bar"], log, max_dt_s,
                               stability_margin, outputs)
        flows.append(choice.peak_flow_L_per_min)
        if best is None or choice.dt_s < best.dt_s:
            best = choice
    if len({len(q) for q in flows}) == 1:  # one layout: cylinder by cylinder
        return best._replace(peak_flow_L_per_min=tuple(float(q) for q in np.max(np.asarray(flows), axis=0)))
    return best._replace(peak_flow_L_per_min=(max(max(q, default=0.0) for q in flows),))


def cost(method: str, dt_s: float) -> float:
    """Wall seconds of one trajectory per simulated second at a method and step, on one core
    (:data:`diffsusp.setup.budget.STEP_SECONDS`: the measured cost of a step of each method)."""
    from . import budget

    return budget.STEP_SECONDS[method] / dt_s


def cost_of(choice) -> float:
    """:func:`cost` of a step choice's method and step."""
    return cost(choice.method, choice.dt_s)


def method_cap(variants, method: str, flow_L_per_min=()) -> float:
    """The largest step ``method`` may take under solver.method = "auto" (s): for rk4, a factor
    :data:`WARN_FACTOR` inside its stability limit over the fastest mode of every config (with the
    accumulators shut too where an event shuts them), the margin a given step is warned within; for the
    rosenbrock methods the pilot's own largest step (their stability is checked at the step they choose).
    At rest no oil flows and the throttles add no stiffness, so the linearisation there overstates rk4's limit
    (6.6 ms on the default vehicle, whose runs on class B roads become unstable near 2.5 ms): given the peak
    throttle flows an earlier pilot measured (``flow_L_per_min``, per cylinder or one for all), the connected
    case takes the throttles' tangent at them (:func:`throttle_tangent`; 1.6 ms on that vehicle). Its pilot
    also keeps the factor inside the first step at which it saw an instability
    (:func:`diffsusp.stepsize.choose_step`'s ``stability_margin``)."""
    import numpy as np

    from ..core import stepsize
    from ..core.integrate import STABILITY_LIMIT

    if method != "rk4":
        return stepsize.MAX_DT_S
    rate = 0.0
    for v in variants:
        params, opts = to_params(v), to_options(v, dt_s=stepsize.REFERENCE_DT_S, method=method)
        flows = flow_L_per_min if len(flow_L_per_min) in (0, 1, opts.n_cylinders) else [max(flow_L_per_min)]
        shut = P.replace(params, accumulator__connected=0.0 * params.accumulator.connected)  # no flow, no throttle
        cases = [(params, flows)] + ([(shut, ())] if _isolates(params, opts) else [])
        rate = max([rate] + [float(np.max(np.abs(_linearised(p, opts, q)))) for p, q in cases])
    return min(stepsize.MAX_DT_S, STABILITY_LIMIT[method] / WARN_FACTOR / rate) if rate > 0 else stepsize.MAX_DT_S


def _auto_method(variants, log, exclude=(), outputs=False):
    """solver.method = "auto": the step choice of the cheapest method (:func:`cost_of`) among
    :data:`AUTO_METHODS` whose pilot meets solver.tolerance_bar within :func:`method_cap` (where none
    does, the most accurate). A method is tried only if it could be cheaper than the best so far at its
    largest step (:func:`method_cap`). The choice says why."""
    tolerance = variants[0]["solver"]["tolerance_bar"]
    rows, best, refused = [], None, None

    def meets(c):
        return c.error_bar <= tolerance

    def rank(c):  # higher is better: meeting the tolerance first, then the cheaper, or (none meets) the more accurate
        return (meets(c), -cost_of(c) if meets(c) else -c.error_bar)

    for method in (m for m in AUTO_METHODS if m not in exclude):
        cap = method_cap(variants, method, best.peak_flow_L_per_min if best is not None else ())
        bound = cost(method, cap)  # its cost at its largest step: the least it could cost
        if best is not None and bound >= cost_of(best):
            rows.append((method, None, None, bound, f"not tried: at its largest step, {cap * 1e3:.3g} ms, "
                         f"it costs {bound / cost_of(best):.2f}x {best.method} at {best.dt_s * 1e3:.3g} ms"))
            continue
        if log:
            log(f"      method {method} (solver.method = \"{C.AUTO}\"): steps up to {cap * 1e3:.3g} ms")
        try:
            choice = _smallest_step(variants, method, log, cap, WARN_FACTOR if method == "rk4" else 1.0, outputs)
        except ConfigError as e:
            refused = refused or e
            rows.append((method, None, None, None, f"no step: {e.allowed}"))
            continue
        error = choice.error_bar if math.isfinite(choice.error_bar) else None
        rows.append((method, choice.dt_s, error, cost_of(choice),
                     "meets the tolerance" if meets(choice) else "misses the tolerance"))
        if best is None or rank(choice) > rank(best):
            best = choice
    if best is None:
        raise refused
    others = [r for r in rows if r[0] != best.method]
    why = (f"{best.method} at {best.dt_s * 1e3:.4g} ms: " +
           ("the cheapest of the methods that meet " if meets(best) else "no method met ") +
           f"solver.tolerance_bar = {tolerance:g} bar" + ("" if meets(best) else ", and its error is the smallest") +
           "".join(f"; {m}: " + (note if h is None else f"{h * 1e3:.4g} ms, {note}, {c / cost_of(best):.2f}x the cost")
                   for m, h, _, c, note in others))
    return best._replace(why=why, methods=tuple(rows))


def _kept_choice_path(key: str, variants) -> Optional[str]:
    """The file of a step choice kept on disk: named by the SHA-256 of the configs (a road profile's contents
    included, not only its name), the model's code and the JAX version; None without a cache folder."""
    import hashlib

    import jax

    from .. import runtime

    folder = runtime.step_cache_dir()
    if folder is None:
        return None
    h = hashlib.sha256(key.encode())
    for v in variants:
        if v["road"]["kind"] == "profile":
            with open(v["road"]["profile_csv"], "rb") as f:
                h.update(hashlib.sha256(f.read()).digest())
    h.update(f"{runtime.code_hash()} {jax.__version__} x64={jax.config.jax_enable_x64}".encode())
    return os.path.join(folder, h.hexdigest()[:32] + ".json")


def unmet_tolerance(choice) -> Optional[str]:
    """The warning of a chosen step whose estimated error is above the tolerance (the finest step the pilot
    tried did not meet it), else None."""
    if choice is None or choice.error_bar <= choice.tolerance_bar:
        return None
    reached = (f"about {choice.error_bar:.3g} bar" if math.isfinite(choice.error_bar)
               else "unknown: the pilot's runs diverged at every step tried")
    return (f"solver.tolerance_bar = {choice.tolerance_bar:g} bar is not met: at the finest step the pilot tried, "
            f"{choice.dt_s * 1e3:.4g} ms, the band and peak error is {reached}; give solver.dt_s as a number, or a "
            "larger tolerance")


def stable_choice(params, wheels, opts, tolerance_bar: float, log: Optional[Callable[[str], None]] = None,
                  max_dt_s: Optional[float] = None, stability_margin: float = 1.0, outputs: bool = False):
    """:func:`diffsusp.stepsize.choose_step` within the stability limit of the linearised model: each step
    :func:`step_check` refuses lowers the cap (``max_dt_s``, default the chooser's own) below it and the pilot
    (its program kept) tries again. A design unstable at rest is refused first: no step would pass, and every
    try would run the pilot again. The check's program of the step's amplification compiles on a thread
    while the pilot's does."""
    from ..core import stepsize

    unstable_check(params, opts)
    if opts.method == "rosenbrock":
        _precompile_amplification(params, opts)
    cap = stepsize.MAX_DT_S if max_dt_s is None else max_dt_s
    for attempt in range(4):
        try:
            choice = stepsize.choose_step(params, wheels, opts, tolerance_bar, max_dt_s=cap, log=log,
                                          stability_margin=stability_margin, outputs=outputs)
        except ValueError as e:
            raise ConfigError("solver.dt_s", C.AUTO, f"a step given as a number: {e}") from None
        try:
            step_check(params, dataclasses.replace(opts, dt_s=choice.dt_s), chosen=True)
            return choice
        except ConfigError:
            # Below the stability limit at once (each try runs the pilot again), then halving from there.
            cap = (stable_step(params, opts, choice.dt_s) if attempt == 0 else choice.dt_s / 2) * (1 - 1e-6)
    raise ConfigError("solver.dt_s", C.AUTO, f"a step given as a number: no step up to {cap:.3g} s that the pilot tried "
                                           f"is stable for method {opts.method}")


def _precompile_amplification(params, opts):
    """Start compiling :func:`diffsusp.model.step_amplification`'s program on a thread (a later call waits for
    it): the pilot's compile holds one core, this the other."""
    from ..core import model
    from ..runtime import precompile_in_background

    structure = _structure(opts)
    J = model.linearise(params, structure)  # compiled already: the check at rest ran it
    precompile_in_background(model._step_amplification, J, params, structure, opts.dt_s,
                             name="compile-amplification")


def stable_step(params, opts, dt_s: float) -> float:
    """The largest step up to ``dt_s`` that :func:`step_check` accepts (s): rk4's limit over the fastest mode,
    or, for rosenbrock, the amplification of its step on the linearised model bisected in log(dt)."""
    import numpy as np

    from ..core.integrate import STABILITY_LIMIT
    from ..core.model import step_amplification

    if opts.method == "rk4":
        return min(dt_s, STABILITY_LIMIT["rk4"] / float(np.max(np.abs(_linearised(params, opts)))))
    lo, hi = dt_s * 1e-4, dt_s
    for _ in range(30):  # to 0.01 % of dt
        mid = math.sqrt(lo * hi)
        if float(step_amplification(params, _structure(opts), mid)) > 1.0 + 1e-9:
            hi = mid
        else:
            lo = mid
    return lo


def route_of(cfg: dict):
    """The config's route as a :class:`diffsusp.core.route.Route` (SI), None without segments."""
    from ..core import route as RT

    segments = C.route_segments(cfg)
    if not segments:
        return None
    return RT.make([g["length_m"] for g in segments], [g["grade_percent"] / 100 for g in segments],
                   [g["cross_slope_percent"] / 100 for g in segments],
                   [1.0 / g["radius_m"] if g["radius_m"] else 0.0 for g in segments],
                   [g["speed_kmh"] * U.KMH for g in segments], cfg["road"]["speed_kmh"] * U.KMH,
                   cfg["route"]["transition_m"])


def travel_m(cfg: dict) -> float:
    """The distance the front axle covers in the run, m: the road's speed times the duration, or along the route."""
    from ..core import route as RT

    duration, route = cfg["solver"]["duration_s"], route_of(cfg)
    if route is None:
        return cfg["road"]["speed_kmh"] * U.KMH * duration
    return float(RT.motion(route, duration)[0])


def wheel_input(cfg: dict, warn: Callable[[str], None] = C.warn, key=None):
    """Wheel input of the road section (ISO 8608 random road, flat road, or a CSV profile) with the route on top;
    ``key``: the PRNG key of the random road instead of ``road.seed``'s (a batch of roads: vmap over keys)."""
    import jax
    import numpy as np

    from ..core import road as R

    road, duration = cfg["road"], cfg["solver"]["duration_s"]
    speed, travel = road["speed_kmh"] * U.KMH, travel_m(cfg)
    if road["kind"] == "flat":
        wheel = R.flat_road()
    elif road["kind"] == "profile":
        wheel = R.profile_from_csv(road["profile_csv"], speed)
        end = float(np.asarray(wheel.origin) + np.asarray(wheel.step) * (wheel.h.shape[-1] - 1))
        if end < travel:
            warn(f"road.profile_csv ends at s = {end:g} m but the front axle travels {travel:g} m in "
                 f"solver.duration_s = {duration:g} s: the road is flat beyond")
    else:
        key = jax.random.PRNGKey(road["seed"]) if key is None else key
        wheel = _iso8608_road(key, speed, road_class=road["class"], length_m=R.road_length_m(1.0, travel),
                              n_min_per_m=road["n_min_per_m"], n_max_per_m=road["n_max_per_m"])
    route = route_of(cfg)
    return wheel if route is None else dataclasses.replace(wheel, route=route)


@kept_jit(static_argnames=("road_class", "length_m", "n_min_per_m", "n_max_per_m"), quick=True)
def _iso8608_road(key, speed_mps, road_class: str, length_m: float, n_min_per_m: float, n_max_per_m: float):
    """The ISO 8608 road as one compiled program per road shape (a few dozen operations run one by one would
    each be a program of their own), kept (:func:`diffsusp.runtime.kept_jit`): the pilot's roads and the run's
    share it."""
    from ..core import road as R

    return R.iso8608_road(key, road_class, length_m=length_m, ds_m=C.ROAD_DS_M, speed_mps=speed_mps,
                          n_min_per_m=n_min_per_m, n_max_per_m=n_max_per_m)


def road_spectrum(cfg: dict, bins: Optional[int] = None):
    """The road section as a :class:`diffsusp.linear.RoadSpectrum` (the ISO 8608 class and band, the speed; the
    tracks independent, as :func:`wheel_input` draws them) for the linear estimate; refused for a road that is
    not random (a flat road or a measured profile has no spectrum here)."""
    from ..core import linear as L
    from ..core import road as R

    road = cfg["road"]
    if road["kind"] != "iso8608":
        raise ConfigError("road.kind", road["kind"], '"iso8608" for the linear estimate (a road spectrum)')
    axles = cfg["vehicle"]["axle_x_m"]
    return L.spectrum_of(R.class_roughness(road["class"]), road["speed_kmh"] * U.KMH, road["n_min_per_m"],
                         road["n_max_per_m"], track_m=cfg["vehicle"]["track_m"], bins=L.BINS if bins is None else bins,
                         span_m=max(axles) - min(axles))


@dataclasses.dataclass(frozen=True)
class Run:
    """A checked config built into what a study runs: SI parameters, options with their step, the wheel input,
    the step choice with its evidence (None for a given step) and the warnings printed while building.

    ``cfg`` is the resolved config it was built from; :meth:`spectrum` is its road as a spectrum for the
    linear estimate."""

    cfg: dict
    params: Any
    opts: P.Options
    wheel: Any
    choice: Optional[Any] = None  # diffsusp.stepsize.StepChoice of an "auto" step
    warnings: tuple = ()

    def spectrum(self, bins: Optional[int] = None):
        """The run's road as a :class:`diffsusp.linear.RoadSpectrum` (:func:`road_spectrum`)."""
        return road_spectrum(self.cfg, bins)

    def roads(self, keys, warn: Callable[[str], None] = C.warn):
        """The run's random road drawn once per PRNG key of ``keys`` (a batch, leading axis; a study chooses
        how its keys derive from road.seed)."""
        import jax

        return jax.vmap(lambda k: wheel_input(self.cfg, warn, key=k))(keys)


def static_bar(cfg: dict):
    """Each hydraulic group's static pressure at rest, bar (G,): the pressure every run starts from."""
    import numpy as np

    from ..core import model, stepsize

    opts = to_options(cfg, dt_s=stepsize.REFERENCE_DT_S)  # the statics need no step
    return np.asarray(model.statics_compiled(to_params(cfg), opts).group_pressure, dtype=float) / U.BAR


def at_rest(cfg: dict, refuse_unstable: bool = True, **options) -> Run:
    """The :class:`Run` of the linear analysis: the model linearised at rest has no time step, so none is
    chosen or checked (``opts`` carry the reference step, which nothing integrates with) and the road is flat
    (:meth:`Run.spectrum` is the random road). ``refuse_unstable``: refuse a design unstable at rest
    (:func:`unstable_check`), as a sizing must; ``diffsusp modes`` analyses it instead."""
    from ..core import road as R
    from ..core import stepsize

    params = to_params(cfg)
    opts = dataclasses.replace(to_options(cfg, dt_s=stepsize.REFERENCE_DT_S), **options)
    if refuse_unstable:
        unstable_check(params, opts)
    return Run(cfg, params, opts, R.flat_road())


def run(cfg: dict, warn: Callable[[str], None] = C.warn, log: Optional[Callable[[str], None]] = None,
        variants: Optional[Sequence[dict]] = None, *, outputs: bool = False, **options) -> Run:
    """The :class:`Run` of a resolved config, after the checks that need the model.

    ``outputs``: the pilot of an "auto" step records a run's whole outputs (:func:`step_choice`), so that the
    run at the chosen step calls the pilot's program (the command line's single run).
    ``options``: fields of :class:`~diffsusp.params.Options` a study sets beyond the config (its decimation,
    or a function of the step giving it); the checks see the options the run will have. Where solver.dt_s is
    "auto", the step is chosen (:func:`step_choice` with a study's ``variants``, its trials reported through
    ``log``) after the checks that need no simulation.

    Raises ConfigError for a run that cannot fit in memory (:mod:`diffsusp.setup.budget`), a design unstable
    at rest, a time step beyond the stability limit or a bad road profile; then warns (one ``warning: ...``
    line on stderr, or through ``warn``) for a number outside its plausible range
    (:func:`diffsusp.setup.config.implausible`), a step near the limit, a precharge that keeps the
    accumulators empty or an impact after the end of the run.
    """
    import numpy as np

    from ..core import model, stepsize
    from . import budget

    auto = cfg["solver"]["dt_s"] == C.AUTO

    def options_at(dt, method=None):  # a study's save_every may be a function of the step
        return dataclasses.replace(to_options(cfg, dt_s=dt, method=method),
                                   **{k: (v(dt) if callable(v) else v) for k, v in options.items()})

    # An "auto" step is chosen once every check that needs no simulation has passed (at the reference step).
    params, opts = to_params(cfg), options_at(stepsize.REFERENCE_DT_S if auto else cfg["solver"]["dt_s"])
    # Memory first: a road or a series that cannot fit is refused before it is allocated.
    budget.check(cfg, budget.size(cfg, trace=opts.save_every > 0), yes=True)
    pending = C.implausible(cfg)  # the warnings, printed only once every check has passed (none before an error)
    group_bar = np.asarray(model.statics_compiled(params, opts).group_pressure, dtype=float) / U.BAR
    if not np.all(np.isfinite(group_bar)):
        raise ConfigError("vehicle.sprung_mass_kg", cfg["vehicle"]["sprung_mass_kg"],
                          f"a load and geometry giving a finite static pressure (got {group_bar.tolist()} bar)")
    if np.any(group_bar <= 0):
        veh, g = cfg["vehicle"], int(np.argmin(group_bar))
        raise ConfigError("vehicle.cg_x_m", veh["cg_x_m"],
                          f"a centre of gravity (here x = {veh['cg_x_m']:g}, y = {veh['cg_y_m']:g} m) inside the "
                          f"support of the hydraulic groups: group {g + 1} would carry {group_bar[g]:.1f} bar at "
                          "rest (<= 0), so the payload is outside the support polygon of the groups' load centres; "
                          "move vehicle.cg_x_m / cg_y_m or regroup (hydraulics.groups)")
    if opts.operation:
        operation_check(cfg, params, group_bar, pending.append)
    acc = cfg["accumulator"]
    precharge = np.broadcast_to(np.asarray(acc["precharge_bar"], dtype=float), group_bar.shape)
    if acc["connected"] and np.any(low := precharge >= group_bar):
        which = "" if low.all() else " of " + ", ".join(f"group {g + 1}" for g in np.flatnonzero(low))
        pending.append(f"accumulator.precharge_bar = {acc['precharge_bar']} bar is not below the static cylinder "
                       f"pressure {', '.join(f'{v:.1f}' for v in np.unique(np.round(group_bar[low], 1)))} bar{which}: "
                       "those accumulators stay empty (inactive) at rest")
    wheel = wheel_input(cfg, pending.append)  # before the step check: a bad profile is reported without compiling
    if auto:  # the chooser checked its step's stability (no margin warning for a chosen step)
        _compile_pilot_ahead(cfg, params, wheel, variants, outputs)
        unstable_check(params, opts)
        choice = step_choice(cfg, variants, log, outputs=outputs)
        opts = options_at(choice.dt_s, choice.method)
        pending += [text] if (text := unmet_tolerance(choice)) else []
    else:
        step_check(params, opts, pending.append)
    dur, imp = opts.duration_s, cfg["impact"]
    if imp["force_N"] != 0 and imp["time_s"] >= dur:
        pending.append(f"impact.time_s = {imp['time_s']:g} s is not within the run (solver.duration_s = {dur:g} s): "
                       "no impact")
    for text in pending:
        warn(text)
    return Run(cfg, params, opts, wheel, choice if auto else None, tuple(pending))
