"""The benchmark's scenario and the programs it times (:mod:`benchmarks.benchmark` runs them).

The scenario: the default vehicle on ISO 8608 class B roads at 10 km/h, dt = 1 ms, the seed's impact at 10 s
(the middle of shorter runs), the pressure band taken from 5 s (a quarter of shorter runs); road i of a batch
is made from ``fold_in(PRNGKey(seed), i)``, so it is the same road in every batch size. The programs:

- :func:`forward_program`: road keys -> roads -> ``simulate`` of the batch -> bands (and peaks), sharded
  over devices by the batch runner (:mod:`diffsusp.batch`), at dt = 1 ms or at a chosen step;
- :func:`diffrax_program`: the same right-hand side through ``diffrax.diffeqsolve`` (Tsit5, or a stiff
  solver), vmapped; its extremes sampled every 1 ms or, ``fine``, every :data:`FINE_DT_S` and refined
  between samples (:func:`sampled_extremes`);
- :func:`road_program`: road generation alone, sharded over devices;
- :func:`objective` and :func:`value_and_gradient`: the sizing objective and its derivatives by each mode
  of :data:`GRADIENT_MODES`;
- :func:`float_promotions`: where a traced program makes float64 values from float32 ones.
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jcore
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import diffsusp
from diffsusp.io import batch
from diffsusp.core import model, road
from diffsusp.setup.config import ROAD_DS_M  # the spacing of every ISO 8608 road diffsusp generates
from diffsusp.core.simulate import simulate
from diffsusp.units import BAR, KMH

SPEED_MPS = 10.0 * KMH
ROAD_CLASS = "B"
DT_S = 1.0e-3
# The sampling of the extremes that stand for the continuous ones (the reference, the accuracy section's
# diffrax rows): a quarter of the 1 ms step, each local extreme then refined by a parabola.
FINE_DT_S = DT_S / 4


def impact_time_s(duration_s):
    """The seed's impact at 10 s, moved to the middle of runs shorter than 20 s."""
    return min(10.0, 0.5 * duration_s)


def window_from_s(duration_s):
    """Start of the pressure-band window: the seed's 5 s, a quarter of runs shorter than 20 s."""
    return min(5.0, 0.25 * duration_s)


def scenario_params(duration_s):
    """The default vehicle with the impact at :func:`impact_time_s`."""
    return diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(impact_time_s(duration_s)))


def scenario_options(duration_s, method="rosenbrock", dt_s=DT_S, **kw):
    """Options of a benchmark run: dt = 1 ms (or ``dt_s``), metrics only (no saved samples), the band from
    :func:`window_from_s`."""
    return diffsusp.Options(duration_s=duration_s, dt_s=dt_s, method=method, save_every=0,
                            metrics_from_s=window_from_s(duration_s), **kw)


def road_length_m(duration_s):
    return road.road_length_m(duration_s, SPEED_MPS)


def make_road(key, duration_s):
    """The wheel input of the class B road of ``key``, long enough for ``duration_s`` at 10 km/h."""
    return road.iso8608_road(key, ROAD_CLASS, length_m=road_length_m(duration_s), speed_mps=SPEED_MPS, ds_m=ROAD_DS_M)


def road_batch(n, duration_s, seed=0):
    """The wheel inputs of roads 0 .. n - 1 as one batch (leading axis), as ``simulate`` takes a batch."""
    return jax.vmap(lambda k: make_road(k, duration_s))(road_keys(n, seed))


def road_keys(n, seed=0):
    """Key of road i = fold_in(PRNGKey(seed), i): road i is the same road in every batch size."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))


def window_times(duration_s):
    """The instants t_k = k dt (k < n_steps) of the band window, as simulate's online metrics see them."""
    n = int(round(duration_s / DT_S))
    k = np.arange(n)
    return DT_S * k[DT_S * k >= window_from_s(duration_s) - 1e-9 * DT_S]


