"""Why the default integrator is ROS34PW2 with a hydraulic W: RK4, ROS34PW2 (hydraulic W) and ROS34PW2
(dense exact Jacobian) over orifice diameters (docs/model.md).

Runs the default vehicle on one class B road at 10 km/h for 20 s with each method and orifice, and prints
the front-left pressure band, the divergence time (if any) and the median wall time of 3 runs after
compilation. Writes results/integrator_choice/integrator_choice.json.

    python studies/integrator_choice.py [--out DIR]
"""

import argparse
import json
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp

import diffsusp
from diffsusp.core import road

SPEED = 10 / 3.6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/integrator_choice", help="output folder")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    diffsusp.configure()  # float64 and the XLA:CPU options, before the first computation
    params = diffsusp.default_params()
    wheel = road.iso8608_road(jax.random.PRNGKey(0), "B", length_m=road.road_length_m(20.0, SPEED), speed_mps=SPEED)
    rows = []
    print(f"{'orifice mm':>10} {'method':>16} {'band FL bar':>12} {'diverged at s':>14} {'wall s':>8}")
    for d_mm in (6.0, 4.0, 3.0, 2.0, 1.0):
        p = diffsusp.replace(params, accumulator__orifice_m=jnp.asarray(d_mm * 1e-3))
        for method in ("rk4", "rosenbrock", "rosenbrock-dense"):
            opts = diffsusp.Options(method=method, save_every=0)
            res = jax.block_until_ready(diffsusp.simulate(p, wheel, opts))
            walls = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(diffsusp.simulate(p, wheel, opts))
                walls.append(time.perf_counter() - t0)
            step = int(res.diverged_step)
            row = {
                "orifice_mm": d_mm,
                "method": method,
                "pressure_band_FL_bar": None if step >= 0 else float(res.metrics["pressure_band_bar"][0]),
                "diverged_at_s": None if step < 0 else step * opts.dt_s,
                "wall_s_median": statistics.median(walls),
            }
            rows.append(row)
            band = "-" if row["pressure_band_FL_bar"] is None else f"{row['pressure_band_FL_bar']:.4f}"
            div = "-" if row["diverged_at_s"] is None else f"{row['diverged_at_s']:.3f}"
            print(f"{d_mm:>10.1f} {method:>16} {band:>12} {div:>14} {row['wall_s_median']:>8.2f}")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "integrator_choice.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
