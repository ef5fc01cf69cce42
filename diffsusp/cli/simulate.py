"""Command line: ``diffsusp simulate`` runs one configuration, ``diffsusp config`` prints one.

Exit codes: 0 ok, 2 bad input (config, override, road profile, output folder; one ``error: ...`` line on
stderr, no traceback, nothing written), 3 the simulation diverged. Everything is loaded and validated
before the output folder is created, and each output file is written under a temporary name and renamed,
so a failed run leaves no partial file. JAX is imported only inside the commands (but note that
``import diffsusp`` itself imports JAX today).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import re
import sys
import time

import numpy as np

EXIT_OK, EXIT_INPUT, EXIT_DIVERGED = 0, 2, 3
CORNERS = ("FL", "FR", "RL", "RR")
OUTPUTS = ("summary.json", "timeseries.csv", "simulate.png")

_DESCRIPTION = """\
diffsusp: differentiable simulator of the hydraulic suspension of heavy transport vehicles
(rigid platform on four balance-arm suspensions, hydraulic cylinders in linked groups, diaphragm gas
accumulators behind lines and orifices, ISO 8608 road).

Units: config keys and outputs are in engineering units named in each key (bar, L, mm, km/h, deg, s);
the model works in SI. Pressures are gauge. Corners: 1 FL, 2 FR, 3 RL, 4 RR."""

_EXIT_CODES = """\
exit codes:
  0  ok
  2  bad input: unknown/mistyped/out-of-range config key, bad --set, unreadable config or road profile,
     time step beyond the stability limit (one line "error: section.key = value: what is allowed")
  3  the simulation diverged (one line "error: ..." saying when, which state and what to change)"""


def _simulate_epilog() -> str:
    from . import config

    return f"""\
configuration (TOML, every key optional; missing keys take the default vehicle's values;
precedence: defaults < --config file < --set):
{config.help_text()}

`diffsusp config > my.toml` writes all of them with units and allowed ranges, ready to edit.

outputs (in --out DIR, default results/):
  summary.json    metrics per corner FL FR RL RR (static/band/impact/min/peak pressure in bar, height
                  change in mm, ...), their smooth versions, the resolved config, units
  timeseries.csv  decimated (about every 10 ms) time series: t_s, p_FL_bar.., height_mm, roll_mrad,
                  pitch_mrad, road_FL_mm.., wheel, stroke, tyre force, accumulator oil
  simulate.png    cylinder pressures and platform height against time

examples:
  diffsusp simulate
  diffsusp simulate --config truck.toml --out runs/a --set accumulator.volume_L=1.0 --set road.class=C

{_EXIT_CODES}"""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (exit 2), like every other input error."""

    def error(self, message):
        self.exit(EXIT_INPUT, f"error: {message} (see '{self.prog} --help')\n")


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    top = _Parser(prog="diffsusp", description=_DESCRIPTION, epilog=_EXIT_CODES, formatter_class=fmt)
    top.add_argument("--version", action="version", version="diffsusp 0.1.0")
    sub = top.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    def common(p):
        p.add_argument("--config", "-c", metavar="FILE",
                       help="TOML config file (engineering units; every key optional). Default: the default "
                            "vehicle (ISO 8608 class B at 10 km/h, 20 s, 1e4 N impact at 10 s)")
        p.add_argument("--set", "-s", metavar="SECTION.KEY=VALUE", action="append", default=[],
                       help='override one key, as a TOML value (a bare word is a string): '
                            '--set accumulator.volume_L=1.0 --set road.class=C. Repeatable; wins over --config')

    sim = sub.add_parser("simulate", help="run one simulation and write summary.json, timeseries.csv and "
                         "simulate.png", description="Run one simulation of the configured vehicle and road.",
                         epilog=_simulate_epilog(), formatter_class=fmt)
    common(sim)
    sim.add_argument("--out", "-o", metavar="DIR", default="results",
                     help="output folder, created after validation (default: results/); existing files of the "
                          "same names are replaced")
    sim.set_defaults(func=_cmd_simulate)

    cfg = sub.add_parser("config", help="print the resolved configuration as TOML (units in comments)",
                         description="Print the fully resolved configuration (the default vehicle, or "
                         "--config/--set applied to it) as TOML with units, to start a config file from: "
                         "diffsusp config > my.toml", epilog=_EXIT_CODES, formatter_class=fmt)
    common(cfg)
    cfg.add_argument("--markdown", action="store_true",
                     help="print the schema as a Markdown table (section, key, type, default, unit, allowed, "
                          "description) instead")
    cfg.set_defaults(func=_cmd_config)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name != name:
                raise
            continue
        module.register(sub, common)
    return top


