"""How the benchmark times a program and reads its memory.

Every time is a median: of ``repeats`` calls after one warm-up call (:func:`time_program`), or of calls made
in rotation with the programs they are compared with (:func:`rotated_calls`, :func:`interleaved_calls`), so
that a slow spell of a shared machine falls on all of them alike. Compilation is timed apart: tracing and
lowering, then XLA's compilation.
"""

from __future__ import annotations

import resource
import statistics
import sys
import time

import jax
import numpy as np


def fit_exponent(x, y):
    """Least-squares slope of log y against log x (the exponent a of y ~ x^a)."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    return float(np.polyfit(lx, ly, 1)[0])


def speeds(batch, duration_s, wall_s):
    """Trajectories per second, simulated seconds per wall second and ms per trajectory of a batch of
    ``batch`` trajectories of ``duration_s`` simulated in ``wall_s``."""
    return {"trajectories_per_s": batch / wall_s, "sim_s_per_wall_s": batch * duration_s / wall_s,
            "ms_per_trajectory": 1e3 * wall_s / batch}


def time_program(jitted, args, repeats, log=None, label="", compile_repeats=1, compiled=None):
    """Compile ``jitted`` for ``args`` (timed: trace + lower, then compile; ``compile_repeats`` times from
    cleared caches, the median reported), one warm-up call, then the median of ``repeats`` timed calls
    (``repeats`` = 0: the warm-up call only, ``wall_s`` None). With ``compiled`` (an executable of
    ``jitted`` for arguments of these shapes) nothing is compiled and the compile times read 0. Returns
    (timing dict, last output, compiled)."""
    traces, compiles = [], []
    reused = compiled is not None
    for _ in range(0 if reused else max(1, compile_repeats)):
        if compile_repeats > 1:
            jax.clear_caches()  # every compilation from scratch: no trace of an earlier one is reused
        t0 = time.perf_counter()
        lowered = jitted.lower(*args)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        traces.append(t1 - t0)
        compiles.append(t2 - t1)
    if not traces:
        traces, compiles = [0.0], [0.0]
    t2 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    t3 = time.perf_counter()
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        walls.append(time.perf_counter() - t)
    totals = [a + b for a, b in zip(traces, compiles)]
    pick = totals.index(statistics.median_low(totals))
    timing = {"trace_lower_s": traces[pick], "compile_s": compiles[pick], "compile_totals_s": totals,
              "warmup_s": t3 - t2, "wall_s": statistics.median(walls) if walls else None, "walls_s": walls}
    timing["compile_total_s"] = timing["trace_lower_s"] + timing["compile_s"]
    timing["first_call_s"] = timing["compile_total_s"] + timing["warmup_s"]
    if log:
        of = f" (median of {len(totals)}: {', '.join(f'{x:.1f}' for x in totals)} s)" if len(totals) > 1 else ""
        built = ("compiled before" if reused else f"compile {timing['compile_total_s']:.1f} s (trace "
                 f"{timing['trace_lower_s']:.1f} + XLA {timing['compile_s']:.1f}){of}")
        timed = f", median of {repeats}: {timing['wall_s']:.3f} s" if walls else ""
        log(f"      {label}: {built}, warm-up {timing['warmup_s']:.2f} s{timed}")
    return timing, out, compiled


def memory_stats(compiled):
    """The compiled executable's memory analysis (bytes) and its peak estimate temp + arguments + outputs."""
    ma = compiled.memory_analysis()
    if ma is None:
        return None
    fields = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
              "generated_code_size_in_bytes")
    out = {f: int(getattr(ma, f, 0) or 0) for f in fields}
    out["peak_bytes"] = (out["temp_size_in_bytes"] + out["argument_size_in_bytes"] + out["output_size_in_bytes"]
                         - out["alias_size_in_bytes"])
    return out


