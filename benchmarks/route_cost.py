"""What a route costs: the default vehicle's forward program on a batch of class B roads without a route, with
a route (docs/model.md section 10) whose ground the batch shares (its speeds per trajectory, as a Monte-Carlo
study's cases) or has per trajectory, and with the shared route and the stability metrics (``vehicle.cg_z_m`` >
0), in one process, the calls alternated, medians over repeats, compilation excluded.

    python benchmarks/route_cost.py                  # 64 roads, 20 s at 2.5 ms, ROS34PW2, 15 rounds
    python benchmarks/route_cost.py --batch 256 --method rk4 --repeats 9
"""

import argparse
import dataclasses
import os
import sys

if __package__ in (None, ""):  # run as a script: the repository root holds the benchmarks package
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import diffsusp  # noqa: E402
from benchmarks.timing import class_b_roads, compare_forward_programs, scenario_arguments  # noqa: E402
from diffsusp.core import route as RT  # noqa: E402


def main(argv=None):
    ap = scenario_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]), batch=64, repeats=15)
    args = ap.parse_args(argv)
    diffsusp.configure()

    speed = 10 / 3.6
    opts = diffsusp.Options(duration_s=args.duration, dt_s=args.dt, save_every=0, metrics_from_s=5.0,
                            method=args.method)
    # 20 m level, 30 m of 8 % grade and 2 % cross-slope in a 30 m bend, then level; 5 m transitions
    route = RT.make([20.0, 30.0, 200.0], [0.0, 0.08, 0.0], [0.0, 0.02, 0.0], [0.0, 1 / 30, 0.0], [speed] * 3, speed,
                    5.0)
    roads = class_b_roads(args, speed)
    per_trajectory = lambda a: jnp.broadcast_to(a, (args.batch,) + a.shape)  # noqa: E731
    routed = dataclasses.replace(roads, route=jax.tree.map(per_trajectory, route))
    # A Monte-Carlo study's batch: the speeds per trajectory, the geometry shared (route.batch_axes)
    shared = dataclasses.replace(roads, route=dataclasses.replace(
        route, speed_mps=per_trajectory(route.speed_mps), start_speed_mps=per_trajectory(route.start_speed_mps)))
    p = diffsusp.default_params()
    tall = diffsusp.replace(p, vehicle__cg_z_m=jnp.asarray(2.0))
    support = dataclasses.replace(opts, support=(0, 2, 1))  # (FL+FR) (RR) (RL), counter-clockwise
    compare_forward_programs({"no route": (p, roads, opts), "route, one ground for the batch": (p, shared, opts),
                              "route, a ground per trajectory": (p, routed, opts),
                              "route + stability (cg_z_m = 2 m)": (tall, shared, support)}, args, "no route")


if __name__ == "__main__":
    main()
