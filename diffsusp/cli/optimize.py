"""``diffsusp optimize``: size the accumulators by gradient descent over a batch of roads (diffsusp.studies.design.study)."""

from __future__ import annotations

import dataclasses
import os
import time

from ..errors import EXIT_DIVERGED, EXIT_INPUT, EXIT_OK
from . import add_command, check_out, fail, loading, stage, within_budget

EPILOG = """\
[design] keys (TOML section, or --set design.key=value; every key optional; units and ranges:
docs/config.md):
{keys}

objectives (design.objective):
{objectives}

The start (design.start = "scan", the default) is the best of the config's design (default: the paper's
0.75 L at 30 bar) and a coarse scan of the box; design.start = "config" starts from the config's design.
Method: augmented Lagrangian in log space with box projection (docs/design.md). Each evaluation
simulates every road once with forward-mode derivatives; the map evaluates map_points^2 designs forward.

outputs (in --out DIR, default results/optimize/):
  history.csv   one row per evaluation: design, objective, constraints g, multipliers, step, note
  answer.json   the answer in engineering units, every constraint (value, limit, active), every metric
                (mean and worst over the roads, per corner), the degeneracy note, timing, the config
  path.png      iterates over the contour map of the objective with the constraint boundaries
  history.png   objective, constraints and design against evaluation

exit codes: 0 ok; 2 bad input or no feasible design in the bounds (one line saying which constraint);
3 the simulation diverged at the start design

--estimate linear: every evaluation is the linear estimate (diffsusp.linear.estimate: the road's ISO 8608
spectrum through the model linearised at rest, the orifice statistically linearised, Rice's expected band;
no roads, no time stepping); answer.json's "estimate" says which. --estimate both: that search first (in
DIR/linear/), then the time-domain search from its answer.

examples:
  diffsusp optimize --estimate linear --out results/optimize-linear
  diffsusp optimize --set design.n_roads=4 --set solver.duration_s=12 --out results/quick
  diffsusp optimize --set design.free='["accumulator.volume_L"]' --set design.volume_cost_per_L=2"""


def _epilog() -> str:
    from ..setup import schema
    from ..studies.design import section as design

    keys = schema.help_text((design.SECTION,))
    objs = "\n".join(f"  {k:<9} {v[0]} [{v[1]}]" for k, v in design.OBJECTIVES.items())
    return EPILOG.format(keys=keys, objectives=objs)


def register(sub):
    p = add_command(
        sub, "optimize", help="size the accumulators (volume, precharge, ...) by gradient descent over a batch of roads",
        description="Size the accumulators by an augmented-Lagrangian gradient method through the simulation, "
                    "on a batch of random ISO 8608 roads, under the design constraints (impact, height, pressure "
                    "ratio, precharge rule, never empty, catalogue bounds).",
        epilog=_epilog(), out=os.path.join("results", "optimize"))
    p.add_argument("--estimate", choices=("time", "linear", "both"), default="time",
                   help="time: every evaluation simulates the road batch (default); linear: on the linear estimate "
                        "(the road's spectrum, no time stepping: seconds per search; answer.json says so); both: "
                        "a first search on the linear estimate (written to DIR/linear/), then the time-domain "
                        "search from its answer")
    p.set_defaults(func=run)


def run(args) -> int:
    """Returns 0, 2 (bad input, infeasible) or 3 (diverged at the start)."""
    from ..setup import config
    from ..studies.design import study as D

    t_all = time.perf_counter()
    loading(args, "[1/4]")
    check_out(args.out)
    cfg = config.load_config(args.config, args.set, sections=(D.SECTION,))
    design = cfg["design"]
    start = None
    if args.estimate in ("linear", "both"):
        out_dir = args.out if args.estimate == "linear" else os.path.join(args.out, "linear")
        stage("      the search on the linear estimate (road spectrum, statistical linearisation of the orifice; "
              "no time stepping)")
        problem = D.make_problem(cfg, estimate="linear")
        code, outcome = _search(problem, cfg, out_dir, t_all, "linear estimate")
        if code != EXIT_OK or args.estimate == "linear":
            return code
        start = outcome.best.z
        stage("      the time-domain search from the linear estimate's answer")
    # the scan and the map forward only, every iteration with forward-mode derivatives (1 + free runs' work)
    n_free = D.free_count(design, cfg)
    scan = design["scan_points"] ** n_free + 1 if design["start"] == "scan" and start is None else 1
    runs = design["n_roads"] * (scan + design["iterations"] * (1 + n_free) + design["map_points"] ** 2)
    within_budget(args, cfg, runs=runs, batch=design["n_roads"], trace=False, runs_key="design.n_roads")
    problem = D.make_problem(cfg)
    if start is not None:
        problem = dataclasses.replace(problem, start=start, design={**problem.design, "start": "config"})
    return _search(problem, cfg, args.out, t_all, "time domain")[0]


