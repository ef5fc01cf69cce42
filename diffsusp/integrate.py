"""Fixed-step integrators in ``lax.scan`` with checkpointed reverse mode (model spec section 6).

Knows nothing of physics: it advances ``y' = f(t, y)`` for a flat state array.

- ``rk4``: classical Runge-Kutta, order 4, explicit (stable for |lambda| dt < 2.78 on the imaginary axis
  and 2.78 on the real axis).
- ``rosenbrock``: ROS34PW2 of Rang & Angermann (2005), a linearly implicit Rosenbrock-W method of order 3
  with 4 stages, stiffly accurate and L-stable with the exact Jacobian, here from ``jax.jacfwd``. Being a
  W-method it keeps order 3 for any Jacobian approximation, so the time derivative ``df/dt`` is left out
  (the system is treated as autonomous in (t, y) with that column of the Jacobian approximated by 0).

Stages in the transformed form of Hairer & Wanner (IV.7): with ``u_i = sum_j Gamma_ij k_j``,
``(I/(h gamma) - J) u_i = f(t + alpha_i h, y + sum_j a_ij u_j) + sum_j (c_ij / h) u_j``,
``y_{n+1} = y_n + sum_i m_i u_i``, where ``a = alpha Gamma^-1``, ``c = diag(1/gamma) - Gamma^-1``,
``m = b Gamma^-1``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

# ROS34PW2 in the (alpha, Gamma, b) form (Rang & Angermann, BIT 45, 2005).
_GAMMA = 4.3586652150845900e-01
_ALPHA = np.array(
    [
        [0.0, 0.0, 0.0, 0.0],
        [8.7173304301691801e-01, 0.0, 0.0, 0.0],
        [8.4457060015369423e-01, -1.1299064236484185e-01, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ]
)
_GAMMA_TABLE = np.array(
    [
        [_GAMMA, 0.0, 0.0, 0.0],
        [-8.7173304301691801e-01, _GAMMA, 0.0, 0.0],
        [-9.0338057013044082e-01, 5.4180672388095326e-02, _GAMMA, 0.0],
        [2.4212380706095346e-01, -1.2232505839045147e00, 5.4526025533510214e-01, _GAMMA],
    ]
)
_B = np.array([2.4212380706095346e-01, -1.2232505839045147e00, 1.5452602553351020e00, 4.3586652150845900e-01])
_GINV = np.linalg.inv(_GAMMA_TABLE)
ROS_A = _ALPHA @ _GINV
ROS_C = np.diag(np.full(4, 1.0 / _GAMMA)) - _GINV
ROS_M = _B @ _GINV
ROS_NODES = _ALPHA.sum(axis=1)

# Stability limits on |lambda| dt for the dt check (model spec section 6).
# rk4: the explicit method's stability boundary. rosenbrock is A-stable with the exact Jacobian; its limit
# is one of resolution: an oscillatory mode with |lambda| dt > 1 (fewer than 2 pi steps a period) is damped
# numerically rather than followed.
STABILITY_LIMIT = {"rk4": 2.78, "rosenbrock": 1.0}
ORDER = {"rk4": 4, "rosenbrock": 3}


def rk4_step(f, t, y, dt, k1=None):
    """One classical RK4 step of ``y' = f(t, y)``; ``k1 = f(t, y)`` may be passed in if already known."""
    k1 = f(t, y) if k1 is None else k1
    k2 = f(t + 0.5 * dt, y + 0.5 * dt * k1)
    k3 = f(t + 0.5 * dt, y + 0.5 * dt * k2)
    k4 = f(t + dt, y + dt * k3)
    return y + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rosenbrock_step(f, t, y, dt, J=None, k1=None):
    """One ROS34PW2 step of ``y' = f(t, y)``.

    ``J`` (the Jacobian df/dy, or any approximation of it: a W-method) defaults to ``jax.jacfwd`` of f;
    ``k1 = f(t, y)`` may be passed in if already known.
    """
    J = jax.jacfwd(f, argnums=1)(t, y) if J is None else J
    n = y.shape[0]
    W = jnp.eye(n, dtype=y.dtype) / (dt * _GAMMA) - J
    lu = jax.scipy.linalg.lu_factor(W)
    us = []
    for i in range(4):
        yi = y
        rhs_extra = jnp.zeros_like(y)
        for j in range(i):
            yi = yi + ROS_A[i, j] * us[j]
            rhs_extra = rhs_extra + (ROS_C[i, j] / dt) * us[j]
        fi = k1 if (i == 0 and k1 is not None) else f(t + ROS_NODES[i] * dt, yi)
        us.append(jax.scipy.linalg.lu_solve(lu, fi + rhs_extra))
    out = y
    for i in range(4):
        out = out + ROS_M[i] * us[i]
    return out


STEPPERS = {"rk4": rk4_step, "rosenbrock": rosenbrock_step}


def chunk_length(n_steps: int, save_every: int, checkpoint_every: int = 0) -> int:
    """Steps per checkpointed chunk: a multiple of ``save_every`` near sqrt(n_steps) unless given."""
    k = max(save_every, 1)
    if checkpoint_every > 0:
        return max(k, int(math.ceil(checkpoint_every / k)) * k)
    target = max(1.0, math.sqrt(n_steps))
    return max(k, int(round(target / k)) * k)


def scan_steps(step, carry, n_steps, save_every, checkpoint_every=0, sample=None):
    """Run ``carry = step(k, carry)`` for k = 0..n_steps-1 in a checkpointed scan.

    The steps are grouped in chunks of about sqrt(n_steps); reverse mode keeps one carry per chunk and
    recomputes the chunk (``jax.checkpoint``), so memory grows as O(sqrt(n_steps)). Steps past n_steps (the
    last chunk is padded) leave the carry unchanged. If ``sample(carry, k)`` is given, it is recorded before
    steps 0, save_every, 2 save_every, ... and returned stacked (decimated outputs).
    """
    k_save = max(save_every, 1)
    chunk = chunk_length(n_steps, k_save, checkpoint_every)
    n_chunks = -(-n_steps // chunk)
    n_inner = chunk // k_save

    def guarded(k, c):
        new = step(k, c)
        return jax.tree.map(lambda a, b: jnp.where(k < n_steps, a, b), new, c)

    def block(c, k0):
        out = sample(c, k0) if sample is not None else None
        c = jax.lax.fori_loop(0, k_save, lambda i, cc: guarded(k0 + i, cc), c)
        return c, out

    @jax.checkpoint
    def chunk_body(c, k0):
        return jax.lax.scan(block, c, k0 + k_save * jnp.arange(n_inner))

    carry, outs = jax.lax.scan(chunk_body, carry, chunk * jnp.arange(n_chunks))
    if sample is None:
        return carry, None
    n_saved = -(-n_steps // k_save)
    outs = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:])[:n_saved], outs)
    return carry, outs
