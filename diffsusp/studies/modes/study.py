"""The linear analysis of a config (diffsusp modes): the model linearised at rest with the accumulators connected and
isolated, its modes, frequency responses and road-spectrum statistics, written with their figures."""

from __future__ import annotations

import os
import time
from typing import Callable

import jax.numpy as jnp
import numpy as np

from ...core import linear as L
from ...core.params import cylinder_labels, default_params, replace
from ...errors import ConfigError
from ...io import files
from ...runtime import kept_jit
from ...setup import build
from ...setup import config as C
from ...units import KMH
from .plots import modes_figure, plot_grid, response_figure
from .report import MIN_MODE_HZ, SET_NAMES, frequency_grid, mode_list, response_table, responses, road_document

# The names of the report are the study's too (diffsusp.linear_report.OUTPUTS, ...).
from .report import METHOD, OUTPUTS, mode_record, mode_table, road_table  # noqa: F401

# Jitted, because dispatching these operations one by one takes longer than compiling them; the road's statistics
# and the estimate are one program (linear.analysis), which computes the orifices' fixed point once.
# Each program runs once for milliseconds, so XLA's backend optimisation (LLVM's passes), which more than
# doubles their compile time, is left out (quick), and a later command loads them (runtime.kept_jit).
_state_space = kept_jit(L.state_space, static_argnames=("opts",), quick=True)
_frequency_response = kept_jit(L.frequency_response, quick=True)
# one chain of solves: XLA:CPU running two independent chains of LAPACK calls side by side has stalled
_road_analysis = kept_jit(L.analysis, static_argnames=("opts",), quick=True)


def _with_connected(params, value: float):
    """``params`` with ``accumulator.connected`` = value, of the configured leaf's shape and dtype (a Python
    float would be a weakly typed leaf: another compile)."""
    return replace(params, accumulator__connected=jnp.full_like(params.accumulator.connected, value))


def inputs(cfg: dict, opts) -> dict:
    """summary.json's "inputs": the vehicle's lines, the groups, the accumulators, the road and the impact."""
    veh, acc, road, imp = cfg["vehicle"], cfg["accumulator"], cfg["road"], cfg["impact"]
    labels = cylinder_labels(opts.n_lines)
    return {
        "vehicle": {"axle_lines": opts.n_lines, "axle_x_m": list(veh["axle_x_m"]), "track_m": veh["track_m"],
                    "sprung_mass_kg": veh["sprung_mass_kg"]},
        "groups": [[labels[i] for i in g] for g in opts.groups],
        "links": bool(opts.links),
        "accumulator": {k: acc[k] for k in ("connected", "volume_L", "precharge_bar", "orifice_mm")},
        "road": {k: road[k] for k in ("kind", "class", "speed_kmh", "n_min_per_m", "n_max_per_m")},
        "impact": {k: imp[k] for k in ("force_N", "longitudinal_m", "lateral_m")},
    }


