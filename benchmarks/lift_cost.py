"""What the supply circuit of lifting and levelling costs (docs/model.md section 11): the default vehicle's forward
program on a batch of class B roads without the circuit (today's program), with it in the model but idle (no
events, levelling off), and with levelling on and a 50 mm lift, in one process, the calls in rotation
(``benchmarks.timing.rotated_calls``), medians over rounds, compilation excluded.

    python benchmarks/lift_cost.py                   # 128 roads, 20 s at 2.5 ms, ROS34PW2, 9 rounds
    python benchmarks/lift_cost.py --method rk4 --repeats 15
"""

import argparse
import dataclasses
import os
import statistics
import sys

if __package__ in (None, ""):  # run as a script: the repository root holds the benchmarks package
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import diffsusp  # noqa: E402
from benchmarks.timing import rotated_calls, scenario_arguments  # noqa: E402
from diffsusp.core import road as R  # noqa: E402


def main(argv=None):
    ap = scenario_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]), batch=128, repeats=9)
    args = ap.parse_args(argv)
    diffsusp.configure()

    speed = 10 / 3.6
    opts = diffsusp.Options(duration_s=args.duration, dt_s=args.dt, save_every=0, method=args.method)
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    length = R.road_length_m(args.duration, speed)
    roads = jax.vmap(lambda k: R.iso8608_road(k, "B", length_m=length, speed_mps=speed))(keys)
    p = diffsusp.default_params()
    f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
    lifting = diffsusp.replace(p, operation__k_p_per_s=f(1 / 3), operation__k_i_per_s2=f(1 / 27),
                               operation__event_start_s=f([2.0]), operation__event_height_m=f([0.05]),
                               operation__event_rate_mps=f([0.01]))
    circuit = dataclasses.replace(opts, operation=True)
    cases = {"no circuit (today's program)": (p, opts), "circuit idle": (p, circuit),
             "levelling on, a 50 mm lift": (lifting, circuit)}
    calls = []
    for params, o in cases.values():
        fn = jax.jit(lambda pp, w, o=o: diffsusp.simulate(pp, w, o).metrics["pressure_band_bar"])
        jax.block_until_ready(fn(params, roads))
        calls.append((fn, (params, roads)))
    walls = rotated_calls(calls, args.repeats)
    base = statistics.median(walls[0])
    print(f"{args.batch} class B roads x {args.duration:g} s at dt {args.dt:g} s, {args.method}, "
          f"{jax.device_count()} device(s); medians of {args.repeats} rounds in rotation")
    print(f"{'run':<32}{'s per call':>12}{'simulated s per s':>20}{'vs no circuit':>15}")
    for name, ts in zip(cases, walls):
        m = statistics.median(ts)
        print(f"{name:<32}{m:>12.3f}{args.batch * args.duration / m:>20.0f}{100 * (m / base - 1):>+14.0f}%")


if __name__ == "__main__":
    main()
