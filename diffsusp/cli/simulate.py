"""``diffsusp simulate``: one simulation of the configured vehicle and road, its summary, series and figure."""

from __future__ import annotations

import os
import time

import numpy as np

from ..core.params import cylinder_labels
from ..errors import EXIT_DIVERGED, EXIT_OK
from . import EXIT_CODES, add_command, check_out, fail, loading, prefetch, stage, within_budget

OUTPUTS = ("summary.json", "timeseries.csv", "simulate.png", "layout.png")


def _epilog() -> str:
    from ..setup import config

    return f"""\
configuration (TOML, every key optional; missing keys take the default vehicle's values;
precedence: defaults < --config file < --set; every key with its unit and range: docs/config.md):
{config.help_text()}

`diffsusp config > my.toml` writes all of them with units and allowed ranges, ready to edit.

outputs (in --out DIR, default results/):
  summary.json    metrics per cylinder in cylinder order ("cylinders": FL FR RL RR for two axle
                  lines, 1L 1R 2L .. for more; static/band/impact/min/peak pressure in bar, height
                  change in mm, ...), their smooth versions, the resolved config, units, "layout"
                  (groups, static load and pressure of each, load centres, support polygon,
                  stability angles given vehicle.cg_z_m), and run.warnings: where the run left the
                  model's range of validity (cavitation, an accumulator beyond its stops, tyre
                  lift-off, the linkage near its limit)
  timeseries.csv  decimated (about every 10 ms) time series: t_s, p_FL_bar.., height_mm, roll_mrad
                  (> 0 lifts the left), pitch_mrad (> 0 lifts the rear), road_FL_mm.., wheel,
                  stroke, tyre force, accumulator oil; on a route route_s_m, speed_kmh, ground_mm,
                  grade_percent, cross_slope_percent, a_x_mps2, a_y_mps2 (heights then from the
                  route's ground under the centre of gravity); given vehicle.cg_z_m
                  stability_angle_deg, resultant_x_m/_y_m, group_load_G1_fraction..; with the
                  supply circuit ([operation]) height_command_mm and valve_flow_G1_L_per_min..
                  (height_mm then from the commanded height)
  simulate.png    cylinder pressures and platform height against time; given vehicle.cg_z_m also
                  the support's stability angle and each group's load, a route's segments shaded
  layout.png      plan view: axle lines, cylinders by group, load centres, support polygon, CG;
                  given vehicle.cg_z_m the resultant's ground point over the run and the polygon of
                  route.stability_limit_deg
  route.png       with [route]: height, grade, cross-slope, curvature and speed against distance
  lift.png        with [operation] events: commanded and reached height, attitude, valve flows and
                  group pressures against time, the 2/2 valves' shut intervals shaded, the
                  reconnection's step and surge in the legend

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
    """Hydraulic groups (1-based cylinders) as cylinder labels: "(FL+FR) (RL) (RR)"."""
    labels = cylinder_labels(sum(len(g) for g in groups) // 2)
    return " ".join("(" + "+".join(labels[c - 1] for c in g) + ")" for g in groups)


def values_text(value) -> str:
    """A config value that is a number or a list of one per group: "0.75" or "[0.75, 1, 1]"."""
    return f"[{', '.join(f'{v:g}' for v in value)}]" if isinstance(value, list) else f"{value:g}"


def road_text(road: dict, short: bool = False) -> str:
    """The configured road in words (the seed only in the long form)."""
    seed = "" if short else f" (seed {road['seed']})"
    prefix = "road profile " if short else "profile "
    return {"iso8608": f"ISO 8608 class {road['class']}{seed}", "flat": "flat road",
            "profile": f"{prefix}{os.path.basename(road['profile_csv'])}"}[road["kind"]]


def run(args) -> int:
    from ..runtime import one_off_runs

    with one_off_runs():  # one run: its program is built quickly (runtime.kept_jit)
        return _run(args)


def _run(args) -> int:
    t0 = time.perf_counter()
    loading(args)
    check_out(args.out, OUTPUTS + ("route.png", "lift.png"))
    prefetch("diffsusp.io.plots", "diffsusp.io.layout_plots", "matplotlib.figure", "matplotlib.backends.backend_agg")

    from ..core.simulate import SimulationError, check
    from ..io import files, report
    from ..setup import build, config

    cfg = config.load_config(args.config, args.set)
    within_budget(args, cfg)
    notes = []  # the warnings of the checks, printed and kept for summary.json

    def note(text):
        notes.append(text)
        config.warn(text)

    run = build.run(cfg, note, log=stage, outputs=True)
    params, opts, wheel = run.params, run.opts, run.wheel
    road = cfg["road"]
    choice = run.choice
    chosen = (f" (chosen for solver.tolerance_bar = {choice.tolerance_bar:g} bar: band and peak error about "
              f"{choice.error_bar:.2g} bar)" if choice else "")
    stage(f"      ok in {time.perf_counter() - t0:.1f} s: {opts.duration_s:g} s at dt {opts.dt_s:.4g} s{chosen} "
          f"({opts.n_steps} steps, {opts.method}), {road_text(road)} at {road['speed_kmh']:g} km/h, "
          f"groups {groups_text(config.groups_of(cfg))}")
    if choice and choice.why:
        stage(f"      method chosen (solver.method = \"{config.AUTO}\"): {choice.why}")

    stage("[2/3] compiling and running ...")
    t1 = time.perf_counter()
    result = _simulate(run)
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
        out.json("summary.json", {**report.summary(metrics, smooth, cfg, facts, opts),
                                  "step": report.step_summary(choice, opts.dt_s),
                                  "layout": report.layout_summary(cfg, params, opts)})
        out.write("timeseries.csv", lambda f: report.write_timeseries(f, trace))
        out.write("simulate.png", lambda f: _plot(f, trace, metrics, cfg, opts), "wb")
        out.write("layout.png", lambda f: plan_view(f, cfg, opts, trace), "wb")
        if cfg["route"]["segments"]:
            out.write("route.png", lambda f: route_figure(f, trace, cfg), "wb")
        if cfg["operation"]["events"]:
            out.write("lift.png", lambda f: lift_figure(f, trace, metrics, cfg, opts), "wb")
    extra = (("route.png",) if cfg["route"]["segments"] else ()) + (("lift.png",) if cfg["operation"]["events"] else ())
    for name in OUTPUTS + extra:
        stage(f"      {os.path.join(args.out, name)}")
    stage(f"done in {time.perf_counter() - t0:.1f} s")
    return EXIT_OK


def _simulate(run):
    """The run's Result: where the step's pilot recorded a run's outputs, its program at the chosen step (compiled
    already), the traces decimated as the run's own; else :func:`diffsusp.simulate.simulate` of the run."""
    import jax

    from ..core import simulate as S, stepsize

    if not (run.choice and run.choice.program_dt_s):
        return jax.block_until_ready(S.simulate(run.params, run.wheel, run.opts))
    program = stepsize.program_options(run.opts, run.choice.program_dt_s)
    result = jax.block_until_ready(S.simulate_at(run.params, run.wheel, program, run.opts.dt_s))
    return result._replace(trace=S.traces_at(result.trace, program, run.opts.dt_s, run.opts.save_every))


