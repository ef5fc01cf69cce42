"""Scenarios and independent reference solvers shared by the validation tests.

The references integrate the *same* right-hand side ``model.scaled_rhs(params, wheel, opts)`` (what the
physics is) with solvers diffsusp does not use (diffrax Tsit5 / Dopri8 / Kvaerno5, adaptive, tight
tolerances), so they check diffsusp's fixed-step integration, its online metrics and its scan, not the
equations themselves (the closed-form tests do that).

Scenarios are built once per process (``functools.lru_cache``) and the ``Options`` are module constants, so
that tests which share a scenario also share ``simulate``'s compiled program (jit caches on equal Options).
"""

from __future__ import annotations

import functools

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import diffsusp  # noqa: F401  (the package; tests/conftest.py configures float64)
from diffsusp.core import integrate, model, road
from diffsusp.core import params as P
from diffsusp.core.params import Options
from diffsusp.units import BAR

SPEED_MPS = 10.0 / 3.6  # the seed's 10 km/h
DT_S = 1.0e-3  # diffsusp's default step; the metrics see every t_k = k DT_S

def replace(params, **changes):
    """``params.replace`` with every new value a float64 array, like ``default_params()``'s leaves: a Python
    float is a weakly typed leaf, and jit would compile simulate again for it."""
    return P.replace(params, **{k: jnp.asarray(v, dtype=float) for k, v in changes.items()})


# --- ISO 8608 class B road at 10 km/h, 8 s, impact at 6 s (reference-solver and rk4-divergence tests) ---
CLASS_B_DURATION_S = 8.0
CLASS_B_IMPACT_S = 6.0
CLASS_B_KEY = 0
CLASS_B_OPTS = {m: Options(duration_s=CLASS_B_DURATION_S, method=m) for m in ("rosenbrock", "rk4")}


@functools.lru_cache(maxsize=None)
def class_b_case():
    """(params, wheel, knot_times_s): default vehicle with the impact moved to 6 s, class B road, and the
    times at which a wheel crosses a knot of the road's C1 piecewise-cubic interpolant (ds = 0.05 m)."""
    params = replace(diffsusp.default_params(), impact__time_s=CLASS_B_IMPACT_S)
    length = road.road_length_m(CLASS_B_DURATION_S, SPEED_MPS)
    wheel = road.iso8608_road(jax.random.key(CLASS_B_KEY), "B", length_m=length, speed_mps=SPEED_MPS)
    s = float(wheel.origin) + float(wheel.step) * np.arange(wheel.h.shape[-1])
    knots = knot_times(s, params, CLASS_B_DURATION_S)
    return params, wheel, knots


def knot_times(s_m, params, duration_s):
    """Times in (0, duration) at which a front (s) or rear (s + wheelbase) wheel is at distance s_m."""
    wb = float(params.vehicle.axle_x_m[0] - params.vehicle.axle_x_m[-1])
    t = np.concatenate([np.asarray(s_m) / SPEED_MPS, (np.asarray(s_m) + wb) / SPEED_MPS])
    return np.unique(t[(t > 0) & (t < duration_s)])


# --- 30 mm x 0.5 m cosine bump on both tracks at 10 km/h, 4 s, no impact (stiff-orifice test) ---
BUMP_DURATION_S = 4.0
BUMP_START_M, BUMP_LENGTH_M, BUMP_HEIGHT_M, BUMP_POINTS = 1.0, 0.5, 0.030, 101
BUMP_OPTS = Options(duration_s=BUMP_DURATION_S, metrics_from_s=0.0)


@functools.lru_cache(maxsize=None)
def bump_case():
    """(params without impact, wheel, knot_times_s). ``profile_from_arrays`` interpolates linearly, so the
    wheel slope (hence the tyre-damping force) jumps at every knot: a reference must stop there."""
    s = np.linspace(BUMP_START_M, BUMP_START_M + BUMP_LENGTH_M, BUMP_POINTS)
    h = 0.5 * BUMP_HEIGHT_M * (1.0 - np.cos(2.0 * np.pi * (s - BUMP_START_M) / BUMP_LENGTH_M))
    wheel = road.profile_from_arrays(s, h, h, SPEED_MPS)
    params = replace(diffsusp.default_params(), impact__force_N=0.0)
    grid = float(wheel.origin) + float(wheel.step) * np.arange(wheel.h.shape[-1])
    return params, wheel, knot_times(grid, params, BUMP_DURATION_S)


# --- helpers ---


def corner_pressure_bar(x_si, opts):
    """Node pressure seen by each cylinder (..., 4), bar, from SI states (..., n)."""
    lay = model.layout(opts)
    return x_si[..., lay.pressure][..., np.asarray(opts.corner_group)] / BAR


