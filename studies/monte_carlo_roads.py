"""Monte-Carlo road study: accumulator off / 0.75 L at 30 bar / sized design x 5, 10, 15 km/h x ISO 8608
classes A, B, C, on the same random roads for every case (docs/montecarlo.md).

Each of the 27 cases runs the default vehicle for 20 s with the paper's 1e4 N impact at 10 s, on ``--roads``
roads (default 1000, the study's target). It is an ordinary ``diffsusp montecarlo`` run: chunks of vmapped
roads sharded over all devices, each chunk saved atomically, so ``--resume`` continues a killed or
``--max-chunks``-limited run and loses nothing; the statistics, figures and per-road tables land in --out.

The "sized" design defaults to the answer of the sizing study (``studies/size_accumulator.py``, docs/design.md:
4 L at 178.9 bar with the 4 mm orifice, from 64 class B roads at 10 km/h); another design is given with
--sized-volume-L / --sized-precharge-bar / --sized-orifice-mm.

Cost. The default method is RK4 at 1 ms (0.04% from a Radau reference on the pressure band with the 4 mm
orifice; it diverges below about 3 mm, so a smaller sized orifice switches to the default ROS34PW2, several
times dearer). On the roughest cases (class C, 15 km/h) RK4 also diverges on a few roads with the 4 mm
orifice: those roads are recomputed with ROS34PW2 (``montecarlo.fallback_method``), so that the harshest
roads are not dropped from the statistics; stats.json counts them (n_fallback).

``--benchmark 8,32,128`` measures roads per second at each batch size and stops; the progress bar prints
the rate and the time left during a run; docs/montecarlo.md gives the time of the full study. Unless XLA_FLAGS
already fixes it, this script asks XLA for one CPU device per core before JAX starts.

    python studies/monte_carlo_roads.py [--roads 1000] [--out results/monte_carlo_roads] [--resume]
        [--max-chunks N] [--chunk-size 512] [--sized-volume-L 4] [--sized-precharge-bar 178.9]
        [--sized-orifice-mm 4] [--method rk4|rosenbrock] [--benchmark 8,32,128]
"""

import argparse
import os
import sys
import time

import diffsusp

# float64, the XLA:CPU options and a CPU device per core, before JAX starts (an explicit count in XLA_FLAGS wins)
if "--xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
    diffsusp.configure()
else:
    diffsusp.configure(cpu_devices=os.cpu_count() or 1)

from diffsusp.io import files  # noqa: E402
from diffsusp.studies.montecarlo import study as MC  # noqa: E402
from diffsusp.errors import ConfigError  # noqa: E402

ROADS = 1000  # roads per case of the full study
SPEEDS_KMH = (5.0, 10.0, 15.0)
CLASSES = ("A", "B", "C")
# The answer of studies/size_accumulator.py (docs/design.md).
SIZED = {"volume_L": 4.0, "precharge_bar": 178.9, "orifice_mm": 4.0}
RK4_MIN_ORIFICE_MM = 3.0  # below it RK4 at 1 ms diverges (docs/model.md)