def fine_times(duration_s, dt_s=FINE_DT_S):
    """The instants j dt_s in [0, duration) of the whole run, ``dt_s`` 1 ms over a whole number (each 1 ms
    instant exactly ``k * DT_S``, as :func:`window_times` makes it), and the indices among them of
    :func:`window_times`."""
    per = int(round(DT_S / dt_s))
    n = int(round(duration_s / DT_S))
    j = np.arange(n * per)
    t = dt_s * j
    on_ms = j % per == 0
    t[on_ms] = DT_S * (j[on_ms] // per)
    first = n - len(window_times(duration_s))
    return t, per * np.arange(first, n)


def sampled_extremes(v, axis=0):
    """(max, min) along ``axis`` of samples ``v`` of a smooth curve: the samples' own extremes, raised (or
    lowered) where the parabola through a local extreme and its two neighbours peaks between them.

    The vertex of the parabola through (a, b, c) is b - (c - a)^2 / (8 (a - 2 b + c)); at a local maximum
    it lies within half a sample of b and above it by at most a quarter of b - min(a, c), so it never
    overshoots by more than the samples vary. A crest of a ringing at omega falls up to half a sample from
    the nearest one, which reads it low by up to (omega dt / 2)^2 / 2 of its amplitude (8e-4 at 50 Hz
    sampled every 0.25 ms); the parabola's error is of the order of (omega dt)^4 / 40 instead (9e-7)."""
    v = jnp.moveaxis(v, axis, 0)
    a, b, c = v[:-2], v[1:-1], v[2:]
    curv = a - 2.0 * b + c
    vertex = b - (c - a) ** 2 / (8.0 * jnp.where(curv != 0, curv, 1.0))
    top = (b >= a) & (b >= c) & (curv < 0)
    bottom = (b <= a) & (b <= c) & (curv > 0)
    hi = jnp.maximum(jnp.max(v, axis=0), jnp.max(jnp.where(top, vertex, -jnp.inf), axis=0))
    lo = jnp.minimum(jnp.min(v, axis=0), jnp.min(jnp.where(bottom, vertex, jnp.inf), axis=0))
    return hi, lo


def knot_times(duration_s, n_grid, step_m, wheelbase_m):
    """Times in (0, duration) at which a front or rear wheel passes a knot of the road's cubic interpolant."""
    s = step_m * np.arange(n_grid)
    t = np.sort(np.concatenate([s / SPEED_MPS, (s + wheelbase_m) / SPEED_MPS]))
    t = t[(t > 0) & (t < duration_s)]
    # a wheelbase of a whole number of grid steps puts rear and front knots at the same instants (to rounding):
    # keep one of each, the controller would otherwise take steps of 1e-16 s between them
    return t[np.concatenate([[True], np.diff(t) > 1e-9])] if t.size else t


EDGE_MARGIN_S = 1.0e-9  # the solvers step over the impact's edges between edge - margin and edge + margin


def jump_times(params):
    """Restart times of the adaptive solvers: each edge of the impact pulse, EDGE_MARGIN_S before and after.

    The rectangular pulse (``rise_s`` = 0) ramps over 1e-12 s (``vehicle.impact_force`` floors the rise
    there), some 560 ulps at 10 s, so a restart at the float just after the edge (diffrax's ``jump_ts``)
    would still read the pulse almost off in its first stage. Restarting 1 ns past each edge puts every
    stage on one side; the 2 ns step across the edge carries an impulse error of force x 1 ns."""
    edges = impact_edges(params)
    return np.sort(np.concatenate([edges - EDGE_MARGIN_S, edges + EDGE_MARGIN_S]))


def impact_edges(params):
    """The two instants at which the impact pulse switches on and off, s."""
    t0, dur = float(params.impact.time_s), float(params.impact.duration_s)
    return np.array([t0, t0 + dur])


def constant_step_times(duration_s, params):
    """The 1 ms grid 0, dt, ..., duration with each impact edge replaced by edge -/+ EDGE_MARGIN_S.

    A constant-step Runge-Kutta method reads the pulse at its stage times; with an edge on a step boundary
    the first (or last) stage of the adjacent step reads the other side of the edge, a first-order error
    (diffsusp's fixed-step methods read a rectangular pulse at the step's midpoint instead, model.frame)."""
    n = int(round(duration_s / DT_S))
    grid = DT_S * np.arange(n + 1)
    on_edge = np.any(np.abs(grid[:, None] - impact_edges(params)[None, :]) <= EDGE_MARGIN_S, axis=1)
    jumps = jump_times(params)
    return np.sort(np.concatenate([grid[~on_edge], jumps[(jumps > 0) & (jumps < duration_s)]]))


@dataclasses.dataclass(frozen=True)
class RoadsSimulated:
    """The forward rows' local program for :mod:`diffsusp.batch`: this device's road keys -> its roads
    (vmapped, cast to ``dtype`` when given) -> ``simulate`` of them as one native batch (the batch on the
    trailing axis of the state) -> the pressure bands and divergence steps, and with ``peaks`` the peak
    pressures (left out otherwise, so that XLA drops their reduction as the 1 ms rows always have)."""

    duration_s: float
    dtype: Optional[Any] = None
    peaks: bool = False

    def __call__(self, opts, keys, params):
        wheels = jax.vmap(lambda k: make_road(k, self.duration_s))(keys)
        if self.dtype is not None:
            wheels = jax.tree.map(lambda a: a.astype(self.dtype), wheels)
        res = simulate(params, wheels, opts)
        out = {"pressure_band_bar": res.metrics["pressure_band_bar"], "diverged_step": res.diverged_step}
        if self.peaks:
            out["peak_pressure_bar"] = res.metrics["peak_pressure_bar"]
        return out


def forward_program(duration_s, method, n_devices, dtype=None, dt_s=DT_S, peaks=False) -> batch.Program:
    """The batch runner's program of :class:`RoadsSimulated` at the step ``dt_s`` on the first ``n_devices``
    devices, each device its share of the roads: ``prog.fn(*prog.place((keys,), (params,)))`` gives the
    bands and divergence steps (and with ``peaks`` the peak pressures) of every road."""
    return batch.program(RoadsSimulated(duration_s, dtype, peaks), scenario_options(duration_s, method, dt_s),
                         jax.devices()[:n_devices])


STIFF_SOLVERS = ("Kvaerno5", "Kvaerno4", "Kvaerno3")  # diffrax's ESDIRK methods for an ODETerm


def diffrax_program(duration_s, adaptive, step_onto_knots=False, solver="Tsit5", sample_dt_s=None):
    """jit(vmap(key -> road -> diffeqsolve -> (band, steps))) on model.scaled_rhs; rtol is an argument.

    ``solver``: "Tsit5" or one of :data:`STIFF_SOLVERS` (adaptive only). The corner pressures are saved
    every 1 ms of the band window; with ``sample_dt_s`` (1 ms over a whole number) every ``sample_dt_s`` of
    the whole run instead (the solver's dense output), and the program returns a dict: the 1 ms band
    (``band_1ms_bar``, of the samples the 1 ms one saves), the band of the window and the peak of the whole
    run from :func:`sampled_extremes` of those samples (``band_bar``, ``peak_bar``), and ``steps``."""
    import diffrax  # optional: only the diffrax, reference and accuracy sections need it

    opts = scenario_options(duration_s)
    lay = model.layout(opts)
    cg = np.asarray(opts.corner_group)
    fine = sample_dt_s is not None
    if fine:
        t_fine, on_window = fine_times(duration_s, sample_dt_s)
        ts = jnp.asarray(t_fine)
        one_ms, window = jnp.asarray(on_window), int(on_window[0])
    else:
        ts = jnp.asarray(window_times(duration_s))
    n_steps = opts.n_steps
    params0 = scenario_params(duration_s)
    jumps = jump_times(params0)
    shape = jax.eval_shape(lambda k: make_road(k, duration_s), jax.random.PRNGKey(0))
    axles = np.asarray(params0.vehicle.axle_x_m, dtype=float)
    knots = knot_times(duration_s, shape.h.shape[-1], ROAD_DS_M, float(axles[0] - axles[-1]))
    grid = constant_step_times(duration_s, params0)
    if solver != "Tsit5" and solver not in STIFF_SOLVERS:
        raise ValueError(f"solver {solver!r}: Tsit5 or one of {', '.join(STIFF_SOLVERS)}")
    method = getattr(diffrax, solver)()
    if solver != "Tsit5" and not adaptive:
        raise ValueError("the stiff solvers run with the PID controller only (their root finder takes its tolerances)")

    def one(key, params, tol):
        wheel = make_road(key, duration_s)
        f, to_si = model.scaled_rhs(params, wheel, opts)
        if adaptive:
            clip = {"jump_ts": jnp.asarray(jumps)}
            if step_onto_knots:
                clip["step_ts"] = jnp.asarray(knots)
            ctrl = diffrax.ClipStepSizeController(diffrax.PIDController(rtol=tol, atol=tol), **clip)
            dt0, max_steps = 1e-5, 50 * n_steps
        else:
            ctrl, dt0, max_steps = diffrax.StepTo(jnp.asarray(grid)), None, len(grid)
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: f(t, y)), method, 0.0, duration_s, dt0, jnp.zeros(lay.size),
            saveat=diffrax.SaveAt(ts=ts, fn=lambda t, y, args: to_si(y)[lay.pressure][cg] / BAR),
            stepsize_controller=ctrl, max_steps=max_steps)
        p = sol.ys
        steps = sol.stats["num_steps"]
        if not fine:
            return jnp.max(p, axis=0) - jnp.min(p, axis=0), steps
        hi, lo = sampled_extremes(p[window:])
        p1 = p[one_ms]
        return {"band_1ms_bar": jnp.max(p1, axis=0) - jnp.min(p1, axis=0), "band_bar": hi - lo,
                "peak_bar": sampled_extremes(p)[0], "steps": steps}

    return jax.jit(jax.vmap(one, in_axes=(0, None, None)))


