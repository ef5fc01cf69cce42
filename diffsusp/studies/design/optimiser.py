"""The optimiser of accumulator sizing: augmented Lagrangian over a box, with projected quasi-Newton inner solvers.

It minimises f(z) subject to g_i(z) <= 0 inside the box lower <= z <= upper (kept by projection), given a
function that returns f, g and their gradients at z (:class:`Evaluation`); :mod:`diffsusp.studies.design.study` gives it
the sizing problem in log space. Method: augmented Lagrangian (Powell-Hestenes-Rockafellar) for the
inequality constraints, with the merit (f normalised by its value at the start, f^ = f / f_0)::

    Phi(z; lam, mu) = f^(z) + sum_i ( max(0, lam_i + mu g_i(z))^2 - lam_i^2 ) / (2 mu)

minimised over the box by one of three inner solvers (:data:`SOLVERS`, each an :class:`InnerSolver`): a
projected quasi-Newton (damped BFGS) trust-region step ("bfgs"), ``optax.scale_by_lbfgs`` directions on the
free variables with a projected backtracking line search ("lbfgs"; Bertsekas 1982, projected Newton methods
for problems with simple constraints, SIAM J. Control Optim. 20(2)), or ``optax.adam`` ("adam").
After each accepted step whose projected gradient is below the inner tolerance the multipliers are updated
``lam_i <- max(0, lam_i + mu g_i)`` and mu grows tenfold when the violation did not fall by 4x. Unlike a
penalty (which stops outside the constraint) or a barrier (which stops inside it), the method of multipliers
converges to a point on the active constraint with the exact multiplier. mu starts small (1e-4) so that the
objective leads the first steps.
"""

from __future__ import annotations

import time
from typing import Any, Callable, NamedTuple, Optional, Sequence

import numpy as np


class Evaluation(NamedTuple):
    """One design evaluated: objective f (engineering units), constraints g (relative), their Jacobian."""

    z: np.ndarray
    f: float
    g: np.ndarray
    df: np.ndarray  # (n,)
    dg: np.ndarray  # (m, n)
    aux: Any = None


class Record(NamedTuple):
    """One row of the history."""

    k: int
    z: np.ndarray
    f: float
    g: np.ndarray
    merit: float
    accepted: bool
    lam: np.ndarray
    mu: float
    radius: float  # trust radius (bfgs) or line-search step |t d|_inf (lbfgs), log units
    step: float
    pgrad: float
    wall_s: float
    note: str


class Outcome(NamedTuple):
    best: Evaluation  # the answer (last accepted iterate, or the best feasible one)
    history: list  # Records, one per evaluation
    lam: np.ndarray
    mu: float
    status: str  # "converged", "iterations", "stalled", "infeasible"
    message: str
    evaluations: int


def project(z, lower, upper):
    """Box projection (the nearest point of the box)."""
    return np.clip(np.asarray(z, dtype=float), lower, upper)


def merit_and_grad(e: Evaluation, f_ref: float, lam, mu):
    """Phi(z; lam, mu) and its gradient (module docstring) from an evaluation's values and Jacobian."""
    w = np.maximum(0.0, lam + mu * e.g)
    phi = e.f / f_ref + float(np.sum(w**2 - lam**2)) / (2.0 * mu)
    return phi, e.df / f_ref + w @ e.dg


def _projected_gradient_norm(z, grad, lower, upper) -> float:
    """|z - P(z - grad)|_inf: zero for a variable held at a bound by a gradient pushing out of the box."""
    return float(np.max(np.abs(z - project(z - grad, lower, upper))))


def _free_set(z, grad, lower, upper, eps=1e-12):
    at_lo = (z <= lower + eps) & (grad > 0)
    at_hi = (z >= upper - eps) & (grad < 0)
    return ~(at_lo | at_hi)


