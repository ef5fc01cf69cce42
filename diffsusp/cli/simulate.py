"""``diffsusp simulate``: one simulation of the configured vehicle and road, its summary, series and figure."""

from __future__ import annotations

import os
import time

import numpy as np

from ..errors import EXIT_DIVERGED, EXIT_OK
from ..params import CORNERS
from . import EXIT_CODES, add_command, check_out, fail, loading, stage, within_budget

OUTPUTS = ("summary.json", "timeseries.csv", "simulate.png")


def _epilog() -> str:
    from .. import config

    return f"""\
configuration (TOML, every key optional; missing keys take the default vehicle's values;
precedence: defaults < --config file < --set; every key with its unit and range: docs/config.md):
{config.help_text()}

`diffsusp config > my.toml` writes all of them with units and allowed ranges, ready to edit.

outputs (in --out DIR, default results/):
  summary.json    metrics per corner FL FR RL RR (static/band/impact/min/peak pressure in bar, height
                  change in mm, ...), their smooth versions, the resolved config, units, and
                  run.warnings: where the run left the model's range of validity (cavitation,
                  an accumulator beyond its stops, tyre lift-off, the linkage near its limit)
  timeseries.csv  decimated (about every 10 ms) time series: t_s, p_FL_bar.., height_mm, roll_mrad,
                  pitch_mrad, road_FL_mm.., wheel, stroke, tyre force, accumulator oil
  simulate.png    cylinder pressures and platform height against time

examples:
  diffsusp simulate
  diffsusp simulate --config truck.toml --out runs/a --set accumulator.volume_L=1.0 --set road.class=C

{EXIT_CODES}"""


def register(sub):
    p = add_command(sub, "simulate", help="run one simulation and write summary.json, timeseries.csv and "
                    "simulate.png", description="Run one simulation of the configured vehicle and road.",
                    epilog=_epilog(), out="results")
    p.set_defaults(func=run)


def groups_text(groups) -> str:
    """Hydraulic groups as cylinder labels: "(FL+FR) (RL) (RR)"."""
    return " ".join("(" + "+".join(CORNERS[c - 1] for c in g) + ")" for g in groups)


def road_text(road: dict, short: bool = False) -> str:
    """The configured road in words (the seed only in the long form)."""
    seed = "" if short else f" (seed {road['seed']})"
    prefix = "road profile " if short else "profile "
    return {"iso8608": f"ISO 8608 class {road['class']}{seed}", "flat": "flat road",
            "profile": f"{prefix}{os.path.basename(road['profile_csv'])}"}[road["kind"]]


def run(args) -> int:
    t0 = time.perf_counter()
    loading(args)
    check_out(args.out, OUTPUTS)

    import jax

    from .. import config, files, report
    from ..simulate import SimulationError, check, simulate

    cfg = config.load_config(args.config, args.set)
    within_budget(args, cfg)
    notes = []  # the warnings of the checks, printed and kept for summary.json

    def note(text):
        notes.append(text)
        config.warn(text)

    params, opts, wheel = config.build(cfg, note)
    road = cfg["road"]
    stage(f"      ok in {time.perf_counter() - t0:.1f} s: {opts.duration_s:g} s at dt {opts.dt_s:g} s "
          f"({opts.n_steps} steps, {opts.method}), {road_text(road)} at {road['speed_kmh']:g} km/h, "
          f"groups {groups_text(cfg['hydraulics']['groups'])}")

    stage("[2/3] compiling and running ...")
    t1 = time.perf_counter()
    result = jax.block_until_ready(simulate(params, wheel, opts))
    wall = time.perf_counter() - t1
    try:
        check(result, opts, params, wheel)
    except SimulationError as e:
        return fail(str(e), EXIT_DIVERGED)
    stage(f"      done in {wall:.1f} s wall time (compile + run)")

    metrics = {k: np.asarray(v, dtype=float) for k, v in result.metrics.items()}
    smooth = {k: np.asarray(v, dtype=float) for k, v in result.smooth.items()}
    trace = {k: np.asarray(v, dtype=float) for k, v in result.trace.items()}
    print(summary_table(metrics, opts))
    for text in report.validity(metrics, params, cfg):  # where the run left the model's range of validity
        note(text)

    stage(f"[3/3] writing {args.out}{os.sep}")
    facts = {"wall_time_s": wall, "n_steps": opts.n_steps, "save_every": opts.save_every,
             "metrics_from_s": opts.metrics_from_s, "version": _version(), "warnings": notes}
    with files.Outputs(args.out) as out:
        out.json("summary.json", report.summary(metrics, smooth, cfg, facts))
        out.write("timeseries.csv", lambda f: report.write_timeseries(f, trace))
        out.write("simulate.png", lambda f: _plot(f, trace, metrics, cfg, opts), "wb")
    for name in OUTPUTS:
        stage(f"      {os.path.join(args.out, name)}")
    stage(f"done in {time.perf_counter() - t0:.1f} s")
    return EXIT_OK


def _version() -> str:
    from .. import __version__

    return __version__


def _plot(f, trace, metrics, cfg, opts):
    from .. import plots

    road = cfg["road"]
    acc = cfg["accumulator"]
    acc_text = (f"accumulators {acc['volume_L']:g} L at {acc['precharge_bar']:g} bar, orifice {acc['orifice_mm']:g} mm"
                if acc["connected"] else "accumulators isolated")
    imp = cfg["impact"]
    impact = imp["force_N"] != 0 and imp["time_s"] < opts.duration_s  # one after the end of the run is none
    title = (f"{road_text(road, short=True)} at {road['speed_kmh']:g} km/h, {acc_text}, groups "
             f"{groups_text(cfg['hydraulics']['groups'])}\n"
             + (f"impact {imp['force_N']:g} N at {imp['time_s']:g} s for {imp['duration_s']:g} s" if impact
                else "no impact within the run"))
    plots.plot_simulation(trace, metrics, f, title=title,
                          impact_time_s=imp["time_s"] if impact else None,
                          impact_duration_s=imp["duration_s"], window_from_s=opts.metrics_from_s)


def summary_table(metrics: dict, opts) -> str:
    """The per-corner table printed after a run."""
    rows = [("static pressure", "static_pressure_bar", "bar"),
            (f"pressure band (t >= {opts.metrics_from_s:g} s)", "pressure_band_bar", "bar"),
            ("impact pressure", "impact_pressure_bar", "bar"),
            ("min pressure", "min_pressure_bar", "bar"),
            ("peak pressure", "peak_pressure_bar", "bar")]
    width = max(len(r[0]) for r in rows) + 6
    lines = [f"      {'':<{width}}" + "".join(f"{c:>9}" for c in CORNERS)]
    for label, key, unit in rows:
        if key in metrics:
            lines.append(f"      {label + ' [' + unit + ']':<{width}}" + "".join(f"{x:9.2f}" for x in metrics[key]))
    if "height_change_mm" in metrics:
        lines.append(f"      {'height change [mm]':<{width}}{float(metrics['height_change_mm']):9.2f}")
    return "\n".join(lines)
