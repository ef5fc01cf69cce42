"""Size the default vehicle's accumulators (volume, precharge) on random class B roads at 10 km/h: the gradient
method of diffsusp.design against the paper's choice (0.75 L, 30 bar) and against a grid search of the same
objective (docs/design.md).

Steps, each with progress lines; the grid keeps its finished chunks in DIR/grid/chunks (a chunk store,
checked against the problem and the model's sources), so an interrupted run resumes where it stopped:

1. cost: one batch of the full-size problem (--full-roads roads x --full-duration s, default 64 roads x
   20 s) is timed, and the cost of the full 20 x 20 grid (25 600 trajectories) extrapolated from it;
2. grid: --points x --points designs, log-spaced over the catalogue box, on --roads roads of --duration s;
   the best grid point is the lowest objective among the points that meet every constraint;
3. gradient: ``diffsusp.design.run`` on the same roads, with at most 1/10 of the grid's simulations, twice:
   from the start scan (the default: the paper's design and 9 cell centres, forward, counted) and from the
   paper's design itself; the first evaluation that meets every constraint with an objective within 0.5 % of
   the best grid point is reported (simulations, wall time);
4. checks: the paper's design, the best grid point and the answer evaluated on the full-size road batch (hard metrics,
   every constraint), and the answer with the default ROS34PW2 integrator against RK4 on 4 roads.

    python studies/size_accumulator.py [--roads 64] [--duration 20] [--points 20] [--out DIR]

Writes DIR/study.json (every number), grid.csv, history_scan.csv and history_config.csv (the two gradient
runs), path.png (scan start), path_paper_start.png and history.png, all or none.
"""

import argparse
import pathlib
import shutil
import sys
import time

import jax
import numpy as np

import diffsusp
from diffsusp.setup import config as C
from diffsusp.studies.design import study as D
from diffsusp.studies.design import report as DR
from diffsusp.studies.design import plots as DP
from diffsusp.io import files
from diffsusp.studies.design.optimiser import Evaluation

PAPER_DESIGN = {"accumulator.volume_L": 0.75, "accumulator.precharge_bar": 30.0}


def say(text):
    print(text, flush=True)


def problem_for(roads, duration, method, extra=()):
    sets = [f"design.n_roads={roads}", f"solver.duration_s={duration:g}", f"solver.method={method}",
            "design.map_points=0", *(f"{k}={v:g}" for k, v in PAPER_DESIGN.items()), *extra]
    return D.make_problem(C.load_config(None, sets, sections=(D.SECTION,)))


