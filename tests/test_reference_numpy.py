"""The independent NumPy right-hand side (diffsusp.reference_numpy) against the JAX one (diffsusp.model).

The NumPy version is written from the model specification, not from the JAX code: equal rates at random
states (near rest and far from it, on a road, during the impact, with the valve closed, with an empty
accumulator against its stop, 3- and 4-point groupings) check both implementations of the equations.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp import model, road
from diffsusp import reference_numpy as RN

SPEED = 10 / 3.6
RTOL = 1e-10
N_TIMES = 30  # states per case (one batch: one compilation per grouping)


def _params(**changes):
    return diffsusp.replace(diffsusp.default_params(), **{k: jnp.asarray(v, dtype=float) for k, v in changes.items()})


@functools.lru_cache(maxsize=None)
def _wheel():
    return road.iso8608_road(jax.random.PRNGKey(7), "B", length_m=road.road_length_m(20.0, SPEED), speed_mps=SPEED)


@functools.lru_cache(maxsize=None)
def _jax_rates(opts):
    """Jitted, vmapped over (t, x): the SI rates of model.frame and the scaled rates of model.scaled_rhs."""

    def both(t, x, y, p, w):
        f, _ = model.scaled_rhs(p, w, opts)
        return model.frame(t, x, p, w, opts).rates, f(t, y)

    return jax.jit(jax.vmap(both, in_axes=(0, 0, 0, None, None)))


CASES = {
    "default": ({}, diffsusp.THREE_POINT),
    "4-point, valve closed 3-8 s, smooth impact": (
        {"accumulator__isolated_from_s": 3.0, "accumulator__isolated_until_s": 8.0, "impact__rise_s": 0.02,
         "impact__lateral_m": 0.4, "impact__longitudinal_m": -1.0}, diffsusp.FOUR_POINT),
    "empty accumulator (precharge above the working pressure), 2 mm orifice": (
        {"accumulator__precharge_Pa": 250e5, "accumulator__orifice_m": 2e-3, "accumulator__volume_m3": 1.5e-3},
        ((0, 2), (1, 3))),
}


def _assert_close(a, b, what):
    err = np.abs(np.asarray(a) - np.asarray(b))
    bad = err > RTOL * np.abs(np.asarray(b))
    assert not bad.any(), f"{what}: entries {np.flatnonzero(bad)} differ, rel {np.max(err / np.abs(b))}"


@pytest.mark.parametrize("case", list(CASES))
def test_static_state_matches(case):
    changes, groups = CASES[case]
    p, opts = _params(**changes), diffsusp.Options(groups=groups)
    c = RN.Constants(p, groups)
    _assert_close(c.static_state(), model.static_state(p, opts), "static state")
    assert c.static_pressure == pytest.approx(float(model.static_pressure(p)), rel=1e-13)


@pytest.mark.parametrize("case", list(CASES))
def test_rates_match_at_random_states_on_a_road(case):
    """States at O(1) scaled units from rest (mm, mrad, cm/s, bar, L/s, K) and at 30 times that, with gas
    volumes within +-50 % of rest (the empty case then presses the diaphragm against its stop), at random
    times on a road and at the edges of the impact and of the valve's isolation window."""
    changes, groups = CASES[case]
    p, opts, wheel = _params(**changes), diffsusp.Options(groups=groups), _wheel()
    f = RN.ScaledRHS(p, wheel, groups)
    rng = np.random.default_rng(sum(map(ord, case)))
    times = np.concatenate([rng.uniform(0.0, 20.0, N_TIMES - 6), [0.0, 3.0, 8.0, 10.0, 10.01, 10.1]])
    spread = np.where(np.arange(times.size) % 2 == 0, 1.0, 30.0)
    ys = spread[:, None] * rng.normal(size=(times.size, f.size))
    gas = slice(18 + len(groups), 22 + len(groups))
    ys[:, gas] = f.ref[gas] * rng.uniform(-0.5, 0.5, (times.size, 4)) / f.scale_[gas]
    xs = np.stack([f.to_si(y) for y in ys])
    si, scaled = _jax_rates(opts)(jnp.asarray(times), jnp.asarray(xs), jnp.asarray(ys), p, wheel)
    for k, t in enumerate(times):
        _assert_close(RN.rates(t, xs[k], f.constants, f.road), si[k], f"SI rates at t = {t:.3f} s")
        _assert_close(f(t, ys[k]), scaled[k], f"scaled rates at t = {t:.3f} s")


def test_road_evaluation_matches():
    wheel = _wheel()
    r = RN.Road(wheel)
    times = np.linspace(-1.0, 25.0, 97)
    yjs, ydjs = jax.jit(jax.vmap(lambda t: road.evaluate(wheel, t, 5.0)))(jnp.asarray(times))
    for t, yj, ydj in zip(times, yjs, ydjs):
        y, yd = r(t, 5.0)
        np.testing.assert_allclose(y, yj, rtol=1e-12, atol=1e-13)  # m, on a road of ~1e-2 m
        np.testing.assert_allclose(yd, ydj, rtol=1e-12, atol=1e-13)
    assert np.max(np.abs(r(10.0, 5.0)[0])) > 1e-4  # the road is not flat there


def test_a_wrong_constant_is_detected():
    """The comparison has teeth: a 1e-8 change of one parameter shows up in the rates."""
    p = _params()
    wheel = _wheel()
    f = RN.ScaledRHS(_params(oil__bulk_modulus_Pa=1.2e9 * (1 + 1e-8)), wheel, diffsusp.THREE_POINT)
    ys = np.random.default_rng(1).normal(size=(N_TIMES, f.size))
    xs = np.stack([f.to_si(y) for y in ys])
    b = np.asarray(_jax_rates(diffsusp.Options())(jnp.asarray(np.full(N_TIMES, 3.0)), jnp.asarray(xs), jnp.asarray(ys), p, wheel)[0])
    a = RN.rates(3.0, xs[0], f.constants, f.road)
    assert np.max(np.abs(a - b[0]) / np.abs(b[0])) > 10 * RTOL