def overrides(args) -> list:
    """The study as ``section.key=value`` overrides of the default vehicle."""
    sized = f"sized {args.sized_volume_L:g} L / {args.sized_precharge_bar:g} bar"
    designs = [
        '{name = "accumulator off", "accumulator.connected" = false}',
        '{name = "0.75 L / 30 bar", "accumulator.volume_L" = 0.75, "accumulator.precharge_bar" = 30.0}',
        f'{{name = "{sized}", "accumulator.volume_L" = {args.sized_volume_L!r}, '
        f'"accumulator.precharge_bar" = {args.sized_precharge_bar!r}, '
        f'"accumulator.orifice_mm" = {args.sized_orifice_mm!r}}}',
    ]
    method = args.method or ("rk4" if args.sized_orifice_mm >= RK4_MIN_ORIFICE_MM else "rosenbrock")
    return [
        f"solver.method={method}",
        f"solver.duration_s={args.duration_s!r}",
        f"montecarlo.n_roads={args.roads}",
        f"montecarlo.chunk_size={args.chunk_size}",
        "montecarlo.fallback_method=" + ("rosenbrock" if method == "rk4" else '""'),
        f"montecarlo.seed={args.seed}",
        "montecarlo.classes=[" + ", ".join(f'"{c}"' for c in CLASSES) + "]",
        "montecarlo.speeds_kmh=[" + ", ".join(f"{v:g}" for v in SPEEDS_KMH) + "]",
        "montecarlo.designs=[" + ", ".join(designs) + "]",
        'montecarlo.metrics=["peak_pressure_bar", "impact_pressure_bar", "pressure_band_bar", "height_change_mm"]',
        'montecarlo.criteria=["impact_pressure_bar > 20", "height_change_mm > 50"]',
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/monte_carlo_roads", help="output folder")
    ap.add_argument("--roads", type=int, default=ROADS, help=f"roads per case (default {ROADS})")
    ap.add_argument("--chunk-size", type=int, default=512,
                    help="simulations per chunk (default 512: 256 per device on a 2-core CPU)")
    ap.add_argument("--seed", type=int, default=0, help="base seed of the roads (default 0)")
    ap.add_argument("--duration-s", dest="duration_s", type=float, default=20.0, help="simulated time per road, s")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out")
    ap.add_argument("--max-chunks", type=int, default=None, help="compute at most N chunks, then stop")
    ap.add_argument("--method", choices=("rk4", "rosenbrock"), default=None,
                    help="integrator (default rk4, or rosenbrock if the sized orifice is below "
                         f"{RK4_MIN_ORIFICE_MM:g} mm)")
    ap.add_argument("--sized-volume-L", dest="sized_volume_L", type=float, default=SIZED["volume_L"],
                    help=f"volume of the sized design, L (default {SIZED['volume_L']:g}, the sizing study's answer)")
    ap.add_argument("--sized-precharge-bar", dest="sized_precharge_bar", type=float,
                    default=SIZED["precharge_bar"],
                    help=f"precharge of the sized design, bar (default {SIZED['precharge_bar']:g}, the sizing study's answer)")
    ap.add_argument("--sized-orifice-mm", dest="sized_orifice_mm", type=float, default=SIZED["orifice_mm"],
                    help=f"orifice of the sized design, mm (default {SIZED['orifice_mm']:g}, the sizing study's answer)")
    ap.add_argument("--benchmark", metavar="SIZES", default=None,
                    help="comma-separated batch sizes: measure roads per second at each, write benchmark.json, stop")
    args = ap.parse_args(argv)
    try:
        study = MC.load(None, overrides(args))
        if args.benchmark:
            return benchmark(study, [int(b) for b in args.benchmark.split(",")], args.out)
        print(f"{study.n_cases} cases x {study.n_roads} roads = {study.n_items} simulations of "
              f"{study.opts.duration_s:g} s ({study.opts.method}); output {args.out}", flush=True)
        MC.run(study, args.out, resume=args.resume, max_chunks=args.max_chunks)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def benchmark(study, sizes, out) -> int:
    import jax

    print(f"throughput of {study.opts.duration_s:g} s roads ({study.opts.method}, dt {study.opts.dt_s:g} s) on "
          f"{len(jax.devices())} {jax.devices()[0].platform} device(s), {os.cpu_count()} CPU core(s); "
          f"load average {os.getloadavg()[0]:.1f}", flush=True)
    rows = MC.throughput(study, sizes, repeats=1)
    doc = {"duration_s": study.opts.duration_s, "method": study.opts.method, "dt_s": study.opts.dt_s,
           "devices": [str(d) for d in jax.devices()], "cpu_count": os.cpu_count(),
           "load_average_1min": os.getloadavg()[0], "measured_at": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows}
    best = max(rows, key=lambda r: r["roads_per_s"])
    total = study.n_cases * ROADS
    doc["full_study_estimate_s"] = total / best["roads_per_s"]
    print(f"the full study ({total} roads) at the best rate, {best['roads_per_s']:.2f} roads/s "
          f"(batch {best['batch']}): "
          f"{total / best['roads_per_s'] / 60:.0f} min; in 15 min: {int(900 * best['roads_per_s'])} roads, "
          f"{int(900 * best['roads_per_s'] / study.n_cases)} per case")
    files.write_text(os.path.join(out, "benchmark.json"), files.to_json(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
