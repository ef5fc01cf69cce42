"""The step chosen from a tolerance (diffsusp.stepsize) and the metrics between steps (diffsusp.metrics).

Checked against what the chooser did not see: a fine reference step (0.25 ms) on other roads, a densely
sampled cubic, the samples of the run's own trace.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.core import metrics, model, road, stepsize
from diffsusp.setup.config import ROAD_DS_M
from diffsusp.core.simulate import simulate, simulate_at, traces_at
from diffsusp.units import KMH

DURATION_S = 3.0
OPTS = diffsusp.Options(duration_s=DURATION_S, metrics_from_s=1.0, save_every=0)
# The impact inside the short run, so that the ladder must land on its edges.
PARAMS = diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(1.5))
FINE_S = 2.5e-4


def _roads(keys, road_class="C", speed_kmh=15.0):
    speed = speed_kmh * KMH
    length = road.road_length_m(DURATION_S, speed)
    return jax.vmap(lambda k: road.iso8608_road(k, road_class, length_m=length, speed_mps=speed, ds_m=ROAD_DS_M))(keys)


@functools.cache
def pilot_roads():
    """The pilot's two roads (made when a test first asks: collection, in every worker, does not)."""
    return _roads(jnp.stack([jax.random.PRNGKey(i) for i in range(2)]))


@functools.cache
def unseen_roads():
    """Three roads the pilot never sees."""
    return _roads(jnp.stack([jax.random.PRNGKey(100 + i) for i in range(3)]))


def test_hermite_extremes_are_those_of_the_densely_sampled_cubic():
    """Where the slope changes sign, the crest (or trough) of the cubic, as a dense sampling finds it; where it
    keeps its sign, nothing (a double turn inside a step is not resolved), and never beyond the cubic's range."""
    rng = np.random.default_rng(0)
    v0, d0, v1, d1 = rng.normal(size=(4, 4000))
    h = 0.7
    hi, lo = (np.asarray(a) for a in metrics.hermite_extremes(*(jnp.asarray(a) for a in (v0, d0, v1, d1)), h))
    th = np.linspace(0.0, 1.0, 20001)[:, None]
    cubic = ((2 * th**3 - 3 * th**2 + 1) * v0 + (th**3 - 2 * th**2 + th) * h * d0
             + (-2 * th**3 + 3 * th**2) * v1 + (th**3 - th**2) * h * d1)
    top, bottom = cubic.max(axis=0), cubic.min(axis=0)
    crest, trough = (d0 > 0) & (d1 < 0), (d0 < 0) & (d1 > 0)
    assert crest.sum() > 500 and trough.sum() > 500
    np.testing.assert_allclose(hi[crest], top[crest], atol=1e-7)
    np.testing.assert_allclose(lo[trough], bottom[trough], atol=1e-7)
    assert np.all(hi[~crest] == -1e30) and np.all(lo[~trough] == 1e30)


def test_lattice_steps_divide_the_run_and_land_on_the_impact_edges():
    steps = stepsize.lattice(20.0, [10.0, 10.1], lo=1e-4, hi=0.02)
    assert steps.size > 10 and np.all(np.diff(steps) > 0) and steps[-1] <= 0.02
    for edge in (20.0, 10.0, 10.1):
        k = edge / steps
        assert np.max(np.abs(k - np.round(k))) < 1e-6
    assert 2.5e-3 in np.round(steps, 12) and 3e-3 not in np.round(steps, 12)  # 0.1 s / 3 ms is no whole number


