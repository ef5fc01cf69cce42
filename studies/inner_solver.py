"""Which inner solver of the augmented Lagrangian sizes the accumulator in fewer simulations: the projected
damped-BFGS trust region (``design.method = "bfgs"``) or projected L-BFGS directions of ``optax.scale_by_lbfgs``
with a line search on the box (``"lbfgs"``), on the default sizing problem at a reduced size (docs/design.md).
Optionally (``--methods ...,sigmoid``) also ``optax.lbfgs`` with its zoom line search in the unbounded
variables u of z = lo + (hi - lo) sigmoid(u), the alternative that keeps the box by reparametrisation.

For each start (the start scan's choice, computed once and shared, and the paper's 0.75 L / 30 bar) and each
method, ``diffsusp.design.run`` on the same roads, --repeats times, the methods taking turns (the answers are
deterministic, only the wall times vary); prints one row per start and method: the answer (volume, precharge),
its objective, the objective's relative difference from the first method's run of the same start, the
evaluations (each one batch of --roads simulations with forward-mode derivatives; the scan's forward
simulations are the same for every method and left out) and how many were rejected trials, the first
evaluation that meets every constraint within 0.1 % of the first method's final objective, the wall time of
the optimisation loop (compilation excluded; median and each run) and the status. Writes
DIR/inner_solver.json.

    python studies/inner_solver.py [--roads 16] [--duration 12] [--dt 0.001] [--integrator rk4] [--repeats 2]
"""

import argparse
import dataclasses
import math
import pathlib
import statistics
import time

import numpy as np

import diffsusp
from diffsusp.setup import config as C
from diffsusp.studies.design import study as D
from diffsusp.studies.design import report as DR
from diffsusp.studies.design import optimiser as O
from diffsusp.io import files

PAPER_DESIGN = {"accumulator.volume_L": 0.75, "accumulator.precharge_bar": 30.0}


def say(text):
    print(text, flush=True)


def sigmoid_lbfgs(evaluate, z0, lower, upper, *, iterations, penalty, tolerance, enforce):
    """The augmented Lagrangian of :func:`diffsusp.design_optimiser.minimise` (same merit, multiplier and
    penalty updates, inner tolerance omega), its inner problem solved by ``optax.lbfgs`` (zoom line search) over
    u, z = lower + (upper - lower) sigmoid(u). The line search runs inside JAX control flow: the evaluator is
    reached through ``jax.pure_callback`` with a custom JVP from its forward-mode Jacobian, and every distinct
    design it asks for is one evaluation. The inner stationarity is |grad_u Phi|_inf <= omega. Returns
    (answer Evaluation, history of Evaluations, status)."""
    import jax
    import jax.numpy as jnp
    import optax

    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    width = upper - lower
    history, last = [], [None]

    def ev(z):
        # A design within rounding (1e-12 in log) of one evaluated is that one: z goes through u and back.
        z = np.asarray(z, dtype=float)
        same = [e for e in history if np.max(np.abs(e.z - z)) <= 1e-12]
        last[0] = same[0] if same else evaluate(z)
        if not same:
            history.append(last[0])
        return last[0]

    first = ev(np.clip(z0, lower, upper))
    m, n = first.g.shape[0], first.z.shape[0]
    mask = np.ones(m, bool) if enforce is None else np.asarray(enforce, bool)
    f_ref = max(abs(first.f), 1e-12)

    def values(z):
        e = ev(z)
        return np.concatenate([[e.f], np.where(mask, e.g, -1.0)])

    def jacobian(z):
        e = ev(z)
        return np.concatenate([e.df[None], np.where(mask[:, None], e.dg, 0.0)])

    out_shape = jax.ShapeDtypeStruct((m + 1,), jnp.float64)
    jac_shape = jax.ShapeDtypeStruct((m + 1, n), jnp.float64)

    @jax.custom_jvp
    def fg(z):
        return jax.pure_callback(values, out_shape, z)

    @fg.defjvp
    def fg_jvp(primals, tangents):
        (z,), (dz,) = primals, tangents
        o, jac = jax.pure_callback(lambda x: (values(x), jacobian(x)), (out_shape, jac_shape), z)
        return o, jac @ dz

    def phi(u, lam, mu):
        o = fg(lower + width * jax.nn.sigmoid(u))
        w = jnp.maximum(0.0, lam + mu * o[1:])
        return o[0] / f_ref + jnp.sum(w**2 - lam**2) / (2.0 * mu)

    solver = optax.lbfgs()
    value_and_grad = jax.jit(jax.value_and_grad(phi))

    @jax.jit
    def update(u, state, lam, mu, value, grad):
        step, state = solver.update(grad, state, u, value=value, grad=grad, value_fn=phi, lam=lam, mu=mu)
        return optax.apply_updates(u, step), state

    p = np.clip((first.z - lower) / width, 1e-12, 1 - 1e-12)
    u = jnp.asarray(np.log(p / (1 - p)))
    state = solver.init(u)
    lam, mu, omega, viol_prev, status = np.zeros(m), float(penalty), 0.1, np.inf, "iterations"
    while len(history) < iterations:
        value, grad = value_and_grad(u, lam, mu)
        e = last[0]  # the design value_and_grad evaluated
        g = np.where(mask, e.g, -1.0)
        viol = float(max(0.0, np.max(g)))
        if float(np.max(np.abs(grad))) <= omega:
            lam = np.maximum(0.0, lam + mu * g)
            if viol > tolerance and viol > 0.25 * viol_prev:
                mu = min(10.0 * mu, 1e8)
            viol_prev, omega = viol, max(omega / 3.0, tolerance)
            value, grad = value_and_grad(u, lam, mu)
            s = 1.0 / (1.0 + np.exp(-np.asarray(u)))
            lagrangian_u = (e.df / f_ref + lam @ np.where(mask[:, None], e.dg, 0.0)) * width * s * (1.0 - s)
            if viol <= tolerance and float(np.max(np.abs(lagrangian_u))) <= tolerance \
                    and float(np.max(np.abs(lam * g))) <= tolerance:
                status = "converged"
                break
        u_next, state = update(u, state, lam, mu, value, grad)
        if np.array_equal(np.asarray(u_next), np.asarray(u)):
            status = "stalled"
            break
        u = u_next
    return last[0], history, status