def _bfgs_update(B, s, y):
    """Damped BFGS (Powell): keeps B positive definite when s.y is small or negative."""
    Bs = B @ s
    sBs = float(s @ Bs)
    if sBs <= 1e-300:
        return B
    sy = float(s @ y)
    theta = 1.0 if sy >= 0.2 * sBs else 0.8 * sBs / (sBs - sy)
    r = theta * y + (1.0 - theta) * Bs
    return B - np.outer(Bs, Bs) / sBs + np.outer(r, r) / float(s @ r)


def box_newton_step(z, grad, B, lower, upper, radius):
    """Quasi-Newton step of the model grad.s + s.B.s / 2 in the box and in |s|_inf <= radius.

    Variables held at a bound by the gradient are fixed; the Newton step of the others is scaled into the
    trust region; a variable it would carry out of the box is fixed on that bound and the step of the rest
    recomputed with it fixed (a small active-set iteration, at most n rounds), so that the projected step
    stays a descent step of the model (projecting a coupled Newton step can make it an ascent step).
    Falls back to the projected, scaled steepest-descent step if the model would not decrease.
    """
    n = z.shape[0]
    s = np.zeros(n)
    fixed = ~_free_set(z, grad, lower, upper)
    for _ in range(n + 1):
        free = ~fixed
        if not free.any():
            break
        rhs = grad[free] + B[np.ix_(free, fixed)] @ s[fixed]
        d = -np.linalg.solve(B[np.ix_(free, free)], rhs)
        big = float(np.max(np.abs(d)))
        if big > radius:
            d *= radius / big
        s[free] = d
        out = free & ((z + s < lower) | (z + s > upper))
        if not out.any():
            break
        s[out] = np.clip(z + s, lower, upper)[out] - z[out]
        fixed = fixed | out
    s = np.clip(z + s, lower, upper) - z
    if not float(grad @ s + 0.5 * s @ B @ s) < 0.0:
        d = -grad / np.maximum(np.diag(B), 1e-300)
        big = float(np.max(np.abs(d)))
        s = np.clip(z + d * (min(1.0, radius / big) if big > 0 else 0.0), lower, upper) - z
    return s


LBFGS_MEMORY = 10  # curvature pairs kept; more than the <= 5 design variables, so none is forgotten early
ARMIJO = 1e-4  # sufficient decrease of the line search: Phi(z(t)) <= Phi(z) + ARMIJO grad.(z(t) - z)


class LbfgsMemory(NamedTuple):
    """The curvature pairs of ``optax.scale_by_lbfgs``: its state holding every accepted pair but the last, and
    the last pair (s, y) (step in log units, change of the merit's gradient; None before the first)."""

    state: Any  # optax.ScaleByLBFGSState, count >= 1
    last: Optional[tuple]


def _lbfgs_update(memory_size: int = LBFGS_MEMORY):
    """(init, jitted update) of ``optax.scale_by_lbfgs``, kept per memory size so that it compiles once."""
    if memory_size not in _LBFGS:
        import jax
        import optax

        tx = optax.scale_by_lbfgs(memory_size=memory_size)
        _LBFGS[memory_size] = (tx.init, jax.jit(tx.update))
    return _LBFGS[memory_size]


_LBFGS: dict = {}


def lbfgs_memory(n: int) -> LbfgsMemory:
    """An empty memory for n variables."""
    import jax

    init, update = _lbfgs_update()
    with jax.enable_x64(True):  # the pairs are float64 whatever the process default (scoped, not global)
        _, state = update(np.zeros(n), init(np.zeros(n)), np.zeros(n))  # count 1: later calls store pairs
    return LbfgsMemory(state, None)


def lbfgs_push(mem: LbfgsMemory, s, y) -> LbfgsMemory:
    """The memory with the pair (s, y) added, or unchanged if s.y is not positive (the inverse-Hessian model
    stays positive definite; a step of negative curvature is skipped, as in Nocedal & Wright, section 7.2)."""
    s, y = np.asarray(s, dtype=float), np.asarray(y, dtype=float)
    if not float(s @ y) > 1e-10 * float(np.linalg.norm(s) * np.linalg.norm(y)):
        return mem
    state = mem.state
    if mem.last is not None:
        import jax

        _, update = _lbfgs_update()
        s0, y0 = mem.last
        with jax.enable_x64(True):
            # One call stores the pair (params - state.params, updates - state.updates) = (s0, y0).
            _, state = update(np.zeros_like(s0), state._replace(params=-s0, updates=-y0), np.zeros_like(s0))
    return LbfgsMemory(state, (s, y))


