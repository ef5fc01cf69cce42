"""``diffsusp paper``: the paper's accumulator study (volume and precharge sweeps, off/on), its options, progress
and the printed off/on table; the study itself is :func:`diffsusp.studies.paper.study.run_study`."""

from __future__ import annotations

import os

from ..core.params import cylinder_labels
from ..errors import EXIT_OK, ConfigError
from . import add_command, check_out, stage, within_budget

QUICK_SEEDS, QUICK_DURATION_S = 2, 12.0

EPILOG = """\
stages (each one compiled program, batched over designs x roads, in chunks of --batch runs):
  volume      V0 = 0.25 0.5 0.75 1.0 1.5 2.0 L at the config's precharge (the paper's Fig. 11: 30 bar)
  precharge   p0 = 10 20 30 50 80 120 160 bar at the config's volume (the paper's Fig. 12: 0.75 L)
  offon       accumulators isolated vs the config's design, on the same roads and a flat road
  degeneracy  V0 as above at the precharge keeping V0 x p0_abs (equal gas springs)
roads: ISO 8608 seeds road.seed .. road.seed + N - 1 (road 0 is the road of `diffsusp simulate`).
An interrupted run continues from its finished chunks (kept in DIR/.paper-partial/ until the end).

outputs (in --out DIR, default results/paper/; all of them or, if the run fails, none):
  sweeps.csv     one row per design and road: pressure band, impact, min, peak pressure per corner (bar),
                 empty time (s), suspension travel (mm), height change (mm), Wk RMS acceleration (m/s^2)
  traces.csv     the time series of road 0 (and the flat road) plotted in the time figures, 10 ms
  summary.json   statistics over roads per design, best design per sweep, criteria (impact <= 20 bar,
                 height change < 50 mm), off/on, the paper's numbers next to ours
  fig11_volume_sweep.png, fig12_precharge_sweep.png, sweep_summary.png, fig16_pressure_off_on.png,
  fig17_height_off_on.png, impact_flat_road.png, degeneracy.png

linear estimate (--estimate linear or both): every design of the stages on the model linearised at rest and
the road's ISO 8608 spectrum (no roads, no time stepping), labelled "linear estimate" in its files.

examples:
  diffsusp paper
  diffsusp paper --estimate linear --out results/paper-linear
  diffsusp paper --quick --out results/paper-quick
  diffsusp paper --quick --set solver.duration_s=20 --out results/paper-quick-20s
  diffsusp paper --seeds 4 --set vehicle.tyre_stiffness_N_per_m=3e7 --out results/paper-stiff-tyre"""


def register(sub):
    p = add_command(
        sub, "paper", help="reproduce the paper's study: volume and precharge sweeps, accumulator off/on",
        description="Reproduce the paper's accumulator study (Figs. 11, 12, 16, 17) as batched runs over designs\n"
        "and ISO 8608 roads, with the paper's criteria (impact pressure <= 20 bar, height change < 50 mm).\n"
        "The sweeps centre on the config's accumulator (default 0.75 L at 30 bar). The comparison with\n"
        "the paper's numbers is in docs/validation.md.",
        epilog=EPILOG, out=os.path.join("results", "paper"))
    p.add_argument("--seeds", type=int, default=None, metavar="N",
                   help=f"number of random roads per design (default 16; --quick: {QUICK_SEEDS})")
    p.add_argument("--quick", action="store_true",
                   help=f"a short check: {QUICK_SEEDS} roads and {QUICK_DURATION_S:g} s runs (impact still at the "
                        "config's time: impact.time_s + 2 s runs if it comes after 11 s); an explicit --seeds or "
                        "--set solver.duration_s wins over --quick")
    p.add_argument("--batch", type=int, default=16, metavar="B",
                   help="trajectories per compiled call (default 16); memory grows with it")
    p.add_argument("--estimate", choices=("time", "linear", "both"), default="time",
                   help="time: the time-domain runs on the roads (default); linear: the sweeps on the linear "
                        "estimate only (road spectrum, no time stepping: seconds; linear_sweeps.csv, "
                        "linear_summary.json, linear_sweeps.png); both: the linear estimate first, then the runs")
    p.add_argument("--cylinder", default=None, metavar="LABEL", help="the cylinder of the time figures and the "
                   "summary (FL, FR, RL, RR for two axle lines, 1L, 1R, 2L, ... for more; default the first, FL or "
                   "1L: in the 3-point default linked with its right neighbour)")
    p.set_defaults(func=run)