def test_a_pilot_holding_the_runs_outputs_runs_the_run_in_its_program():
    """choose_step(..., outputs=True): the pilot's program is simulate_at itself, recording every step, its
    samples switched off in the pilot's runs. At the chosen step, with the samples on, the same compiled program
    gives the run: its metrics those of the samples off (bit for bit: one program computes both), its traces
    the run's samples (zeros with them off). That they are simulate's at that step: the slow test below."""
    choice = stepsize.choose_step(PARAMS, pilot_roads(), OPTS, 0.05, outputs=True)
    finest = stepsize.REFERENCE_DT_S / 2 ** stepsize.REFERENCE_HALVINGS  # the program's step at most
    assert 0 < choice.program_dt_s <= finest * (1 + 1e-9) and choice.dt_s > choice.program_dt_s
    program = stepsize.program_options(OPTS, choice.program_dt_s)
    one = jax.tree.map(lambda a: a[0], pilot_roads())
    on, off = (simulate_at(PARAMS, one, program, choice.dt_s, record) for record in (True, False))
    for k, v in on.metrics.items():
        np.testing.assert_array_equal(np.asarray(off.metrics[k]), np.asarray(v), err_msg=k)
    assert all(not np.any(np.asarray(v)) for v in off.trace.values())
    trace = traces_at(on.trace, program, choice.dt_s, 1)
    n = round(DURATION_S / choice.dt_s)
    np.testing.assert_allclose(trace["t_s"], np.arange(n) * choice.dt_s, rtol=0, atol=1e-9)
    static = np.asarray(on.metrics["static_pressure_bar"])
    assert np.all(np.abs(trace["pressure_bar"] - static) < 0.5 * static)  # every sample a run's, none a zero
    # Without outputs, or where the trace would be too long, the program holds the pilot's metrics alone.
    assert stepsize._plan(PARAMS, OPTS, stepsize.MAX_DT_S, 1.0, False).program.save_every == 0
    long = dataclasses.replace(OPTS, duration_s=1.5 * stepsize.OUTPUT_SAMPLES * finest / OPTS.n_cylinders)
    assert stepsize._plan(PARAMS, long, stepsize.MAX_DT_S, 1.0, True).program.save_every == 0


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_simulate_at_a_traced_step_equals_simulate_at_that_step():
    """One program for every step: the pilot's metrics at a step are simulate's at that step, every metric (the
    Wk weighting's rule for steps up to 1 ms too); recording every step, its traces decimated by traces_at are
    simulate's at that step and its decimation (to 1e-9: the step a number in one program, an argument in
    the other)."""
    program = dataclasses.replace(OPTS, dt_s=FINE_S, save_every=1)
    for h in (1e-3, 1.5e-3, 2.5e-3):
        at = simulate_at(PARAMS, pilot_roads(), program, h)
        fixed = simulate(PARAMS, pilot_roads(), dataclasses.replace(OPTS, dt_s=h, save_every=4, cubic_extremes=True))
        for k, v in fixed.metrics.items():
            np.testing.assert_allclose(np.asarray(at.metrics[k]), np.asarray(v), rtol=1e-9, atol=1e-9,
                                       err_msg=f"{k} at {h}")
        trace = traces_at(at.trace, program, h, 4)
        assert set(trace) == set(fixed.trace)
        for k, v in fixed.trace.items():
            assert trace[k].shape == v.shape, k
            np.testing.assert_allclose(trace[k], np.asarray(v), rtol=1e-9, atol=1e-9, err_msg=f"{k} at {h}")


@pytest.mark.slow  # 20 s: the Hermite extremes' own test stays in the fast suite; `make test-all` runs it
def test_extremes_between_steps_beat_the_samples():
    """At a 4 ms step the band from the cubic is nearer the fine reference than the band of the step points."""
    h = 4e-3
    opts = dataclasses.replace(OPTS, dt_s=h, save_every=1)
    res = simulate(PARAMS, unseen_roads(), opts)
    ref = simulate_at(PARAMS, unseen_roads(), dataclasses.replace(OPTS, dt_s=FINE_S), FINE_S)
    p, t = np.asarray(res.trace["pressure_bar"]), np.asarray(res.trace["t_s"])[0]
    window = p[:, t >= OPTS.metrics_from_s - 1e-9]
    sampled = window.max(axis=1) - window.min(axis=1)
    band, band_ref = np.asarray(res.metrics["pressure_band_bar"]), np.asarray(ref.metrics["pressure_band_bar"])
    assert np.all(band >= sampled - 1e-12)
    assert np.max(np.abs(band - band_ref)) < 0.5 * np.max(np.abs(sampled - band_ref))


@pytest.mark.slow  # 24 s: the auto step's choice and read-back (test_config) and the command's auto step (test_cli) stay in the fast suite; `make test-all` runs it
def test_chosen_step_keeps_the_tolerance_on_roads_the_pilot_did_not_see():
    tol = 0.05
    choice = stepsize.choose_step(PARAMS, pilot_roads(), OPTS, tol)
    assert 1e-3 < choice.dt_s <= stepsize.MAX_DT_S and choice.error_bar <= stepsize.SAFETY * tol
    assert all(h < choice.dt_s or not e <= stepsize.SAFETY * tol or h == choice.dt_s for h, e in choice.trials)
    run = simulate(PARAMS, unseen_roads(), dataclasses.replace(OPTS, dt_s=choice.dt_s))
    ref = simulate_at(PARAMS, unseen_roads(), dataclasses.replace(OPTS, dt_s=FINE_S), FINE_S)
    assert np.all(np.asarray(run.diverged_step) < 0)
    for k in stepsize.METRICS:
        assert np.max(np.abs(np.asarray(run.metrics[k]) - np.asarray(ref.metrics[k]))) <= tol, k
    loose = stepsize.choose_step(PARAMS, pilot_roads(), OPTS, 1.0)
    tight = stepsize.choose_step(PARAMS, pilot_roads(), OPTS, 0.005)
    assert tight.dt_s < choice.dt_s < loose.dt_s
    assert tight.reference_dt_s <= 1e-3 and tight.error_bar <= stepsize.SAFETY * 0.005


