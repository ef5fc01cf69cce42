"""The inner solvers of diffsusp.design_optimiser on cheap analytic problems with known answers: the projected
L-BFGS of method "lbfgs" (its optax memory, its direction, the answer on a bound, on an active inequality
constraint, both at once) against closed forms and scipy.optimize (a test-only reference), and the
hand-written "bfgs" on the same problems for comparison. Gradients are analytic; every problem runs in well
under a second.
"""

import numpy as np
import pytest
from scipy import optimize

from diffsusp.setup import config as C
from diffsusp.studies.design import study as D
from diffsusp.studies.design import optimiser as O
from diffsusp.errors import ConfigError

M = 5  # constraint slots of the sizing problem; unused ones are held at -1 (inactive)


def problem(f, df, g=None, dg=None, seen=None):
    """An evaluator of f(z) subject to g(z) <= 0 from analytic functions and gradients (numpy); ``seen``
    collects every evaluated z."""

    def evaluate(z):
        z = np.asarray(z, dtype=float)
        if seen is not None:
            seen.append(z.copy())
        gv, gj = np.full(M, -1.0), np.zeros((M, z.size))
        if g is not None:
            gv[0], gj[0] = g(z), dg(z)
        return O.Evaluation(z.copy(), float(f(z)), gv, np.asarray(df(z), dtype=float), gj)

    return evaluate


def quadratic(H, c, offset=1.0):
    """f = offset + (z - c).H.(z - c) and its gradient."""
    H, c = np.asarray(H, dtype=float), np.asarray(c, dtype=float)
    return (lambda z: offset + (z - c) @ H @ (z - c)), (lambda z: 2.0 * H @ (z - c))


# ----------------------------------------------------------------------------------------- the memory
def test_lbfgs_memory_meets_the_secant_condition_and_stays_positive_definite():
    """After pairs (s, A s) of a positive definite A, the model H of optax.scale_by_lbfgs maps the last y onto
    the last s (the secant condition), is symmetric and positive definite; a pair of negative curvature is
    skipped (the memory is unchanged), and with no pair H v is v scaled to length 1."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    A = A @ A.T + np.eye(3)
    mem = O.lbfgs_memory(3)
    v = np.array([3.0, 4.0, 12.0])
    np.testing.assert_allclose(O.lbfgs_product(mem, v), v / 13.0, rtol=1e-12)
    for _ in range(4):
        s = rng.normal(size=3)
        mem = O.lbfgs_push(mem, s, A @ s)
    s_last, y_last = mem.last
    np.testing.assert_allclose(O.lbfgs_product(mem, y_last), s_last, rtol=1e-10)
    H = np.stack([O.lbfgs_product(mem, e) for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(H, H.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(0.5 * (H + H.T)) > 0)
    skipped = O.lbfgs_push(mem, np.array([1.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]))
    assert skipped is mem


def test_lbfgs_direction_holds_variables_pushed_out_of_the_box():
    """A variable on its bound with the gradient pushing it out gets no step; the others a descent step; a
    variable on its bound with the gradient pulling it in is free."""
    mem = O.lbfgs_memory(3)
    lo, hi = -np.ones(3), np.ones(3)
    z = np.array([1.0, 0.2, -1.0])
    grad = np.array([-2.0, 0.5, -1.0])  # z1 pushed up (held), z3 pulled up from its lower bound (free)
    d = O.lbfgs_direction(mem, z, grad, lo, hi)
    assert d[0] == 0.0 and d[1] < 0 and d[2] > 0
    assert grad @ d < 0


# ------------------------------------------------------------------------------------ known answers
@pytest.mark.parametrize("method", ["lbfgs", "bfgs"])
def test_quadratic_with_its_answer_on_a_bound(method):
    """A coupled quadratic whose unconstrained minimum (3, -1) lies outside the box z1 <= 1: the answer is z1
    exactly on the bound and z2 minimising f with z1 = 1 (closed form: z2 = c2 - H12 (1 - c1) / H22), with every
    evaluated point in the box."""
    H, c = np.array([[2.0, 0.6], [0.6, 1.0]]), np.array([3.0, -1.0])
    f, df = quadratic(H, c)
    lo, hi = np.array([-4.0, -4.0]), np.array([1.0, 4.0])
    seen = []
    out = O.minimise(problem(f, df, seen=seen), np.array([-2.0, 2.0]), lo, hi, iterations=40, tolerance=1e-8,
                     method=method)
    assert out.status == "converged", out.message
    want_z2 = c[1] - H[0, 1] * (1.0 - c[0]) / H[1, 1]
    assert out.best.z[0] == 1.0  # on the bound, not near it
    assert out.best.z[1] == pytest.approx(want_z2, abs=1e-6)
    zs = np.array(seen)
    assert np.all(zs >= lo) and np.all(zs <= hi)
    assert len(seen) == out.evaluations  # every evaluation counted, rejected trials too


@pytest.mark.parametrize("method", ["lbfgs", "bfgs"])
def test_active_nonlinear_constraint_against_scipy(method):
    """min (z1-2)^2 + (z2-1)^2 + 0.5 z1 z2 subject to z1^2 + z2^2 <= 1 (the minimum outside the disc): the answer
    on the circle, as scipy's SLSQP finds it, with the multiplier of the KKT condition grad f = -lam grad g."""
    f = lambda z: 1.0 + (z[0] - 2) ** 2 + (z[1] - 1) ** 2 + 0.5 * z[0] * z[1]  # noqa: E731
    df = lambda z: np.array([2 * (z[0] - 2) + 0.5 * z[1], 2 * (z[1] - 1) + 0.5 * z[0]])  # noqa: E731
    g = lambda z: z[0] ** 2 + z[1] ** 2 - 1.0  # noqa: E731
    dg = lambda z: 2.0 * z  # noqa: E731
    z0 = np.array([-1.5, 0.5])
    out = O.minimise(problem(f, df, g, dg), z0, np.full(2, -3.0), np.full(2, 3.0), iterations=60, tolerance=1e-7,
                     method=method)
    ref = optimize.minimize(f, z0, jac=df, method="SLSQP", bounds=[(-3, 3)] * 2, tol=1e-10,
                            constraints=[{"type": "ineq", "fun": lambda z: -g(z), "jac": lambda z: -dg(z)}])
    assert ref.success
    assert out.status == "converged", out.message
    np.testing.assert_allclose(out.best.z, ref.x, atol=1e-5)
    assert abs(out.best.g[0]) < 1e-6  # on the constraint
    lam = -(df(ref.x) @ dg(ref.x)) / (dg(ref.x) @ dg(ref.x))  # KKT multiplier of the reference
    assert out.lam[0] * f(z0) == pytest.approx(lam, rel=1e-2)  # lam is in units of f / f(start)


