"""simulate(): static equilibrium, jit/vmap/grad, divergence handling."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.core import model
from diffsusp.core import road as R
from diffsusp.core.simulate import batch_axes
from diffsusp.units import BAR

SPEED = 10 / 3.6


def _road(key, seconds, road_class="B"):
    return R.iso8608_road(key, road_class, length_m=R.road_length_m(seconds, SPEED), speed_mps=SPEED)


@pytest.mark.parametrize("groups", [((0, 1, 2, 3),), ((0, 2), (1, 3))])
def test_fewer_than_three_groups_are_refused(groups):
    """One group (all four cylinders joined) leaves the platform no roll or pitch stiffness, the sides joined
    ((FL, RL), (FR, RR)) none in pitch: no static load split exists (docs/model.md section 9), so Options refuses."""
    with pytest.raises(ValueError, match="at least three groups"):
        diffsusp.Options(groups=groups)


# FOUR_POINT: test_multiaxle's off-centre start at rest covers the 4-point layout in the fast suite
@pytest.mark.parametrize("groups", [diffsusp.THREE_POINT, pytest.param(diffsusp.FOUR_POINT, marks=pytest.mark.slow)])
def test_rest_on_flat_road(groups):
    """No road, no impact: the static state is an exact equilibrium: its rates vanish to rounding, and it
    drifts less than 1e-6 m over 10 s (the platform's slowest mode, the gas's heat exchange, has a time constant
    of 4 s) on the 3- and 4-point supports."""
    p = diffsusp.replace(diffsusp.default_params(), impact__force_N=jnp.asarray(0.0))
    opts = diffsusp.Options(groups=groups, duration_s=10.0, save_every=100)
    x0 = jax.jit(model.static_state, static_argnums=1)(p, opts)  # one program each, not one per operation
    rates = jax.jit(lambda x: model.frame(jnp.asarray(0.0), x, p, R.flat_road(), opts).rates)(x0)
    assert np.max(np.abs(rates / model.state_scale(model.layout(opts), x0.dtype))) < 1e-9
    growing = np.linalg.eigvals(np.asarray(diffsusp.linearise(p, opts))).real > 1e-6
    assert growing.sum() == 0
    res = diffsusp.simulate(p, R.flat_road(), opts)
    assert np.max(np.abs(res.trace["height_mm"])) * 1e-3 < 1e-6
    assert np.max(np.abs(res.trace["wheel_mm"])) * 1e-3 < 1e-6
    assert np.max(np.abs(res.final_state[:14])) < 1e-6
    assert np.allclose(res.metrics["static_pressure_bar"], 213.0, atol=0.05)
    assert np.allclose(res.trace["pressure_bar"], np.asarray(diffsusp.static_pressure(p, opts)) / BAR, atol=1e-6)


@pytest.mark.slow  # 13 s: native batch = vmap and vmap over a parameter stay in the fast suite; `make test-all` runs it
def test_vmap_over_keys_equals_single_runs():
    """A batch of 8 roads (vmap over keys) equals 8 single runs to 1e-12."""
    opts = diffsusp.Options(duration_s=3.0, save_every=50, metrics_from_s=1.0, method="rk4")
    p = diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(2.0))
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    batch = jax.vmap(lambda k: diffsusp.simulate(p, _road(k, 3.0), opts))(keys)
    bands = []
    for i, k in enumerate(keys):
        one = diffsusp.simulate(p, _road(k, 3.0), opts)
        for name, value in one.metrics.items():
            np.testing.assert_allclose(batch.metrics[name][i], value, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(batch.trace["pressure_bar"][i], one.trace["pressure_bar"], rtol=1e-12)
        bands.append(float(one.metrics["pressure_band_bar"][0]))
    assert len(set(bands)) == 8  # different roads, different answers


@pytest.mark.parametrize("method", ["rk4", pytest.param("rosenbrock", marks=pytest.mark.slow)])  # rk4: the fast suite
def test_native_batch_equals_vmap(method):
    """simulate on a batch of wheel inputs (the state batch-last, per-trajectory design parameters, the valve
    open or closed among them) equals jax.vmap of single runs to 1e-12 in metrics, smooth metrics, traces,
    final state and divergence."""
    opts = diffsusp.Options(duration_s=3.0, save_every=50, metrics_from_s=1.0, method=method)
    p = diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(2.0),
                         accumulator__volume_m3=jnp.array([0.4e-3, 0.75e-3, 1.5e-3]),
                         accumulator__precharge_Pa=jnp.array([2e6, 3e6, 8e6]),
                         accumulator__connected=jnp.array([1.0, 0.0, 1.0]))  # isolated in one: a number per trajectory
    wheels = jax.vmap(lambda k: _road(k, 3.0, "C"))(jax.random.split(jax.random.PRNGKey(3), 3))
    axes = batch_axes(p, opts, 3)
    ref = jax.vmap(diffsusp.simulate, in_axes=(axes, 0, None))(p, wheels, opts)
    got = diffsusp.simulate(p, wheels, opts)
    for a, b in zip(jax.tree.leaves((ref.metrics, ref.smooth, ref.trace, ref.final_state, ref.diverged_step)),
                    jax.tree.leaves((got.metrics, got.smooth, got.trace, got.final_state, got.diverged_step))):
        assert a.shape == b.shape
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * (1.0 + float(np.max(np.abs(a)))))
    assert len({float(b) for b in got.metrics["pressure_band_bar"][:, 0]}) == 3
    with pytest.raises(ValueError, match="params field"):
        diffsusp.simulate(diffsusp.replace(p, accumulator__volume_m3=jnp.ones(2) * 1e-3), wheels, opts)


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_valve_window_is_read_at_each_stage_time():
    """The valves' opening, carried from each step to the next, is the one of each stage's own time:
    isolation windows opening and closing between a step's first and middle stages give the bare RK4
    stepper's steps on ``model.scaled_rhs`` (which computes the opening from t at every stage) to 1e-9 scaled
    units, single and as a native batch of per-trajectory windows; the window one step later differs."""
    from diffsusp.core import integrate, model

    seconds, dt = 0.3, 1e-3
    opts = diffsusp.Options(duration_s=seconds, dt_s=dt, save_every=0, method="rk4")
    wheel = _road(jax.random.PRNGKey(5), seconds, "C")
    base = diffsusp.default_params()

    def bare(p):
        f, _ = model.scaled_rhs(p, wheel, opts)
        y0 = jnp.zeros(model.layout(opts).size)
        y = jax.lax.fori_loop(0, opts.n_steps, lambda k, y: integrate.rk4_step(f, k * dt, y, dt), y0)
        return np.asarray(model.static_state(p, opts) + model.state_scale(model.layout(opts)) * y)

    def scaled(x):
        return x / np.asarray(model.state_scale(model.layout(opts)))

    windows = [(0.1002, 0.2004), (0.0503, 0.1507)]
    finals = []
    for lo, hi in windows:
        p = diffsusp.replace(base, accumulator__isolated_from_s=jnp.asarray(lo), accumulator__isolated_until_s=jnp.asarray(hi))
        got = np.asarray(diffsusp.simulate(p, wheel, opts).final_state)
        assert np.max(np.abs(scaled(got - bare(p)))) < 1e-9
        later = diffsusp.replace(p, accumulator__isolated_from_s=jnp.asarray(lo + dt), accumulator__isolated_until_s=jnp.asarray(hi + dt))
        assert np.max(np.abs(scaled(got - bare(later)))) > 1e-6  # the test sees a window off by one step
        finals.append(got)
    lo, hi = (jnp.asarray(w) for w in zip(*windows))
    pb = diffsusp.replace(base, accumulator__isolated_from_s=lo, accumulator__isolated_until_s=hi)
    wheels = jax.tree.map(lambda a: jnp.stack([a, a]), wheel)
    batch = np.asarray(diffsusp.simulate(pb, wheels, opts).final_state)
    for i in range(2):
        assert np.max(np.abs(scaled(batch[i] - finals[i]))) < 1e-9


# Both slow; the fast sibling: tests/test_montecarlo.py::test_float32_arithmetic_runs_the_same_roads_within_its_rounding
# (rk4 in a study's float32 native batch, the same bound).
@pytest.mark.slow
@pytest.mark.parametrize("method", ["rk4", "rosenbrock"])
def test_float32_stays_near_float64(method):
    """float32 params and road: the pressure band within 2e-4 bar of float64's (6 s, class B). Both methods
    take their stages in physical units in float64 only: in float32 those entries would lose the digits of
    their excursions from rest."""
    from benchmarks import programs

    seconds = 6.0
    opts = programs.scenario_options(seconds, method)
    p, wheel = programs.scenario_params(seconds), programs.make_road(jax.random.PRNGKey(0), seconds)
    band64 = diffsusp.simulate(p, wheel, opts).metrics["pressure_band_bar"]
    as32 = lambda tree: jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), tree)  # noqa: E731
    r32 = diffsusp.simulate(as32(p), as32(wheel), opts)
    assert r32.final_state.dtype == jnp.float32
    diff = float(jnp.max(jnp.abs(r32.metrics["pressure_band_bar"] - band64)))
    print(f"float32 band - float64 band: {diff:.2e} bar")
    assert 0 < diff < 2e-4


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_batch_in_blocks_equals_one_block():
    """A batch run as equal blocks (5 roads in blocks of at most 2: sizes 2, 2, 1 + 1 padded) gives the
    one-block results to 1e-13, with per-trajectory parameters, and its gradient through the blocks equals
    the one-block gradient."""
    opts = diffsusp.Options(duration_s=1.5, save_every=50, metrics_from_s=0.5, method="rk4", batch_block=0)
    p = diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(1.0),
                         accumulator__volume_m3=jnp.linspace(0.5e-3, 1.5e-3, 5))
    wheels = jax.vmap(lambda k: _road(k, 1.5, "C"))(jax.random.split(jax.random.PRNGKey(5), 5))
    blocked = dataclasses.replace(opts, batch_block=2)
    ref, got = diffsusp.simulate(p, wheels, opts), diffsusp.simulate(p, wheels, blocked)
    for a, b in zip(jax.tree.leaves((ref.metrics, ref.smooth, ref.trace, ref.final_state, ref.diverged_step)),
                    jax.tree.leaves((got.metrics, got.smooth, got.trace, got.final_state, got.diverged_step))):
        assert a.shape == b.shape
        np.testing.assert_allclose(b, a, rtol=1e-13, atol=1e-13 * (1.0 + float(np.max(np.abs(a)))))
    assert len({float(b) for b in got.metrics["pressure_band_bar"][:, 0]}) == 5

    def loss(v0, o):
        pp = diffsusp.replace(p, accumulator__volume_m3=p.accumulator.volume_m3 * v0)
        return jnp.mean(diffsusp.simulate(pp, wheels, o).smooth["pressure_band_bar"])

    grad = jax.jit(jax.grad(loss), static_argnums=1)  # one program (eagerly, the scan's pieces: twice the time)
    g_ref, g_got = grad(1.0, opts), grad(1.0, blocked)
    np.testing.assert_allclose(g_got, g_ref, rtol=1e-12)
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="batch_block"):
            diffsusp.Options(batch_block=bad)


@pytest.mark.parametrize("batch", [(5,), ()])
def test_rates_written_in_place_equal_their_concatenation(batch):
    """``model._rows`` (the rates, whose tangents of a native batch are written into zeros) is
    ``jnp.concatenate`` bit for bit: its value, its two-tangent forward-mode Jacobian (where the pieces move to
    axis 1) and its reverse-mode gradient, for pieces with a batch axis (written in place) and without."""
    rng = np.random.default_rng(3)
    pieces = [jnp.asarray(rng.normal(size=(n,) + batch)) for n in (3, 4, 1, 7)]
    weights = jnp.asarray(rng.normal(size=(15,) + batch))

    def of(assemble):
        return lambda a, b: assemble([jnp.sin(a * p) + b * p**2 for p in pieces])

    assert of(model._rows)(0.3, 0.7).shape == (15,) + batch
    np.testing.assert_array_equal(of(model._rows)(0.3, 0.7), of(jnp.concatenate)(0.3, 0.7))
    jac = [jax.jit(jax.jacfwd(of(f), argnums=(0, 1)))(0.3, 0.7) for f in (model._rows, jnp.concatenate)]
    for got, want in zip(*jac):
        assert float(jnp.max(jnp.abs(want))) > 0.1
        np.testing.assert_array_equal(got, want)
    grads = [jax.grad(lambda a, b, f=f: jnp.sum(weights * of(f)(a, b)), argnums=(0, 1))(0.3, 0.7)
             for f in (model._rows, jnp.concatenate)]
    np.testing.assert_array_equal(grads[0], grads[1])


@pytest.mark.slow  # the fast sibling: test_native_batch_equals_vmap (vmap over volume, precharge and connected)
def test_vmap_over_a_parameter():
    """vmap over a numeric parameter (volume) equals the loop; connected on/off is vmappable too."""
    opts = diffsusp.Options(duration_s=2.0, save_every=0, metrics_from_s=0.5, method="rk4")
    p = diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(1.0))
    wheel = _road(jax.random.PRNGKey(2), 2.0)
    vols = jnp.array([0.5e-3, 1.0e-3])
    on = jnp.array([1.0, 0.0])

    def band(v, c):
        pp = diffsusp.replace(p, accumulator__volume_m3=v, accumulator__connected=c)
        return diffsusp.simulate(pp, wheel, opts).metrics["pressure_band_bar"]

    batch = jax.vmap(band)(vols, on)
    for i in range(2):
        np.testing.assert_allclose(batch[i], band(vols[i], on[i]), rtol=1e-12)
    assert float(batch[1][0]) > float(batch[0][0])  # isolated accumulator: larger band


def _objective(names, opts, wheel, base):
    def f(*values):
        pp = diffsusp.replace(base, **dict(zip(names, values)))
        return jnp.mean(diffsusp.simulate(pp, wheel, opts).smooth["pressure_band_bar"])

    return f


def test_gradients_match_central_differences():
    """jax.grad of a smooth metric w.r.t. volume, precharge, orifice and tyre stiffness agrees with
    central finite differences within 1e-4 relative (measured: ~1e-9)."""
    seconds = 3.0
    opts = diffsusp.Options(duration_s=seconds, save_every=0, metrics_from_s=1.5)
    base = diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(2.0))
    names = ["accumulator__volume_m3", "accumulator__precharge_Pa", "accumulator__orifice_m",
             "vehicle__tyre_stiffness_N_per_m"]  # fmt: skip
    x0 = [base.accumulator.volume_m3, base.accumulator.precharge_Pa, base.accumulator.orifice_m,
          base.vehicle.tyre_stiffness_N_per_m]  # fmt: skip
    f = _objective(names, opts, _road(jax.random.PRNGKey(1), seconds), base)
    grads = jax.jit(jax.grad(f, argnums=(0, 1, 2, 3)))(*x0)
    fj = jax.jit(f)
    for i in range(4):
        h = 1e-5 * x0[i]
        up, down = list(x0), list(x0)
        up[i], down[i] = x0[i] + h, x0[i] - h
        fd = (fj(*up) - fj(*down)) / (2 * h)
        assert abs(float(fd)) > 0
        assert float(grads[i]) == pytest.approx(float(fd), rel=1e-4), names[i]


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_w_method_sensitivities_converge_to_the_exact_ones():
    """sensitivity="w-method" holds the W-matrix constant under differentiation: the values stay those of
    "exact" (to rounding), and the derivatives differ from the exact derivative of the computed solution by
    a third-order term, so halving dt shrinks the difference about 8-fold (at least 5-fold asked)."""
    p0 = diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(0.1))
    wheel = _road(jax.random.PRNGKey(3), 0.4, "C")

    def tangents(dt, sensitivity):
        opts = diffsusp.Options(duration_s=0.4, dt_s=dt, save_every=0, metrics_from_s=0.0, sensitivity=sensitivity)

        def f(volume, precharge):
            p = diffsusp.replace(p0, accumulator__volume_m3=volume, accumulator__precharge_Pa=precharge)
            return diffsusp.simulate(p, wheel, opts).final_state

        jvp = jax.jit(lambda x, dx: jax.jvp(f, x, dx))
        return jvp((jnp.asarray(0.75e-3), jnp.asarray(30e5)), (jnp.asarray(1e-3), jnp.asarray(1e5)))

    diff = []
    for dt in (1e-3, 5e-4):
        (x_e, t_e), (x_w, t_w) = tangents(dt, "exact"), tangents(dt, "w-method")
        np.testing.assert_allclose(x_w, x_e, rtol=1e-10, atol=1e-14)
        d = float(np.max(np.abs(t_w - t_e)) / np.max(np.abs(t_e)))
        assert 0 < d < 1e-3
        diff.append(d)
    assert diff[0] / diff[1] > 5.0, diff
    with pytest.raises(ValueError, match="sensitivity"):
        diffsusp.Options(sensitivity="frozen")


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_gradients_finite_when_isolated_or_empty():
    """With the accumulator isolated (valve closed) or empty (precharge 250 bar above the 213 bar working
    pressure) the gradient w.r.t. its volume, precharge and orifice is finite; both cases in one vmap."""
    seconds = 1.5
    opts = diffsusp.Options(duration_s=seconds, save_every=0, metrics_from_s=0.5)
    base = diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(1.0))
    names = ["accumulator__connected", "accumulator__volume_m3", "accumulator__precharge_Pa", "accumulator__orifice_m"]
    f = _objective(names, opts, _road(jax.random.PRNGKey(4), seconds, "C"), base)
    connected = jnp.array([0.0, 1.0])
    precharge = jnp.array([30 * BAR, 250 * BAR])
    v0, d0 = base.accumulator.volume_m3, base.accumulator.orifice_m
    both = jax.jit(jax.vmap(lambda c, p0: jax.value_and_grad(f, argnums=(1, 2, 3))(c, v0, p0, d0)))
    value, grads = both(connected, precharge)
    assert np.all(np.isfinite(np.asarray(value)))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_divergence_is_reported_without_nan():
    """RK4 with a 2 mm orifice at dt = 1e-3 diverges (the spec's measured fact): the state freezes, the
    outputs stay finite and check() names the time and the state."""
    seconds = 6.0
    opts = diffsusp.Options(duration_s=seconds, save_every=10, method="rk4", metrics_from_s=1.0)
    p = diffsusp.replace(diffsusp.default_params(), accumulator__orifice_m=jnp.asarray(2e-3))
    res = diffsusp.simulate(p, _road(jax.random.PRNGKey(0), seconds), opts)
    assert int(res.diverged_step) >= 0
    for tree in (res.metrics, res.trace):
        assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(tree))
    with pytest.raises(diffsusp.SimulationError, match=r"diverged at t = .* s: .* blew up"):
        diffsusp.check(res, opts)
    stable = diffsusp.simulate(p, _road(jax.random.PRNGKey(0), seconds), diffsusp.Options(duration_s=seconds))
    assert int(stable.diverged_step) == -1
    diffsusp.check(stable, opts)
    # In a native batch, each run freezes on its own: the same step and entry as alone, the stable one -1.
    roads = jax.vmap(lambda k: _road(k, seconds))(jnp.stack([jax.random.PRNGKey(0)] * 2))
    both = diffsusp.replace(p, accumulator__orifice_m=jnp.asarray([2e-3, 20e-3]))
    batch = diffsusp.simulate(both, roads, opts)
    assert list(np.asarray(batch.diverged_step)) == [int(res.diverged_step), -1]
    assert list(np.asarray(batch.diverged_entry)) == [int(res.diverged_entry), -1]
    size = np.abs((np.asarray(res.final_state) - np.asarray(batch.final_state[0])))
    assert np.max(size) < 1e-9 * np.max(np.abs(np.asarray(res.final_state)))
