"""Metrics (docs/model.md section 7): online reductions equal offline ones, smooth -> hard, Wk weighting."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.core import metrics as M
from diffsusp.core import road as R

SPEED = 10 / 3.6
SECONDS = 3.0


@pytest.fixture(scope="module")
def setup():
    p = diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(2.0))
    wheel = R.iso8608_road(jax.random.PRNGKey(5), "C", length_m=R.road_length_m(SECONDS, SPEED), speed_mps=SPEED)
    return p, wheel


def _run(setup, **kw):
    p, wheel = setup
    opts = diffsusp.Options(duration_s=SECONDS, save_every=1, metrics_from_s=1.0, method="rk4", **kw)
    return diffsusp.simulate(p, wheel, opts)


def test_online_metrics_equal_offline_ones(setup):
    """Every-step online reductions equal the same formulas applied to the every-step trace."""
    res = _run(setup)
    t = np.asarray(res.trace["t_s"])
    p = np.asarray(res.trace["pressure_bar"])
    z = np.asarray(res.trace["height_mm"])
    win = t >= 1.0 - 1e-12
    np.testing.assert_allclose(res.metrics["pressure_band_bar"], np.ptp(p[win], axis=0), rtol=1e-12)
    np.testing.assert_allclose(res.metrics["height_change_mm"], np.ptp(z[win]), rtol=1e-12)
    np.testing.assert_allclose(res.metrics["min_pressure_bar"], p.min(axis=0), rtol=1e-12)
    imp = (t >= 2.0 - 1e-12) & (t <= 3.0 + 1e-12)  # the windows' edges within rounding of a step time
    pre = (t >= 1.0 - 1e-12) & (t < 2.0 - 1e-12)
    expect = p[imp].max(axis=0) - p[pre].mean(axis=0)
    np.testing.assert_allclose(res.metrics["impact_pressure_bar"], expect, rtol=1e-10)
    stroke = np.asarray(res.trace["stroke_mm"])
    np.testing.assert_allclose(res.metrics["suspension_travel_mm"], np.ptp(stroke[win], axis=0), rtol=1e-12)
    # The range-of-validity metrics cover the whole run.
    np.testing.assert_allclose(res.metrics["min_stroke_mm"], stroke.min(axis=0), rtol=1e-12)
    np.testing.assert_allclose(res.metrics["max_stroke_mm"], stroke.max(axis=0), rtol=1e-12)
    oil = np.asarray(res.trace["accumulator_oil_L"])
    np.testing.assert_allclose(res.metrics["min_accumulator_oil_L"], oil.min(axis=0), rtol=1e-12)
    np.testing.assert_allclose(res.metrics["max_accumulator_oil_L"], oil.max(axis=0), rtol=1e-12)
    # The peak throttle flow, against the rate of the accumulator's oil (dV_oil/dt = Q with the valve open) by
    # central differences of the trace: second order in the 1 ms step (measured 1e-4 relative).
    flow = np.abs(np.gradient(oil, t, axis=0)).max(axis=0) * 60.0
    assert np.all(flow > 1.0)
    np.testing.assert_allclose(res.metrics["peak_accumulator_flow_L_per_min"], flow, rtol=2e-3)
    veh = setup[0].vehicle
    static_kN = (0.25 * veh.sprung_mass_kg * 9.81 + veh.unsprung_mass_kg * 9.81) / 1e3
    lifted = (np.asarray(res.trace["tyre_force_kN"]) < M.LIFT_OFF_FRACTION * float(static_kN)).sum(axis=0)
    np.testing.assert_allclose(res.metrics["lift_off_time_s"], lifted * 1e-3, rtol=1e-12)


@pytest.mark.slow  # 20 s: the online metrics' test stays in the fast suite; `make test-all` runs it
def test_smooth_metrics_converge_to_hard_ones(setup):
    """The mean-log-sum-exp soft extremes approach the hard ones as the temperature falls."""
    errors = []
    for tau in (1.0, 0.1, 0.01):
        res = _run(setup, smooth_bar=tau, smooth_mm=tau)
        errors.append(
            [
                float(np.max(np.abs(res.smooth[k] - res.metrics[k])))
                for k in ("pressure_band_bar", "impact_pressure_bar", "height_change_mm", "min_stroke_mm",
                          "max_stroke_mm")
            ]
        )
    errors = np.array(errors)
    assert np.all(errors[1] < errors[0]) and np.all(errors[2] < errors[1])
    res = _run(setup)
    band = float(np.max(res.metrics["pressure_band_bar"]))
    assert errors[2, 0] < 0.01 * band
    # The soft extremes of the oil volume (temperature SMOOTH_OIL_L) lie within tau log n inside the hard ones.
    bound = M.SMOOTH_OIL_L * np.log(round(SECONDS / 1e-3))
    below_max = res.metrics["max_accumulator_oil_L"] - res.smooth["max_accumulator_oil_L"]
    above_min = res.smooth["min_accumulator_oil_L"] - res.metrics["min_accumulator_oil_L"]
    assert np.all((below_max >= 0) & (below_max <= bound)) and np.all((above_min >= 0) & (above_min <= bound))
    assert np.all(res.smooth["lift_off_time_s"] >= 0) and np.all(res.smooth["lift_off_time_s"] < 1e-6)


def test_a_traced_step_takes_the_wk_rule_of_its_value():
    """The Wk biquads at a step given as an argument (simulate_at, the step chooser's pilot) are those of the
    step given as a number: the plain bilinear transform up to 1 ms, prewarped above (to 1e-9: NumPy's tangent
    and XLA's may differ by ulps, amplified by the k^2 terms; the other rule is off by 1e-3 and more)."""
    traced = jax.jit(M.wk_sections)
    for dt in (5e-4, 1e-3, 1.5e-3, 2.5e-3):
        for (b, a), (bt, at) in zip(M.wk_sections(dt), traced(jnp.asarray(dt))):
            np.testing.assert_allclose(np.asarray(bt), b, rtol=1e-9, atol=1e-12, err_msg=f"b at {dt}")
            np.testing.assert_allclose(np.asarray(at), a, rtol=1e-9, atol=1e-12, err_msg=f"a at {dt}")


@pytest.mark.parametrize("dt, rel", [(1e-3, 0.02), (2.5e-3, 0.025)])
def test_wk_weighting_matches_iso_2631(dt, rel):
    """The discrete Wk biquads reproduce the analog ISO 2631-1 Wk gain up to 40 Hz: within 2 % at 1 ms steps
    (the bilinear transform), within 2.5 % at 2.5 ms (prewarped: unwarped it is 3.6 % low at 40 Hz)."""
    sections = M.wk_sections(dt)
    t = np.arange(0, 40.0, dt)
    for f in (0.5, 1.0, 4.0, 8.0, 16.0, 40.0):
        x = jnp.sin(2 * np.pi * f * t)

        def body(state, s):
            return M.wk_step(state, s, sections)

        _, y = jax.lax.scan(body, jnp.zeros((4, 2)), x)
        y = np.asarray(y)[len(t) // 2 :]
        gain = np.sqrt(2 * np.mean(y**2))
        assert gain == pytest.approx(float(M.wk_gain(f)), rel=rel), f
    # Tabulated Wk (ISO 2631-1 Table 3): 0.482 at 1 Hz, 1.036 at 5 Hz, 0.513 at 25 Hz, 0.405 at 31.5 Hz.
    assert float(M.wk_gain(1.0)) == pytest.approx(0.482, abs=0.01)
    assert float(M.wk_gain(5.0)) == pytest.approx(1.036, abs=0.02)
    assert float(M.wk_gain(25.0)) == pytest.approx(0.513, abs=0.005)
    assert float(M.wk_gain(31.5)) == pytest.approx(0.405, abs=0.005)


def test_the_impact_window_keeps_a_step_time_that_rounds_past_its_end():
    """A step time k dt can land an ulp past the window's end (9240 x 20/16800 s = 11.000000000000002 with the
    impact at 10 s): that sample is the window's last, not outside it (at that step on a class B road it held
    the impact maximum: 0.3 bar lost before); one an ulp before the impact is its first, not the pre-window's."""
    from diffsusp.core import metrics as MT

    dt = 20.0 / 16800
    for k, (in_imp, in_pre) in {8400: (1, 0), 9240: (1, 0), 9241: (0, 0), 8399: (0, 1), 7560: (0, 1)}.items():
        t = k * dt
        imp, pre = MT.impact_windows(jnp.asarray(t), 10.0, dt)
        assert (float(imp), float(pre)) == (in_imp, in_pre), (k, t)
    assert 9240 * dt > 11.0  # the rounding the window must absorb
    imp, _ = MT.impact_windows(jnp.asarray(11.0 + 1e-6), 10.0, dt)  # a microsecond past: outside
    assert float(imp) == 0.0
