"""Order of convergence of the fixed-step methods on the full model (docs/model.md section 6: "dt halving must
show the method's order of convergence (at least 2)").

A 2 s run on a smooth wheel input (four sines per corner, through ``road.corner_history`` with the exact
ydot, impact off), at dt = 2, 1, 0.5, 0.25 ms. The error is the max-norm of the final state in diffsusp's
scaled units (mm, mrad, cm/s, bar, L/s, L, K; pressures dominate) against an independent reference, diffrax
Dopri8 at rtol = atol = 1e-12 that steps onto the input's knots. The observed order is the least-squares
slope of log(error) against log(dt) over the four steps.

The Hermite input has a knot every 2 ms, the largest step, so every step of every dt lies inside one cubic
piece: the jumps of the input's second derivative sit on step boundaries and do not cost order.

Two cases:
- accumulators isolated (valve closed: Q = 0): the right-hand side is C-infinity, the methods must show
  their textbook orders, 4 for classical RK4 and 3 for ROS34PW2, within 0.3;
- the default vehicle (4 mm orifice): the orifice law rho Q |Q| / (2 Cd^2 A^2) has a jump in its second
  derivative at Q = 0, and each zero crossing of an accumulator flow inside a step costs a local error
  O(dt^3): RK4 drops towards 3 there, Rosenbrock stays at 3. The spec's floor, order >= 2, is asserted.

Methods: simulate's default "rosenbrock" (ROS34PW2 as a W-method: the hydraulic block of the Jacobian,
with the orifice taken at the flow the step can reach; the mechanical part explicit) is run through
``simulate`` itself (one compilation per dt, shared by both cases). "rk4" is run through the bare stepper
``integrate.rk4_step`` in one compiled loop with dt traced. The slow tests add "rosenbrock-dense" (exact
Jacobian, ``integrate.rosenbrock_step``) and check that simulate makes exactly the bare steps.

Measured (fitted order; pairwise 2->1, 1->0.5, 0.5->0.25 ms):
  isolated: rk4 3.93 (3.87, 3.95, 3.98), rosenbrock-dense 3.01 (3.02, 3.01, 3.01)
  default:  rk4 3.69 (3.72, 4.33, 2.81), rosenbrock-dense 2.94 (2.85, 2.94, 3.03)
  simulate "rosenbrock": isolated 2.96 (2.91, 2.98, 2.99), default 3.02 (3.00, 3.03, 3.02)
"""

import functools

import numpy as np
import pytest

import diffsusp
from diffsusp.core import model, road
from diffsusp.core.params import Options

from ._common import fixed_step_final, make_reference, replace

DURATION_S = 2.0
DTS = (2.0e-3, 1.0e-3, 5.0e-4, 2.5e-4)
KNOT_S = 2.0e-3  # = the largest dt
FREQS_HZ = (1.3, 3.1, 9.0, 17.0)
OPTS = Options(duration_s=DURATION_S, save_every=0)
NOMINAL = {"rk4": 4.0, "rosenbrock": 3.0, "rosenbrock-dense": 3.0}

CASES = {
    # name: (parameter changes, amplitude of each sine in m)
    "isolated": ({"accumulator__connected": 0.0}, 3.0e-3),
    "default": ({}, 1.0e-3),  # 1 mm: RK4 at 2 ms stays inside its stability region (3 mm diverges there)
}


def sine_wheel(amplitude_m):
    """Four sines per corner with random phases, shifted to start at 0, exact ydot, knots every KNOT_S."""
    t = KNOT_S * np.arange(int(round(DURATION_S / KNOT_S)) + 2)
    phase = np.random.default_rng(0).uniform(0.0, 2.0 * np.pi, (4, len(FREQS_HZ)))
    y = np.zeros((4, t.size))
    yd = np.zeros((4, t.size))
    for j, f in enumerate(FREQS_HZ):
        w = 2.0 * np.pi * f
        ph = phase[:, j : j + 1]
        y += amplitude_m * (np.sin(w * t + ph) - np.sin(ph))
        yd += amplitude_m * w * np.cos(w * t + ph)
    return road.corner_history(y, KNOT_S, yd)


