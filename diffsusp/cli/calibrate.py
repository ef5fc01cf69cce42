"""``diffsusp calibrate``: fit free config keys to a measured pressure (and height) trace."""

from __future__ import annotations

import os

from ..errors import EXIT_OK, NO_VALUE, ConfigError
from . import EXIT_CODES, add_command, check_out, stage, within_budget


def _epilog() -> str:
    from ..setup import schema
    from ..studies.calibration import section as calibration

    bounds = "\n".join(f"  {k:<34} [{lo:g}, {hi:g}]" for k, (lo, hi) in calibration.DEFAULT_BOUNDS.items())
    return f"""\
the config file's section (every key optional; --trace, --free and --steps win over it):
{schema.help_text((calibration.SECTION,))}
for example:
  [calibrate]
  trace_csv = "field.csv"        measured trace: header t_s,pressure_bar or t_s,pressure_bar,height_mm
  free = ["vehicle.tyre_stiffness_N_per_m", "accumulator.orifice_mm"]
  corner = "FL"
  [calibrate.bounds]             plausible bounds [lo, hi] in the keys' units
  "accumulator.orifice_mm" = [1.5, 10.0]

default bounds (physically plausible ranges, in the keys' units):
{bounds}
  any other float key                [start / 3, start x 3]
The road in the config must be the road of the trace
(road.kind = "profile" with the measured profile, or the ISO 8608 road of a synthetic trace's seed).

outputs (in --out DIR, default results/calibrate/):
  calibration.json   start and fitted values, bounds, misfit before and after, loss history (written
                     after every iteration with "status": "running", so an interrupted fit keeps them)
  fit_trace.csv      measured, start and fitted series at the measured times (bar, mm)
  calibration.png    measured vs fitted against time, loss against iteration

example:
  diffsusp calibrate --config truck.toml --trace field.csv --free vehicle.tyre_stiffness_N_per_m oil.bulk_modulus_Pa

{EXIT_CODES}"""


def register(sub):
    p = add_command(
        sub, "calibrate", help="fit model parameters to a measured pressure (and height) trace by gradient descent",
        description="Fit free parameters of the configured vehicle to a measured trace of one cylinder's\n"
        "pressure (and the platform height) by L-BFGS (or Adam) on the gradient through the simulation\n"
        "(forward mode), within bounds.", epilog=_epilog(), out=os.path.join("results", "calibrate"))
    p.add_argument("--trace", metavar="FILE.csv", help="measured trace (wins over calibrate.trace_csv)")
    p.add_argument("--free", nargs="+", metavar="SECTION.KEY", help="config keys to fit (win over calibrate.free)")
    p.add_argument("--steps", type=int, metavar="N", help="iterations at most (wins over calibrate.steps)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..setup import config
    from ..studies.calibration import study as calibration

    cfg = config.load_config(args.config, args.set, sections=(calibration.SECTION,))
    settings = cfg.pop(calibration.SECTION.name)  # the rest is the model's config, as calibration.json records it
    if args.trace:
        settings["trace_csv"] = args.trace
    if args.free:
        settings["free"] = list(args.free)
    if args.steps is not None:
        if not 0 <= args.steps <= calibration.MAX_STEPS:
            raise ConfigError("--steps", args.steps, f"an integer in [0, {calibration.MAX_STEPS}]")
        settings["steps"] = args.steps
    trace_csv, free = settings["trace_csv"], settings["free"]
    if not trace_csv:
        raise ConfigError(calibration.TRACE_KEY, NO_VALUE, "a measured trace: --trace FILE.csv or calibrate.trace_csv in the config")
    check_out(args.out)
    # every iteration simulates once with forward-mode derivatives, about (1 + free) runs' work
    within_budget(args, cfg, runs=(settings["steps"] + 1) * (1 + len(free)), runs_key="calibrate.steps")
    stage(f"[1/3] reading {trace_csv}")
    trace = calibration.read_trace(trace_csv)
    calibration.check_trace_in_run(trace, cfg)
    calibration.free_parameters(free, cfg, settings["bounds"])  # bad keys are reported before compiling
    for text in calibration.trace_warnings(trace):
        config.warn(text)
    stage(f"[2/3] fitting {', '.join(free)} (at most {settings['steps']} {settings['method']} iterations, "
          "forward-mode gradients)")
    report = calibration.calibrate_trace(cfg, trace, free, settings["corner"], settings["steps"], settings["method"],
                               settings["learning_rate"], settings["bounds"], log=stage,
                               on_step=lambda history: calibration.write_progress(args.out, history, free, trace_csv, cfg))
    stage(f"[3/3] writing {args.out}{os.sep}")
    paths = calibration.write_outputs(args.out, report, trace_csv, cfg)
    for p in report["parameters"]:
        stage(f"      {p['key']}: {p['start']:.6g} -> {p['fitted']:.6g}  (bounds {p['lower_bound']:g}.."
              f"{p['upper_bound']:g}{', AT A BOUND' if p['at_bound'] else ''})")
    stage(f"      pressure misfit RMS {report['residuals_start']['pressure_rms_bar']:.3f} -> "
          f"{report['residuals_fitted']['pressure_rms_bar']:.3f} bar")
    for path in paths:
        stage(f"      {path}")
    return EXIT_OK
