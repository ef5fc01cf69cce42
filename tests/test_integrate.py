"""Integrators (docs/model.md section 6): orders, the W-method property, the arrow solver (the checkpointed
gradient's memory: tests/compiler/test_programs.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffsusp.core import integrate as I


def _oscillator(t, y):
    """A forced, damped, mildly nonlinear oscillator with a known smooth solution to converge to."""
    return jnp.stack([y[1], -4.0 * y[0] - 0.3 * y[1] - 0.5 * y[0] ** 3 + jnp.sin(3.0 * t)])


def _solve(step, dt, t_end=2.0):
    n = int(round(t_end / dt))
    y = jnp.array([1.0, 0.0])
    body = lambda y, k: (step(_oscillator, k * dt, y, dt), None)  # noqa: E731
    return jax.lax.scan(body, y, jnp.arange(n))[0]


@pytest.mark.parametrize(
    "name, step, order",
    [
        ("rk4", I.rk4_step, 4),
        ("ros34pw2 exact J", I.rosenbrock_step, 3),
        # A W-method keeps its order with any Jacobian approximation, here none at all.
        ("ros34pw2 W = I/(h gamma)", lambda f, t, y, dt: I.rosenbrock_step(f, t, y, dt, J=jnp.zeros((2, 2))), 3),
    ],
)
def test_order_of_convergence(name, step, order):
    ref = _solve(I.rk4_step, 1e-4)
    errs = [float(jnp.max(jnp.abs(_solve(step, dt) - ref))) for dt in (0.02, 0.01, 0.005)]
    observed = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(observed > order - 0.3), (name, observed)


def test_rosenbrock_step_is_the_textbook_ros34pw2_step():
    """One step equals ROS34PW2 in its (alpha, Gamma, b) form, solved stage by stage in NumPy.

    The stepper uses the transformed stages and the stiff accuracy of the method (the new state is the last
    stage's plus u_4); this reference uses neither: (I - h gamma J) k_i = h f(y + sum_j alpha_ij k_j)
    + h J sum_j gamma_ij k_j, y_1 = y + sum_i b_i k_i, for a Jacobian approximation J (a W-method)."""
    gamma, alpha, b = I._GAMMA, I._ALPHA, I._B
    G = I._GAMMA_TABLE - np.diag(np.diag(I._GAMMA_TABLE))  # the gamma_ii are on the left-hand side
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    J = rng.normal(size=(3, 3))  # not the Jacobian of f: the W-method's order holds for any
    f_np = lambda y: A @ y + np.sin(y) + 0.5  # noqa: E731
    y0, h = rng.normal(size=3), 0.05
    ks = []
    for i in range(4):
        yi = y0 + sum(alpha[i, j] * ks[j] for j in range(i))
        rhs = h * f_np(yi) + h * J @ sum((G[i, j] * ks[j] for j in range(i)), np.zeros(3))
        ks.append(np.linalg.solve(np.eye(3) - h * gamma * J, rhs))
    expected = y0 + sum(b[i] * ks[i] for i in range(4))
    f = lambda t, y: jnp.asarray(A) @ y + jnp.sin(y) + 0.5  # noqa: E731
    got = I.rosenbrock_step(f, 0.0, jnp.asarray(y0), h, J=jnp.asarray(J))
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-13, atol=1e-13)
    assert np.max(np.abs(expected - y0)) > 1e-2  # a step that moves
    # The general update y + sum_i m_i u_i of a tableau given as an argument (the path a method that is not
    # stiffly accurate takes, studies/fourth_order_w_method.py), here with ROS34PW2's own m = b Gamma^-1.
    own = (I.ROS_A, I.ROS_C, I.ROS_NODES, I.ROS_M)
    general = I.rosenbrock_step(f, 0.0, jnp.asarray(y0), h, J=jnp.asarray(J), tableau=own)
    np.testing.assert_allclose(np.asarray(general), expected, rtol=1e-13, atol=1e-13)
    still = I.rosenbrock_step(f, 0.0, jnp.asarray(y0), h, J=jnp.asarray(J), tableau=own[:3] + (np.zeros(4),))
    np.testing.assert_array_equal(np.asarray(still), y0)  # m = 0: the update reads m, not the last stage


def test_arrow_solver_equals_a_dense_solve():
    """The Schur-complement solve of the hub-and-leaf W equals numpy's solve of the assembled matrix."""
    rng = np.random.default_rng(0)
    n, dt = 12, 1e-3
    hubs, leaves, leaf_hub = (0, 1), ((2, 3, 4), (5, 6, 7), (8, 9, 10)), (0, 0, 1)
    J_leaf = jnp.asarray(rng.normal(size=(3, 3, 3)) * 500)
    J_leaf_hub = jnp.asarray(rng.normal(size=(3, 3)) * 50)
    J_hub_leaf = jnp.asarray(rng.normal(size=(3, 3)) * 50)
    J_hub = jnp.asarray(rng.normal(size=2) * 10)
    A = np.zeros((n, n))
    for b, (idx, h) in enumerate(zip(leaves, leaf_hub)):
        A[np.ix_(idx, idx)] = J_leaf[b]
        A[list(idx), hubs[h]] = J_leaf_hub[b]
        A[hubs[h], list(idx)] = J_hub_leaf[b]
    A[hubs, hubs] = J_hub
    W = np.eye(n) / (dt * I._GAMMA) - A
    v = rng.normal(size=n)
    solve = I.arrow_solver(hubs, leaves, leaf_hub, J_leaf, J_leaf_hub, J_hub_leaf, J_hub, dt)
    np.testing.assert_allclose(np.asarray(solve(jnp.asarray(v))), np.linalg.solve(W, v), rtol=1e-10, atol=1e-14)
    # Structural zeros given as None (the accumulator branch's pattern) are zeros of the matrix.
    W_sparse = W.copy()
    pattern = [[None if (i, j) in ((1, 1), (1, 2), (2, 0)) else J_leaf[:, i, j] for j in range(3)] for i in range(3)]
    for b, idx in enumerate(leaves):
        for i, j in ((1, 1), (1, 2), (2, 0)):
            W_sparse[idx[i], idx[j]] = 1.0 / (dt * I._GAMMA) if i == j else 0.0
        for j in (1, 2):
            W_sparse[idx[j], hubs[leaf_hub[b]]] = W_sparse[hubs[leaf_hub[b]], idx[j]] = 0.0
    solve = I.arrow_solver(hubs, leaves, leaf_hub, pattern, [J_leaf_hub[:, 0], None, None],
                           [J_hub_leaf[:, 0], None, None], J_hub, dt)
    np.testing.assert_allclose(np.asarray(solve(jnp.asarray(v))), np.linalg.solve(W_sparse, v), rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("save_every", [0, 3])
def test_each_step_reads_its_own_and_the_next_rows_of_the_prepared_inputs(save_every):
    """scan_steps hands step k rows k and k + 1 of its chunk's prepared inputs, read in place: across the chunks'
    and the samples' block boundaries, and past the last step (the padded chunk's steps change nothing)."""
    n_steps = 50  # chunks of 7 (or 6 with save_every 3): the last one padded

    def prepare(ks):  # a row per step and one for the step after the chunk
        rows = jnp.concatenate([ks, ks[-1:] + 1]).astype(float)
        return (rows, 10.0 * rows)

    def step(k, c, rows):
        ok = (rows[0][0] == k) & (rows[0][1] == k + 1) & (rows[1][1] == 10.0 * (k + 1))
        return c.at[0].add(1.0).at[1].add(jnp.where(ok, 0.0, 1.0))

    sample = (lambda c, k: c[0]) if save_every else None
    carry, samples = jax.jit(lambda c: I.scan_steps(step, c, n_steps, save_every, sample=sample, prepare=prepare))(
        jnp.zeros(2))
    assert float(carry[0]) == n_steps and float(carry[1]) == 0.0  # every step ran once, on its own rows
    if save_every:
        np.testing.assert_array_equal(np.asarray(samples), np.arange(0, n_steps, save_every))