def road_program(duration_s, n_devices):
    """jit(shard_map(vmap(road.iso8608_tracks))) over n_devices: each device generates its share of the roads.

    shard_map, not a sharded jit: XLA's partitioner does not split an FFT along its batch axis, so under a
    sharded jit every device would gather all the spectra and transform every road."""

    def local(keys):
        return jax.vmap(lambda k: road.iso8608_tracks(k, ROAD_CLASS, length_m=road_length_m(duration_s),
                                                      ds_m=ROAD_DS_M))(keys)

    mesh = Mesh(np.array(jax.devices()[:n_devices], dtype=object), ("batch",))
    split = NamedSharding(mesh, PartitionSpec("batch"))
    fn = jax.shard_map(local, mesh=mesh, in_specs=(split.spec,), out_specs=(split.spec, split.spec))
    return jax.jit(fn, in_shardings=(split,), out_shardings=(split, split)), split


def objective(duration_s, checkpoint, sensitivity="exact", dt_s=DT_S):
    """J(volume_m3, precharge_Pa, keys): mean over the batch (and corners) of the smooth pressure band, bar,
    the batch of roads simulated as one native batch at the step dt_s."""
    opts = scenario_options(duration_s, checkpoint_every=0 if checkpoint else -1, sensitivity=sensitivity, dt_s=dt_s)
    base = scenario_params(duration_s)

    def J(volume_m3, precharge_Pa, keys):
        p = diffsusp.replace(base, accumulator__volume_m3=volume_m3, accumulator__precharge_Pa=precharge_Pa)
        wheels = jax.vmap(lambda k: make_road(k, duration_s))(keys)
        return jnp.mean(simulate(p, wheels, opts).smooth["pressure_band_bar"])

    return J, opts


