"""Where a step of the forward program goes, on one CPU device (docs/performance.md, "Where the step's time
goes: the work in the kernels, not their dispatch").

Two tables for one method (the default vehicle on class B roads, float64, ``programs.forward_program``):

1. Wall time of a step against the number of trajectories in the native batch (median of ``--repeats``
   calls after compilation; a batch above ``Options.batch_block``, 128, runs as blocks one after another).
   The time at 1-8 trajectories is mostly the fixed cost of a step (dispatching its XLA kernels); the slope
   between the two largest batches is the marginal cost of a trajectory, the work inside the kernels.
2. A ``jax.profiler`` trace of one call at ``--batch``: the XLA kernels that run on every step, their
   number and their time per trajectory-step, the largest ones and the kernel kinds (the name XLA gives a
   fusion: its root operations). The profiler adds a fixed cost to every kernel, so the sum reads higher
   than table 1; compare kernels with each other, not with the wall time.

    python benchmarks/profile_step.py [--method rk4] [--batch 128] [--batches 1 8 32 128] [--duration 1]
        [--separate-kernels]

``diffsusp.configure()`` has XLA compile the step loop as one kernel (``diffsusp.runtime.SMALL_LOOP_BYTES``);
the profiler then sees one call a chunk and table 2 lists no kernel of the step. ``--separate-kernels``
compiles the step as XLA does by default, as separate kernels dispatched one by one, for table 2 and for
table 1 of that program.

Writes ``--out``/profile_step.json (default results/profile_step). Time nothing else on the machine meanwhile.
"""

import argparse
import collections
import glob
import gzip
import json
import os
import statistics
import sys
import tempfile
import time

if __package__ in (None, ""):  # run as a script: the repository root holds the benchmarks package
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

import diffsusp  # noqa: E402
from benchmarks import programs  # noqa: E402
from diffsusp.io import files  # noqa: E402
from diffsusp import runtime

# Names of the trace events that contain kernels rather than being one (the executor, loops and conditionals,
# Python frames).
_CONTAINERS = ("$", "Thunk", "while", "cond")


def kernel_times(events, n_steps, n_traj):
    """From trace events (dicts with 'name', 'ph', 'dur' in us): the kernels that ran on every step (at least
    0.9 calls a step), as {name: (ns per trajectory-step, calls per step)}, largest first."""
    total = collections.defaultdict(float)
    calls = collections.Counter()
    for e in events:
        if e.get("ph") != "X" or "dur" not in e or e["name"].startswith(_CONTAINERS):
            continue
        total[e["name"]] += e["dur"]
        calls[e["name"]] += 1
    rows = {k: (total[k] * 1e3 / (n_steps * n_traj), calls[k] / n_steps) for k in total if calls[k] >= 0.9 * n_steps}
    return dict(sorted(rows.items(), key=lambda kv: -kv[1][0]))


def kernel_kinds(rows):
    """{kind: ns per trajectory-step} of :func:`kernel_times` rows, the kind being the name without its
    numbering (``divide_add_fusion.2`` -> ``divide_add_fusion``), largest first."""
    kinds = collections.defaultdict(float)
    for name, (ns, _) in rows.items():
        kinds[name.split(".")[0]] += ns
    return dict(sorted(kinds.items(), key=lambda kv: -kv[1]))


def _n_steps(duration_s, method):
    return programs.scenario_options(duration_s, method).n_steps


def _program(duration_s, method, batch):
    prog = programs.forward_program(duration_s, method, 1)
    args = prog.place((programs.road_keys(batch),), (programs.scenario_params(duration_s),))
    compiled = prog.fn.lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    return compiled, args


def step_cost(duration_s, method, batches, repeats):
    """[(batch, us per step, ns per trajectory-step)] of the forward program, one device, one block each."""
    n_steps = _n_steps(duration_s, method)
    rows = []
    for b in batches:
        compiled, args = _program(duration_s, method, b)
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            walls.append(time.perf_counter() - t0)
        t = statistics.median(walls) / n_steps
        rows.append((b, t * 1e6, t * 1e9 / b))
        print(f"  batch {b:5d}: {t * 1e6:8.1f} us per step, {t * 1e9 / b:7.0f} ns per trajectory-step", flush=True)
    return rows


def traced(duration_s, method, batch):
    """:func:`kernel_times` of one profiled call of the forward program at this batch."""
    compiled, args = _program(duration_s, method, batch)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            jax.block_until_ready(compiled(*args))
        (path,) = glob.glob(d + "/**/*.trace.json.gz", recursive=True)
        with gzip.open(path) as f:
            events = json.load(f)["traceEvents"]
    return kernel_times(events, _n_steps(duration_s, method), batch)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--method", default="rosenbrock", choices=("rosenbrock", "rk4"), help="integration method")
    ap.add_argument("--duration", type=float, default=1.0, help="simulated seconds per call (default 1)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32, 128], help="native batches of table 1")
    ap.add_argument("--batch", type=int, default=128, help="batch of the profiled call (default 128)")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per batch after compilation (default 5)")
    ap.add_argument("--top", type=int, default=20, help="kernels listed (default 20)")
    ap.add_argument("--out", default="results/profile_step", help="output folder")
    ap.add_argument("--separate-kernels", action="store_true",
                    help="compile the step as separate kernels (XLA's default; see above)")
    args = ap.parse_args(argv)
    if args.duration <= 0 or args.repeats < 1 or args.batch < 1 or min(args.batches) < 1:
        ap.error("--duration must be > 0 s, --repeats, --batch and --batches >= 1")

    diffsusp.configure()
    if args.separate_kernels:  # before JAX starts: diffsusp's backend options, the loop threshold at 0
        loop = "xla_cpu_small_while_loop_byte_threshold="
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = flags.replace(f"{loop}{runtime.SMALL_LOOP_BYTES}", f"{loop}0")

    print(f"{args.method}, default vehicle, class {programs.ROAD_CLASS}, {args.duration:g} s at dt "
          f"{programs.DT_S * 1e3:g} ms, 1 CPU device, float64")
    print("[1] wall time of a step against the native batch")
    cost = step_cost(args.duration, args.method, args.batches, args.repeats)
    if len(cost) >= 2:
        (b0, t0, _), (b1, t1, _) = sorted(cost)[-2:]
        print(f"  marginal cost of a trajectory between batch {b0} and {b1}: {(t1 - t0) / (b1 - b0) * 1e3:.0f} ns a step")
    print(f"[2] kernels of a step, profiled call at batch {args.batch} (profiler overhead included)")
    rows = traced(args.duration, args.method, args.batch)
    total = sum(ns for ns, _ in rows.values())
    per_step = sum(n for _, n in rows.values())
    print(f"  {per_step:.0f} kernels a step, {total:.0f} ns per trajectory-step in all")
    if not rows:
        print("  (the step loop runs as one kernel: --separate-kernels lists its kernels)")
    for name, (ns, n) in list(rows.items())[: args.top]:
        print(f"  {ns:8.1f} ns  {n:4.1f} a step  {name}")
    print("  by kind:")
    kinds = kernel_kinds(rows)
    for kind, ns in list(kinds.items())[: args.top]:
        print(f"  {ns:8.1f} ns  {100 * ns / total:5.1f} %  {kind}")
    path = os.path.join(args.out, "profile_step.json")
    result = {"method": args.method, "duration_s": args.duration, "step_cost": cost, "batch": args.batch,
              "kernels_ns_per_trajectory_step": rows, "kinds_ns_per_trajectory_step": kinds}
    files.write_text(path, files.to_json(result))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
