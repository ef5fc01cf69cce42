"""Fixed-step integrators in ``lax.scan`` with checkpointed reverse mode (docs/model.md section 6).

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

import functools
import math
import operator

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
# Stiffly accurate (b is the last row of alpha + Gamma), so m = (a_41, a_42, a_43, 1): the new state is the
# last stage's state plus u_4, one addition in place of four products and sums (the same in exact arithmetic;
# the two tables differ in their last bits, from their two products with Gamma^-1).
assert np.allclose(ROS_M, np.append(ROS_A[3, :3], 1.0), rtol=0.0, atol=1e-14)

# Stability limits on |lambda| dt for the dt check (docs/model.md section 6).
# rk4: the explicit method's stability boundary (beyond it a step is refused). rosenbrock is A-stable with the
# exact Jacobian; its "limit" is one of resolution, a warning: an oscillatory mode with |lambda| dt > 1
# (fewer than 2 pi steps a period) is damped numerically rather than followed.
# "rosenbrock" (the default) treats the hydraulic sub-system implicitly and the mechanical part explicitly
# (ROS34PW2 with a zero Jacobian there is stable to |lambda| dt = 1.6 on the imaginary axis and 2.0 on the
# real one); the config loader also checks it by the spectral radius of its step on the linearised model.
STABILITY_LIMIT = {"rk4": 2.78, "rosenbrock": 1.0, "rosenbrock-dense": 1.0}
ORDER = {"rk4": 4, "rosenbrock": 3, "rosenbrock-dense": 3}


# Stage times of each method as fractions of the step: stage i evaluates f at ``t + NODES[method][i] * dt``.
NODES = {"rk4": (0.0, 0.5, 0.5, 1.0)}


def _staged(f, inputs):
    """``f(t, y)`` for stage i: ``f(t, y, inputs[i])`` if per-stage inputs are given, else f itself."""
    if inputs is None:
        return lambda i, t, y: f(t, y)
    return lambda i, t, y: f(t, y, inputs[i])


def stage_times(t, dt, method, nodes=None):
    """The times of the stages of a step of ``method`` from t, shape ``t.shape + (4,)``, as the steppers
    compute them (``t + node * dt`` with ``node * dt`` a Python float), so that inputs sampled ahead at
    these times are the ones a stage would read itself. ``nodes``: other fractions of the step in place of
    the method's (e.g. :func:`distinct_nodes`'), shape ``t.shape + (len(nodes),)``."""
    nodes = NODES[method] if nodes is None else nodes
    return jnp.stack([t + float(node) * dt if node else t for node in nodes], axis=-1)


def distinct_nodes(method):
    """The fewest times of a step at which inputs are sampled for all its stages: ``(nodes, sources)``.

    ``nodes``: the distinct fractions of the step at which the stages read their inputs, less 1.0, which is
    the next step's 0.0 (RK4: (0, 0.5) for its four stages; ROS34PW2: three of four). ``sources[i] = (j,
    ahead)``: stage i of step k reads node j of step ``k + ahead``. The inputs at the end of a step are then
    the ones read at the start of the next (``(k + 1) dt`` against ``k dt + dt``: the same time to rounding).
    """
    nodes = []
    sources = []
    for node in NODES[method]:
        ahead = int(node == 1.0 and 0.0 in NODES[method])
        node = 0.0 if ahead else node
        if node not in nodes:
            nodes.append(node)
        sources.append((nodes.index(node), ahead))
    return tuple(nodes), tuple(sources)


def rk4_step(f, t, y, dt, k1=None, inputs=None):
    """One classical RK4 step of ``y' = f(t, y)``; ``k1 = f(t, y)`` may be passed in if already known.

    ``inputs``: optional per-stage inputs (a sequence of 4, e.g. the road sampled ahead at
    :func:`stage_times`); stage i then calls ``f(t_i, y_i, inputs[i])``.
    """
    g = _staged(f, inputs)
    k1 = g(0, t, y) if k1 is None else k1
    k2 = g(1, t + 0.5 * dt, y + 0.5 * dt * k1)
    k3 = g(2, t + 0.5 * dt, y + 0.5 * dt * k2)
    k4 = g(3, t + dt, y + dt * k3)
    return y + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def dense_solver(J, dt):
    """``v -> (I / (dt gamma) - J)^-1 v`` with one LU of the full matrix (exact-Jacobian Rosenbrock)."""
    W = jnp.eye(J.shape[0], dtype=J.dtype) / (dt * _GAMMA) - J
    lu = jax.scipy.linalg.lu_factor(W)
    return lambda v: jax.scipy.linalg.lu_solve(lu, v)


# Entries of the W-matrix's pieces may be None: structurally zero (the accumulator branch's gas volume depends
# on its flow alone, the node on the flow alone). XLA does not fold a product with an array of zeros (it would
# change NaN and infinity), so these skip the terms; the sums are the same numbers bit for bit.
def _prod(a, b):
    return None if a is None or b is None else a * b


def _total(*terms):
    terms = [x for x in terms if x is not None]
    return functools.reduce(operator.add, terms) if terms else None


def _diff(a, b):
    return a if b is None else (-b if a is None else a - b)


def _inverse3(m):
    """Inverse of 3 x 3 blocks given as a nested list of entries (nl, *batch), by the adjugate, as the same
    nested list: elementwise, cheap under vmap and batched on any backend. Entries may be None (zero)."""
    (a, b, c), (d, e, f), (g, h, i) = m

    def minor(p, q, r, s):
        return _diff(_prod(p, q), _prod(r, s))

    co = [[minor(e, i, f, h), minor(c, h, b, i), minor(b, f, c, e)],
          [minor(f, g, d, i), minor(a, i, c, g), minor(c, d, a, f)],
          [minor(d, h, e, g), minor(b, g, a, h), minor(a, e, b, d)]]  # fmt: skip
    inv_det = 1.0 / _total(_prod(a, co[0][0]), _prod(b, co[1][0]), _prod(c, co[2][0]))
    return [[_prod(entry, inv_det) for entry in row] for row in co]


def _take(v, idx):
    """``v[idx]`` for a static index array: a slice where idx is a contiguous ascending run."""
    idx = np.asarray(idx)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return v[int(idx[0]) : int(idx[0]) + idx.size]
    return v[idx]


def _segment_sum(x, ids, n):
    """Static ``segment_sum`` along axis 0 by slices and adds (a scatter is slow in a vmapped CPU loop)."""
    members = [[i for i, g in enumerate(ids) if g == k] for k in range(n)]
    zero = jnp.zeros(x.shape[1:], x.dtype)
    return jnp.stack([sum((x[i] for i in m), zero) for m in members])


def _assemble(n, pieces):
    """The length-n vector with ``out[idx] = values`` for static (idx, values) pieces covering 0..n-1 once,
    built from contiguous runs of the pieces by slicing and one concatenation (no scatter)."""
    source = np.full((n, 2), -1)
    for p, (idx, _) in enumerate(pieces):
        idx = np.asarray(idx)
        source[idx, 0], source[idx, 1] = p, np.arange(idx.size)
    assert (source >= 0).all(), "the pieces must cover every entry"
    runs, start = [], 0
    for i in range(1, n + 1):
        if i == n or source[i, 0] != source[start, 0] or source[i, 1] != source[i - 1, 1] + 1:
            p, j = source[start]
            runs.append(pieces[p][1][j : j + i - start])
            start = i
    return jnp.concatenate(runs)


def arrow_solver(hub_index, leaf_index, leaf_hub, J_leaf, J_leaf_hub, J_hub_leaf, J_hub, dt, links=None):
    """``v -> W^-1 v`` for a W-method whose Jacobian approximation couples hubs and 3-entry leaves.

    The approximated Jacobian A is zero except on a set of hub entries (``hub_index``, (nh,)) and leaf
    blocks (``leaf_index``, (nl, 3)), each leaf attached to one hub (``leaf_hub``, (nl,), static):
    ``J_leaf`` (nl, 3, 3) within a leaf, ``J_leaf_hub`` (nl, 3) the leaf's dependence on its hub,
    ``J_hub_leaf`` (nl, 3) the hub's dependence on the leaf, ``J_hub`` (nh,) the hub's own diagonal (each
    with any batch axes trailing, as the vectors v the solver is applied to; the first three may also be
    given as nested lists of their (nl, ...) entries, ``J_leaf[i][j]``, which avoids materialising stacks;
    an entry None is a structural zero, whose terms are skipped).
    With
    c = 1/(dt gamma) and B_i = c I - J_leaf_i, the Schur complement on the hubs is scalar:
    ``x_hub = (v_hub + sum_i J_hub_leaf_i . B_i^-1 v_i) / (c - J_hub - sum_i J_hub_leaf_i . B_i^-1 J_leaf_hub_i)``,
    then ``x_i = B_i^-1 (v_i + J_leaf_hub_i x_hub)``. Elsewhere W = c I. Everything is elementwise, with
    static slices in place of gathers and scatters.

    ``links``: the chain of a linked group (docs/model.md section 9), ``(p_index, q_index, J_pq, J_qp, J_qq, J_qm,
    J_mq)``: leaf i hangs from a node p_i of its own (``J_leaf_hub`` / ``J_hub_leaf`` then couple the leaf to
    p_i; ``J_hub_leaf`` holds dp_i/d leaf, ``J_hub`` is the manifold's own diagonal), p_i from a flow q_i
    (dp_i/dq_i = J_pq), and q_i from hub ``leaf_hub[i]`` (dq_i/dp_i = J_qp, dq_i/dq_i = J_qq, dq_i/dhub = J_qm,
    dhub/dq_i = J_mq); p_i has no diagonal. Eliminating leaf, p_i and q_i in turn leaves a scalar
    equation per hub, as without links.
    """
    hub_index, leaf_index, leaf_hub = np.asarray(hub_index), np.asarray(leaf_index), np.asarray(leaf_hub)
    n_hub = hub_index.shape[0]
    c = 1.0 / (dt * _GAMMA)
    # Kept as lists of (nl,) arrays, one per matrix entry: under vmap every operation below is then an
    # elementwise one on (batch, nl) arrays, which XLA fuses (stacked (nl, 3, 3) blocks cost transposes).
    if not isinstance(J_leaf, (list, tuple)):  # arrays (nl, 3, 3, ...), (nl, 3, ...) -> lists of entries
        J_leaf = [[J_leaf[:, i, j] for j in range(3)] for i in range(3)]
        J_leaf_hub = [J_leaf_hub[:, j] for j in range(3)]
        J_hub_leaf = [J_hub_leaf[:, j] for j in range(3)]
    B = _inverse3([[_diff(c if i == j else None, J_leaf[i][j]) for j in range(3)] for i in range(3)])
    a, h = list(J_leaf_hub), list(J_hub_leaf)

    def dot3(row, v):
        return _total(*(_prod(row[j], v[j]) for j in range(3)))

    w = [dot3(B[i], a) for i in range(3)]
    hub_of_leaf = [int(k) for k in leaf_hub]
    covered = set(hub_index.tolist()) | set(leaf_index.ravel().tolist())
    if links is not None:
        return _linked_solver(hub_index, leaf_index, leaf_hub, B, h, w, c, links, covered, dot3, J_hub)
    denom = c - J_hub - _segment_sum(dot3(h, w), leaf_hub, n_hub)

    def solve(v):
        n = v.shape[0]
        vl = [_take(v, leaf_index[:, k]) for k in range(3)]
        u = [dot3(B[i], vl) for i in range(3)]
        x_hub = (_take(v, hub_index) + _segment_sum(dot3(h, u), leaf_hub, n_hub)) / denom
        x_at_leaf = jnp.stack([x_hub[k] for k in hub_of_leaf])
        rest = np.array([i for i in range(n) if i not in covered], dtype=int)
        pieces = [(rest, _take(v, rest) / c), (hub_index, x_hub)]
        pieces += [(leaf_index[:, k], _total(u[k], _prod(w[k], x_at_leaf))) for k in range(3)]
        return _assemble(n, pieces)

    return solve


def _linked_solver(hub_index, leaf_index, leaf_hub, B, h, w, c, links, covered, dot3, J_hub=0.0):
    """:func:`arrow_solver`'s solve with a link chain hub - q_i - p_i - leaf_i (see there): per cylinder
    ``x_leaf = u + w x_p`` (u = B^-1 v_leaf), ``x_p = (r_p + J_pq x_q) / d_p`` with ``d_p = c - h . w``,
    ``r_p = v_p + h . u``; ``x_q = (r_q + J_qm x_hub) / d_q`` with ``d_q = c - J_qq - J_qp J_pq / d_p``,
    ``r_q = v_q + J_qp r_p / d_p``; and per hub ``x_hub = (v_hub + sum J_mq r_q / d_q) / (c - J_hub - sum J_mq J_qm
    / d_q)``."""
    p_index, q_index, J_pq, J_qp, J_qq, J_qm, J_mq = links
    p_index, q_index = np.asarray(p_index), np.asarray(q_index)
    n_hub = np.asarray(hub_index).shape[0]
    hub_of_leaf = [int(k) for k in leaf_hub]
    covered = covered | set(p_index.tolist()) | set(q_index.tolist())
    d_p = c - dot3(h, w)
    d_q = c - J_qq - J_qp * J_pq / d_p
    denom = c - J_hub - _segment_sum(J_mq * J_qm / d_q, leaf_hub, n_hub)

    def solve(v):
        n = v.shape[0]
        vl = [_take(v, leaf_index[:, k]) for k in range(3)]
        u = [dot3(B[i], vl) for i in range(3)]
        r_p = _take(v, p_index) + dot3(h, u)
        r_q = _take(v, q_index) + J_qp * r_p / d_p
        x_hub = (_take(v, hub_index) + _segment_sum(J_mq * r_q / d_q, leaf_hub, n_hub)) / denom
        x_q = (r_q + J_qm * jnp.stack([x_hub[k] for k in hub_of_leaf])) / d_q
        x_p = (r_p + J_pq * x_q) / d_p
        rest = np.array([i for i in range(n) if i not in covered], dtype=int)
        pieces = [(rest, _take(v, rest) / c), (hub_index, x_hub), (p_index, x_p), (q_index, x_q)]
        pieces += [(leaf_index[:, k], _total(u[k], _prod(w[k], x_p))) for k in range(3)]
        return _assemble(n, pieces)

    return solve


def rosenbrock_step(f, t, y, dt, J=None, k1=None, solve=None, inputs=None, tableau=None):
    """One ROS34PW2 step of ``y' = f(t, y)``.

    The linear solves use ``solve`` (``v -> (I / (dt gamma) - A)^-1 v`` for a Jacobian approximation A: a
    W-method keeps order 3 for any A), else the dense exact Jacobian ``J`` (default ``jax.jacfwd`` of f).
    ``k1 = f(t, y)`` may be passed in if already known. ``inputs``: optional per-stage inputs, as for
    :func:`rk4_step`. ``tableau``: another 4-stage method's ``(a, c, nodes, m)`` in the same transformed
    form (m None: stiffly accurate), for comparisons (studies/fourth_order_w_method.py); its gamma is the
    solver's, which ``solve`` holds.
    """
    a_, c_, nodes, m = (ROS_A, ROS_C, ROS_NODES, None) if tableau is None else tableau
    g = _staged(f, inputs)
    if solve is None:
        if J is None and inputs is not None:
            raise ValueError("the default Jacobian (jacfwd of f at the first stage) needs f(t, y) without inputs")
        solve = dense_solver(jax.jacfwd(f, argnums=1)(t, y) if J is None else J, dt)
    us = []
    for i in range(4):
        yi, extra = y, None  # the stage's state and its sum_j (c_ij / h) u_j (none at the first stage)
        for j in range(i):
            # Python floats (weakly typed) so that a float32 state stays float32.
            yi = yi + float(a_[i, j]) * us[j]
            term = (float(c_[i, j]) / dt) * us[j]
            extra = term if extra is None else extra + term
        fi = k1 if (i == 0 and k1 is not None) else g(i, t + float(nodes[i]) * dt if i else t, yi)
        us.append(solve(fi if extra is None else fi + extra))
    if m is not None:
        return y + sum(float(w) * u for w, u in zip(m, us))
    return yi + us[3]  # yi is the last stage's state: y + sum_i m_i u_i, m = (a_41, a_42, a_43, 1)


STEPPERS = {"rk4": rk4_step, "rosenbrock": rosenbrock_step, "rosenbrock-dense": rosenbrock_step}
NODES["rosenbrock"] = NODES["rosenbrock-dense"] = tuple(float(a) for a in ROS_NODES)


def chunk_length(n_steps: int, save_every: int, checkpoint_every: int = 0) -> int:
    """Steps per checkpointed chunk: a multiple of ``save_every`` near sqrt(n_steps) unless given."""
    k = max(save_every, 1)
    if checkpoint_every > 0:
        return max(k, int(math.ceil(checkpoint_every / k)) * k)
    if checkpoint_every < 0:  # no checkpointing: chunking is irrelevant
        return max(k, int(math.ceil(n_steps / k)) * k) if n_steps > 0 else k
    target = max(1.0, math.sqrt(n_steps))
    return max(k, int(round(target / k)) * k)


def scan_steps(step, carry, n_steps, save_every, checkpoint_every=0, sample=None, prepare=None, active=None,
               record=None):
    """Run ``carry = step(k, carry)`` for k = 0..n_steps-1 in a checkpointed scan.

    The steps are grouped in chunks of about sqrt(n_steps); reverse mode keeps one carry per chunk and
    recomputes the chunk (``jax.checkpoint``), so memory grows as O(sqrt(n_steps)). Steps past n_steps (the
    last chunk is padded) leave the carry unchanged. ``checkpoint_every < 0`` turns checkpointing off (reverse
    mode then stores every step: for comparisons). If ``sample(carry, k)`` is given, it is recorded before
    steps 0, save_every, 2 save_every, ... and returned stacked (decimated outputs).

    ``prepare(ks)``: optional inputs of the steps ks (an int array of one chunk's step numbers), a pytree
    with a leading axis of len(ks) + 1 (the last row the next chunk's first step's), computed once per chunk,
    ahead of its steps, as one vectorised operation (the road at every node of every step, in place of a lookup
    per stage); the steps are then called as ``step(k, carry, rows)``, rows the inputs' rows of steps k and k + 1
    (leading axis 2), read in place: a stage at a step's end reads the next step's start.

    ``active``: a traced number of steps to take, at most n_steps (a program built for n_steps that runs
    fewer: the step chooser's pilot, whose step is an argument); the steps past it leave the carry unchanged,
    and a chunk that starts past it is skipped whole. The samples still number those of n_steps: the ones
    before steps past ``active`` are the final carry's, or zeros in a skipped chunk, and are not the run's.

    ``record``: a traced switch of the samples (False: zeros, the sample not computed), so that one program
    serves runs with and without them.
    """
    limit = n_steps if active is None else active
    k_save = max(save_every, 1)
    chunk = chunk_length(n_steps, k_save, checkpoint_every)
    n_chunks = -(-n_steps // chunk)
    n_inner = chunk // k_save

    def guarded(k, c, x):
        new = step(k, c) if prepare is None else step(k, c, x)
        return jax.tree.map(lambda a, b: jnp.where(k < limit, a, b), new, c)

    def zeros(c, k0, lead=()):  # a sample's shapes alone (the steps are not traced again), of ``lead`` samples
        return jax.tree.map(lambda a: jnp.zeros(lead + a.shape, a.dtype), jax.eval_shape(sample, c, k0))

    def chunk_body(c, k0):
        # The steps read their rows of the chunk's inputs in place (a window of two: the step's and the next's).
        table = None if prepare is None else prepare(k0 + jnp.arange(chunk))
        window = lambda k: None if table is None else jax.tree.map(  # noqa: E731
            lambda a: jax.lax.dynamic_slice_in_dim(a, k - k0, 2), table)

        def block(c, kb):
            out = None
            if sample is not None:
                out = sample(c, kb) if record is None else jax.lax.cond(record, sample, zeros, c, kb)
            if k_save == 1:
                c = guarded(kb, c, window(kb))
            else:
                c = jax.lax.fori_loop(0, k_save, lambda i, cc: guarded(kb + i, cc, window(kb + i)), c)
            return c, out

        return jax.lax.scan(block, c, k0 + k_save * jnp.arange(n_inner))

    if checkpoint_every >= 0:
        chunk_body = jax.checkpoint(chunk_body)
    if active is not None:
        taken = chunk_body

        def skipped(c, k0):  # zeros of a chunk's samples (n_inner of them): a chunk past the run records none
            return c, None if sample is None else zeros(c, k0, (n_inner,))

        chunk_body = lambda c, k0: jax.lax.cond(k0 < active, taken, skipped, c, k0)  # noqa: E731

    carry, outs = jax.lax.scan(chunk_body, carry, chunk * jnp.arange(n_chunks))
    if sample is None:
        return carry, None
    n_saved = -(-n_steps // k_save)
    outs = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:])[:n_saved], outs)
    return carry, outs
