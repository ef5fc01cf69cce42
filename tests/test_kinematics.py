"""Linkage kinematics (seed Eqs. 1-6): static point, dx/du = -L1/L2, virtual work."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.core import kinematics as K
from diffsusp import units as U


@pytest.fixture
def link():
    return diffsusp.default_params().linkage


def test_static_point_matches_the_seed(link):
    """Seed: G = 17 t x 9.81 = 166.77 kN gives F = 382.5 kN and, with a 151.2 mm bore, 21.3 MPa."""
    F = K.static_cylinder_force(17 * U.TONNE * U.GRAVITY, link)
    assert float(F) / 1e3 == pytest.approx(382.5, abs=0.05)
    p = diffsusp.static_pressure(diffsusp.default_params())[0]
    assert float(p) / U.BAR == pytest.approx(213.0, abs=0.05)
    # Independent of the package: the triangle by hand.
    a, j = np.radians(75.0), np.radians(60.5)
    ac = np.sqrt(0.7**2 + 0.3**2 - 2 * 0.7 * 0.3 * np.cos(a))
    L1, L2 = 0.7 * 0.3 * np.sin(a) / ac, 0.7 * np.cos(a - j)
    assert float(F) == pytest.approx(166770.0 * L2 / L1, rel=1e-12)
    assert float(p) == pytest.approx(166770.0 * L2 / L1 / (np.pi * 0.1512**2 / 4), rel=1e-12)


@pytest.mark.parametrize("u", [-0.08, -0.02, 0.0, 0.03, 0.1])
def test_stroke_rate_is_minus_lever_ratio(link, u):
    """dx/du by automatic differentiation of x(u) equals -L1/L2 (Eq. 2 from virtual work)."""
    dxdu = jax.grad(lambda uu: K.stroke(uu, link))(jnp.asarray(u))
    _, ratio = K.stroke_and_ratio(jnp.asarray(u), link)
    assert float(dxdu) == pytest.approx(-float(ratio), rel=1e-12)


def test_virtual_work(link):
    """F dx = -G du along a finite move (the cylinder force F, the wheel load G = F L1/L2): work balances."""
    us = jnp.linspace(-0.05, 0.05, 2001)
    x, ratio = K.stroke_and_ratio(us, link)
    F = 382.5e3
    G = F * ratio  # wheel load carried by a constant cylinder force
    work_cylinder = -F * (x[-1] - x[0])  # work done on the oil as the wheel rises
    work_wheel = jnp.trapezoid(G, us)
    assert float(work_cylinder) == pytest.approx(float(work_wheel), rel=1e-6)


def test_mounting_offset_enters_eqs_1_3_4_alike(link):
    """With b = a - a' the geometry equals that of mounting angle a' (one angle at B in Eqs. 1, 3, 4)."""
    b = 5 * U.DEG
    shifted = diffsusp.replace(diffsusp.default_params(), linkage__b_rad=b).linkage
    c = jnp.asarray(0.02)
    ref = diffsusp.replace(diffsusp.default_params(), linkage__a_rad=link.a_rad - b).linkage
    assert float(K.cylinder_length(c, shifted)) == pytest.approx(float(K.cylinder_length(c, ref)), rel=1e-14)
    assert float(K.lever_arms(c, shifted)[0]) == pytest.approx(float(K.lever_arms(c, ref)[0]), rel=1e-14)


@pytest.mark.parametrize("b_deg", [0.0, 7.0])
def test_stroke_and_ratio_equal_the_direct_formulas(link, b_deg):
    """The angle-sum form of stroke_and_ratio equals Eqs. 1-5 through arcsin, cos and sin to rounding."""
    link = diffsusp.replace(diffsusp.default_params(), linkage__b_rad=b_deg * U.DEG).linkage
    us = jnp.linspace(-0.15, 0.15, 301)
    c = K.arm_rotation(us, link)
    L1, L2 = K.lever_arms(c, link)
    x_direct = K.cylinder_length(c, link) - K.cylinder_length(jnp.zeros_like(c), link)
    x, ratio = K.stroke_and_ratio(us, link)
    np.testing.assert_allclose(x, x_direct, rtol=1e-11, atol=1e-15)
    np.testing.assert_allclose(ratio, L1 / L2, rtol=1e-13)


def _direct(u, link):
    """x(u) and L1/L2 by Eqs. 1-5 through arcsin, cos and sin (no custom derivative)."""
    c = K.arm_rotation(u, link)
    L1, L2 = K.lever_arms(c, link)
    return K.cylinder_length(c, link) - K.cylinder_length(jnp.zeros_like(c), link), L1 / L2


@pytest.mark.parametrize("b_deg", [0.0, 7.0])
def test_stroke_and_ratio_derivatives_equal_those_of_the_direct_formulas(link, b_deg):
    """The custom derivative of stroke_and_ratio (dx = -ratio du, d ratio = slope du) equals autodiff of
    Eqs. 1-5: in u, forward mode with two tangents, reverse mode, and in the linkage's parameters; and a
    central difference of the ratio."""
    import dataclasses

    link = dataclasses.replace(link, b_rad=b_deg * U.DEG)
    us = jnp.linspace(-0.15, 0.15, 61)
    rng = np.random.default_rng(1)
    dlink = jax.tree.map(lambda a: jnp.asarray(rng.normal() * 1e-2), link)

    @jax.jit  # every derivative in one compiled program (the linkage an argument: one for both angles)
    def derivatives(us, link, dlink):
        ones = jnp.ones_like(us)
        got = jax.jvp(lambda u: K.stroke_and_ratio(u, link), (us,), (ones,))[1]
        want = jax.jvp(lambda u: _direct(u, link), (us,), (ones,))[1]
        h = 1e-6
        fd = (K.stroke_and_ratio(us + h, link)[1] - K.stroke_and_ratio(us - h, link)[1]) / (2 * h)
        # Two tangents at once (as jax.jacfwd of a sizing objective carries), and reverse mode.
        basis = jnp.stack([ones, 2.0 * ones])
        two = jax.vmap(lambda t: jax.jvp(lambda u: K.stroke_and_ratio(u, link), (us,), (t,))[1])(basis)
        grad = jax.grad(lambda u: jnp.sum(K.stroke_and_ratio(u, link)[1] + K.stroke_and_ratio(u, link)[0]))(us)
        # The linkage's parameters (all of them at once, in a random direction).
        got_link = jax.jvp(lambda lk: K.stroke_and_ratio(us, lk), (link,), (dlink,))[1]
        want_link = jax.jvp(lambda lk: _direct(us, lk), (link,), (dlink,))[1]
        return got, want, fd, two, grad, got_link, want_link

    got, want, fd, two, grad, got_link, want_link = derivatives(us, link, dlink)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(got[1], fd, rtol=1e-6)
    for g, w in zip(two, want):  # (x, ratio), each (2 tangents, 61)
        np.testing.assert_allclose(g, np.stack([w, 2.0 * w]), rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(grad, want[0] + want[1], rtol=1e-9, atol=1e-14)
    for g, w in zip(got_link, want_link):
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-14)