# The gradient configurations of the gradient section: (label, mode, checkpointed, sensitivity).
GRADIENT_MODES = (
    ("reverse, checkpointed", "reverse", True, "exact"),
    ("reverse, not checkpointed", "reverse", False, "exact"),
    ("forward, W held", "forward", True, "w-method"),
    ("forward, exact", "forward", True, "exact"),
)


def value_and_gradient(J, mode):
    """``(volume, precharge, keys) -> (J, (dJ/dvolume, dJ/dprecharge))``: ``jax.value_and_grad`` (reverse
    mode) or, for ``mode == "forward"``, ``jax.jacfwd``: one forward-mode pass with both parameters as
    tangents, whose memory does not grow with the duration."""
    if mode == "reverse":
        return jax.value_and_grad(J, argnums=(0, 1))

    def both(volume_m3, precharge_Pa, keys):
        def with_value(v, p):
            j = J(v, p, keys)
            return j, j

        grads, value = jax.jacfwd(with_value, argnums=(0, 1), has_aux=True)(volume_m3, precharge_Pa)
        return value, grads

    return both


def _short_path(path):
    """A source location relative to the package (no machine paths in the outputs)."""
    m = re.search(r"(diffsusp[\\/].*)$", path or "")
    return m.group(1).replace("\\", "/") if m else os.path.basename(path or "?")


def float_promotions(fn, args):
    """Source locations (in diffsusp) where the traced program makes float64 values from float32 ones (or
    from none): the places that promote a float32 computation to float64. Returns [(location, primitive)]."""
    try:
        from jax._src import source_info_util
    except ImportError:  # pragma: no cover
        source_info_util = None
    limit = jax.config.jax_traceback_in_locations_limit
    jax.config.update("jax_traceback_in_locations_limit", 200)  # deep enough to reach diffsusp's frames
    try:
        closed = jax.make_jaxpr(fn)(*args)
    finally:
        jax.config.update("jax_traceback_in_locations_limit", limit)
    found = {}

    def is64(v):
        return getattr(getattr(v, "aval", None), "dtype", None) == np.dtype("float64")

    def subs(eqn):
        for v in eqn.params.values():
            for x in (v if isinstance(v, (list, tuple)) else [v]):
                if isinstance(x, jcore.ClosedJaxpr):
                    yield x.jaxpr
                elif isinstance(x, jcore.Jaxpr):
                    yield x

    def walk(jaxpr):
        for e in jaxpr.eqns:
            inner = list(subs(e))
            if inner:
                for j in inner:
                    walk(j)
                continue
            if any(is64(o) for o in e.outvars) and not any(is64(v) for v in e.invars):
                where = "inside JAX (no diffsusp frame)"
                if source_info_util is not None:
                    try:
                        frame = source_info_util.user_frame(e.source_info.traceback)
                    except Exception:  # the private API moved: fall back to its summary string
                        frame = None
                        where = _short_path(source_info_util.summarize(e.source_info))
                    if frame is not None:
                        where = f"{_short_path(frame.file_name)}:{frame.start_line} ({frame.function_name})"
                found.setdefault(where, e.primitive.name)

    walk(closed.jaxpr)

    def order(item):
        m = re.match(r"(.*):(\d+)", item[0])
        return (m.group(1), int(m.group(2))) if m else (item[0], 0)

    return sorted(found.items(), key=order)