def lbfgs_product(mem: LbfgsMemory, v) -> np.ndarray:
    """H v: the L-BFGS inverse-Hessian model of the memory's pairs times v (optax's two-loop recursion, the
    identity scaled by s.y / y.y of the last pair; with no pair, v scaled to a length of at most 1)."""
    import jax

    init, update = _lbfgs_update()
    v = np.asarray(v, dtype=float)
    zero = np.zeros_like(v)
    with jax.enable_x64(True):
        if mem.last is None:
            hv, _ = update(v, init(zero), zero)
        else:
            s, y = mem.last
            hv, _ = update(v, mem.state._replace(params=-s, updates=v - y), zero)
    return np.asarray(hv, dtype=float)


def lbfgs_direction(mem: LbfgsMemory, z, grad, lower, upper) -> np.ndarray:
    """The projected L-BFGS direction d = -P H P grad, P the projection on the free variables (those not held
    at a bound by the gradient, :func:`_free_set`): zero on the held variables, and a descent direction of the
    free ones since P H P is positive semi-definite. With pairs restricted to the free variables
    (:func:`minimise` pushes them so), H models the inverse of the Hessian's free block, and d is the projected
    Newton direction of Bertsekas (1982). Falls back to -P grad if rounding made it no descent."""
    free = _free_set(z, grad, lower, upper)
    v = np.where(free, grad, 0.0)
    d = -np.where(free, lbfgs_product(mem, v), 0.0)
    if not float(grad @ d) < 0.0:
        d = -v
    return d


def _backtrack(t, phi0, slope0, phi_t, t_min_factor=0.1, t_max_factor=0.5):
    """Next step of a backtracking line search: the minimiser of the quadratic through Phi(0), its slope
    along the step and Phi(t), kept in [0.1 t, 0.5 t] (Nocedal & Wright, section 3.5)."""
    curv = phi_t - phi0 - slope0 * t
    t_new = -slope0 * t * t / (2.0 * curv) if curv > 0 else t_max_factor * t
    return float(np.clip(t_new, t_min_factor * t, t_max_factor * t))


class InnerSolver(NamedTuple):
    """An inner solver of the merit over the box, in the optax style: pure functions of an explicit state.

    init(z) -> state. update(state, z, grad, new_merit) -> (trial, state): the next point to evaluate from the
    iterate z and the merit's gradient there (new_merit: the multipliers changed since the last call).
    judge(state, z, s, phi, grad, merit) -> (accepted, note, stall, state): the verdict on the step s = trial - z
    given the merit (phi, its gradient) at the trial, or None when the trial was not finite; stall is the reason
    to stop, or None. inner_done(pg, omega, k): whether the inner problem counts as solved at evaluation k.
    Every state has a field ``radius`` (the history's column of that name).
    """

    init: Callable
    update: Callable
    judge: Callable
    inner_done: Callable


class BfgsState(NamedTuple):
    """State of the "bfgs" solver: the Hessian model (None before the first step) and the trust radius."""

    B: Optional[np.ndarray]
    radius: float


class LbfgsState(NamedTuple):
    """State of the "lbfgs" solver: curvature pairs, line search (d None when a new one is due, t) and |t d|_inf."""

    mem: LbfgsMemory
    d: Optional[np.ndarray]
    t: float
    radius: float


class AdamState(NamedTuple):
    """State of the "adam" solver: optax's state and a radius that only a non-finite trial changes."""

    opt: Any
    radius: float


def _solved_to_omega(pg, omega, k) -> bool:
    """The inner problem is solved once the projected gradient of the merit is below omega."""
    return pg <= omega


