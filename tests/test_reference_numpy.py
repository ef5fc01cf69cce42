"""The independent NumPy right-hand side (diffsusp.reference_numpy) against the JAX one (diffsusp.model).

The NumPy version is written from the model specification, not from the JAX code: equal rates at random
states (near rest and far from it, on a road, during the impact, with the valve closed, with an empty
accumulator against its stop, 3- and 4-point groupings, two and six axle lines with the centre of gravity
off centre, per-group accumulators, explicit wheel histories, links) check both implementations of the equations.
Closed forms check the NumPy load split and links on their own.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.core import model, road
from diffsusp.core import params as P
from diffsusp.core import reference_numpy as RN

SPEED = 10 / 3.6
RTOL = 1e-10
N_TIMES = 30  # states per case (one batch: one compilation per case)
SIX_LINES = {"vehicle__axle_x_m": np.linspace(3.75, -3.75, 6), "vehicle__track_m": 1.8,
             "vehicle__cg_x_m": 0.4, "vehicle__cg_y_m": -0.1}


def _params(**changes):
    return diffsusp.replace(diffsusp.default_params(), **{k: jnp.asarray(v, dtype=float) for k, v in changes.items()})


@functools.lru_cache(maxsize=None)
def _wheel():
    return road.iso8608_road(jax.random.PRNGKey(7), "B", length_m=road.road_length_m(20.0, SPEED), speed_mps=SPEED)


@functools.lru_cache(maxsize=None)
def _history(n):
    """Explicit C1 (Hermite) histories for n cylinders over 0-20 s: a different bump and sine on each row."""
    t = np.arange(0.0, 20.0 + 1e-9, 0.01)
    k = np.arange(n)[:, None]
    y = 0.02 * np.sin(2 * np.pi * (0.5 + 0.1 * k) * t + k) + 0.03 * np.exp(-((t - 4.0 - 0.3 * k) / 0.2) ** 2)
    yd = (0.02 * 2 * np.pi * (0.5 + 0.1 * k) * np.cos(2 * np.pi * (0.5 + 0.1 * k) * t + k)
          - 0.03 * 2 * (t - 4.0 - 0.3 * k) / 0.04 * np.exp(-((t - 4.0 - 0.3 * k) / 0.2) ** 2))
    return road.corner_history(y, 0.01, yd)


@functools.lru_cache(maxsize=None)
def _jax_rates(opts):
    """Jitted, vmapped over (t, x): the SI rates of model.frame and the scaled rates of model.scaled_rhs."""

    def both(t, x, y, p, w):
        f, _ = model.scaled_rhs(p, w, opts)
        return model.frame(t, x, p, w, opts).rates, f(t, y)

    return jax.jit(jax.vmap(both, in_axes=(0, 0, 0, None, None)))


# An event of 3 + 5 s raising 30 mm, one lowering it again, and the levelling loop on (docs/model.md section 11).
SUPPLY = {"operation__event_start_s": [3.0, 10.0], "operation__event_height_m": [0.03, -0.03],
          "operation__event_rate_mps": [0.01, 0.01], "operation__k_p_per_s": 1.0 / 3.0, "operation__k_i_per_s2": 1 / 27}

# name: (parameter changes, groups, links, wheel input); parameters of the supply circuit turn it on
CASES = {
    "default": ({}, P.THREE_POINT, False, "road"),
    "4-point, valve closed 3-8 s, smooth off-centre impact": (
        {"accumulator__isolated_from_s": 3.0, "accumulator__isolated_until_s": 8.0, "impact__rise_s": 0.02,
         "impact__lateral_m": 0.4, "impact__longitudinal_m": -1.0}, P.FOUR_POINT, False, "road"),
    "empty accumulator (precharge above the working pressure), 2 mm orifice, left side one group": (
        {"accumulator__precharge_Pa": 250e5, "accumulator__orifice_m": 2e-3, "accumulator__volume_m3": 1.5e-3},
        ((0, 2), (1,), (3,)), False, "road"),
    "6 lines, 3-point, CG off centre, per-group volumes, impact off centre": (
        {**SIX_LINES, "accumulator__volume_m3": [0.75e-3, 1.0e-3, 0.5e-3], "impact__lateral_m": -0.5,
         "impact__longitudinal_m": 2.0, "impact__rise_s": 0.05}, P.three_point(6), False, "road"),
    "6 lines, 4-point, per-group volumes and precharges, valve closed 3-8 s": (
        {**SIX_LINES, "accumulator__volume_m3": [0.75e-3, 1.0e-3, 0.5e-3, 1.5e-3],
         "accumulator__precharge_Pa": [30e5, 25e5, 40e5, 20e5], "accumulator__isolated_from_s": 3.0,
         "accumulator__isolated_until_s": 8.0}, P.four_point(6), False, "road"),
    "6 lines, 3-point, explicit histories per cylinder": (SIX_LINES, P.three_point(6), False, "history"),
    "links, default vehicle": ({}, P.THREE_POINT, True, "road"),
    "links, 6 lines, 4-point, per-group volumes, valve closed 3-8 s, off-centre impact": (
        {**SIX_LINES, "accumulator__volume_m3": [0.75e-3, 1.0e-3, 0.5e-3, 1.5e-3], "accumulator__isolated_from_s": 3.0,
         "accumulator__isolated_until_s": 8.0, "impact__lateral_m": 0.3, "impact__longitudinal_m": -1.5},
        P.four_point(6), True, "road"),
    "route, 6 lines, CG 2 m high: a ramp and a cambered left bend, slowing": (
        {**SIX_LINES, "vehicle__cg_z_m": 2.0}, P.three_point(6), False, "route"),
    "route, default vehicle, CG 1.5 m high, 4-point: braking to a stop on a right bend": (
        {"vehicle__cg_z_m": 1.5, "vehicle__cg_y_m": 0.1}, P.FOUR_POINT, False, "route-stop"),
    # the supply circuit (docs/model.md section 11): its rates at random states, which exercise every clip
    "supply, levelling on, an isolated lift at 3-8 s and a lowering at 10-15 s": (
        {**SUPPLY, "operation__isolate": 1.0, "operation__compensate": 0.0},
        P.THREE_POINT, False, "road"),
    "supply, links, 6 lines, 4-point, compensated, a small pump (flow sharing), relief at 250 bar": (
        {**SIX_LINES, **SUPPLY, "operation__pump_flow_m3s": 0.5e-3, "operation__relief_Pa": 250e5},
        P.four_point(6), True, "road"),
}
ROUTES = {  # (lengths, grades, cross-slopes, curvatures, end speeds, transition), docs/model.md section 10
    "route": ([12.0, 15.0, 40.0], [0.0, 0.08, 0.03], [0.0, 0.02, -0.03], [0.0, 1 / 40.0, 1 / 25.0],
              [SPEED, 0.8 * SPEED, 0.5 * SPEED], 6.0),
    "route-stop": ([20.0, 10.0], [0.0, -0.05], [0.01, 0.04], [0.0, -1 / 30.0], [SPEED, 0.0], 20.0),
}


@functools.lru_cache(maxsize=None)
def _route_wheel(name):
    """The ISO 8608 road of the cases with a route of ROUTES on top (its ground and its motion)."""
    from diffsusp.core import route as RT

    lengths, grades, cross, kappa, speeds, transition = ROUTES[name]
    return dataclasses.replace(_wheel(), route=RT.make(lengths, grades, cross, kappa, speeds, SPEED, transition))


def _case(case):
    changes, groups, links, wheel = CASES[case]
    p = _params(**changes)
    opts = diffsusp.Options(groups=groups, links=links, operation=any(k.startswith("operation__") for k in changes))
    if wheel.startswith("route"):
        return p, opts, groups, links, _route_wheel(wheel)
    return p, opts, groups, links, _wheel() if wheel == "road" else _history(2 * len(np.atleast_1d(
        np.asarray(p.vehicle.axle_x_m))))


def _assert_close(a, b, what):
    err = np.abs(np.asarray(a) - np.asarray(b))
    # An absolute floor far below any physical rate: a relief valve's softplus far below its set pressure is a
    # subnormal in one implementation and 0 in the other.
    bad = err > RTOL * np.abs(np.asarray(b)) + 1e-290
    assert not bad.any(), f"{what}: entries {np.flatnonzero(bad)} differ, rel {np.max(err / np.abs(b))}"


@pytest.mark.parametrize("case", list(CASES))
def test_static_state_matches(case):
    p, opts, groups, links, _ = _case(case)
    c = RN.Constants(p, groups, links, opts.operation)
    _assert_close(c.static_state(), model.static_state(p, opts), "static state")


@pytest.mark.parametrize("case", list(CASES))
def test_rates_match_at_random_states_on_a_road(case):
    """States at O(1) scaled units from rest (mm, mrad, cm/s, bar, L/s, K) and at 30 times that, with gas
    volumes within +-50 % of rest (the empty case then presses the diaphragm against its stop), at random
    times on a road and at the edges of the impact and of the valve's isolation window."""
    p, opts, groups, links, wheel = _case(case)
    f = RN.ScaledRHS(p, wheel, groups, links, opts.operation)
    rng = np.random.default_rng(sum(map(ord, case)))
    times = np.concatenate([rng.uniform(0.0, 20.0, N_TIMES - 6), [0.0, 3.0, 8.0, 10.0, 10.01, 10.1]])
    spread = np.where(np.arange(times.size) % 2 == 0, 1.0, 30.0)
    ys = spread[:, None] * rng.normal(size=(times.size, f.size))
    gas = f.constants.slices()["vg"]
    ys[:, gas] = f.ref[gas] * rng.uniform(-0.5, 0.5, (times.size, f.constants.n_cylinders)) / f.scale_[gas]
    xs = np.stack([f.to_si(y) for y in ys])
    si, scaled = _jax_rates(opts)(jnp.asarray(times), jnp.asarray(xs), jnp.asarray(ys), p, wheel)
    for k, t in enumerate(times):
        _assert_close(RN.rates(t, xs[k], f.constants, f.road), si[k], f"SI rates at t = {t:.3f} s")
        _assert_close(f(t, ys[k]), scaled[k], f"scaled rates at t = {t:.3f} s")