def _version() -> str:
    from .. import __version__

    return __version__


def _plot(f, trace, metrics, cfg, opts):
    from ..io import plots
    from ..setup import config

    road = cfg["road"]
    acc = cfg["accumulator"]
    acc_text = (f"accumulators {values_text(acc['volume_L'])} L at {values_text(acc['precharge_bar'])} bar, "
                f"orifice {acc['orifice_mm']:g} mm"
                if acc["connected"] else "accumulators isolated")
    imp = cfg["impact"]
    impact = imp["force_N"] != 0 and imp["time_s"] < opts.duration_s  # one after the end of the run is none
    title = (f"{road_text(road, short=True)} at {road['speed_kmh']:g} km/h, {acc_text}, groups "
             f"{groups_text(config.groups_of(cfg))}\n"
             + (f"impact {imp['force_N']:g} N at {imp['time_s']:g} s for {imp['duration_s']:g} s" if impact
                else "no impact within the run"))
    segments = cfg["route"]["segments"]
    ends = np.cumsum([g["length_m"] for g in segments]).tolist() if segments else None
    plots.plot_simulation(trace, metrics, f, title=title,
                          impact_time_s=imp["time_s"] if impact else None,
                          impact_duration_s=imp["duration_s"], window_from_s=opts.metrics_from_s,
                          groups=opts.groups, segment_ends_m=ends,
                          stability_limit_deg=cfg["route"]["stability_limit_deg"])


def route_figure(f, trace, cfg):
    """route.png: the route against distance (``plots.plot_route``)."""
    from ..io import plots
    from ..setup import build

    n = len(cfg["route"]["segments"])
    plots.plot_route(build.route_of(cfg), trace, f, title=f"the route: {n} segment{'s' * (n != 1)} (dotted: their ends), transitions "
                     f"{cfg['route']['transition_m']:g} m")