def _every_third(pg, omega, k) -> bool:
    """The inner problem counts as solved at every third evaluation."""
    return k % 3 == 0


def _shrunk_radius(s) -> float:
    """The radius after a rejected or non-finite step s: a quarter of its length."""
    return max(0.25 * float(np.max(np.abs(s))), 1e-8)


def bfgs_solver(lower, upper, max_step) -> InnerSolver:
    """The projected damped-BFGS trust-region solver ("bfgs"): :func:`box_newton_step`, rejected steps shrink it."""

    def init(z):
        """No Hessian model yet, the first trust radius."""
        return BfgsState(None, min(0.25, max_step))

    def update(state, z, grad, new_merit):
        """The box Newton step of the model, B scaled from the first gradient so that its step fills the radius."""
        B = state.B
        if B is None:
            B = np.eye(z.shape[0]) * max(float(np.max(np.abs(grad))), 1e-12) / state.radius
        return z + box_newton_step(z, grad, B, lower, upper, state.radius), state._replace(B=B)

    def judge(state, z, s, phi, grad, merit):
        """Accept on a sufficient ratio rho of actual to predicted decrease, updating B and the radius by rho."""
        if merit is None:
            return False, None, None, state._replace(radius=_shrunk_radius(s))
        phi_new, grad_new = merit
        B, radius = state.B, state.radius
        step_len = float(np.max(np.abs(s)))
        predicted = -float(grad @ s + 0.5 * s @ B @ s)
        rho = (phi - phi_new) / predicted if predicted > 0 else -1.0
        if phi_new < phi and rho > 1e-4:
            B = _bfgs_update(B, s, grad_new - grad)
            if rho > 0.75 and step_len >= 0.99 * radius:
                radius = min(2.0 * radius, max_step)
            elif rho < 0.25:
                radius = max(0.5 * step_len, 1e-8)
            if rho > 1.5 and step_len < 0.99 * radius:
                # The merit fell more than twice as fast as the model predicted on a step short of the
                # trust radius: B overstates the curvature (the objective is concave in log space below the
                # knee of the band curve, where damped BFGS keeps B positive but too large). Halve it.
                B = 0.5 * B
            return True, f"accepted (rho {rho:.2f})", None, BfgsState(B, radius)
        radius = _shrunk_radius(s)
        stall = "the trust region collapsed" if radius < 1e-7 else None
        return False, f"rejected (rho {rho:.2f})", stall, state._replace(radius=radius)

    return InnerSolver(init, update, judge, _solved_to_omega)


def lbfgs_solver(lower, upper, max_step) -> InnerSolver:
    """The projected L-BFGS solver ("lbfgs"): :func:`lbfgs_direction`, then a backtracking projected line search."""

    def init(z):
        """An empty memory and no line search under way."""
        return LbfgsState(lbfgs_memory(z.shape[0]), None, 1.0, min(0.25, max_step))

    def update(state, z, grad, new_merit):
        """The next trial P(z + t d) of the line search, starting a new one (t = 1 or less) when due."""
        d, t = state.d, state.t
        if d is None or new_merit:
            d = lbfgs_direction(state.mem, z, grad, lower, upper)
            t = min(1.0, max_step / max(float(np.max(np.abs(d))), 1e-300))
        return project(z + t * d, lower, upper), state._replace(d=d, t=t, radius=t * float(np.max(np.abs(d))))

    def judge(state, z, s, phi, grad, merit):
        """Accept on the Armijo condition, storing the pair; else backtrack, stalling when the step vanishes."""
        if merit is None:
            return False, None, None, state._replace(t=state.t * 0.25, radius=_shrunk_radius(s))
        phi_new, grad_new = merit
        t = state.t
        slope = float(grad @ s)  # the merit's slope along the whole projected step; slope / t is per unit of t
        if phi_new <= phi + ARMIJO * slope and phi_new < phi:
            # Only the free variables' part of the pair: it models the Hessian's free block, whose inverse is
            # the projected Newton step, where a full pair models the inverse Hessian's free block instead.
            free = _free_set(z, grad, lower, upper)
            mem = lbfgs_push(state.mem, np.where(free, s, 0.0), np.where(free, grad_new - grad, 0.0))
            return True, f"accepted (t {t:.3g})", None, state._replace(mem=mem, d=None)
        t_new = _backtrack(t, phi, slope / t, phi_new)
        stall = "the line search found no decrease" if t_new * float(np.max(np.abs(state.d))) < 1e-7 else None
        return False, f"rejected (t {t:.3g})", stall, state._replace(t=t_new)

    return InnerSolver(init, update, judge, _solved_to_omega)


