"""Stiff throttle orifices (docs/model.md section 6: "Classical RK4 ... diverges with a 2 mm one: the orifice's
resistance grows with the flow and makes the branch stiff ... The method must stay stable there").

The branch's eigenvalue is about -rho |Q| / (Cd^2 A_d^2 I): it grows as d^-4 and with the flow, and vanishes
at Q = 0, so the linearisation at rest does not see it.

Scenario: default vehicle, impact off, a 30 mm high, 0.5 m long raised-cosine bump on both tracks (from
s = 1 m, ``road.profile_from_arrays``, 101 points, linear between them) at 10 km/h, 4 s. The front wheels
cross it at 0.36-0.54 s and the rear ones at 2.16-2.34 s, both before the default 5 s metric window, so the
band is taken over the whole run (``Options(metrics_from_s=0)``): max - min of the node pressure over
t_k = k ms, k = 0..3999, which contains the static start, the bump and the ringing after it, on both sides
of the comparison alike.

Reference: diffrax Kvaerno5 (L-stable ESDIRK, order 5) with a PID controller at rtol = atol = 1e-8 on the
same ``scaled_rhs``, saved at the same t_k; the linear interpolation makes the wheel slope, hence the tyre
damping force, jump at every knot, so the knot times are ``jump_ts`` (without them the controller steps
over the whole bump: 13 steps, band 2e-13 bar). Tolerance 2 % of the band (the acceptance criterion;
measured 1e-6..1.2e-4 for the default method, 1-6 mm).

Finding (reported, not fixed here): with the exact-Jacobian ROS34PW2 (the default when this test was
written, now ``method="rosenbrock-dense"``) and the 1 mm orifice, the run diverges at t = 2.081 s
(diverged_step 2081, entry Z) although the 1 mm reference run is smooth (band 192 / 169 bar). Just before,
the RL/RR accumulator flow crosses zero (0.00045 L/s at step 2051); from there the steps alternate in sign
with growing amplitude (-0.014, -0.002, -0.156, +0.075, ... -4.5 L/s at step 2059) until the oil volume
leaves [0, V0]. The orifice's Jacobian is proportional to |Q| and vanishes at Q = 0, so a linearly
implicit step that starts near Q = 0 treats the branch as non-stiff and overshoots into the region where
it is very stiff (|lambda| ~ 1e5-3e6 /s). 0.8 and 1.2 mm diverge too, 1.5 mm does not; at dt = 0.5 ms the
1 mm run is stable. The current default "rosenbrock" (a W-method whose matrix takes the orifice at the flow
the step can reach) passes all five diameters; "rosenbrock-dense" at 1 mm is ``xfail(strict=True)`` in
the slow suite, so that a fix shows up as a failure and the marker is removed.
"""

import dataclasses
import functools

import numpy as np
import pytest

import diffsusp

from ._common import (
    BUMP_OPTS,
    CLASS_B_OPTS,
    all_finite,
    band_bar,
    bump_case,
    class_b_case,
    corner_pressure_bar,
    make_reference,
    metric_times,
    replace,
)

BAND_RTOL = 0.02
ONE_MM_BUG = (
    "exact-Jacobian Rosenbrock at dt = 1 ms diverges at t = 2.081 s for a 1 mm orifice: the orifice Jacobian "
    "vanishes at Q = 0 (see the module docstring)"
)


@functools.lru_cache(maxsize=None)
def _reference_fn():
    _, _, knots = bump_case()
    return make_reference(BUMP_OPTS, metric_times(BUMP_OPTS), solver="kvaerno5", rtol=1e-8, jump_ts=knots)


def with_orifice(d_mm):
    params, wheel, _ = bump_case()
    return replace(params, accumulator__orifice_m=d_mm * 1e-3), wheel


DENSE = pytest.mark.slow
# In `make test-all` (25 s a case unoptimised): the default vehicle against an independent stiff solver
# (validation/test_reference_solver.py) stays in the fast suite
SWEEP = [pytest.param("rosenbrock", d, marks=pytest.mark.slow) for d in (1.0, 2.0, 3.0, 4.0, 6.0)] + [
    pytest.param("rosenbrock-dense", 1.0, marks=[DENSE, pytest.mark.xfail(strict=True, reason=ONE_MM_BUG)])
] + [pytest.param("rosenbrock-dense", d, marks=DENSE) for d in (2.0, 3.0, 4.0, 6.0)]


@pytest.mark.parametrize("method, d_mm", SWEEP)
def test_orifice_sweep_against_stiff_reference(method, d_mm):
    """dt = 1 ms: no divergence (diverged_step == -1), finite metrics and trace, and the pressure band
    within 2 % of the Kvaerno5 reference at every corner. Default method in the fast suite; the
    exact-Jacobian "rosenbrock-dense" in the slow one."""
    params, wheel = with_orifice(d_mm)
    opts = dataclasses.replace(BUMP_OPTS, method=method)
    res = diffsusp.simulate(params, wheel, opts)
    band = np.asarray(res.metrics["pressure_band_bar"])
    print(f"{method}, d = {d_mm} mm: diverged_step {int(res.diverged_step)}, band {band}")
    assert int(res.diverged_step) == -1
    assert all_finite(res.metrics) and all_finite(res.trace)

    x, n_steps, n_rej = _reference_fn()(params, wheel)
    p_ref = corner_pressure_bar(np.asarray(x), BUMP_OPTS)
    band_ref = band_bar(p_ref, metric_times(BUMP_OPTS), 0.0)
    rel = np.abs(band - band_ref) / band_ref
    print(f"  reference band {band_ref} ({int(n_steps)} steps, {int(n_rej)} rejected), rel diff {rel}")
    assert band_ref.min() > 50.0, "the reference must see the bump"
    assert np.all(rel < BAND_RTOL), rel


@pytest.mark.slow  # 13 s: test_cli's divergence exit stays in the fast suite; `make test-all` runs it
def test_rk4_diverges_with_2mm_orifice_and_reports_it():
    """RK4 at dt = 1 ms with a 2 mm orifice on the class B road diverges (the spec's measured fact: measured
    at t = 3.722 s), and simulate still returns finite metrics and trace (the state is frozen at the last
    good step) and ``check`` raises SimulationError. The default method on the same input does not diverge."""
    params, wheel, _ = class_b_case()
    params = replace(params, accumulator__orifice_m=2e-3)
    res = diffsusp.simulate(params, wheel, CLASS_B_OPTS["rk4"])
    print(f"rk4, 2 mm: diverged_step {int(res.diverged_step)}, entry {int(res.diverged_entry)}")
    assert int(res.diverged_step) >= 0
    assert all_finite(res.metrics) and all_finite(res.trace) and all_finite(res.final_state)
    with pytest.raises(diffsusp.SimulationError):
        diffsusp.check(res, CLASS_B_OPTS["rk4"])

    res = diffsusp.simulate(params, wheel, CLASS_B_OPTS["rosenbrock"])
    assert int(res.diverged_step) == -1
    assert all_finite(res.metrics)