def peak_rss_bytes():
    """Peak resident set size of this process so far (ru_maxrss is in KiB on Linux, bytes on macOS)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) if sys.platform == "darwin" else int(r) * 1024


def available_memory_bytes():
    """The memory available to new work (Linux's MemAvailable), bytes; None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def scenario_arguments(ap, batch: int, repeats: int):
    """The options of a side-by-side cost script (benchmarks/route_cost.py, lift_cost.py): the batch of class B
    roads, the simulated time, the step, the method and the rounds of calls in rotation."""
    ap.add_argument("--batch", type=int, default=batch, help=f"roads simulated together (default {batch})")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds (default 20)")
    ap.add_argument("--dt", type=float, default=2.5e-3, help="step, s (default 2.5e-3: the chosen default)")
    ap.add_argument("--method", default="rosenbrock", help="integrator (default rosenbrock)")
    ap.add_argument("--repeats", type=int, default=repeats, help=f"rounds of calls in rotation (default {repeats})")
    return ap


def class_b_roads(args, speed_mps=10 / 3.6):
    """The batch of ``args.batch`` class B roads (keys split from PRNGKey(0)) a cost script drives, long enough for
    ``args.duration`` at ``speed_mps``."""
    from diffsusp.core import road as R

    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    length = R.road_length_m(args.duration, speed_mps)
    return jax.vmap(lambda k: R.iso8608_road(k, "B", length_m=length, speed_mps=speed_mps))(keys)


def compare_forward_programs(cases: dict, args, against: str):
    """Compile the forward program of each case {name: (params, wheel input, Options)} (its pressure band), call
    them in rotation ``args.repeats`` times (:func:`rotated_calls`) and print a table of the medians, each against
    the first case's (``against`` names it in the header)."""
    import diffsusp

    calls = []
    for params, wheel, o in cases.values():
        fn = jax.jit(lambda pp, w, o=o: diffsusp.simulate(pp, w, o).metrics["pressure_band_bar"])
        jax.block_until_ready(fn(params, wheel))
        calls.append((fn, (params, wheel)))
    walls = rotated_calls(calls, args.repeats)
    print(f"{args.batch} class B roads x {args.duration:g} s at dt {args.dt:g} s, {args.method}, "
          f"{jax.device_count()} device(s); medians of {args.repeats} rounds in rotation")
    print_rotation(list(cases), walls, args.batch * args.duration, against)


def print_rotation(labels, walls, simulated_s: float, against: str, base: int = 0, as_ratio: bool = False):
    """The table of calls timed in rotation (:func:`rotated_calls`): each label's median wall time, simulated
    seconds per wall second (``simulated_s`` a call) and its time against ``walls[base]``'s (named ``against``),
    as a percentage more or, ``as_ratio``, as that call's speed over its own."""
    ref = statistics.median(walls[base])
    width, last = max(map(len, labels)) + 4, len(against) + 6
    print(f"{'run':<{width}}{'s per call':>12}{'simulated s per s':>20}{'vs ' + against:>{last}}")
    for name, ts in zip(labels, walls):
        m = statistics.median(ts)
        versus = f"{ref / m:>{last - 1}.2f}x" if as_ratio else f"{100 * (m / ref - 1):>+{last - 1}.0f}%"
        print(f"{name:<{width}}{m:>12.3f}{simulated_s / m:>20.0f}{versus}")


def rotated_calls(calls, repeats):
    """Wall times of ``repeats`` rounds in which each (compiled, args) of ``calls`` is called once, in turn:
    a spell in which this shared machine runs slower falls on all of them alike, not on one."""
    walls = [[] for _ in calls]
    for _ in range(repeats):
        for (fn, args), w in zip(calls, walls):
            t = time.perf_counter()
            jax.block_until_ready(fn(*args))
            w.append(time.perf_counter() - t)
    return walls


def interleaved_calls(fn_a, fn_b, args, repeats):
    """Median wall times of fn_a and fn_b called alternately (a, b, a, b, ...) and the median of the
    ratios a / b of each adjacent pair: a drift of the machine's speed over the run cancels in the ratio."""
    a, b = rotated_calls([(fn_a, args), (fn_b, args)], repeats)
    return statistics.median(a), a, statistics.median(b), b, statistics.median(x / y for x, y in zip(a, b))