@functools.lru_cache(maxsize=None)
def _reference():
    """One compiled reference for both cases (same wheel structure, same Options)."""
    knots = KNOT_S * np.arange(1, int(round(DURATION_S / KNOT_S)))
    return make_reference(OPTS, [DURATION_S], solver="dopri8", rtol=1e-12, step_ts=knots)


@functools.lru_cache(maxsize=None)
def case(name):
    """(params, wheel, scaled reference state at DURATION_S)."""
    changes, amplitude = CASES[name]
    params = replace(diffsusp.default_params(), impact__force_N=0.0, **changes)
    wheel = sine_wheel(amplitude)
    x_ref, _, _ = _reference()(params, wheel)
    return params, wheel, _scaled(np.asarray(x_ref)[-1], params)


def _scaled(x_si, params):
    ref = np.asarray(model.static_state(params, OPTS))
    scale = np.asarray(model.state_scale(model.layout(OPTS)))
    return (np.asarray(x_si) - ref) / scale


def _simulate_final(params, wheel, dt, method):
    opts = Options(duration_s=DURATION_S, dt_s=dt, method=method, save_every=0)
    res = diffsusp.simulate(params, wheel, opts)
    assert int(res.diverged_step) == -1, f"{method} diverged at dt = {dt}"
    return _scaled(res.final_state, params)


def _check_order(name, method, errors):
    errors = np.array(errors)
    order = float(np.polyfit(np.log(DTS), np.log(errors), 1)[0])
    pairwise = np.log2(errors[:-1] / errors[1:])
    print(f"{name} {method}: errors {errors} pairwise orders {np.round(pairwise, 2)} fitted {order:.2f}")
    assert errors[-1] < errors[0], "the error must fall with dt"
    if name == "isolated":
        assert abs(order - NOMINAL[method]) < 0.3, (order, pairwise)
    else:
        assert order >= 2.0, (order, pairwise)


@pytest.mark.parametrize("method", ["rk4", pytest.param("rosenbrock-dense", marks=pytest.mark.slow)])
@pytest.mark.parametrize("name", ["isolated", "default"])
def test_order_of_bare_steppers(name, method):
    """Fitted order over dt = 2 .. 0.25 ms: within 0.3 of the textbook order when the right-hand side is
    smooth (isolated accumulators), >= 2 (the spec) with the orifice's Q |Q| kink (default vehicle)."""
    params, wheel, y_ref = case(name)
    errors = []
    for dt in DTS:
        y = np.asarray(fixed_step_final(params, wheel, dt, int(round(DURATION_S / dt)), method, OPTS))
        assert np.all(np.isfinite(y)), f"{method} diverged at dt = {dt}"
        errors.append(np.max(np.abs(y - y_ref)))
    _check_order(name, method, errors)


@pytest.mark.slow  # over 20 s each; the bare steppers' orders stay in the fast suite; `make test-all` runs it
@pytest.mark.parametrize("name", ["isolated", "default"])
def test_order_of_simulate_default_method(name):
    """The same criteria for simulate's default method, through ``simulate``: a W-method keeps order 3 for
    any Jacobian approximation, so the approximate hydraulic Jacobian must not cost order."""
    params, wheel, y_ref = case(name)
    errors = [np.max(np.abs(_simulate_final(params, wheel, dt, "rosenbrock") - y_ref)) for dt in DTS]
    _check_order(name, "rosenbrock", errors)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["rk4", "rosenbrock-dense"])
def test_simulate_makes_the_bare_steps(method):
    """simulate's final state for "rk4" and "rosenbrock-dense" equals the bare stepper's to 1e-9 scaled units
    at every dt (so the fast test's orders are simulate's), and the orders through simulate pass too."""
    params, wheel, y_ref = case("default")
    errors = []
    for dt in DTS:
        y = _simulate_final(params, wheel, dt, method)
        y_bare = np.asarray(fixed_step_final(params, wheel, dt, int(round(DURATION_S / dt)), method, OPTS))
        assert np.max(np.abs(y - y_bare)) < 1e-9
        errors.append(np.max(np.abs(y - y_ref)))
    _check_order("default", method, errors)
