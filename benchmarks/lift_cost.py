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
import sys

if __package__ in (None, ""):  # run as a script: the repository root holds the benchmarks package
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax.numpy as jnp  # noqa: E402

import diffsusp  # noqa: E402
from benchmarks.timing import class_b_roads, compare_forward_programs, scenario_arguments  # noqa: E402


def main(argv=None):
    ap = scenario_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]), batch=128, repeats=9)
    args = ap.parse_args(argv)
    diffsusp.configure()

    opts = diffsusp.Options(duration_s=args.duration, dt_s=args.dt, save_every=0, method=args.method)
    roads = class_b_roads(args)
    p = diffsusp.default_params()
    f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
    lifting = diffsusp.replace(p, operation__k_p_per_s=f(1 / 3), operation__k_i_per_s2=f(1 / 27),
                               operation__event_start_s=f([2.0]), operation__event_height_m=f([0.05]),
                               operation__event_rate_mps=f([0.01]))
    circuit = dataclasses.replace(opts, operation=True)
    compare_forward_programs({"no circuit (today's program)": (p, roads, opts), "circuit idle": (p, roads, circuit),
                              "levelling on, a 50 mm lift": (lifting, roads, circuit)}, args, "no circuit")


if __name__ == "__main__":
    main()