def lift_figure(f, trace, metrics, cfg, opts):
    """lift.png: the lift and lower events (``plots.plot_lift``)."""
    from ..io import plots
    from ..setup import config

    op = cfg["operation"]
    events = [(e["start_s"], config.event_end_s(e, op["blend_s"])) for e in op["events"]]
    mode = op["accumulators"] if cfg["accumulator"]["connected"] else "isolated"
    loop = (f"levelling on (k_p {op['k_p_per_s']:g} /s, k_i {op['k_i_per_s2']:g} /s^2, filter {op['filter_s']:g} s)"
            if op["levelling"] else "levelling off (feed-forward alone)")
    text = ", ".join(f"{e['height_mm']:+g} mm at {e['rate_mm_s']:g} mm/s from {e['start_s']:g} s" for e in op["events"])
    plots.plot_lift(trace, metrics, events, f, mode=mode, groups=opts.groups,
                    title=f"{len(events)} event{'s' * (len(events) != 1)}: {text}\naccumulators {mode}, {loop}")


def plan_view(f, cfg, opts, trace=None):
    """layout.png: the plan view of the configured layout (``layout_plots.plan_view``), with the resultant's
    track over the run where the trace has it."""
    from ..io.layout_plots import plan_view as draw

    veh = cfg["vehicle"]
    resultant = None
    if trace is not None and "resultant_x_m" in trace:
        resultant = (trace["resultant_x_m"], trace["resultant_y_m"], trace["stability_angle_deg"])
    fig = draw(veh["axle_x_m"], veh["track_m"], opts.groups, (veh["cg_x_m"], veh["cg_y_m"]),
               cylinder_labels(opts.n_lines), veh["cg_z_m"] or None,
               title=f"layout: {opts.n_lines} axle lines, {len(opts.groups)} hydraulic groups",
               resultant=resultant, limit_deg=cfg["route"]["stability_limit_deg"] if veh["cg_z_m"] else None)
    fig.savefig(f, format="png", dpi=130)


def summary_table(metrics: dict, opts) -> str:
    """The per-cylinder table printed after a run: a column a cylinder for two axle lines, a row a cylinder
    for more (24 columns would not fit a terminal)."""
    rows = [("static pressure", "static_pressure_bar", "bar"),
            (f"pressure band (t >= {opts.metrics_from_s:g} s)", "pressure_band_bar", "bar"),
            ("impact pressure", "impact_pressure_bar", "bar"),
            ("min pressure", "min_pressure_bar", "bar"),
            ("peak pressure", "peak_pressure_bar", "bar")]
    rows = [r for r in rows if r[1] in metrics]
    labels = cylinder_labels(opts.n_lines)
    width = max(len(r[0]) for r in rows) + 6
    if len(labels) > 4:
        heads = ["static", "band", "impact", "min", "peak"][:len(rows)]
        lines = [f"      {'cylinder':<9}" + "".join(f"{h + ' [bar]':>14}" for h in heads)]
        for i, c in enumerate(labels):
            lines.append(f"      {c:<9}" + "".join(f"{float(metrics[key][i]):14.2f}" for _, key, _ in rows))
        width = 9
    else:
        lines = [f"      {'':<{width}}" + "".join(f"{c:>9}" for c in labels)]
        for label, key, unit in rows:
            lines.append(f"      {label + ' [' + unit + ']':<{width}}" + "".join(f"{x:9.2f}" for x in metrics[key]))
    if "height_change_mm" in metrics:
        lines.append(f"      {'height change [mm]':<{width}}{float(metrics['height_change_mm']):9.2f}")
    if "reconnect_step_bar" in metrics:  # lift and lower events (docs/model.md section 11): the worst cylinder
        step, surge = (np.asarray(metrics[k], dtype=float) for k in ("reconnect_step_bar", "reconnect_surge_bar"))
        lines.append(f"      events: attitude error {float(metrics['event_attitude_error_mrad']):.3g} mrad, height error "
                     f"{float(metrics['event_height_error_mm']):.3g} mm, settled {float(metrics['event_settle_s']):.3g} s "
                     f"after; as the 2/2 valves reopen a step of {step[np.argmax(np.abs(step))]:+.3g} bar and a surge of "
                     f"{np.max(surge):.3g} bar (worst cylinder)")
    if "relief_oil_L" in metrics and np.max(metrics["relief_oil_L"]) > 0:
        lines.append("      relief valves: " + ", ".join(f"G{g + 1} {v:.3g} L" for g, v in enumerate(metrics["relief_oil_L"])))
    return "\n".join(lines)