def run_modes(cfg: dict, out: str, log: Callable[[str], None] = print,
              warn: Callable[[str], None] = C.warn) -> tuple[dict, list]:
    """The linear analysis of a resolved config, written into ``out`` (:data:`OUTPUTS`, all or none; no
    road_spectrum.json for a road that is not ISO 8608); progress through ``log``, an unstable linearisation
    through ``warn``. Returns (summary.json's content with the documents of modes.json and road_spectrum.json
    (None where skipped) added under "modes" and "road_spectrum", the paths written)."""
    from ... import __version__

    t0 = time.perf_counter()
    run = build.at_rest(cfg, refuse_unstable=False)  # an unstable design is analysed, with a warning
    params, opts = run.params, run.opts
    if cfg["impact"]["duration_s"] == 0:
        # linear.state_space reads the force inside the pulse, which a pulse of no length does not have: the
        # model gets the default pulse's length with no force, which is what a pulse of no length is
        imp = params.impact
        params = replace(params, impact__duration_s=jnp.full_like(imp.duration_s, default_params().impact.duration_s),
                         impact__force_N=jnp.zeros_like(imp.force_N))
        log("      note: impact.duration_s = 0 is no impact; the responses to the force are per kN of a force "
            "held at the impact's point")
    labels = cylinder_labels(opts.n_lines)
    speed = cfg["road"]["speed_kmh"] * KMH
    try:
        spectrum = run.spectrum()
    except ConfigError as e:
        spectrum = None
        log(f"      note: no road spectrum ({e}): road_spectrum.json is not written, and the frequency "
            "responses take the orifices at their zero tangent")

    log("[2/3] linearising at rest: modes" + (", road spectrum" if spectrum else "") + ", frequency responses")
    on, off = _with_connected(params, 1.0), _with_connected(params, 0.0)
    ss_on, ss_off = _state_space(on, opts), _state_space(off, opts)
    found = {"accumulator_connected": L.modes(on, opts, a=ss_on.a),
             "accumulator_isolated": L.modes(off, opts, a=ss_off.a)}
    configured = bool(cfg["accumulator"]["connected"])
    ss = ss_on if configured else ss_off  # the configured valves
    road_doc = None
    if spectrum is not None:
        stats, est = _road_analysis(params, opts, spectrum)
        road_doc = road_document(stats, est, spectrum, opts, labels, ss.connected)
        # the connected set on the road: this run's resistances where the valves are open, else a run with them open
        r_on = stats.resistance if configured else _road_analysis(on, opts, spectrum)[0].resistance
        found["accumulator_connected_on_road"] = L.modes(on, opts, a=L.with_resistance(ss_on, r_on, opts).a)
        ss = L.with_resistance(ss, stats.resistance, opts)
    lag_s = np.asarray(ss.lag_m, dtype=float) / speed
    speed_mps = jnp.asarray(speed, dtype=ss.a.dtype)
    f, f_plot, step = frequency_grid(), *plot_grid(lag_s)
    h = np.asarray(_frequency_response(ss, jnp.asarray(f_plot), speed_mps))
    items, items_plot = responses(h[::step], f, opts.n_cylinders), responses(h, f_plot, opts.n_cylinders)

    modes_doc, neutral = {}, {}
    for key, ms in found.items():
        modes_doc[key], neutral[key] = mode_list(ms)
    modes_doc["neutral"] = neutral
    unstable = []  # one warning for every set of modes: a design unstable at rest is analysed, not refused
    for key, ms in found.items():  # every mode, the neutral ones too: a slow one may grow
        limit = max(build.UNSTABLE_RATE, 1e-9 * max(abs(m.eigenvalue) for m in ms))  # build.unstable_check's
        growing = [m for m in ms if m.eigenvalue.real > limit]
        if growing:
            worst = max(growing, key=lambda m: m.eigenvalue.real)
            unstable.append(f"{SET_NAMES[key]}: {len(growing)} mode(s) grow, the fastest \"{worst.name}\" at "
                            f"{worst.eigenvalue.real:.3g} 1/s")
    if unstable:
        warn("the linearised model is unstable at rest (" + "; ".join(unstable) + "): its modes are listed (a "
             "negative damping ratio), its frequency responses and road statistics describe no steady state, and "
             "every other command refuses this design")
    modes_doc["notes"] = {
        "frequency_hz": "undamped natural frequency |lambda| / 2 pi; damping_ratio -Re(lambda) / |lambda| "
                        "(1 for a first-order mode)",
        "shares": "of the mode's kinetic energy (masses, inertias, line inertances), or of its scaled state "
                  "for a first-order mode",
        "neutral": f"modes below {MIN_MODE_HZ:g} Hz, counted and not listed",
    }
    if spectrum is not None:
        modes_doc["notes"]["accumulator_connected_on_road"] = ("each orifice replaced by its equivalent linear "
                                                               "resistance on the road spectrum (road_spectrum.json)")
    shown = ("accumulator_connected_on_road" if spectrum is not None and configured else
             "accumulator_connected" if configured else "accumulator_isolated")
    where = ("the orifices at their equivalent linear resistance on the road spectrum (road_spectrum.json)"
             if spectrum is not None else "the orifices at their zero tangent (no road spectrum)")
    facts = {
        "state_space": f"linearised at rest, accumulators {'connected' if configured else 'isolated'} as "
                       f"configured, {where}",
        "modes_of_the_responses": shown,
        "inputs_of_the_responses": "left and right road track elevation (mm; each axle line reads it lag / speed "
                                   "after the first) and the impact force (kN, down, at the impact's point)",
        "phase": "deg, of the output relative to the input, in (-180, 180]; for a track the track under the first "
                 "axle line (frequency_response.png draws a pressure's from the track at its own line, the "
                 "platform's from the track midway between the first and the last line)",
        "speed_kmh": cfg["road"]["speed_kmh"],
        "axle_line_delay_s": [float(x) for x in lag_s[::2]],
    }
    log(f"      done in {time.perf_counter() - t0:.1f} s (compile + run)")

    log(f"[3/3] writing {out}{os.sep}")
    title = _title(cfg, opts)
    with files.Outputs(out) as o:
        paths = [o.json("modes.json", modes_doc)]
        columns, table = response_table(f, items)
        paths.append(o.csv("frequency_response.csv", columns, table, digits=8))
        paths.append(o.figure("frequency_response.png",
                              response_figure(f_plot, items_plot, labels, lag_s, modes_doc.get(shown, []), title,
                                              SET_NAMES[shown]), dpi=130))
        paths.append(o.figure("modes.png", modes_figure(modes_doc, title), dpi=130))
        if road_doc is not None:
            paths.append(o.json("road_spectrum.json", road_doc))
        names = [os.path.basename(p) for p in paths] + ["summary.json"]
        summary = {"inputs": inputs(cfg, opts), "cylinders": list(labels), "responses": facts,
                   "neutral_modes": neutral,
                   "road_spectrum": ("written" if road_doc is not None else
                                     f"not written: road.kind = {cfg['road']['kind']} has no spectrum"),
                   "files": names, "config": cfg,
                   "run": {"wall_time_s": time.perf_counter() - t0, "version": __version__}}
        paths.append(o.json("summary.json", summary))
    return {**summary, "modes": modes_doc, "road_spectrum": road_doc}, paths


def _title(cfg: dict, opts) -> str:
    acc, road = cfg["accumulator"], cfg["road"]
    vol = acc["volume_L"]
    vol = "/".join(f"{v:g}" for v in vol) if isinstance(vol, list) else f"{vol:g}"
    pre = acc["precharge_bar"]
    pre = "/".join(f"{v:g}" for v in pre) if isinstance(pre, list) else f"{pre:g}"
    labels = cylinder_labels(opts.n_lines)
    groups = " ".join("(" + "+".join(labels[i] for i in g) + ")" for g in opts.groups)
    road_text = (f"ISO 8608 class {road['class']}" if road["kind"] == "iso8608" else f"{road['kind']} road")
    return (f"{opts.n_lines} axle lines, groups {groups}; accumulators {vol} L at {pre} bar, orifice "
            f"{acc['orifice_mm']:g} mm; {road_text} at {road['speed_kmh']:g} km/h")
