"""Elementwise operations a trajectory-step of the compiled forward program, per model function
(docs/performance.md, "The road at a step's distinct times, and the W-matrix's structural zeros").

Every function of the model's modules is wrapped in a ``jax.named_scope`` of its name, the forward program of
the benchmark (``programs.forward_program``, the default vehicle on class B roads, float64, one CPU device, one
native block of ``--batch`` trajectories) is compiled, and the elementwise operations of its optimised HLO are
counted:

- in the step loop's body, once a step;
- in the chunk's body outside the step loop (the road sampled ahead for a chunk of steps), divided by the
  steps of a chunk.

An operation inside a fused kernel counts the smaller of its own elements and the kernel's output elements (a
fusion computes only the elements its output needs: a slice of a (29, B) sum computes the slice), divided by
the batch. A count, not a timing: deterministic for a program, so two trees compare without the host's noise.
The two branches of a conditional are both counted (the stops' smooth branch rarely runs).

    python benchmarks/count_ops.py [--method rk4] [--batch 128] [--top 25]
"""

import argparse
import collections
import functools
import inspect
import math
import os
import re
import sys

if __package__ in (None, ""):  # run as a script: the repository root holds the benchmarks package
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

import diffsusp  # noqa: E402
from benchmarks import programs  # noqa: E402
from diffsusp.core import hydraulics, integrate, kinematics, metrics, model, road, vehicle  # noqa: E402

ELEMENTWISE = set(
    "add subtract multiply divide maximum minimum abs negate exponential log log-plus-one sqrt rsqrt select compare "
    "and or not convert power sign floor clamp gather".split()
)
# The solver's helpers of arithmetic with structural zeros: their operations are their callers'.
ARITHMETIC = {"_prod", "_total", "_diff"}
_INSTRUCTION = re.compile(r"\s*(?:ROOT )?%\S+ = (.*?) ([\w\-]+)\(")


def _elements(shape):
    """The largest number of elements among the arrays of an HLO shape (a tuple's largest member)."""
    sizes = [math.prod(int(d) for d in dims.split(",") if d) for dims in re.findall(r"\w+\[([\d,]*)\]", shape)]
    return max(sizes, default=1)


def computations(hlo_text):
    """{name: [instruction lines]} of an HLO module's text."""
    comps, current = {}, None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head and not line.startswith(" "):
            current = head.group(1)
            comps[current] = []
        elif current is not None:
            comps[current].append(line)
    return comps


def count(comps, name, batch, cap=None, into=None):
    """Elementwise operations of computation ``name`` per trajectory, into {scope: count}; fusions, calls and
    conditionals are entered, loops are not."""
    into = collections.Counter() if into is None else into
    for line in comps[name]:
        m = _INSTRUCTION.match(line)
        if not m:
            continue
        shape, op = m.groups()
        if op == "fusion":
            count(comps, re.search(r"calls=%?([\w.\-]+)", line).group(1), batch, _elements(shape), into)
        elif op == "call":
            count(comps, re.search(r"to_apply=%?([\w.\-]+)", line).group(1), batch, cap, into)
        elif op == "conditional":
            for branch in re.findall(r"%([\w.\-]+)", re.search(r"branch_computations=\{([^}]*)\}", line).group(1)):
                count(comps, branch, batch, cap, into)
        elif op in ELEMENTWISE:
            n = _elements(shape)
            path = re.search(r'op_name="([^"]*)"', line)
            into[path.group(1) if path else "?"] += (min(n, cap) if cap else n) / batch
    return into


def step_loops(comps, n_state, batch):
    """(step body, chunk body): the loop carrying the (n_state, batch) state without a loop inside, and the
    loop whose body runs it (directly, or through the call that XLA makes of a loop it compiles as one kernel,
    ``diffsusp.runtime.SMALL_LOOP_BYTES``)."""
    carries = f"[{n_state},{batch}]"
    bodies = []
    for lines in comps.values():
        for line in lines:
            if " while(" in line and carries in line.split(" while(")[0]:
                bodies.append(re.search(r"body=%?([\w.\-]+)", line).group(1))

    def reaches(name, found):
        """Whether computation ``name`` or one it calls has a line for which ``found`` is true."""
        lines = comps[name]
        called = [m.group(1) for x in lines if " call(" in x for m in [re.search(r"to_apply=%?([\w.\-]+)", x)] if m]
        return any(found(x) for x in lines) or any(reaches(c, found) for c in called)

    inner = [b for b in bodies if not reaches(b, lambda x: " while(" in x)]
    step = max(inner, key=lambda b: len(comps[b]))
    runs_step = re.compile(rf"body=%?{re.escape(step)}\b")
    chunk = next(b for b in bodies if b not in inner and reaches(b, runs_step.search))
    return step, chunk


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--method", default="rosenbrock", choices=("rosenbrock", "rk4"), help="integration method")
    ap.add_argument("--batch", type=int, default=128, help="trajectories in the native block (default 128)")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds (sets the chunk; default 2)")
    ap.add_argument("--top", type=int, default=25, help="functions listed (default 25)")
    args = ap.parse_args()
    diffsusp.configure()
    known = set()
    for module in (model, hydraulics, kinematics, vehicle, road, integrate, metrics):
        for name, f in list(vars(module).items()):
            if inspect.isfunction(f) and f.__module__ == module.__name__ and name not in ARITHMETIC:
                known.add(name)

                def scoped(*a, _f=f, _name=name, **k):
                    with jax.named_scope(_name):
                        return _f(*a, **k)

                setattr(module, name, functools.wraps(f)(scoped))
    prog = programs.forward_program(args.duration, args.method, 1)
    keys, params = programs.road_keys(args.batch, 0), programs.scenario_params(args.duration)
    comps = computations(prog.fn.lower(*prog.place((keys,), (params,))).compile().as_text())
    opts = programs.scenario_options(args.duration, args.method)
    n_state, n_steps = model.layout(opts).size, opts.n_steps
    chunk_steps = integrate.chunk_length(n_steps, 1)
    step, chunk = step_loops(comps, n_state, args.batch)
    in_step = count(comps, step, args.batch)
    in_chunk = count(comps, chunk, args.batch)

    def by_function(counter, per=1.0):
        out = collections.Counter()
        for path, n in counter.items():
            names = [s for s in path.split("/") if s in known]
            out[names[-1] if names else "(the step's own)"] += n / per
        return out

    step_total, chunk_total = sum(in_step.values()), sum(in_chunk.values()) / chunk_steps
    print(f"{args.method}, batch {args.batch}, float64, 1 CPU device: elementwise operations a trajectory-step")
    print(f"  step loop {step_total:8.0f}")
    print(f"  chunk, outside the step loop (per step of its {chunk_steps}) {chunk_total:8.0f}")
    print(f"  total {step_total + chunk_total:8.0f}")
    print("  by function (innermost model function of each operation):")
    rows = by_function(in_step) + by_function(in_chunk, chunk_steps)
    for name, n in rows.most_common(args.top):
        print(f"    {n:8.1f}  {name}")


if __name__ == "__main__":
    main()
