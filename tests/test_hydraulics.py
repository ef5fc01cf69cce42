"""Hydraulics (seed Eqs. 7-20, docs/model.md section 4): gas law limits, Eq. 20, stops, branch constants."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.core import hydraulics as H
from diffsusp.core import integrate as I
from diffsusp.core import road as R
from diffsusp.units import BAR, LITRE, P_ATM


@pytest.fixture
def p():
    return diffsusp.default_params()


def _compress(acc, v1, v2, duration, n=2000):
    """Integrate the gas temperature ODE along a prescribed volume ramp v1 -> v2; returns p_abs(end)."""
    rate = (v2 - v1) / duration
    dt = duration / n

    def f(t, y):  # y = (V_g, T)
        vg, T = y[0], y[1]
        dT = (acc.wall_temperature_K - T) / acc.thermal_time_constant_s - (acc.gamma - 1.0) * T * rate / vg
        return jnp.stack([rate, dT])

    def step(y, k):
        return I.rosenbrock_step(f, k * dt, y, dt), None

    y, _ = jax.lax.scan(step, jnp.stack([v1, acc.wall_temperature_K]), jnp.arange(n))
    return H.gas_pressure_abs(y[0], y[1], acc)


@pytest.mark.parametrize("tau, exponent", [(1e-7, 1.0), (1e9, 1.4)])
def test_gas_law_limits(p, tau, exponent):
    """tau -> 0 gives p V = const (isothermal), tau -> inf gives p V^gamma = const (adiabatic)."""
    acc = diffsusp.replace(p, accumulator__thermal_time_constant_s=jnp.asarray(tau)).accumulator
    v1, v2 = acc.volume_m3, 0.3 * acc.volume_m3
    p1 = H.gas_pressure_abs(v1, acc.wall_temperature_K, acc)
    assert float(p1) == pytest.approx(30 * BAR + P_ATM, rel=1e-12)
    p2 = _compress(acc, v1, v2, 0.05)
    assert float(p2 / p1) == pytest.approx((1 / 0.3) ** exponent, rel=1e-4)


def test_eq20_stiffness_against_finite_difference(p):
    """Eq. 20 ``K = A^2 gamma p_abs / V_g`` equals A^2 |dp/dV| of the adiabatic (and isothermal) law."""
    A = H.piston_area(p.cylinder)
    v, p_abs = 0.2 * LITRE, 150 * BAR
    for gamma in (1.4, 1.0):
        law = lambda vv: p_abs * (v / vv) ** gamma  # noqa: E731
        h = 1e-6 * v
        fd = -(law(v + h) - law(v - h)) / (2 * h)
        assert float(H.gas_spring_stiffness(A, p_abs, v, gamma)) == pytest.approx(float(A**2 * fd), rel=1e-8)


def test_static_charge_is_isothermal(p):
    """V_g = V0 p0_abs / p_abs above the precharge, V0 (empty) below it."""
    acc = p.accumulator
    for p_bar in (100.0, 213.0, 300.0):
        vg = H.static_gas_volume(jnp.asarray(p_bar * BAR), acc)
        assert float(vg) == pytest.approx(float(acc.volume_m3 * (30 * BAR + P_ATM) / (p_bar * BAR + P_ATM)), rel=1e-9)
    vg = H.static_gas_volume(jnp.asarray(20 * BAR), acc)  # below the precharge: empty, port closed
    assert float(vg) == pytest.approx(float(acc.volume_m3), rel=2e-3)
    # and it is an exact equilibrium of the smooth stop: oil-side pressure equals the node pressure
    assert float(H.accumulator_pressure(vg, acc.wall_temperature_K, acc)) == pytest.approx(20 * BAR, rel=1e-9)


def test_branch_constants(p):
    """I = rho l / A_line, R = 128 mu l / (pi d^4), orifice drop rho Q|Q| / (2 Cd^2 A_d^2), by hand."""
    acc, oil = p.accumulator, p.oil
    assert float(H.line_inertance(acc, oil)) == pytest.approx(870 * 0.5 / (np.pi * 0.006**2), rel=1e-12)
    assert float(H.line_resistance(acc, oil)) == pytest.approx(128 * 0.04 * 0.5 / (np.pi * 0.012**4), rel=1e-12)
    Q = -1e-4
    expect = -870 * Q**2 / (2 * 0.7**2 * (np.pi * 0.002**2) ** 2)
    assert float(H.orifice_drop(jnp.asarray(Q), acc, oil)) == pytest.approx(expect, rel=1e-12)


def test_eq19_and_surge_closed_forms(p):
    """Eq. 19 as printed and the Joukowsky surge rho c v of the default oil."""
    v = H.shock_volume_L(60.0, 213.0, 233.0, 0.5, 0.001)
    assert float(v) == pytest.approx(0.004 * 60 * 233 * (0.0164 * 0.5 - 0.001) / 20.0, rel=1e-12)
    c = np.sqrt(1.2e9 / 870)
    assert float(H.wave_speed(p.oil)) == pytest.approx(c, rel=1e-12)
    assert float(H.joukowsky_surge(1.0, p.oil)) == pytest.approx(870 * c, rel=1e-12)


def _oil_history(params, seconds=8.0):
    opts = diffsusp.Options(duration_s=seconds, save_every=1)
    speed = 10 / 3.6
    wheel = R.iso8608_road(jax.random.PRNGKey(3), "C", length_m=R.road_length_m(seconds, speed), speed_mps=speed)
    res = diffsusp.simulate(params, wheel, opts)
    assert int(res.diverged_step) == -1
    return np.asarray(res.trace["accumulator_oil_L"]) * LITRE, np.asarray(res.trace["pressure_bar"])


def test_empty_stop_holds(p):
    """Precharge above the working pressure (250 bar vs 213 bar): the accumulator is empty at rest and its
    oil volume overshoots below 0 by less than 1% of V0 while the node pressure swings down to < 200 bar
    on a class C road (peaks above 250 bar do fill it for a moment, which is physical)."""
    params = diffsusp.replace(p, accumulator__precharge_Pa=jnp.asarray(250 * BAR))
    oil, pressure = _oil_history(params)
    v0 = float(params.accumulator.volume_m3)
    assert pressure.min() < 200.0  # the stop is really loaded
    assert oil.min() > -0.01 * v0
    assert oil.min() < -1e-4 * v0  # and it did press against it


def test_full_stop_holds(p):
    """A 5 bar precharge at 213 bar would squeeze the gas below min_gas_fraction: the full stop holds
    the oil volume within 1% of V0 above V0 (1 - min_gas_fraction)."""
    params = diffsusp.replace(p, accumulator__precharge_Pa=jnp.asarray(5 * BAR))
    oil, pressure = _oil_history(params)
    v0 = float(params.accumulator.volume_m3)
    full = v0 * (1 - float(params.accumulator.min_gas_fraction))
    assert pressure.max() > 225.0
    assert oil.max() < full + 0.01 * v0


def test_stops_softplus_difference_matches_two_softplus():
    """The stops' one-logarithm form equals softplus(a) - softplus(b) (float64 logaddexp) to 1e-13 of the
    larger term, and its derivatives are the sigmoids, also at exactly 0 (an empty accumulator at rest
    sits there), to second order."""
    a = np.concatenate([np.linspace(-60.0, 60.0, 1201), [0.0, -0.0, 1e-300, -1e-300]])
    f = H._softplus_difference

    @jax.jit  # the values and derivatives in one program, b an argument (as in a run)
    def values_and_derivatives(a, b):
        grads = (jax.grad(f), jax.grad(f, 1), jax.grad(jax.grad(f)))
        return (f(a, b),) + tuple(jax.vmap(g, in_axes=(0, None))(a, b) for g in grads)

    for b in [-50.0, -3.0, 0.0, 1.5, 40.0]:
        want = np.logaddexp(a, 0.0) - np.logaddexp(b, 0.0)
        got, da, db, d2a = (np.asarray(v) for v in values_and_derivatives(jnp.asarray(a), jnp.asarray(b)))
        np.testing.assert_array_less(np.abs(got - want), 1e-13 * np.maximum(np.logaddexp(a, 0.0), np.logaddexp(b, 0.0)))
        sig_a, sig_b = 1.0 / (1.0 + np.exp(-a)), 1.0 / (1.0 + np.exp(-b))
        np.testing.assert_allclose(np.asarray(da), sig_a, rtol=1e-14, atol=1e-300)
        np.testing.assert_allclose(np.asarray(db), -sig_b, rtol=1e-14, atol=0)
        np.testing.assert_allclose(np.asarray(d2a), sig_a * (1.0 - sig_a), rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_stops_far_from_their_corners_skip_the_exponentials_exactly(dtype):
    """A whole array of stop arguments beyond the underflow of exp(-|x|) takes the branch without
    exponentials (max(a, 0) - max(b, 0), step-function derivatives); it gives what float64 logaddexp
    gives, and the far entries of an array that also holds a near one (the smooth branch) read the same.
    Whole arrays 5-600 widths out (float32: 5-80) still take the smooth branch (a threshold below that fails)."""
    rng = np.random.default_rng(5)
    far = np.concatenate([-np.geomspace(800.0, 1e5, 50), np.geomspace(800.0, 1e5, 50)]).astype(dtype)
    a, b = rng.permutation(far), rng.permutation(far)
    fn = jax.jit(H._softplus_difference)
    got = np.asarray(fn(jnp.asarray(a), jnp.asarray(b)))
    want = np.logaddexp(a.astype(np.float64), 0.0) - np.logaddexp(b.astype(np.float64), 0.0)
    tol = 1e-15 if dtype == np.float64 else 1e-6
    np.testing.assert_allclose(got, want, rtol=tol, atol=0)
    with_near = np.asarray(fn(jnp.asarray(np.append(a, dtype(0.5))), jnp.asarray(np.append(b, dtype(-2.0)))))
    np.testing.assert_array_equal(with_near[:-1], got)
    # Derivatives (forward mode on the whole array, unbatched: the same branch): the steps.
    da = jax.jvp(lambda x: fn(x, jnp.asarray(b)), (jnp.asarray(a),), (jnp.ones_like(jnp.asarray(a)),))[1]
    db = jax.jvp(lambda x: fn(jnp.asarray(a), x), (jnp.asarray(b),), (jnp.ones_like(jnp.asarray(b)),))[1]
    np.testing.assert_array_equal(np.asarray(da), (a > 0).astype(dtype))
    np.testing.assert_array_equal(np.asarray(db), -(b > 0).astype(dtype))
    grad = jax.grad(lambda x: jnp.sum(fn(x, jnp.asarray(b))))(jnp.asarray(a))
    np.testing.assert_array_equal(np.asarray(grad), (a > 0).astype(dtype))
    # Arrays all at one distance d from the corners, unbatched (one branch for the whole array): up to
    # where exp(-d) underflows, the smooth values and their sigmoid derivatives (a threshold set too low
    # would give 0 for sigmoid(-d) = 1e-261 at d = 600).
    # float32: up to 80 (sigmoid(-80) = 1.8e-35, a normal float32).
    distances, rtol = ([5.0, 30.0, 100.0, 300.0, 600.0], 1e-13) if dtype == np.float64 else ([5.0, 30.0, 80.0], 1e-6)
    for d in distances:
        xa = np.tile([d, -d], 8).astype(dtype)
        xb = -xa
        got = np.asarray(fn(jnp.asarray(xa), jnp.asarray(xb)))
        want = np.logaddexp(xa.astype(np.float64), 0.0) - np.logaddexp(xb.astype(np.float64), 0.0)
        np.testing.assert_array_less(np.abs(got - want), rtol * d)
        da = jax.jvp(lambda x: fn(x, jnp.asarray(xb)), (jnp.asarray(xa),), (jnp.ones_like(jnp.asarray(xa)),))[1]
        sig = 1.0 / (1.0 + np.exp(-xa.astype(np.float64)))
        np.testing.assert_allclose(np.asarray(da), sig, rtol=10 * rtol * (dtype == np.float32) + 1e-14, atol=1e-300)


@pytest.mark.parametrize("open_", [1.0, 0.0, 0.4])
def test_branch_jacobian_equals_forward_mode(p, open_):
    """The written-out branch Jacobian equals jax.jacfwd of branch_rates, over flows of both signs and 0,
    gas volumes inside and past both stops, and temperatures, for an open, a closed and a half-open valve."""
    acc, oil = p.accumulator, p.oil
    rng = np.random.default_rng(3)
    n, v0 = 300, float(acc.volume_m3)
    pn = rng.uniform(0.0, 400 * BAR, n)
    q = rng.normal(0.0, 2e-3, n)
    q[:5] = 0.0
    vg = rng.uniform(-0.02, 1.03, n) * v0
    vg[5:10], vg[10:15] = v0, acc.min_gas_fraction * v0
    temp = rng.uniform(250.0, 400.0, n)

    def both(*x):
        exact = jax.jacfwd(lambda z: jnp.stack(H.branch_rates(*z, open_, acc, oil)))(jnp.stack(x))
        rows = H.branch_jacobian(*x, open_, acc, oil)
        return exact, jnp.stack([jnp.stack([jnp.zeros(()) if e is None else jnp.broadcast_to(e, ()) for e in row])
                                 for row in rows])

    # None: zero by the branch's structure (read from the shapes alone; the values in one compiled program)
    rows = jax.eval_shape(lambda *x: H.branch_jacobian(*x, open_, acc, oil), pn[0], q[0], vg[0], temp[0])
    zeros = np.array([[e is None for e in row] for row in rows])
    assert zeros.sum() == 4  # dV_g/dt on p, V_g and T; dT/dt on p; and none else
    exact, written = (np.asarray(a) for a in jax.jit(jax.vmap(both))(pn, q, vg, temp))
    assert np.all(exact[:, zeros] == 0.0)
    # Entries relative to themselves, with a floor at 1e-12 of the largest of each column.
    floor = 1e-12 * np.max(np.abs(exact), axis=(0, 1))
    np.testing.assert_array_less(np.abs(written - exact), 1e-12 * np.abs(exact) + floor + 1e-300)


@pytest.mark.slow  # 17 s: the branch Jacobian's test stays in the fast suite; `make test-all` runs it
def test_hydraulic_jacobian_pieces_are_the_rates_derivatives_in_si_and_scaled_units(p):
    """The W-matrix's pieces (``model.hydraulic_jacobian``) against ``jax.jacfwd`` of the full right-hand side
    (``model.frame``) at a state off rest, in SI units (``scaled=False``, what ROS34PW2's float64 stages use)
    and scaled by ``model.state_scale`` (d(rate_i / s_i) / d(x_j / s_j)), what the float32 stages use."""
    from diffsusp.core import model
    from diffsusp.core.params import Options

    opts = Options()
    lay = model.layout(opts)
    x0 = model.static_state(p, opts)
    x = x0.at[lay.pressure].add(2.0 * BAR).at[lay.flow].set(jnp.array([1e-4, -5e-5, 2e-4, -1e-4]))
    x = x.at[lay.gas_volume].multiply(0.99).at[lay.temperature].add(3.0)
    t = jnp.asarray(0.3)
    J = np.asarray(jax.jacfwd(lambda xx: model.frame(t, xx, p, R.flat_road(), opts).rates)(x))
    s = np.asarray(model.state_scale(lay))
    idx = np.arange(lay.size)
    leaf = np.stack([idx[lay.flow], idx[lay.gas_volume], idx[lay.temperature]])  # (3, 4): entry i of corner c
    hub = idx[lay.pressure][np.asarray(opts.corner_group)]  # the node of corner c
    si = model.hydraulic_jacobian(t, x, p, opts, scaled=False)
    scaled = model.hydraulic_jacobian(t, x, p, opts)

    def check(si_entry, scaled_entry, exact, ratio):
        if si_entry is None:  # a structural zero, skipped by the solver: zero in the full Jacobian too
            assert scaled_entry is None and np.all(exact == 0.0)
            return
        np.testing.assert_allclose(si_entry, exact, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(scaled_entry, exact * ratio, rtol=1e-12, atol=1e-300)

    for i in range(3):
        check(si[1][i], scaled[1][i], J[leaf[i], hub], s[hub] / s[leaf[i]])
        check(si[2][i], scaled[2][i], J[hub, leaf[i]], s[leaf[i]] / s[hub])
        for j in range(3):
            check(si[0][i][j], scaled[0][i][j], J[leaf[i], leaf[j]], s[leaf[j]] / s[leaf[i]])