def run_sigmoid(prob, z0):
    """:func:`sigmoid_lbfgs` on a problem from z0: (answer, history of (z, f, g, wall_s), status, wall s)."""
    fn, _ = D.evaluator(prob, derivatives=True)
    evaluate = D.evaluation_of(fn)
    t0 = time.perf_counter()
    d = prob.design
    best, history, status = sigmoid_lbfgs(evaluate, z0, prob.lower, prob.upper, iterations=d["iterations"],
                                          penalty=d["penalty"], tolerance=d["tolerance"],
                                          enforce=prob.consts["enforce"] > 0)
    return best, history, status, time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--roads", type=int, default=16, help="roads in the batch")
    ap.add_argument("--duration", type=float, default=12.0, help="simulated time per road, s")
    ap.add_argument("--dt", type=float, default=0.001, help="integration step, s")
    ap.add_argument("--integrator", default="rk4", help="solver.method")
    ap.add_argument("--methods", default="bfgs,lbfgs",
                    help="inner solvers, comma-separated, among bfgs, lbfgs, adam, sigmoid; the first is the reference")
    ap.add_argument("--starts", default="scan,paper", help="starts, comma-separated: scan, paper")
    ap.add_argument("--iterations", type=int, default=40, help="evaluations at most per run")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each start and method (wall time: the median)")
    ap.add_argument("--verbose", action="store_true", help="a progress line per evaluation (first repeat)")
    ap.add_argument("--out", default="results/inner_solver", help="output folder")
    args = ap.parse_args(argv)
    diffsusp.configure()
    methods, starts = args.methods.split(","), args.starts.split(",")
    sets = [f"design.n_roads={args.roads}", f"solver.duration_s={args.duration:g}", f"solver.dt_s={args.dt:g}",
            f"solver.method={args.integrator}", "design.map_points=0", "design.start=config",
            f"design.iterations={args.iterations}", *(f"{k}={v:g}" for k, v in PAPER_DESIGN.items())]
    base = D.make_problem(C.load_config(None, sets, sections=(D.SECTION,)))
    enforce = base.consts["enforce"] > 0
    tol = base.design["tolerance"]
    O.lbfgs_product(O.lbfgs_memory(len(base.free)), np.ones(len(base.free)))  # compile outside the timing
    z_starts = {}
    if "scan" in starts:
        z_scan, scan = D.choose_start(base)
        z_starts["scan"] = z_scan
        say(f"scan: {len(scan['designs'])} designs x {base.n_roads} roads, start at "
            + ", ".join(f"{k} {v:.4g}" for k, v in base.values(z_scan).items()) + f" ({scan['wall_s']:.1f} s + "
            f"compile {scan['compile_s']:.1f} s)")
    if "paper" in starts:
        z_starts["paper"] = base.start
    unit = D.OBJECTIVES[base.design["objective"]][1]
    rows = []
    for start, z0 in z_starts.items():
        runs = {m: [] for m in methods}
        for rep in range(args.repeats):
            for method in methods:
                prob = dataclasses.replace(base, start=np.asarray(z0, dtype=float),
                                           design={**base.design, "method": "bfgs" if method == "sigmoid" else method})
                if method == "sigmoid":
                    best, hist, status, wall = run_sigmoid(prob, z0)
                    points = [(e.z, e.f, e.g, True) for e in hist]
                    evals, rejected = len(hist), 0  # the line search's trials are not told apart
                else:
                    show = DR.progress_line(prob, say) if args.verbose and rep == 0 else None
                    res, timing = D.run(prob, progress=show)
                    best, status, wall = res.best, res.status, timing["evaluation_s"]
                    points = [(r.z, r.f, r.g, r.accepted) for r in res.history]
                    evals, rejected = res.evaluations, sum(not r.accepted for r in res.history)
                runs[method].append({"best": best, "status": status, "wall": wall, "points": points,
                                     "evaluations": evals, "rejected": rejected})
                say(f"  {start} start, {method}, run {rep + 1}: {evals} evaluations, {wall:.1f} s, {status}")
        ref_f = runs[methods[0]][0]["best"].f
        for method in methods:
            r = runs[method][0]
            walls = [x["wall"] for x in runs[method]]
            within = [i for i, (z, f, g, ok) in enumerate(r["points"])
                      if ok and np.max(g[enforce]) <= tol and f <= ref_f * (1 + 1e-3)]
            rows.append({"start": start, "method": method, "answer": base.values(r["best"].z),
                         "objective": r["best"].f, "objective_vs_reference": r["best"].f / ref_f - 1.0,
                         "max_violation": float(np.max(r["best"].g[enforce])), "evaluations": r["evaluations"],
                         "simulations": r["evaluations"] * base.n_roads, "rejected": r["rejected"],
                         "within_0.1_percent_at": within[0] + 1 if within else None,
                         "wall_s": walls, "wall_s_median": statistics.median(walls), "status": r["status"],
                         "same_in_every_repeat": all(x["evaluations"] == r["evaluations"]
                                                     and x["best"].f == r["best"].f for x in runs[method])})
    say(f"{'start':<6} {'method':<7} {'volume L':>9} {'precharge bar':>13} {'objective ' + unit:>15} "
        f"{'vs ' + methods[0]:>9} {'max g':>9} {'evaluations':>11} {'rejected':>8} {'to 0.1 %':>8} "
        f"{'wall s, median (runs)':>22}  status")
    for r in rows:
        v = list(r["answer"].values())
        walls = "/".join(f"{w:.1f}" for w in r["wall_s"])
        say(f"{r['start']:<6} {r['method']:<7} {v[0]:9.4f} {v[1]:13.2f} {r['objective']:15.4f} "
            f"{100 * r['objective_vs_reference']:+8.3f}% {r['max_violation']:+9.1e} {r['evaluations']:11d} "
            f"{r['rejected']:8d} {r['within_0.1_percent_at'] or '-':>8} {r['wall_s_median']:8.1f} ({walls})"
            f"  {r['status']}")
    doc = {"settings": vars(args), "config_sets": sets, "objective_unit": unit, "rows": rows,
           "note": "wall_s: the optimisation loop, compilation excluded; evaluations: batches of the roads, with "
                   "derivatives; within_0.1_percent_at: evaluations until one meets every constraint within 0.1 % "
                   "of the first method's objective"}
    files.write_text(str(pathlib.Path(args.out) / "inner_solver.json"), files.to_json(doc))
    say(f"wrote {pathlib.Path(args.out) / 'inner_solver.json'}")
    return 0 if all(math.isfinite(r["objective"]) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