@pytest.mark.parametrize("case", list(CASES))
def test_rest_is_an_equilibrium(case):
    """Every rate of the NumPy model vanishes at its static state on flat ground before the impact: the load
    split, the static pressures, the tyre deflections and the accumulators' charge agree with each other."""
    p, opts, groups, links, _ = _case(case)
    f = RN.ScaledRHS(p, road.flat_road(), groups, links, opts.operation)
    np.testing.assert_allclose(f(1.0, np.zeros(f.size)), 0.0, atol=1e-9)


def test_load_split_closed_forms():
    """Four single-cylinder groups at the corners (+-L, +-W) carry ``Mg/4 (1 + cg_x x_i / L^2 + cg_y y_i / W^2)``
    (the minimum of sum G^2 under the three equilibrium equations); three groups are the unique solution of
    the equilibrium equations; two groups, collinear centres and a CG outside the support are refused."""
    x, y = RN.cylinder_positions([2.5, -2.5], 2.4)
    W = 68_000.0 * RN.GRAVITY
    for cgx, cgy in [(0.0, 0.0), (0.4, -0.1), (-1.0, 0.5)]:
        G = RN.load_split(x, y, cgx, cgy, P.FOUR_POINT, W)
        np.testing.assert_allclose(G, W / 4 * (1 + cgx * x / 2.5**2 + cgy * y / 1.2**2), rtol=1e-13)
        G3 = RN.load_split(x, y, cgx, cgy, P.THREE_POINT, W)
        Gi = G3[[0, 0, 1, 2]]
        np.testing.assert_allclose([Gi.sum(), ((y - cgy) * Gi).sum(), ((x - cgx) * Gi).sum()], [W, 0.0, 0.0],
                                   atol=1e-9 * W)
    np.testing.assert_allclose(RN.load_split(x, y, 0.0, 0.0, P.THREE_POINT, W), W / 4, rtol=1e-13)
    with pytest.raises(ValueError, match="at least 3"):
        RN.load_split(x, y, 0.0, 0.0, ((0, 2), (1, 3)), W)
    x6, y6 = RN.cylinder_positions(np.linspace(3.75, -3.75, 6), 1.8)
    with pytest.raises(ValueError, match="collinear"):  # three groups of two whole lines: no support in roll
        RN.load_split(x6, y6, 0.0, 0.0, ((0, 1, 2, 3), (4, 5, 6, 7), (8, 9, 10, 11)), W)
    with pytest.raises(ValueError, match="outside"):
        RN.load_split(x, y, 0.0, 1.0, P.THREE_POINT, W)