def adam_solver(lower, upper, max_step) -> InnerSolver:
    """The ``optax.adam`` solver ("adam"), learning rate max_step / 5, every finite step taken."""
    import optax

    tx = optax.adam(max_step / 5.0)

    def init(z):
        """optax's state at z."""
        return AdamState(tx.init(z), min(0.25, max_step))

    def update(state, z, grad, new_merit):
        """One adam step from z, projected into the box."""
        upd, opt = tx.update(grad, state.opt, z)
        return project(z + np.asarray(upd), lower, upper), state._replace(opt=opt)

    def judge(state, z, s, phi, grad, merit):
        """Every finite step is taken."""
        if merit is None:
            return False, None, None, state._replace(radius=_shrunk_radius(s))
        return True, "adam step", None, state

    return InnerSolver(init, update, judge, _every_third)


SOLVERS = {"bfgs": bfgs_solver, "lbfgs": lbfgs_solver, "adam": adam_solver}  # method name -> solver factory


def minimise(evaluate: Callable[[np.ndarray], Evaluation], z0, lower, upper, *, iterations=30, max_step=0.5,
             penalty=1e-4, tolerance=1e-3, method="bfgs", enforce=None, names: Sequence[str] = (),
             progress=None) -> Outcome:
    """Augmented-Lagrangian minimisation of f subject to g <= 0 in the box [lower, upper] (module docstring).

    evaluate(z) -> :class:`Evaluation` (f, g and their gradients at z); z0 is projected into the box and every
    point evaluated lies in it. iterations: evaluations at most (every trial counts, rejected or not).
    max_step: largest step (trust-region radius cap, or first trial of a line search; infinity norm, log
    units). tolerance: feasibility (g <= tolerance) and stationarity (projected gradient of the Lagrangian,
    infinity norm, relative to f at the start). method: the inner solver (:data:`SOLVERS`): "bfgs" (projected
    damped BFGS in a trust region; rejected steps shrink it), "lbfgs" (:func:`lbfgs_direction` from
    ``optax.scale_by_lbfgs``, then a backtracking line search along the projection arc z(t) = P(z + t d) from
    t = 1, or less so that the step is at most max_step, to the Armijo condition; a rejected trial is a
    backtracking step) or "adam" (``optax.adam`` with learning rate max_step / 5, every step taken).
    enforce: mask of the constraints used (others are reported only). names: the constraints' names, for the
    message of an infeasible end (else their index). progress(record) is called per evaluation.
    """
    if method not in SOLVERS:
        raise ValueError(f"method must be one of {', '.join(SOLVERS)}, got {method!r}")
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    t0 = time.perf_counter()
    z = project(z0, lower, upper)
    cur = evaluate(z)
    if not (np.isfinite(cur.f) and np.all(np.isfinite(cur.g))):
        raise FloatingPointError("the start design gives a non-finite objective or constraint")
    m = cur.g.shape[0]
    mask = np.ones(m, bool) if enforce is None else np.asarray(enforce, bool)

    def masked(e: Evaluation) -> Evaluation:
        return e._replace(g=np.where(mask, e.g, -1.0), dg=np.where(mask[:, None], e.dg, 0.0))

    cur = masked(cur)
    f_ref = max(abs(cur.f), 1e-12)
    lam, mu = np.zeros(m), float(penalty)
    omega = 0.1  # inner stationarity tolerance, tightened at each multiplier update
    viol_prev = np.inf
    solver = SOLVERS[method](lower, upper, max_step)
    state = solver.init(z)
    history, feasible = [], []
    status, message = "iterations", f"stopped after {iterations} evaluations"
    step_len = 0.0

    def lagrangian_pg(e, lam_):
        return _projected_gradient_norm(e.z, e.df / f_ref + lam_ @ e.dg, lower, upper)

    def record(e, accepted, note_):
        phi, _ = merit_and_grad(e, f_ref, lam, mu)
        rec = Record(len(history), e.z.copy(), float(e.f), e.g.copy(), phi, accepted, lam.copy(), mu,
                     state.radius, step_len, lagrangian_pg(e, lam), time.perf_counter() - t0, note_)
        history.append(rec)
        if progress:
            progress(rec)

    if np.max(cur.g) <= tolerance:
        feasible.append(cur)
    record(cur, True, "start")
    fresh = True  # cur is a new point: the multipliers may be updated there
    k = 1
    done = False
    while k < iterations and not done:
        phi, grad = merit_and_grad(cur, f_ref, lam, mu)
        viol = float(max(0.0, np.max(cur.g)))
        # Outer (multiplier) updates: once the inner problem is solved to omega at a new point (adam: every
        # third step), and again, without a new evaluation, while the box leaves no step to take (the point is
        # then an exact minimiser of Phi over the box). Since max(0, lam + mu g) are the weights of grad Phi,
        # the Lagrangian gradient with the new multipliers equals grad Phi with the old ones.
        for _ in range(40):
            pg = _projected_gradient_norm(cur.z, grad, lower, upper)
            new_merit = (fresh and solver.inner_done(pg, omega, k)) or pg <= 1e-12
            if new_merit:
                lam = np.maximum(0.0, lam + mu * cur.g)
                if viol > tolerance and viol > 0.25 * viol_prev:
                    mu = min(10.0 * mu, 1e8)
                viol_prev = viol
                omega = max(omega / 3.0, tolerance)
                phi, grad = merit_and_grad(cur, f_ref, lam, mu)
                complementary = float(np.max(np.abs(lam * cur.g))) <= tolerance
                if viol <= tolerance and lagrangian_pg(cur, lam) <= tolerance and complementary:
                    status, message = "converged", f"converged after {k} evaluations (feasible and stationary)"
                    done = True
                    break
            fresh = False
            trial, state = solver.update(state, cur.z, grad, new_merit)
            step_len = float(np.max(np.abs(trial - cur.z)))
            if step_len >= 1e-10:
                break
        if done:
            break
        s = trial - cur.z
        if step_len < 1e-10:
            status, message = "stalled", f"stalled after {k} evaluations: no step in the box reduces the violation"
            break

        new = evaluate(trial)
        k += 1
        finite = bool(np.isfinite(new.f) and np.all(np.isfinite(new.g)) and np.all(np.isfinite(new.df))
                      and np.all(np.isfinite(new.dg)))
        if not finite:
            *_, state = solver.judge(state, cur.z, s, phi, grad, None)
            record(new._replace(f=float("nan")), False, "non-finite (diverged?): step rejected")
            continue
        new = masked(new)
        accepted, note, stall, state = solver.judge(state, cur.z, s, phi, grad, merit_and_grad(new, f_ref, lam, mu))
        if accepted:
            cur, fresh = new, True
            if np.max(new.g) <= tolerance:
                feasible.append(new)
        record(new, accepted, note)
        if stall:
            status, message = "stalled", f"stalled after {k} evaluations: {stall}"
            break

    best = cur
    if np.max(cur.g) > tolerance:
        if feasible:
            best = min(feasible, key=lambda e: e.f)
        else:
            worst = int(np.argmax(cur.g))
            status = "infeasible"
            message = (f"no design in the bounds met every constraint within {len(history)} evaluations; the least "
                       f"violated point violates {names[worst] if len(names) == m else worst} by "
                       f"{100 * cur.g[worst]:.3g} % of its limit")
    return Outcome(best, history, lam, mu, status, message, len(history))