def quick_duration_s(cfg: dict, overrides) -> float | None:
    """--quick's run length for a loaded config: None (the config's) where ``--set solver.duration_s`` is
    given, else 12 s, or the impact time + 2 s where the impact ends too close to 12 s."""
    from ..setup.config import parse_override

    if any(parse_override(text)[:2] == ("solver", "duration_s") for text in overrides):
        return None
    if cfg["impact"]["time_s"] + 1.0 > QUICK_DURATION_S:
        return cfg["impact"]["time_s"] + 2.0
    return QUICK_DURATION_S


def run(args) -> int:
    from ..setup import config
    from ..studies.paper import study as paper

    seeds = args.seeds if args.seeds is not None else (QUICK_SEEDS if args.quick else paper.Study.seeds)
    if seeds < 1:
        raise ConfigError("--seeds", seeds, "an integer >= 1")
    if args.batch < 1:
        raise ConfigError("--batch", args.batch, "an integer >= 1")
    check_out(args.out)
    cfg = config.load_config(args.config, args.set)
    labels = cylinder_labels(len(cfg["vehicle"]["axle_x_m"]))
    corner = labels[0] if args.cylinder is None else args.cylinder.strip().upper()
    if corner not in labels:
        raise ConfigError("--cylinder", args.cylinder, "one of " + ", ".join(labels))
    duration = quick_duration_s(cfg, args.set) if args.quick else None
    study = paper.Study(seeds=seeds, batch=args.batch, corner=corner, duration_s=duration)
    if args.estimate in ("linear", "both"):
        linear = paper.run_linear(config.with_values(cfg, {"solver.duration_s": duration}) if duration else cfg,
                                  study, args.out, log=stage)
        stage(linear_table(linear.summary, corner))
        for path in linear.files:
            stage(f"      {path}")
        if args.estimate == "linear":
            return EXIT_OK
    sized = config.with_values(cfg, {"solver.duration_s": duration}) if duration else cfg
    designs = sum(len(s.designs) for s in paper.stages(cfg, study))
    # every design on every road; all the roads in memory at once (paper.road_batch)
    within_budget(args, sized, values={"--seeds": seeds}, runs=designs * (seeds + 1), batch=seeds + 1, trace=False,
                  runs_key="--seeds", batch_key="--seeds")
    result = paper.run_study(cfg, study, args.out, log=stage)
    summary = result.summary
    stage(off_on_table(summary, corner))
    ours = summary["ours"]
    stage(f"      best volume (min mean band {corner}): {ours[f'volume_L_min_mean_band_{corner}']:g} L; best "
          f"precharge: {ours[f'precharge_bar_min_mean_band_{corner}']:g} bar")
    for path in result.files:
        stage(f"      {path}")
    stage(f"done in {summary['run']['wall_time_s']:.1f} s")
    return EXIT_OK


def linear_table(summary: dict, corner: str) -> str:
    """The printed lines of the linear estimate: off/on bands, the sweeps' best designs, the speed."""
    lines = ["      linear estimate (labelled so in every file): expected pressure band [bar], off / on"]
    for c, (off, on) in summary["band_off_on_bar"].items():
        lines.append(f"      {c:<6}{off:10.2f}{on:10.2f}")
    run = summary["run"]
    lines.append(f"      best volume (min band {corner}): {summary.get(f'volume_L_min_band_{corner}', float('nan')):g} L; "
                 f"best precharge: {summary.get(f'precharge_bar_min_band_{corner}', float('nan')):g} bar; "
                 f"{run['designs']} designs in {run['evaluation_s']:.2f} s ({run['designs_per_s']:.0f} designs/s) "
                 f"after {run['compile_s']:.1f} s of compilation")
    return "\n".join(lines)


def off_on_table(summary: dict, corner: str) -> str:
    """The printed table: accumulator off and on, medians over the roads (and the flat road)."""
    off, on = summary["stages"]["offon"]
    foff, fon = summary["offon_flat_road"]
    lines = [f"      {'median over roads':<34}{'off':>10}{'on':>10}{'on - off':>10}"]

    def row(label, a, b):
        lines.append(f"      {label:<34}{a:10.2f}{b:10.2f}{b - a:10.2f}")

    labels = list(off["pressure_band_bar"])
    for c in labels:
        row(f"pressure band {c} [bar]", off["pressure_band_bar"][c]["median"], on["pressure_band_bar"][c]["median"])
    for c in labels:
        row(f"impact pressure {c} [bar]", off["impact_pressure_bar"][c]["median"],
            on["impact_pressure_bar"][c]["median"])
    row(f"impact pressure {corner}, flat road [bar]", foff["impact_pressure_bar"][corner]["median"],
        fon["impact_pressure_bar"][corner]["median"])
    row("height change [mm]", off["height_change_mm"]["median"], on["height_change_mm"]["median"])
    return "\n".join(lines)