def evaluate_designs(problem, designs, label):
    """Forward evaluation (objective, constraints, hard metrics) of a few designs on a problem's roads."""
    fn, _ = D.evaluator(problem, derivatives=False)
    out = []
    for name, values in designs.items():
        z = np.log([values[f.name] for f in problem.free])
        t0 = time.perf_counter()
        o, aux = fn(z)
        o = np.asarray(o, dtype=float)
        e = Evaluation(z, float(o[0]), o[1:], np.zeros(len(z)), np.zeros((len(o) - 1, len(z))), aux)
        rows = DR.constraint_table(problem, e)
        out.append({"design": name, "values": values, "objective": e.f, "wall_s": time.perf_counter() - t0,
                    "feasible": all(r["satisfied"] for r in rows if r["enforced"]),
                    "constraints": {r["name"]: {"value": r["value"], "limit": r["limit"], "satisfied": r["satisfied"],
                                                "g": r["g"]} for r in rows}})
        say(f"      {label}: {name:<14} f {e.f:9.4f} {D.OBJECTIVES[problem.design['objective']][1]}  "
            + ("meets every constraint" if out[-1]["feasible"] else "violates: " + ", ".join(
                r["name"] for r in rows if r["enforced"] and not r["satisfied"])))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--roads", type=int, default=64, help="roads in the batch of the grid and the gradient method")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated time per road, s")
    ap.add_argument("--points", type=int, default=20, help="grid points per axis")
    ap.add_argument("--method", default="rk4", help="integrator of the grid and the gradient method")
    ap.add_argument("--full-roads", type=int, default=64, help="roads of the full-size problem (cost, checks)")
    ap.add_argument("--full-duration", type=float, default=20.0, help="duration of the full-size problem, s")
    ap.add_argument("--iterations", type=int, default=0, help="evaluations of each gradient run (0: 1/10 of the grid's simulations, scan included)")
    ap.add_argument("--skip-paper-start", action="store_true",
                    help="run the gradient method from the start scan only (not also from the paper's design)")
    ap.add_argument("--out", default="results/size_accumulator", help="output folder")
    args = ap.parse_args(argv)
    diffsusp.configure()
    out = pathlib.Path(args.out)
    t_start = time.perf_counter()
    study = {"settings": vars(args), "paper_design": PAPER_DESIGN}

    # 1. cost of the full-size grid, measured on one batch of it
    say(f"[1/4] cost of one grid batch at full size ({args.full_roads} roads x {args.full_duration:g} s, {args.method})")
    full = problem_for(args.full_roads, args.full_duration, args.method)
    fn, compile_s = D.evaluator(full, derivatives=False)
    z = full.start
    jax.block_until_ready(fn(z))  # warm
    t0 = time.perf_counter()
    jax.block_until_ready(fn(z))
    per_design = time.perf_counter() - t0
    per_traj = per_design / full.n_roads
    n_full = args.points**2 * args.full_roads
    study["cost"] = {"compile_s": compile_s, "batch_s": per_design, "trajectories_per_batch": full.n_roads,
                     "s_per_trajectory": per_traj, "full_grid_trajectories": n_full,
                     "full_grid_estimate_s": per_traj * n_full}
    say(f"      {full.n_roads} trajectories in {per_design:.1f} s ({per_traj:.3f} s each, compile {compile_s:.1f} s): "
        f"the full grid of {n_full} trajectories would take about {per_traj * n_full / 3600:.1f} h here")

    # 2. grid search
    prob = problem_for(args.roads, args.duration, args.method)
    P = args.points
    say(f"[2/4] grid: {P} x {P} designs x {prob.n_roads} roads x {args.duration:g} s = {P * P * prob.n_roads} "
        "simulations")
    store = D.map_store(prob, P, str(out / "grid"))
    resumed = len(store.done())
    if resumed:
        say(f"      resuming: {resumed} chunks already done")

    shown = [0]

    def grid_progress(done, total, wall):
        if done - shown[0] >= total / 20 or done == total:
            shown[0] = done
            say(f"      {done}/{total} designs  [{wall:.0f} s]")

    axes, values, grid_s, grid_compile = D.grid(prob, P, progress=grid_progress, store=store)
    enforce = prob.consts["enforce"] > 0
    tol = prob.design["tolerance"]
    F = values[..., 0]
    G = values[..., 1:][..., enforce]
    ok = np.all(G <= tol, axis=-1) & np.isfinite(F)
    if not ok.any():
        say("      no grid point meets every constraint")
        return 2
    i, j = np.unravel_index(np.argmin(np.where(ok, F, np.inf)), F.shape)
    grid_best = {"accumulator.volume_L": float(axes[0][i]), "accumulator.precharge_bar": float(axes[1][j])}
    f_grid = float(F[i, j])
    # A resumed grid's wall time covers only the chunks computed in this run; the grid's time in the comparison
    # is then the batch timing of step 1 (64 trajectories per call, as in the grid's chunks) x its simulations.
    if resumed:
        say(f"      (resumed: {resumed} chunks from an earlier run; the grid's time below is estimated from step 1)")
        grid_s = per_traj * P * P * prob.n_roads * args.duration / args.full_duration
    study["grid"] = {"points": P, "simulations": P * P * prob.n_roads, "wall_s": grid_s, "compile_s": grid_compile,
                     "wall_estimated_from_step_1": bool(resumed),
                     "resumed_chunks": resumed, "best": grid_best,
                     "best_objective": f_grid, "feasible_points": int(ok.sum())}
    say(f"      best grid point: {grid_best['accumulator.volume_L']:.4g} L, {grid_best['accumulator.precharge_bar']:.4g} "
        f"bar, objective {f_grid:.4f} (of {int(ok.sum())} feasible points); {grid_s:.0f} s + compile {grid_compile:.0f} s")
    grid_head = ["volume_L", "precharge_bar", "objective_bar"] + [f"g_{c}" for c in D.CONSTRAINTS] + ["feasible"]
    grid_rows = [[f"{axes[0][a]:.6g}", f"{axes[1][b]:.6g}", f"{F[a, b]:.6g}"] + [f"{x:.6g}" for x in values[a, b, 1:]]
                 + [int(ok[a, b])] for a in range(P) for b in range(P)]

    # 3. gradient method on the same problem: from a start scan (the default), and from the paper's design
    grid_sims = P * P * prob.n_roads
    runs = {}
    starts = (("scan start", "scan"),) + (() if args.skip_paper_start else (("paper start", "config"),))
    for name, start in starts:
        k = len(D.scan_designs(prob)) if start == "scan" else 0
        evals = args.iterations or max(1, (grid_sims // 10 - k * prob.n_roads) // prob.n_roads)  # 1/10 of the grid
        p = problem_for(args.roads, args.duration, args.method, [f"design.iterations={evals}", f"design.start={start}"])
        say(f"[3/4] gradient method, {name}: at most {k} scan designs + {evals} evaluations = "
            f"{(k + evals) * prob.n_roads} simulations (1/10 of the grid's {grid_sims})")
        res, timing = D.run(p, progress=DR.progress_line(p, say), scan_progress=lambda rep: say(
            f"      scan: {len(rep['designs'])} designs, start at " + ", ".join(
                f"{key.split('.')[1]} {v:.4g}" for key, v in rep["designs"][rep["chosen"]].items())
            + f" (objective {rep['objective'][rep['chosen']]:.4g}); {rep['wall_s']:.1f} s + compile {rep['compile_s']:.1f} s"))
        runs[name] = (p, res, timing)
        say(f"      {res.message}")
        scan_sims, scan_s = timing["scan_simulations"], timing["scan_s"]
        within = [r for r in res.history if r.accepted and np.max(r.g[enforce]) <= tol and r.f <= 1.005 * f_grid]
        first = within[0] if within else None
        answer = p.values(res.best.z)
        rows = DR.constraint_table(p, res.best, res.lam)
        degen = DR.degeneracy(p, res.best, rows)
        feasible = res.status != "infeasible"
        study[f"gradient, {name}"] = {
            "status": res.status, "message": res.message, "evaluations": res.evaluations,
            "scan_simulations": scan_sims, "scan_s": scan_s, "scan": timing["scan"],
            "simulations": timing["simulations"], "compile_s": timing["compile_s"], "wall_s": timing["evaluation_s"] + scan_s,
            "answer": answer if feasible else None, "last_design": answer, "objective": res.best.f,
            "objective_vs_grid_best": res.best.f / f_grid - 1.0,
            "within_half_percent": None if first is None else {
                "evaluation": first.k, "simulations": scan_sims + (first.k + 1) * p.n_roads,
                "wall_s": scan_s + first.wall_s, "objective": first.f,
                "fraction_of_grid_simulations": (scan_sims + (first.k + 1) * p.n_roads) / grid_sims,
                "fraction_of_grid_wall": (scan_s + first.wall_s) / grid_s},
            "constraints": rows, "degeneracy": degen, "multipliers": dict(zip(D.CONSTRAINTS, res.lam.tolist())),
        }
        say(f"      {'answer' if feasible else 'last design'}: " + ", ".join(f"{key} = {v:.4g}" for key, v in answer.items())
            + f"; objective {res.best.f:.4f} ({100 * (res.best.f / f_grid - 1):+.3f} % vs the best grid point)")
        say(DR.format_constraints(rows))
        if degen:
            say("      " + degen["text"])
        if first is not None:
            n_sims = scan_sims + (first.k + 1) * p.n_roads
            say(f"      within 0.5 % of the best grid point at evaluation {first.k}: {n_sims} simulations "
                f"({100 * n_sims / grid_sims:.1f} % of the grid's), {scan_s + first.wall_s:.0f} s "
                f"({100 * (scan_s + first.wall_s) / grid_s:.1f} % of the grid's wall time) + compile "
                f"{timing['compile_s'] + timing['scan_compile_s']:.0f} s")
        else:
            say("      did not come within 0.5 % of the best grid point")
    prob, res, timing = runs["scan start"]
    answer = prob.values(res.best.z)

    # 4. checks at full size and with the default integrator
    say(f"[4/4] checks: the three designs on {full.n_roads} roads x {args.full_duration:g} s ({args.method})")
    designs = {"paper": PAPER_DESIGN, "grid best": grid_best, "gradient": answer}
    study["full_size"] = evaluate_designs(full, designs, f"{full.n_roads} roads")
    small = problem_for(4, args.duration, "rosenbrock")
    small_rk4 = problem_for(4, args.duration, args.method)
    say(f"      integrator check on 4 roads x {args.duration:g} s: rosenbrock against {args.method}")
    ros = evaluate_designs(small, designs, "rosenbrock")
    rk = evaluate_designs(small_rk4, designs, args.method)
    study["integrator_check"] = [
        {"design": a["design"], "objective_rosenbrock": a["objective"], f"objective_{args.method}": b["objective"],
         "relative_difference": b["objective"] / a["objective"] - 1.0} for a, b in zip(ros, rk)]
    for c in study["integrator_check"]:
        say(f"      {c['design']:<10} rosenbrock {c['objective_rosenbrock']:.4f}  {args.method} "
            f"{c[f'objective_{args.method}']:.4f}  ({100 * c['relative_difference']:+.3f} %)")

    study["total_wall_s"] = time.perf_counter() - t_start
    title = DR.figure_title(prob).replace("\n", f"; {P} x {P} grid\n", 1)
    v0, p0 = PAPER_DESIGN["accumulator.volume_L"], PAPER_DESIGN["accumulator.precharge_bar"]
    extra = [(grid_best["accumulator.volume_L"], grid_best["accumulator.precharge_bar"], "best grid point", "D"),
             (v0, p0, f"paper ({v0:g} L, {p0:g} bar)", "o")]
    with files.Outputs(str(out)) as o:
        o.json("study.json", study)
        o.csv("grid.csv", grid_head, grid_rows)
        for p, r, _ in runs.values():
            o.csv(f"history_{p.design['start']}.csv", *DR.history_rows(p, r))
        o.figure("path.png", DP.plot_map(prob, res, axes, values, extra_points=extra, title=title,
                                         scan=timing["scan"]["designs"]), DP.DPI)
        o.figure("history.png", DP.plot_history(prob, res, title=title), DP.DPI)
        if "paper start" in runs:
            p2, res2, _ = runs["paper start"]
            o.figure("path_paper_start.png", DP.plot_map(
                p2, res2, axes, values, extra_points=extra,
                title=title.replace("\nobjective", ", started at the paper's design\nobjective")), DP.DPI)
    shutil.rmtree(store.folder)  # the grid is in grid.csv now; its chunks only served a resume
    say(f"done in {study['total_wall_s']:.0f} s; {out}/study.json, grid.csv, history_*.csv, path*.png, history.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
