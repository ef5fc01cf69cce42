"""The step chosen from a tolerance, checked on roads the pilot did not see (docs/model.md quotes the table).

    python studies/step_choice.py [--tolerance BAR] [--roads N] [--method M] [--stability-margin F] [--cases NAME ...]

For each case: ``diffsusp.stepsize.choose_step`` on the case's pilot roads (the first eight, as
``diffsusp.setup.build.PILOT_ROADS``, or the one profile), then the run at the chosen step on ``--roads`` roads (the pilot's and as many unseen ones) and
the same roads at a fine reference step (0.25 ms, extremes from the cubic between steps, the same program
for both); per metric, the largest difference over roads and cylinders. Cases: the default scenario (class B
road at 10 km/h, 20 s, the impact at 10 s), a class C road at 15 km/h, the 1 mm orifice on that road, the
1 mm orifice over a 20 mm bump (4 s, no impact, the band over the whole run), and a small accumulator that
bottoms (0.2 L, class C at 15 km/h: hard stops).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import diffsusp  # noqa: E402

diffsusp.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffsusp.core import road, stepsize  # noqa: E402
from diffsusp.setup.config import ROAD_DS_M
from diffsusp.setup.build import PILOT_ROADS  # noqa: E402
from diffsusp.core.simulate import simulate, simulate_at  # noqa: E402
from diffsusp.units import KMH, LITRE  # noqa: E402

METRICS = ("pressure_band_bar", "peak_pressure_bar", "min_pressure_bar", "impact_pressure_bar", "height_change_mm",
           "suspension_travel_mm", "wk_rms_accel_mps2", "dynamic_tyre_load")
REFERENCE_DT_S = 2.5e-4


def random_roads(road_class, speed_kmh, duration_s, n, seed=0):
    base = jax.random.PRNGKey(seed)
    keys = jnp.stack([base] + [jax.random.fold_in(base, i) for i in range(1, n)])
    speed = speed_kmh * KMH
    length = road.road_length_m(duration_s, speed)
    return jax.vmap(lambda k: road.iso8608_road(k, road_class, length_m=length, speed_mps=speed, ds_m=ROAD_DS_M))(keys)


def bump(height_m=0.02, length_m=0.5, start_m=1.0, speed_kmh=10.0):
    s = np.linspace(start_m, start_m + length_m, 101)
    h = 0.5 * height_m * (1.0 - np.cos(2.0 * np.pi * (s - start_m) / length_m))
    wheel = road.profile_from_arrays(s, h, h, speed_kmh * KMH)
    return jax.tree.map(lambda a: a[None], wheel)


def cases(n_roads):
    p0 = diffsusp.default_params()
    opts20 = diffsusp.Options(duration_s=20.0, save_every=0)
    return {
        "default (B, 10 km/h)": (p0, random_roads("B", 10.0, 20.0, n_roads), opts20),
        "class C, 15 km/h": (p0, random_roads("C", 15.0, 20.0, n_roads), opts20),
        "1 mm orifice, C, 15 km/h": (diffsusp.replace(p0, accumulator__orifice_m=jnp.asarray(1e-3)),
                                     random_roads("C", 15.0, 20.0, n_roads), opts20),
        "1 mm orifice, 20 mm bump": (diffsusp.replace(p0, accumulator__orifice_m=jnp.asarray(1e-3),
                                                      impact__force_N=jnp.asarray(0.0)),
                                     bump(), diffsusp.Options(duration_s=4.0, metrics_from_s=0.0, save_every=0)),
        "0.2 L accumulator, C, 15 km/h": (diffsusp.replace(p0, accumulator__volume_m3=jnp.asarray(0.2 * LITRE)),
                                          random_roads("C", 15.0, 20.0, n_roads), opts20),
    }


def first(wheel, n):
    return jax.tree.map(lambda a: a[:n], wheel)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tolerance", type=float, default=stepsize.TOLERANCE_BAR, help="bar (default %(default)g)")
    ap.add_argument("--roads", type=int, default=24, help="roads checked per random-road case (default %(default)d)")
    ap.add_argument("--method", default="rosenbrock", help="rosenbrock or rk4 (default %(default)s)")
    ap.add_argument("--stability-margin", type=float, default=1.0,
                    help="the chosen step this factor inside the first unstable step of the ladder (solver.method = "
                         "\"auto\" gives rk4 2; default %(default)g)")
    ap.add_argument("--cases", nargs="*", default=None, help="names (default all)")
    args = ap.parse_args(argv)
    rows = []
    for name, (params, wheels, opts) in cases(args.roads).items():
        if args.cases and name not in args.cases:
            continue
        opts = dataclasses.replace(opts, method=args.method)
        t0 = time.perf_counter()
        choice = stepsize.choose_step(params, first(wheels, PILOT_ROADS), opts, args.tolerance,
                                      stability_margin=args.stability_margin)
        pilot_s = time.perf_counter() - t0
        # As solver.dt_s = "auto" runs it: the extremes between steps and the end sample at any chosen step.
        chosen = simulate(params, wheels, dataclasses.replace(opts, dt_s=choice.dt_s, cubic_extremes=True))
        ref = simulate_at(params, wheels, dataclasses.replace(opts, dt_s=REFERENCE_DT_S), REFERENCE_DT_S)
        stable = bool(np.all(np.asarray(chosen.diverged_step) < 0)) and bool(np.all(np.asarray(ref.diverged_step) < 0))
        err = {m: float(np.max(np.abs(np.asarray(chosen.metrics[m]) - np.asarray(ref.metrics[m])))) for m in METRICS}
        rows.append((name, choice, err, stable, pilot_s, int(wheels.h.shape[0])))
        print(f"{name}: dt {choice.dt_s * 1e3:.4g} ms (pilot estimate {choice.error_bar:.3g} bar, {pilot_s:.0f} s), "
              f"{'stable' if stable else 'DIVERGED'}, " + ", ".join(f"{m} {e:.2g}" for m, e in err.items()), flush=True)
    print()
    margin = f", margin {args.stability_margin:g}" if args.stability_margin != 1 else ""
    print(f"| case ({args.method}{margin}, tolerance {args.tolerance:g} bar) | dt chosen | pilot estimate | roads | "
          "band | peak | min | impact | height | travel | Wk | tyre load |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, choice, err, stable, _, n in rows:
        cells = [f"{err[m]:.2g}" for m in METRICS]
        print(f"| {name} | {choice.dt_s * 1e3:.4g} ms | {choice.error_bar:.2g} bar | {n}{'' if stable else ' (diverged)'} | "
              + " | ".join(cells) + " |")
    print("errors against the 0.25 ms reference: bar (band, peak, min, impact), mm (height, travel), m/s^2 (Wk), "
          "- (tyre load)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