# Modules that add their own subcommands: each has ``register(subparsers, common)``, where ``common(p)``
# adds --config/--set, and sets ``func`` (args -> exit code; raises ConfigError for bad input).
_COMMAND_MODULES = (
    "diffsusp.paper", "diffsusp.calibration", "diffsusp.design", "diffsusp.montecarlo", "diffsusp.bench",
)


def main(argv=None) -> int:
    """Entry point of ``diffsusp``; returns the exit code (0 ok, 2 bad input, 3 diverged)."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, usage errors
        return int(e.code or 0) if not isinstance(e.code, str) else EXIT_INPUT
    if args.command is None:
        parser.print_help()
        return EXIT_OK
    from .runtime import configure

    configure()
    from .errors import ConfigError

    try:
        return args.func(args)
    except ConfigError as e:
        return _fail(str(e), EXIT_INPUT)
    except OSError as e:
        where = f" {e.filename}" if e.filename else ""
        return _fail(f"cannot access{where}: {e.strerror or e}", EXIT_INPUT)


def _fail(message: str, code: int) -> int:
    print("error: " + " ".join(str(message).split()), file=sys.stderr)
    return code


def _cmd_config(args) -> int:
    from . import config

    if args.markdown:
        sys.stdout.write(config.schema_markdown())
        return EXIT_OK
    sys.stdout.write(config.to_toml(config.load_config(args.config, args.set)))
    return EXIT_OK


def _check_out(out: str):
    """Refuse an --out that cannot become a folder, before anything runs."""
    from .errors import ConfigError

    path = os.path.abspath(out)
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError("--out", out, "a folder (this path is an existing file)")
    parent = path
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent) or not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError("--out", out, f"a folder that can be created or written ({parent} is not writable)")


def _stage(text: str):
    print(text, flush=True)


def _cmd_simulate(args) -> int:
    t0 = time.perf_counter()
    source = args.config or "defaults"
    extra = f" + {len(args.set)} override(s)" if args.set else ""
    _stage(f"[1/3] loading {source}{extra}")
    _check_out(args.out)

    import jax

    from . import config

    sim = importlib.import_module("diffsusp.simulate")  # the package rebinds diffsusp.simulate to the function
    cfg = config.load_config(args.config, args.set)
    params, opts, wheel = config.build(cfg)
    road = cfg["road"]
    road_text = {"iso8608": f"ISO 8608 class {road['class']} (seed {road['seed']})", "flat": "flat road",
                 "profile": f"profile {os.path.basename(road['profile_csv'])}"}[road["kind"]]
    _stage(f"      ok in {time.perf_counter() - t0:.1f} s: {opts.duration_s:g} s at dt {opts.dt_s:g} s "
           f"({opts.n_steps} steps, {opts.method}), {road_text} at {road['speed_kmh']:g} km/h, "
           f"groups {_groups_text(cfg['hydraulics']['groups'])}")

    _stage("[2/3] compiling and running ...")
    t1 = time.perf_counter()
    result = jax.block_until_ready(sim.simulate(params, wheel, opts))
    wall = time.perf_counter() - t1
    try:
        sim.check(result, opts)
    except sim.SimulationError as e:
        return _fail(str(e), EXIT_DIVERGED)
    _stage(f"      done in {wall:.1f} s wall time (compile + run)")

    metrics = {k: np.asarray(v, dtype=float) for k, v in result.metrics.items()}
    smooth = {k: np.asarray(v, dtype=float) for k, v in result.smooth.items()}
    trace = {k: np.asarray(v, dtype=float) for k, v in result.trace.items()}
    print(summary_table(metrics, opts))

    _stage(f"[3/3] writing {args.out}{os.sep}")
    os.makedirs(args.out, exist_ok=True)
    run = {"wall_time_s": wall, "n_steps": opts.n_steps, "save_every": opts.save_every,
           "metrics_from_s": opts.metrics_from_s, "version": _version()}
    files = [
        ("summary.json", lambda f: f.write(to_json(summary(metrics, smooth, cfg, run))), "w"),
        ("timeseries.csv", lambda f: write_timeseries(f, trace), "w"),
        ("simulate.png", lambda f: _plot(f, trace, metrics, cfg, opts), "wb"),
    ]
    for name, write, mode in files:
        _atomic_write(os.path.join(args.out, name), write, mode)
    for name in OUTPUTS:
        _stage(f"      {os.path.join(args.out, name)}")
    _stage(f"done in {time.perf_counter() - t0:.1f} s")
    return EXIT_OK


def _version() -> str:
    try:
        from . import __version__

        return __version__
    except ImportError:
        return "unknown"


def _groups_text(groups) -> str:
    return " ".join("(" + "+".join(CORNERS[c - 1] for c in g) + ")" for g in groups)


def _atomic_write(path: str, write, mode: str):
    tmp = os.path.join(os.path.dirname(path) or ".", f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        with open(tmp, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as f:
            write(f)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _plot(f, trace, metrics, cfg, opts):
    from . import plots

    road = cfg["road"]
    road_text = {"iso8608": f"ISO 8608 class {road['class']}", "flat": "flat road",
                 "profile": f"road profile {os.path.basename(road['profile_csv'])}"}[road["kind"]]
    acc = cfg["accumulator"]
    acc_text = (f"accumulators {acc['volume_L']:g} L at {acc['precharge_bar']:g} bar, orifice {acc['orifice_mm']:g} mm"
                if acc["connected"] else "accumulators isolated")
    imp = cfg["impact"]
    groups = _groups_text(cfg["hydraulics"]["groups"])
    title = (f"{road_text} at {road['speed_kmh']:g} km/h, {acc_text}, groups {groups}"
             f"\nimpact {imp['force_N']:g} N at {imp['time_s']:g} s for {imp['duration_s']:g} s")
    plots.plot_simulation(trace, metrics, f, title=title,
                          impact_time_s=imp["time_s"] if imp["force_N"] != 0 else None,
                          impact_duration_s=imp["duration_s"], window_from_s=opts.metrics_from_s)


# ----------------------------------------------------------------------------------------------- outputs
def _unit(name: str) -> str:
    for suffix, unit in (("_bar", "bar"), ("_mm", "mm"), ("_mps2", "m/s^2"), ("_s", "s"), ("_kN", "kN"),
                         ("_mrad", "mrad"), ("_L", "L")):
        if name.endswith(suffix):
            return unit
    return "-"


def _jsonable(v):
    a = [float(x) for x in v.ravel()] if v.ndim else float(v)
    clean = [x if math.isfinite(x) else None for x in a] if isinstance(a, list) else (a if math.isfinite(a) else None)
    return clean


def to_json(doc) -> str:
    """Indented JSON with short arrays of numbers on one line."""
    text = json.dumps(doc, indent=2, allow_nan=False)
    return re.sub(r"\[\s*([-+0-9.eE,\s]*?|null)\s*\]",
                  lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text) + "\n"


def summary(metrics: dict, smooth: dict, cfg: dict, run: dict) -> dict:
    """The content of summary.json: metrics (per-corner lists FL FR RL RR, scalars), config, units."""
    return {
        "metrics": {**{k: _jsonable(v) for k, v in metrics.items()},
                    "smooth": {k: _jsonable(v) for k, v in smooth.items()}},
        "config": cfg,
        "units": {k: _unit(k) for k in metrics},
        "corners": list(CORNERS),
        "run": run,
    }


_TRACE_ORDER = ("t_s", "pressure_bar", "height_mm", "roll_mrad", "pitch_mrad", "road_mm", "wheel_mm",
                "stroke_mm", "tyre_force_kN", "accumulator_oil_L")
_ALIAS = {"pressure": "p"}


def timeseries_columns(trace: dict):
    """(column names with units, 2-D array) of the decimated trace; per-corner quantities get _FL.. ."""
    names, cols = [], []
    keys = [k for k in _TRACE_ORDER if k in trace] + sorted(k for k in trace if k not in _TRACE_ORDER)
    for k in keys:
        v = np.asarray(trace[k], dtype=float)
        if v.ndim == 1:
            names.append(k)
            cols.append(v)
        elif v.ndim == 2 and v.shape[1] == 4:
            quantity, unit = k.rsplit("_", 1)
            quantity = _ALIAS.get(quantity, quantity)
            names += [f"{quantity}_{c}_{unit}" for c in CORNERS]
            cols += list(v.T)
    return names, np.stack(cols, axis=1)


def write_timeseries(f, trace: dict):
    names, data = timeseries_columns(trace)
    f.write(",".join(names) + "\n")
    for row in data:
        f.write(f"{row[0]:.4f}," + ",".join(f"{x:.6g}" for x in row[1:]) + "\n")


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


if __name__ == "__main__":
    sys.exit(main())