def test_lbfgs_on_a_bound_and_a_constraint_at_once_against_scipy():
    """Three variables, a coupled quadratic, the box [-1, 1]^3 and z1 + z2 + z3 <= 0.5: lbfgs finds what scipy's
    SLSQP finds, exactly on the bound and on the constraint that SLSQP finds active."""
    rng = np.random.default_rng(7)
    A = rng.normal(size=(3, 3))
    H = A @ A.T + 0.5 * np.eye(3)
    c = np.array([3.0, 0.5, -3.0])
    f, df = quadratic(H, c)
    g = lambda z: z.sum() - 0.5  # noqa: E731
    dg = lambda z: np.ones(3)  # noqa: E731
    lo, hi = -np.ones(3), np.ones(3)
    z0 = np.array([-0.5, 0.0, 0.5])
    out = O.minimise(problem(f, df, g, dg), z0, lo, hi, iterations=60, tolerance=1e-8, method="lbfgs")
    ref = optimize.minimize(f, z0, jac=df, method="SLSQP", bounds=list(zip(lo, hi)), tol=1e-10,
                            constraints=[{"type": "ineq", "fun": lambda z: -g(z), "jac": lambda z: -dg(z)}])
    assert ref.success and out.status == "converged", out.message
    np.testing.assert_allclose(out.best.z, ref.x, atol=1e-5)
    on_bound = np.isclose(ref.x, lo, atol=1e-9) | np.isclose(ref.x, hi, atol=1e-9)
    assert on_bound.any()  # the test can fail: the reference answer touches the box
    np.testing.assert_array_equal(out.best.z[on_bound], np.where(np.isclose(ref.x, lo), lo, hi)[on_bound])
    assert abs(out.best.g[0]) < 1e-6 and abs(g(ref.x)) < 1e-8  # both on the constraint


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lbfgs_keeps_the_box_and_matches_scipy_on_random_quadratics(seed):
    """Random convex quadratics with minima outside the box [-1, 1]^3: every evaluated point lies in the box and
    the answer is scipy's L-BFGS-B answer (a test-only reference)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3))
    H = A @ A.T + 0.1 * np.eye(3)
    c = rng.normal(scale=4.0, size=3)
    f, df = quadratic(H, c)
    lo, hi = -np.ones(3), np.ones(3)
    seen = []
    z0 = rng.uniform(-1, 1, 3)
    out = O.minimise(problem(f, df, seen=seen), z0, lo, hi, iterations=80, tolerance=1e-8, method="lbfgs")
    ref = optimize.minimize(f, z0, jac=df, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                            options={"ftol": 1e-15, "gtol": 1e-12})
    zs = np.array(seen)
    assert np.all(zs >= lo) and np.all(zs <= hi)
    assert out.status == "converged", out.message
    np.testing.assert_allclose(out.best.z, ref.x, atol=1e-5)


def test_method_key_accepts_lbfgs_and_refuses_others():
    """design.method = "lbfgs" reaches the optimiser; an unknown method is refused with the key's name, and
    so is one passed to minimise directly."""
    cfg = C.load_config(None, ["design.method=lbfgs"], sections=(D.SECTION,))
    assert cfg["design"]["method"] == "lbfgs"
    with pytest.raises(ConfigError, match="design.method"):
        C.load_config(None, ["design.method=newton"], sections=(D.SECTION,))
    f, df = quadratic(np.eye(2), np.zeros(2))
    with pytest.raises(ValueError, match="method"):
        O.minimise(problem(f, df), np.ones(2), -np.ones(2), np.ones(2), method="newton")