def test_rk4_step_stops_before_its_instability():
    """RK4's error explodes past its stability limit: the chooser stops below it even at a loose tolerance."""
    loose = 5.0  # bar: far above rk4's error until its instability, so that the instability ends the ladder
    choice = stepsize.choose_step(PARAMS, pilot_roads(), dataclasses.replace(OPTS, method="rk4"), loose)
    from diffsusp.setup import build

    build.step_check(PARAMS, dataclasses.replace(OPTS, method="rk4", dt_s=choice.dt_s), chosen=True)  # raises beyond
    assert choice.error_bar < 0.5
    # With a stability margin (solver.method = "auto" gives rk4 a factor 2): the step stays that factor inside
    # the first step of the ladder that was unstable (diverged, or its error grew past GROWTH x the order).
    kept = stepsize.choose_step(PARAMS, pilot_roads(), dataclasses.replace(OPTS, method="rk4"), loose,
                                stability_margin=2.0)
    assert kept.trials[:len(choice.trials)] == choice.trials  # the same ladder, read the same way
    unstable = [h for (h, e), (h0, e0) in zip(kept.trials[1:], kept.trials)
                if not e <= stepsize.GROWTH * max(e0, 1e-3 * loose) * (h / h0) ** stepsize.ORDER["rk4"]]
    assert unstable, kept.trials  # this pilot does reach rk4's instability
    assert kept.dt_s * 2.0 <= unstable[0] * (1 + 1e-9) and kept.dt_s < choice.dt_s
    assert (kept.dt_s, kept.error_bar) in ((h, e) for h, e in kept.trials) or kept.dt_s == kept.reference_dt_s


def test_float32_differs_from_float64_at_a_step_by_its_rounding_only():
    """stepsize.float32_difference: the pilot's runs in float32 (parameters and roads rounded, integers kept)
    differ from its float64 runs at the same step by more than 0 (they ran in float32) and by less than the
    share of the default tolerance it may take (measured: 6.5e-5 bar on these 3 s roads at 1 ms)."""
    opts = dataclasses.replace(OPTS, method="rk4")
    as32 = model.as_float32((PARAMS, pilot_roads()))
    assert all(a.dtype == (jnp.float32 if jnp.issubdtype(b.dtype, jnp.floating) else b.dtype)
               for a, b in zip(jax.tree.leaves(as32), jax.tree.leaves((PARAMS, pilot_roads()))))
    difference = stepsize.float32_difference(PARAMS, pilot_roads(), opts, 1e-3)
    print(f"float32 - float64 at 1 ms: {difference:.2e} bar")
    assert 0 < difference < stepsize.ROUNDING_SHARE * stepsize.TOLERANCE_BAR


def test_the_throttles_at_the_pilots_peak_flow_bound_rk4s_step():
    """solver.method = "auto" caps rk4 by the model linearised at rest with each throttle's tangent at the peak
    flow the first pilot measured (build.throttle_tangent): that tangent is the right-hand side's own (jacfwd at a
    state with those flows, to rounding), and the stability limit it gives at a pilot's peak flows does not
    exceed the first step at which rk4's ladder diverges, which the rest state's limit does."""
    from diffsusp.core import model
    from diffsusp.core.integrate import STABILITY_LIMIT
    from diffsusp.setup import build

    opts = dataclasses.replace(OPTS, method="rk4", dt_s=1e-3)
    lay = model.layout(opts)
    f, _ = model.scaled_rhs(PARAMS, road.flat_road(), model.structure(opts))
    flows = np.array([5.0, -10.0, 20.0, 0.0])  # L/min, both directions
    y = np.zeros(lay.size)
    y[lay.flow] = flows / 60e3 / model._scale_entries(lay)[lay.flow]
    rows = np.arange(lay.size)[lay.flow]
    jacobian = jax.jit(jax.jacfwd(f, argnums=1))
    J0, J1 = (np.asarray(jacobian(0.0, jnp.asarray(v))) for v in (np.zeros(lay.size), y))
    tangent = build.throttle_tangent(PARAMS, opts, np.abs(flows))
    np.testing.assert_allclose(np.diag(J1 - J0)[rows], tangent[rows], rtol=1e-9,
                               atol=1e-9 * np.max(np.abs(tangent)))
    assert np.all(tangent[rows[:3]] < 0) and np.all(np.delete(tangent, rows) == 0)

    # Class D roads (the pilot's program: the same shapes): flows near 30 L/min, at which rk4 diverges at 2.5 ms
    # where the rest state puts its limit at 6.6 ms. Its reference runs' peak flows are the road's, as the
    # rosenbrock reference sees them.
    rough = _roads(jnp.stack([jax.random.PRNGKey(i) for i in range(2)]), "D")
    rk4 = stepsize.choose_step(PARAMS, rough, dataclasses.replace(OPTS, method="rk4"), 5.0)
    assert len(rk4.peak_flow_L_per_min) == 4 and min(rk4.peak_flow_L_per_min) > 1.0
    unstable = [h for h, e in rk4.trials if not math.isfinite(e)]
    assert unstable, rk4.trials
    rest, peak = (STABILITY_LIMIT["rk4"] / np.max(np.abs(build._linearised(PARAMS, opts, q)))
                  for q in ((), rk4.peak_flow_L_per_min))
    assert peak <= unstable[0] < rest, (peak, unstable, rest)


