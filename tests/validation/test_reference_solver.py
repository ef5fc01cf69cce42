"""diffsusp against an independent adaptive solver on the seed's scenario (docs/model.md section 6: "an
independent adaptive or stiff solver (diffrax, at tight tolerances) is the reference in tests").

Scenario: default vehicle (3-point support, 4 mm orifice), ISO 8608 class B road at 10 km/h (key 0), 8 s,
the 1e4 N x 0.1 s rectangular impact moved to 6 s, pressure band over t >= 5 s.

Reference: diffrax Tsit5 with a PID controller at rtol = atol = 1e-9 in the scaled units (bar, mm, ...) on
the same ``model.scaled_rhs``, saving the state at every t_k = k * 1 ms, k = 0..7999: exactly the samples
simulate's online metrics see, so both bands are max - min over the same instants and differ only by the
integration error. The road's ``evaluate`` is a C1 piecewise cubic in distance with knots every 0.05 m
(18 ms at 10 km/h, front and rear wheels at different times): its second derivative jumps there, so the
controller steps exactly onto every knot time (``step_ts``, 752 of them); the impact's edges at 6.0 and
6.1 s are discontinuities of the right-hand side (``jump_ts``: the solver restarts there). With tight
tolerances alone the answer barely changes (band within 2e-7 relative: the slow test checks it),
the step_ts make it certain. Tsit5 suffices: with the 4 mm orifice the model is not stiff at this
tolerance (|lambda| <~ 1e3 /s, steps of ~1 ms limited by accuracy).

Measured: band (FL=FR, RL, RR) reference 38.0975 / 55.6650 / 52.8392 bar; Rosenbrock (default) rel.
differences 3.2e-6 / 1.2e-5 / 5.1e-5 (the exact-Jacobian variant, the default when this was written:
4e-7 / 1.1e-5 / 4.9e-5); RK4 2e-8 / 5e-6 / 3.5e-5 (the spec quotes 0.04 % for RK4 against Radau).
"""

import functools

import numpy as np
import pytest

import diffsusp

from ._common import (
    CLASS_B_IMPACT_S,
    CLASS_B_OPTS,
    band_bar,
    class_b_case,
    corner_pressure_bar,
    make_reference,
    metric_times,
)

BAND_RTOL = 0.01  # the acceptance criterion
TRAJ_TOL = 0.01  # of the band: saved pressures (every 10 ms) against the reference at the same instants


@functools.lru_cache(maxsize=None)
def reference(solver="tsit5", rtol=1e-9, with_knots=True):
    params, wheel, knots = class_b_case()
    opts = CLASS_B_OPTS["rosenbrock"]
    imp = params.impact
    edges = [CLASS_B_IMPACT_S, CLASS_B_IMPACT_S + float(imp.duration_s)]
    t = metric_times(opts)
    ref = make_reference(opts, t, solver=solver, rtol=rtol, step_ts=knots if with_knots else None, jump_ts=edges)
    x, n_steps, n_rejected = ref(params, wheel)
    p = corner_pressure_bar(np.asarray(x), opts)
    return t, p, band_bar(p, t, opts.metrics_from_s), int(n_steps), int(n_rejected)


@functools.lru_cache(maxsize=None)
def run(method):
    params, wheel, _ = class_b_case()
    return diffsusp.simulate(params, wheel, CLASS_B_OPTS[method])


@pytest.mark.parametrize("method", ["rosenbrock", pytest.param("rk4", marks=pytest.mark.slow)])  # the default method: fast suite
def test_pressure_band_matches_reference(method):
    """metrics["pressure_band_bar"] within 1 % of the reference's band at every corner (both methods; the
    acceptance criterion names the default method, RK4 is reported alongside)."""
    _, _, band_ref, n_steps, n_rej = reference()
    res = run(method)
    assert int(res.diverged_step) == -1
    band = np.asarray(res.metrics["pressure_band_bar"])
    rel = np.abs(band - band_ref) / band_ref
    print(f"{method}: band {band} reference {band_ref} rel diff {rel} (reference: {n_steps} steps, {n_rej} rejected)")
    assert band_ref.min() > 10.0, "the reference must see the road and the impact"
    assert np.all(rel < BAND_RTOL), rel


@pytest.mark.parametrize("method", ["rosenbrock", "rk4"])
def test_trajectory_matches_reference(method):
    """The decimated pressure trace (every 10 ms, over the whole 8 s) stays within 1 % of the band of the
    reference at the same instants: the trajectory agrees, not only its extremes (measured: max 0.009 bar
    Rosenbrock, 0.006 bar RK4, against a 38-56 bar band)."""
    t_ref, p_ref, band_ref, _, _ = reference()
    res = run(method)
    t = np.asarray(res.trace["t_s"])
    k = np.rint(t / CLASS_B_OPTS[method].dt_s).astype(int)
    assert np.allclose(t_ref[k], t)
    err = np.abs(np.asarray(res.trace["pressure_bar"]) - p_ref[k]).max(axis=0)
    print(f"{method}: max |p - p_ref| over the trace {err} bar")
    assert np.all(err < TRAJ_TOL * band_ref), err


@pytest.mark.slow
def test_reference_is_converged():
    """The reference itself: Dopri8 at rtol 1e-10 and Tsit5 without the knot stops agree with it on the band
    to 1e-6 relative (so its error is far below the 1 % being tested)."""
    _, _, band, _, _ = reference()
    for other in (reference("dopri8", 1e-10), reference("tsit5", 1e-9, False)):
        assert np.all(np.abs(other[2] - band) / band < 1e-6), (other[2], band)