def band_bar(p_bar, t_s, from_s):
    """max - min over the samples with t >= from_s (the metric's window), per corner."""
    sel = np.asarray(t_s) >= from_s - 1e-9
    p = np.asarray(p_bar)[sel]
    return p.max(axis=0) - p.min(axis=0)


def metric_times(opts):
    """The times at which simulate's online metrics sample the state: t_k = k dt, k = 0..n-1."""
    return opts.dt_s * np.arange(opts.n_steps)


def make_reference(opts, save_ts, *, solver="tsit5", rtol=1e-9, step_ts=None, jump_ts=None, max_steps=1_000_000):
    """A jitted ``ref(params, wheel) -> (x_si (len(save_ts), n), num_steps, num_rejected)``.

    Integrates diffsusp's own ``scaled_rhs`` with a diffrax adaptive solver from the static state (y = 0) and
    saves the SI state at ``save_ts``. rtol = atol in the scaled units (mm, mrad, cm/s, bar, L/s, L, K: O(1)).
    ``step_ts`` (the solver steps exactly onto them: kinks of the input) and ``jump_ts`` (discontinuities of
    the right-hand side, the solver restarts there) keep the steps from straddling non-smooth points.
    solver: "tsit5", "dopri8" (explicit) or "kvaerno5" (L-stable ESDIRK, with a chord-Newton solve whose
    Jacobian is refreshed at every stage: the default VeryChord, which freezes it for the whole step, copes
    badly with the orifice law, whose Jacobian vanishes at Q = 0, and takes ~10x more steps).
    """
    save_ts = np.asarray(save_ts, dtype=float)
    t_end = float(save_ts[-1])
    if solver == "tsit5":
        slv = diffrax.Tsit5()
    elif solver == "dopri8":
        slv = diffrax.Dopri8()
    elif solver == "kvaerno5":
        slv = diffrax.Kvaerno5(root_finder=optx.Chord(rtol=1e-2 * rtol, atol=1e-2 * rtol))
    else:
        raise ValueError(solver)
    clip = {}
    if step_ts is not None and len(step_ts):
        clip["step_ts"] = jnp.asarray(step_ts)
    if jump_ts is not None and len(jump_ts):
        clip["jump_ts"] = jnp.asarray(jump_ts)

    @jax.jit
    def ref(params, wheel):
        f, to_si = model.scaled_rhs(params, wheel, opts)
        ctrl = diffrax.PIDController(rtol=rtol, atol=rtol)
        if clip:
            ctrl = diffrax.ClipStepSizeController(ctrl, **clip)
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: f(t, y)),
            slv,
            0.0,
            t_end,
            1e-5,
            jnp.zeros(model.layout(opts).size),
            saveat=diffrax.SaveAt(ts=jnp.asarray(save_ts), fn=lambda t, y, args: to_si(y)),
            stepsize_controller=ctrl,
            max_steps=max_steps,
        )
        return sol.ys, sol.stats["num_steps"], sol.stats["num_rejected_steps"]

    return ref


def fixed_step_final(params, wheel, dt, n_steps, method, opts):
    """Scaled state after ``n_steps`` fixed steps of the bare stepper on ``model.scaled_rhs``: method "rk4"
    (``integrate.rk4_step``) or "rosenbrock-dense" (``integrate.rosenbrock_step`` with the exact Jacobian).

    For RK4, dt and n_steps are traced (a while loop): one compilation serves every step size.
    ``integrate.rosenbrock_step`` needs a concrete dt (it folds its coefficients / dt into Python floats),
    so it compiles once per dt. simulate makes the same steps for both (checked in the slow convergence test).
    """
    if method == "rk4":
        return _fixed_rk4(params, wheel, dt, n_steps, opts)
    if method == "rosenbrock-dense":
        return _fixed_rosenbrock(params, wheel, float(dt), int(n_steps), opts)
    raise ValueError(method)


@functools.partial(jax.jit, static_argnames=("opts",))
def _fixed_rk4(params, wheel, dt, n_steps, opts):
    f, _ = model.scaled_rhs(params, wheel, opts)
    y0 = jnp.zeros(model.layout(opts).size)
    return jax.lax.fori_loop(0, n_steps, lambda k, y: integrate.rk4_step(f, k * dt, y, dt), y0)


@functools.partial(jax.jit, static_argnames=("dt", "n_steps", "opts"))
def _fixed_rosenbrock(params, wheel, dt, n_steps, opts):
    f, _ = model.scaled_rhs(params, wheel, opts)
    y0 = jnp.zeros(model.layout(opts).size)
    return jax.lax.fori_loop(0, n_steps, lambda k, y: integrate.rosenbrock_step(f, k * dt, y, dt), y0)


def all_finite(tree):
    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in jax.tree.leaves(tree))