def test_link_natural_frequency():
    """Without friction a link between its cylinder's chamber and a one-cylinder manifold rings at
    ``omega^2 = K / I_l (1 / V_cyl + 1 / V_m)``: the (p_cyl, q, p_manifold) block of the NumPy Jacobian."""
    p = _params(oil__viscosity_Pa_s=0.0)
    c = RN.Constants(p, P.FOUR_POINT, links=True)
    x0, sl = c.static_state(), c.slices()
    idx = [sl["p_cyl"].start, sl["q"].start, sl["p"].start]
    steps = [1e3, 1e-5, 1e3]  # Pa, m^3/s, Pa: the block is linear in these entries
    flat = RN.Road(road.flat_road(), c.axle_x)
    J = np.zeros((3, 3))
    for k, (i, h) in enumerate(zip(idx, steps)):
        dx = np.zeros_like(x0)
        dx[i] = h
        J[:, k] = ((RN.rates(1.0, x0 + dx, c, flat) - RN.rates(1.0, x0 - dx, c, flat)) / (2 * h))[idx]
    K, lk, cyl = c.oil["bulk_modulus_Pa"], p.link, p.cylinder
    inertance = c.oil["density_kg_m3"] * float(lk.length_m) / (np.pi * float(lk.bore_m) ** 2 / 4)
    v_cyl = float(cyl.dead_volume_m3) + c.area * float(cyl.oil_column_m)
    omega = np.sqrt(K / inertance * (1 / v_cyl + 1 / float(lk.manifold_volume_m3)))
    np.testing.assert_allclose(np.sort(np.abs(np.linalg.eigvals(J).imag)), [0.0, omega, omega], rtol=1e-8, atol=1e-6)