def _search(problem, cfg, out_dir, t_all, label):
    """Compile, optimise, map and write one problem: (exit code, outcome)."""
    from ..core.simulate import SimulationError
    from ..studies.design import report as DR
    from ..studies.design import study as D

    design = problem.design
    road = cfg["road"]
    linear = problem.spec.spectrum is not None
    names = ", ".join(f"{f.title} in [{design[f.bounds_key][0]:g}, {design[f.bounds_key][1]:g}] {f.unit}"
                      for f in problem.free)
    where = (f"the spectrum of ISO 8608 class {road['class']} at {road['speed_kmh']:g} km/h (linear estimate)" if linear
             else f"{problem.n_roads} road(s) ISO 8608 class {road['class']} at {road['speed_kmh']:g} km/h")
    stage(f"      {where}, {cfg['solver']['duration_s']:g} s ({problem.spec.opts.method}); objective {design['objective']}; "
          f"free: {names}; constraints: {', '.join(design['constraints'])}")
    stage(f"[2/4] compiling the evaluator ({label}: objective, constraints and forward-mode derivatives) ...")
    _, compile_s = D.evaluator(problem, derivatives=True)
    each = "the linear estimate" if linear else f"{problem.n_roads} simulations"
    stage(f"      compiled in {compile_s:.1f} s; optimising ({design['method']}, at most {design['iterations']} "
          f"evaluations of {each} each)")

    def scan_line(rep):
        i = rep["chosen"]
        chosen = ", ".join(f"{k.split('.')[1]} {v:.4g}" for k, v in rep["designs"][i].items())
        state = ("feasible" if rep["max_violation"][i] <= design["tolerance"]
                 else f"least violated, {rep['max_violation'][i]:.3g}")
        stage(f"      start scan: the config's design and {len(rep['designs']) - 1} cell centres x {problem.n_roads} "
              f"roads (forward) in {rep['wall_s']:.1f} s + compile {rep['compile_s']:.1f} s; start at {chosen} "
              f"(objective {rep['objective'][i]:.4g}, {state})")

    try:
        out, timing = D.run(problem, progress=DR.progress_line(problem, stage), scan_progress=scan_line)
    except SimulationError as e:
        return fail(str(e), EXIT_DIVERGED), None
    stage(f"      {out.message}")
    rows = DR.constraint_table(problem, out.best, out.lam)
    degen = DR.degeneracy(problem, out.best, rows)
    if out.status == "infeasible":
        blocked = [r["name"].replace(" bounds", "").split("[")[0] for r in rows[len(D.CONSTRAINTS):] if r["active"]]
        hint = (f"; the search ended against the bounds of {', '.join(blocked)}: widen design."
                f"{'/'.join(D.FREE[b].bounds_key for b in blocked)}") if blocked else ""
        stage(DR.format_constraints(rows))  # the table on stdout, before the one line of the error on stderr
        return fail(f"{out.message}{hint}, or relax the constraint (design.constraints, its limit)", EXIT_INPUT), out

    answer = problem.values(out.best.z)
    unit = D.OBJECTIVES[design["objective"]][1]
    stage("      answer: " + ", ".join(f"{f.title} = {answer[f.title]:.4g} {f.unit}" for f in problem.free)
          + f"; objective {out.best.f:.4g} {unit} (start {out.history[0].f:.4g} {unit})"
          + (" [linear estimate]" if linear else ""))
    stage(DR.format_constraints(rows))
    if degen:
        stage("      " + degen["text"])

    axes = values = None
    map_s = map_compile = 0.0
    if design["map_points"] and len(problem.free) >= 2:
        P = design["map_points"]
        stage(f"[3/4] objective map: {P} x {P} designs x {each} (forward only) ...")

        def grid_progress(done, total, wall):
            stage(f"      {done}/{total} designs  [{wall:.1f} s]")

        axes, values, map_s, map_compile = D.grid(problem, P, progress=grid_progress)
    else:
        stage("[3/4] objective map skipped (design.map_points = 0 or a single free variable)")
    timing.update({"map_s": map_s, "map_compile_s": map_compile, "map_points": design["map_points"],
                   "total_s": time.perf_counter() - t_all})

    stage(f"[4/4] writing {out_dir}{os.sep}")
    for path in DR.write_outputs(out_dir, problem, out, timing, rows, degen, axes, values):
        stage(f"      {path}")
    stage(f"done in {time.perf_counter() - t_all:.1f} s")
    return EXIT_OK, out
