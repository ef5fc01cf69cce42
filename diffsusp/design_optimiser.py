"""The optimiser of accumulator sizing: augmented Lagrangian over a box, with a projected BFGS trust region.

It minimises f(z) subject to g_i(z) <= 0 inside the box lower <= z <= upper (kept by projection), given a
function that returns f, g and their gradients at z (:class:`Evaluation`); :mod:`diffsusp.design` gives it
the sizing problem in log space. Method: augmented Lagrangian (Powell-Hestenes-Rockafellar) for the
inequality constraints, with the merit (f normalised by its value at the start, f^ = f / f_0)::

    Phi(z; lam, mu) = f^(z) + sum_i ( max(0, lam_i + mu g_i(z))^2 - lam_i^2 ) / (2 mu)

minimised over the box by a projected quasi-Newton (damped BFGS) trust-region step, or by ``optax.adam``.
After each accepted step whose projected gradient is below the inner tolerance the multipliers are updated
``lam_i <- max(0, lam_i + mu g_i)`` and mu grows tenfold when the violation did not fall by 4x. Unlike a
penalty (which stops outside the constraint) or a barrier (which stops inside it), the method of multipliers
converges to a point on the active constraint with the exact multiplier. mu starts small (1e-4) so that the
objective leads the first steps.
"""

from __future__ import annotations

import time
from typing import Any, Callable, NamedTuple, Sequence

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
    radius: float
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


def minimise(evaluate: Callable[[np.ndarray], Evaluation], z0, lower, upper, *, iterations=30, max_step=0.5,
             penalty=1e-4, tolerance=1e-3, method="bfgs", enforce=None, names: Sequence[str] = (),
             progress=None) -> Outcome:
    """Augmented-Lagrangian minimisation of f subject to g <= 0 in the box [lower, upper] (module docstring).

    evaluate(z) -> :class:`Evaluation` (f, g and their gradients at z); z0 is projected into the box and every
    point evaluated lies in it. iterations: evaluations at most. max_step: trust-region radius cap (log
    units). tolerance: feasibility (g <= tolerance) and stationarity (projected gradient of the Lagrangian,
    infinity norm, relative to f at the start). method: "bfgs" (projected damped BFGS in a trust region;
    rejected steps shrink it) or "adam" (``optax.adam`` with learning rate max_step / 5, every step taken).
    enforce: mask of the constraints used (others are reported only). names: the constraints' names, for the
    message of an infeasible end (else their index). progress(record) is called per evaluation.
    """
    import optax

    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    t0 = time.perf_counter()
    z = project(z0, lower, upper)
    cur = evaluate(z)
    if not (np.isfinite(cur.f) and np.all(np.isfinite(cur.g))):
        raise FloatingPointError("the start design gives a non-finite objective or constraint")
    m, n = cur.g.shape[0], z.shape[0]
    mask = np.ones(m, bool) if enforce is None else np.asarray(enforce, bool)

    def masked(e: Evaluation) -> Evaluation:
        return e._replace(g=np.where(mask, e.g, -1.0), dg=np.where(mask[:, None], e.dg, 0.0))

    cur = masked(cur)
    f_ref = max(abs(cur.f), 1e-12)
    lam, mu = np.zeros(m), float(penalty)
    omega = 0.1  # inner stationarity tolerance, tightened at each multiplier update
    viol_prev = np.inf
    radius = min(0.25, max_step)
    B = None
    adam = optax.adam(max_step / 5.0) if method == "adam" else None
    adam_state = adam.init(z) if adam else None
    history, feasible = [], []
    status, message = "iterations", f"stopped after {iterations} evaluations"
    note = "start"
    step_len = 0.0

    def lagrangian_pg(e, lam_):
        return _projected_gradient_norm(e.z, e.df / f_ref + lam_ @ e.dg, lower, upper)

    def record(e, accepted, note_):
        phi, _ = merit_and_grad(e, f_ref, lam, mu)
        rec = Record(len(history), e.z.copy(), float(e.f), e.g.copy(), phi, accepted, lam.copy(), mu, radius,
                     step_len, lagrangian_pg(e, lam), time.perf_counter() - t0, note_)
        history.append(rec)
        if progress:
            progress(rec)

    if np.max(cur.g) <= tolerance:
        feasible.append(cur)
    record(cur, True, note)
    fresh = True  # cur is a new point: the multipliers may be updated there
    k = 1
    done = False
    while k < iterations and not done:
        phi, grad = merit_and_grad(cur, f_ref, lam, mu)
        viol = float(max(0.0, np.max(cur.g)))
        trial = None
        # Outer (multiplier) updates: once the inner problem is solved to omega at a new point (adam: every
        # third step), and again, without a new evaluation, while the box leaves no step to take (the point is
        # then an exact minimiser of Phi over the box). Since max(0, lam + mu g) are the weights of grad Phi,
        # the Lagrangian gradient with the new multipliers equals grad Phi with the old ones.
        for _ in range(40):
            pg = _projected_gradient_norm(cur.z, grad, lower, upper)
            inner_done = pg <= omega if method == "bfgs" else (k % 3 == 0)
            if (fresh and inner_done) or pg <= 1e-12:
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
            if method == "adam":
                upd, adam_state = adam.update(grad, adam_state, cur.z)
                trial = project(cur.z + np.asarray(upd), lower, upper)
            else:
                if B is None:
                    B = np.eye(n) * max(float(np.max(np.abs(grad))), 1e-12) / radius
                trial = cur.z + box_newton_step(cur.z, grad, B, lower, upper, radius)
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
            radius = max(0.25 * step_len, 1e-8)
            record(new._replace(f=float("nan")), False, "non-finite (diverged?): step rejected")
            continue
        new = masked(new)
        if method == "adam":
            cur, fresh = new, True
            if np.max(new.g) <= tolerance:
                feasible.append(new)
            record(new, True, "adam step")
            continue
        phi_new, grad_new = merit_and_grad(new, f_ref, lam, mu)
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
            cur, fresh = new, True
            if np.max(new.g) <= tolerance:
                feasible.append(new)
            record(new, True, f"accepted (rho {rho:.2f})")
        else:
            radius = max(0.25 * step_len, 1e-8)
            record(new, False, f"rejected (rho {rho:.2f})")
            if radius < 1e-7:
                status, message = "stalled", f"stalled after {k} evaluations: the trust region collapsed"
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