@pytest.mark.slow
def test_one_mm_orifice_over_a_bump_stays_stable_and_within_tolerance():
    """The stiff case: a 1 mm orifice (branch |lambda| up to 1e5-3e6 1/s) over a 20 mm bump, at the step chosen
    for 0.05 bar, against the fine reference."""
    s = np.linspace(1.0, 1.5, 101)
    h = 0.01 * (1.0 - np.cos(2.0 * np.pi * (s - 1.0) / 0.5))
    wheel = jax.tree.map(lambda a: a[None], road.profile_from_arrays(s, h, h, 10.0 * KMH))
    params = diffsusp.replace(diffsusp.default_params(), accumulator__orifice_m=jnp.asarray(1e-3),
                              impact__force_N=jnp.asarray(0.0))
    opts = diffsusp.Options(duration_s=4.0, metrics_from_s=0.0, save_every=0)
    choice = stepsize.choose_step(params, wheel, opts, 0.05)
    run = simulate(params, wheel, dataclasses.replace(opts, dt_s=choice.dt_s))
    ref = simulate_at(params, wheel, dataclasses.replace(opts, dt_s=FINE_S), FINE_S)
    assert np.all(np.asarray(run.diverged_step) < 0)
    for k in stepsize.METRICS:
        assert np.max(np.abs(np.asarray(run.metrics[k]) - np.asarray(ref.metrics[k]))) <= 0.05, k


@pytest.mark.parametrize("unstable_ms, error_per_ms4, margin, expected_ms", [
    (3.0, 1e-5, 1.0, 2.5),   # no margin: the largest step below the instability (errors tiny)
    (3.0, 1e-5, 2.0, 1.43),  # a factor 2 inside the first unstable step, 3.03 ms: at most 1.515 ms
    (8.0, 2e-3, 2.0, 1.72),  # the tolerance ends the choice at 1.72 ms; stable when probed up to 3.45 ms
])
def test_the_ladder_keeps_its_stability_margin(monkeypatch, unstable_ms, error_per_ms4, margin, expected_ms):
    """The ladder's rule on a pilot whose answers are known (error = c dt^4 on the band and peak, diverged from
    ``unstable_ms`` on): with a stability margin it probes past the tolerance until it is that factor above the
    largest step it may choose, and keeps the chosen step that factor inside the first unstable one."""
    def fake_pilot(opts):
        def run(params, wheel, dt):
            h_ms = float(dt) * 1e3
            value = jnp.full((2, 4), 100.0 + error_per_ms4 * h_ms ** 4)
            return {k: value for k in stepsize.METRICS}, jnp.full((2,), 7 if h_ms >= unstable_ms else -1)
        return run

    monkeypatch.setattr(stepsize, "_pilot", fake_pilot)
    opts = dataclasses.replace(OPTS, duration_s=20.0, method="rk4")
    params = diffsusp.replace(PARAMS, impact__time_s=jnp.asarray(10.0))
    choice = stepsize.choose_step(params, pilot_roads(), opts, 0.05, stability_margin=margin)
    assert choice.dt_s * 1e3 == pytest.approx(expected_ms, rel=0.01)
    probed = max(h for h, _ in choice.trials)
    unstable = [h for h, e in choice.trials if not np.isfinite(e)]
    assert choice.dt_s * margin <= (unstable[0] if unstable else probed) * (1 + 1e-9)
    assert choice.error_bar <= 0.5 * 0.05