def test_road_evaluation_matches():
    wheel = _wheel()
    axle_x = np.linspace(3.75, -3.75, 6)
    r = RN.Road(wheel, axle_x)
    np.testing.assert_allclose(r.lag, np.repeat(3.75 - axle_x, 2))
    times = np.linspace(-1.0, 25.0, 97)
    lag = jnp.asarray(r.lag)
    yjs, ydjs = jax.jit(jax.vmap(lambda t: road.evaluate(wheel, t, lag)))(jnp.asarray(times))
    for t, yj, ydj in zip(times, yjs, ydjs):
        y, yd = r(t)
        np.testing.assert_allclose(y, yj, rtol=1e-12, atol=1e-13)  # m, on a road of ~1e-2 m
        np.testing.assert_allclose(yd, ydj, rtol=1e-12, atol=1e-13)
    assert np.max(np.abs(r(10.0)[0])) > 1e-4  # the road is not flat there
    # Line k + 1 reads at time t what the front line read at t - (x_1 - x_k+1) / v.
    np.testing.assert_allclose(r(10.0)[0][10:], r(10.0 - 7.5 / SPEED)[0][:2], rtol=1e-12)


def test_a_wrong_constant_is_detected():
    """The comparison has teeth: a 1e-8 change of one parameter shows up in the rates."""
    p = _params()
    wheel = _wheel()
    f = RN.ScaledRHS(_params(oil__bulk_modulus_Pa=1.2e9 * (1 + 1e-8)), wheel, P.THREE_POINT)
    ys = np.random.default_rng(1).normal(size=(N_TIMES, f.size))
    xs = np.stack([f.to_si(y) for y in ys])
    b = np.asarray(_jax_rates(diffsusp.Options())(jnp.asarray(np.full(N_TIMES, 3.0)), jnp.asarray(xs), jnp.asarray(ys), p, wheel)[0])
    a = RN.rates(3.0, xs[0], f.constants, f.road)
    assert np.max(np.abs(a - b[0]) / np.abs(b[0])) > 10 * RTOL
