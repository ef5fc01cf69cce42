"""The linear analysis's report (``diffsusp modes``): the modes of the model linearised at rest, its frequency
responses to the road and to the impact, and its statistics on the config's ISO 8608 road spectrum
(:mod:`diffsusp.linear`; docs/model.md, "Linear analysis"). Nothing is time-stepped.

Outputs (:data:`OUTPUTS`, in one folder, all or none through :class:`diffsusp.io.files.Outputs`):

- ``modes.json``: the modes with the accumulators connected and isolated (orifices at their zero tangent) and,
  for an ISO 8608 road, connected with each orifice at its equivalent linear resistance on that road; modes
  below :data:`MIN_MODE_HZ` (the neutral modes of linked cylinders) are counted, not listed;
- ``frequency_response.csv`` / ``.png``: road tracks (per mm) and impact force (per kN) to each cylinder's
  pressure, the platform's heave, roll, pitch and vertical acceleration (plain and Wk-weighted), on a log grid
  :data:`F_MIN_HZ` .. :data:`F_MAX_HZ`, at the equivalent resistance on the road (at the zero tangent where the
  road has no spectrum);
- ``modes.png``: every mode's frequency and damping ratio, and the energy shares of the connected modes;
- ``road_spectrum.json``: RMS, expected bands and equivalent resistances on the road spectrum, and
  :func:`diffsusp.linear.estimate`'s metrics (only for an ISO 8608 road);
- ``summary.json``: the inputs, the state space the responses use, the files, the wall time.
"""

from __future__ import annotations

import math
import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ...core import linear as L
from ...core.metrics import wk_response
from ...core.params import cylinder_labels, default_params, replace
from ...errors import ConfigError
from ...io import files
from ...setup import build
from ...setup import config as C
from ...units import BAR, KMH, KN, LITRE, MM

OUTPUTS = ("modes.json", "frequency_response.csv", "frequency_response.png", "modes.png", "road_spectrum.json",
           "summary.json")
MIN_MODE_HZ = 0.01  # below: the neutral modes (oil shared by linked cylinders, rigid-body drift), counted only
F_MIN_HZ, F_MAX_HZ, N_FREQUENCIES = 0.1, 100.0, 400
METHOD = "linear estimate: ISO 8608 spectrum, statistical linearisation of the orifice, Rice expected band"
RESISTANCE_UNIT = BAR / LITRE  # Pa s/m^3 in one bar s/L
MRAD = 1e-3  # rad
SET_NAMES = {"accumulator_connected": "accumulators connected",
             "accumulator_isolated": "accumulators isolated",
             "accumulator_connected_on_road": "connected, orifices at their equivalent resistance on the road"}

# Jitted, because dispatching these operations one by one takes longer than compiling them; the road's statistics
# and the estimate are one program (linear.analysis), which computes the orifices' fixed point once.
# Each program runs once for milliseconds, so XLA's backend optimisation (LLVM's passes), which more than
# doubles their compile time, is left out.
COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}
_state_space = jax.jit(L.state_space, static_argnums=1, compiler_options=COMPILER_OPTIONS)
_frequency_response = jax.jit(L.frequency_response, compiler_options=COMPILER_OPTIONS)


# one chain of solves: XLA:CPU running two independent chains of LAPACK calls side by side has stalled
_road_analysis = jax.jit(L.analysis, static_argnums=1, compiler_options=COMPILER_OPTIONS)


def _with_connected(params, value: float):
    """``params`` with ``accumulator.connected`` = value, of the configured leaf's shape and dtype (a Python
    float would be a weakly typed leaf: another compile)."""
    return replace(params, accumulator__connected=jnp.full_like(params.accumulator.connected, value))


# ------------------------------------------------------------------------------------------------- the modes
def mode_record(mode: L.Mode) -> dict:
    """A mode of :func:`diffsusp.linear.modes` as modes.json lists it (Hz, 1/s, shares of 1)."""
    lam = complex(mode.eigenvalue)
    return {"name": mode.name, "frequency_hz": float(mode.frequency_hz), "damping_ratio": float(mode.damping_ratio),
            "damped_frequency_hz": abs(lam.imag) / (2 * math.pi), "eigenvalue_real_per_s": lam.real,
            "eigenvalue_imag_per_s": lam.imag, "shares": {k: float(v) for k, v in mode.shares.items()}}


def mode_list(found) -> tuple[list, int]:
    """(the records of the modes at or above :data:`MIN_MODE_HZ`, the number of neutral ones left out)."""
    kept = [mode_record(m) for m in found if m.frequency_hz >= MIN_MODE_HZ]
    return kept, len(found) - len(kept)


def _record(mode) -> dict:
    return mode if isinstance(mode, dict) else mode_record(mode)


def mode_table(modes) -> str:
    """The printed table of modes (records of :func:`mode_record` or :class:`diffsusp.linear.Mode`): natural
    frequency (Hz), damping ratio, name; one line a mode."""
    lines = [f"      {'f [Hz]':>10}  {'damping':>8}  mode"]
    for m in map(_record, modes):
        lines.append(f"      {m['frequency_hz']:10.4g}  {m['damping_ratio']:8.4f}  {m['name']}")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------- frequency responses
def frequency_grid() -> np.ndarray:
    """The frequencies of frequency_response.csv, Hz: :data:`N_FREQUENCIES` log-spaced."""
    return np.geomspace(F_MIN_HZ, F_MAX_HZ, N_FREQUENCIES)


def responses(h, f_hz, n_cylinders: int) -> list:
    """(stem, unit, complex response (K,)) of every column pair of frequency_response.csv from ``h`` (K, n_out,
    3), :func:`diffsusp.linear.frequency_response`'s SI transfer functions from the left track, the right track
    (m) and the impact force (N): pressures per mm of each track (bar/mm), heave (mm/mm), roll and pitch
    (mrad/mm), the platform's vertical acceleration and its Wk-weighted version ((m/s^2)/mm), then from the
    force each pressure (bar/kN) and the heave (mm/kN)."""
    h = np.asarray(h)
    blocks = L.outputs(n_cylinders)
    labels = cylinder_labels(n_cylinders // 2)
    p = h[:, blocks["pressure_Pa"]]
    one = {name: h[:, blocks[name].start] for name in L.PLATFORM_OUTPUTS}
    wk = wk_response(np.asarray(f_hz, dtype=float))
    out = []
    for k, side in ((0, "left"), (1, "right")):
        out += [(f"p_{c}_{side}", "bar_per_mm", p[:, i, k] * MM / BAR) for i, c in enumerate(labels)]
    for k, side in ((0, "left"), (1, "right")):
        out += [(f"heave_{side}", "mm_per_mm", one["heave_m"][:, k] * MM / MM),
                (f"roll_{side}", "mrad_per_mm", one["roll_rad"][:, k] * MM / MRAD),
                (f"pitch_{side}", "mrad_per_mm", one["pitch_rad"][:, k] * MM / MRAD)]
    for k, side in ((0, "left"), (1, "right")):
        out.append((f"accel_{side}", "mps2_per_mm", one["accel_mps2"][:, k] * MM))
    for k, side in ((0, "left"), (1, "right")):
        out.append((f"accel_wk_{side}", "mps2_per_mm", one["accel_mps2"][:, k] * MM * wk))
    out += [(f"p_{c}_force", "bar_per_kN", p[:, i, 2] * KN / BAR) for i, c in enumerate(labels)]
    out.append(("heave_force", "mm_per_kN", one["heave_m"][:, 2] * KN / MM))
    return out


def response_table(f_hz, items) -> tuple[list, np.ndarray]:
    """(columns, rows (K, 1 + 2 items)) of frequency_response.csv: f_hz, then each response's magnitude (its
    unit in the name) and phase (deg, in (-180, 180])."""
    columns, cols = ["f_hz"], [np.asarray(f_hz, dtype=float)]
    for stem, unit, x in items:
        columns += [f"{stem}_{unit}", f"{stem}_phase_deg"]
        cols += [np.abs(x), np.degrees(np.angle(x))]
    return columns, np.stack(cols, axis=1)


# -------------------------------------------------------------------------------------------- the road
def road_document(stats, est: dict, spectrum, opts, labels, connected) -> dict:
    """road_spectrum.json's content from :func:`diffsusp.linear.road_statistics` and
    :func:`diffsusp.linear.estimate` (engineering units; arrays per cylinder in cylinder order; ``connected``:
    each branch's valve, 0 or 1, an isolated branch's resistance null: no flow defines one)."""
    blocks = L.outputs(opts.n_cylinders)
    rms, rms_w, band = (np.asarray(x, dtype=float) for x in (stats.rms, stats.rms_window, stats.band))
    resistance = np.where(np.asarray(connected) > 0, np.asarray(stats.resistance, dtype=float), np.nan)
    one = lambda v, name: float(v[blocks[name].start])  # noqa: E731
    return {
        "method": METHOD,
        "road": {"gd_n0_m3": float(spectrum.gd_n0_m3), "speed_kmh": float(spectrum.speed_mps) / KMH,
                 "n_min_per_m": spectrum.n_min_per_m, "n_max_per_m": spectrum.n_max_per_m,
                 "tracks": "isotropic surface" if spectrum.surface else "independent"},
        "window_s": opts.duration_s - opts.metrics_from_s,
        "cylinders": list(labels),
        "pressure_rms_bar": rms[blocks["pressure_Pa"]] / BAR,
        "pressure_rms_window_bar": rms_w[blocks["pressure_Pa"]] / BAR,
        "pressure_band_bar": band[blocks["pressure_Pa"]] / BAR,
        "equivalent_resistance_bar_s_per_L": resistance / RESISTANCE_UNIT,
        "stroke_rms_mm": rms[blocks["stroke_m"]] / MM,
        "heave_rms_mm": one(rms, "heave_m") / MM,
        "roll_rms_mrad": one(rms, "roll_rad") / MRAD,
        "pitch_rms_mrad": one(rms, "pitch_rad") / MRAD,
        "accel_rms_mps2": one(rms, "accel_mps2"),
        "wk_rms_accel_mps2": float(stats.wk_rms_accel_mps2),
        "estimate": {k: np.asarray(v, dtype=float) for k, v in est.items()},
        "notes": {
            "pressure_rms_bar": "about the mean, the whole band; _window: about the mean of a metrics window",
            "pressure_band_bar": "the road's expected max - min over the metrics window (Rice), no impact",
            "estimate": "diffsusp.linear.estimate: the metrics of diffsusp simulate, impact included "
                        "(its pressure_band_bar is the larger of the road's band and the impact's pulse)",
            "equivalent_resistance_bar_s_per_L": "sqrt(8/pi) k sigma_Q of each orifice at its RMS flow on the road "
                                                 "(null: the branch isolated)",
        },
    }


def road_table(doc: dict) -> str:
    """The printed road-spectrum table: per cylinder pressure RMS, expected band (road alone and with the
    impact), equivalent resistance; then the platform's RMS motion and the Wk-weighted acceleration."""
    est = doc["estimate"]
    lines = [f"      {'cylinder':<9}{'RMS [bar]':>11}{'band [bar]':>12}{'band+impact':>13}{'R_eq [bar s/L]':>16}"]
    for i, c in enumerate(doc["cylinders"]):
        r = float(doc["equivalent_resistance_bar_s_per_L"][i])
        lines.append(f"      {c:<9}{doc['pressure_rms_bar'][i]:11.2f}{doc['pressure_band_bar'][i]:12.2f}"
                     f"{float(est['pressure_band_bar'][i]):13.2f}{f'{r:.3g}' if math.isfinite(r) else 'isolated':>16}")
    lines.append(f"      RMS heave {doc['heave_rms_mm']:.2f} mm, roll {doc['roll_rms_mrad']:.2f} mrad, pitch "
                 f"{doc['pitch_rms_mrad']:.2f} mrad; Wk-weighted RMS acceleration {doc['wk_rms_accel_mps2']:.3f} m/s^2")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- the study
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


# ---------------------------------------------------------------------------------------------- figures
PLOT_POINTS_PER_NOTCH = 8  # the figure's grid resolves the comb of the axle lines' delays this finely
MAX_PLOT_POINTS = 20000


def plot_grid(lag_s) -> tuple[np.ndarray, int]:
    """(the frequency response figure's grid, Hz; its step between the CSV's points): log-spaced, every
    ``step``-th point one of :func:`frequency_grid`'s (one evaluation serves both), and fine enough at
    :data:`F_MAX_HZ` to resolve the notches that the delay between the first and the last axle line puts every
    1 / delay Hz (the CSV's 400 points alias them above a few Hz)."""
    delay = float(np.max(lag_s) - np.min(lag_s))
    want = PLOT_POINTS_PER_NOTCH * delay * F_MAX_HZ * math.log(F_MAX_HZ / F_MIN_HZ)
    step = max(1, min(int(math.ceil(want / (N_FREQUENCIES - 1))), MAX_PLOT_POINTS // (N_FREQUENCIES - 1)))
    coarse = frequency_grid()
    fine = np.exp(np.interp(np.arange((N_FREQUENCIES - 1) * step + 1) / step, np.arange(N_FREQUENCIES),
                            np.log(coarse)))
    fine[::step] = coarse
    return fine, step


def _cylinder_styles(labels) -> dict:
    """A hue per axle line, the left cylinder dark and solid, the right light and dashed, so that the two of
    a line read as a pair and a linked pair's identical curves both show."""
    import matplotlib

    n_lines = len(labels) // 2
    if n_lines <= 10:
        cmap = matplotlib.colormaps["tab20"]
        colour = lambda i: cmap(2 * (i // 2) + i % 2)  # noqa: E731
    else:
        cmap = matplotlib.colormaps["viridis"]
        colour = lambda i: cmap((i // 2) / (n_lines - 1))  # noqa: E731
    return {c: dict(color=colour(i), linestyle="-" if i % 2 == 0 else (0, (4, 2)),
                    linewidth=1.4 if i % 2 == 0 else 1.2) for i, c in enumerate(labels)}


def _broken_phase(phase_deg):
    """A wrapped phase (deg) with NaN where it jumps by more than 180 deg, so that the line breaks there."""
    p = np.asarray(phase_deg, dtype=float).copy()
    p[1:][np.abs(np.diff(p)) > 180.0] = np.nan
    return p


def _wrap(deg):
    """Degrees wrapped into [-180, 180)."""
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def _short(name: str, most: int = 3) -> str:
    """A mode's name shortened for a plot label: "wheel hop FL, FR (anti-phase)" -> "wheel hop FL,FR anti", and
    a list of more than ``most`` cylinders cut to its first two and a count ("1L,1R +4")."""
    name = name.replace("first order: ", "").replace("accumulator line", "acc. line")
    words = name.replace(" (anti-phase)", " anti").replace(" (in phase)", " in phase").replace(", ", ",").split(" ")
    for i, word in enumerate(words):
        cylinders = word.split(",")
        if len(cylinders) > most:
            words[i] = f"{','.join(cylinders[:2])} +{len(cylinders) - 2}"
    return " ".join(words)


def _kind(name: str) -> str:
    """What moves in a mode, without which cylinders: "wheel hop", "acc. line", "gas", or the platform's name."""
    short = _short(name)
    for kind in ("wheel hop", "acc. line", "link", "node", "gas"):
        if short.startswith(kind):
            return kind
    return short


def _cluster_label(modes) -> str:
    """One label for modes drawn at one spot: the name of one, "wheel hop x3" for several of a kind, else the
    kinds joined."""
    if len(modes) == 1:
        return _short(modes[0]["name"])
    kinds = list(dict.fromkeys(_kind(m["name"]) for m in modes))
    return f"{kinds[0]} \u00d7{len(modes)}" if len(kinds) == 1 else " / ".join(kinds)


def _clusters(modes, near) -> list:
    """Modes (records, sorted by frequency) grouped where ``near(previous, next)``."""
    out = []
    for m in sorted(modes, key=lambda m: m["frequency_hz"]):
        if out and near(out[-1][-1], m):
            out[-1].append(m)
        else:
            out.append([m])
    return out


def _log_gap(a, b, key):
    return abs(math.log10(max(a[key], 1e-12)) - math.log10(max(b[key], 1e-12)))


def response_figure(f_hz, items, labels, lag_s, modes, title: str, modes_name: str):
    """frequency_response.png from :func:`responses` on ``f_hz``: magnitude (log-log, top) and phase (bottom)
    of each cylinder's pressure per mm of the left track (phase from the track at the cylinder's own axle line,
    ``lag_s`` removed), of heave, roll and pitch per mm of the left track (phase from the track midway between
    the first and the last axle line), and of each pressure per kN of the
    impact force; the oscillatory modes of ``modes`` (records) as thin vertical lines, named on the middle
    panel."""
    from matplotlib.ticker import NullLocator

    from ...io.plots import figure

    by = {stem: x for stem, _, x in items}
    styles = _cylinder_styles(labels)
    fig, axes = figure(15.0, 8.6, 2, 3, sharex=True, height_ratios=(3, 2))
    thin = len(f_hz) > 2 * N_FREQUENCIES  # a comb of notches: thinner lines keep it legible
    width = 0.8 if thin else 1.0
    for i, c in enumerate(labels):
        style = {**styles[c], "linewidth": styles[c]["linewidth"] * width}
        x = by[f"p_{c}_left"]
        axes[0, 0].loglog(f_hz, np.abs(x), label=c, **style)
        axes[1, 0].semilogx(f_hz, _broken_phase(_wrap(np.degrees(np.angle(x)) + 360.0 * f_hz * lag_s[i])), **style)
        y = by[f"p_{c}_force"]
        axes[0, 2].loglog(f_hz, np.abs(y), label=c, **styles[c])
        axes[1, 2].semilogx(f_hz, _broken_phase(np.degrees(np.angle(y))), **styles[c])
    # the platform's phase from the track midway between the first and last line: the delays' common part
    # removed, what is left flips by 180 deg at the notches instead of winding
    centre_s = 0.5 * (float(np.min(lag_s)) + float(np.max(lag_s)))
    for stem, unit, colour in (("heave", "mm/mm", "#1f77b4"), ("roll", "mrad/mm", "#d62728"),
                               ("pitch", "mrad/mm", "#2ca02c")):
        x = by[f"{stem}_left"]
        axes[0, 1].loglog(f_hz, np.abs(x), color=colour, linewidth=1.3 * width, label=f"{stem} [{unit}]")
        axes[1, 1].semilogx(f_hz, _broken_phase(_wrap(np.degrees(np.angle(x)) + 360.0 * f_hz * centre_s)),
                            color=colour, linewidth=0.9 * width)

    axes[0, 0].set_title("cylinder pressure per mm of the left track")
    axes[0, 1].set_title("platform motion per mm of the left track")
    axes[0, 2].set_title("cylinder pressure per kN of the impact force")
    axes[0, 0].set_ylabel("|pressure / left track| [bar/mm]")
    axes[0, 1].set_ylabel("|heave| [mm/mm], |roll|, |pitch| [mrad/mm]")
    axes[0, 2].set_ylabel("|pressure / force| [bar/kN]")
    axes[1, 0].set_ylabel("phase from the track at the\ncylinder's own axle line [deg]")
    axes[1, 1].set_ylabel("phase from the track midway between\nthe first and last axle line [deg]")
    axes[1, 2].set_ylabel("phase from the force [deg]")
    osc = [m for m in map(_record, modes) if m["eigenvalue_imag_per_s"] > 0 and f_hz[0] <= m["frequency_hz"] <= f_hz[-1]]
    for ax in axes[0]:
        peak = max(np.nanmax(line.get_ydata()) for line in ax.get_lines())
        # five decades below the peak; above it room for the modes' names on the middle panel
        ax.set_ylim(peak * 1e-5, peak * (40 if ax is axes[0, 1] else 4))
        for m in osc:
            ax.axvline(m["frequency_hz"], color="0.6", linewidth=0.6, zorder=0)
        ax.yaxis.set_minor_locator(NullLocator())  # decades suffice over five of them, and ticks cost draw time
        ax.grid(True, which="major", alpha=0.35)
        ax.grid(True, which="minor", axis="x", alpha=0.12, linewidth=0.5)
        ax.legend(fontsize=8, ncol=2 if len(labels) > 4 and ax is not axes[0, 1] else 1, loc="lower left",
                  framealpha=0.9)
    # names at the top of the middle panel, modes within 15 % of each other under one name
    for group in _clusters(osc, lambda a, b: b["frequency_hz"] <= a["frequency_hz"] * 1.15):
        freq = float(np.exp(np.mean([math.log(m["frequency_hz"]) for m in group])))
        axes[0, 1].text(freq, 0.985, _cluster_label(group) + " ", transform=axes[0, 1].get_xaxis_transform(),
                        rotation=90, va="top", ha="right", fontsize=7, color="0.25")
    for ax in axes[1]:
        ax.set_ylim(-185, 185)
        ax.set_yticks(range(-180, 181, 90))
        ax.set_xlabel("frequency [Hz]")
        ax.grid(True, which="major", alpha=0.35)
        ax.grid(True, which="minor", alpha=0.12, linewidth=0.5)
    axes[0, 0].set_xlim(f_hz[0], f_hz[-1])
    fig.suptitle(f"{title}\nlinear model at rest, {modes_name}; grey lines: its oscillatory modes", fontsize=10)
    return fig


_PART_KINDS = (("heave", "heave", "#1f77b4"), ("roll", "roll", "#d62728"), ("pitch", "pitch", "#2ca02c"),
               ("wheel", "wheels", "#8c564b"), ("line", "accumulator lines", "#ff7f0e"),
               ("link", "links", "#9467bd"), ("node", "nodes", "#7f7f7f"), ("gas", "gas", "#17becf"))
# (modes.json key, colour, marker, filled, label offset in points): connected above right, isolated below left
_SETS = (("accumulator_connected", "#1f77b4", "o", True, (5, 5)),
         ("accumulator_isolated", "#e6550d", "s", True, (-5, -6)),
         ("accumulator_connected_on_road", "#1f77b4", "^", False, None))


def modes_figure(doc: dict, title: str):
    """modes.png from modes.json's content: damping ratio against natural frequency of every listed mode
    (connected and isolated, labelled; connected on the road, open markers), and the energy shares of the
    connected modes between :data:`F_MIN_HZ` and :data:`F_MAX_HZ`, summed by kind of part, as stacked bars."""
    from ...io.plots import figure

    fig, (ax, bars) = figure(15.5, 7.0, 1, 2, width_ratios=(1.2, 1))
    for key, colour, marker, filled, offset in _SETS:
        modes = doc.get(key)
        if not modes:
            continue
        f = np.array([m["frequency_hz"] for m in modes])
        z = np.clip(np.array([m["damping_ratio"] for m in modes]), 1e-4, None)
        ax.scatter(f, z, s=34 if filled else 40, marker=marker, color=colour if filled else "none",
                   edgecolors=colour, linewidths=1.2, label=f"{SET_NAMES[key]} ({len(modes)})", zorder=3)
        if offset is None:
            continue
        near = lambda a, b: _log_gap(a, b, "frequency_hz") < 0.06 and _log_gap(a, b, "damping_ratio") < 0.12  # noqa: E731
        for group in _clusters(modes, near):
            m = group[0]
            ax.annotate(_cluster_label(group), (m["frequency_hz"], max(m["damping_ratio"], 1e-4)), xytext=offset,
                        textcoords="offset points", fontsize=7, color=colour,
                        va="bottom" if offset[1] > 0 else "top", ha="left" if offset[0] > 0 else "right")
    ax.set_xscale("log")
    ax.set_yscale("log")
    low = min([m["damping_ratio"] for key, *_ in _SETS for m in doc.get(key) or []] + [1.0])
    ax.set_ylim(max(low, 1e-4) / 3, 3.0)
    every_f = [m["frequency_hz"] for key, *_ in _SETS for m in doc.get(key) or []]
    ax.set_xlim(min(every_f + [F_MIN_HZ]) / 2, max(every_f + [F_MAX_HZ]) * 2.5)
    ax.set_xlabel("natural frequency |lambda| / 2 pi [Hz]")
    ax.set_ylabel("damping ratio -Re(lambda) / |lambda| [-]")
    ax.grid(True, which="major", alpha=0.35)
    ax.grid(True, which="minor", alpha=0.12)
    neutral = doc.get("neutral", {})
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=1, frameon=False,
              title=f"not shown: neutral modes below {MIN_MODE_HZ:g} Hz ("
              + ", ".join(f"{v} {k.replace('accumulator_', '').replace('_', ' ')}" for k, v in neutral.items()) + ")",
              title_fontsize=7.5)
    ax.set_title("modes at rest (first-order modes at damping ratio 1)")

    shown = [m for m in doc.get("accumulator_connected", []) if F_MIN_HZ <= m["frequency_hz"] <= F_MAX_HZ]
    x = np.arange(len(shown))
    bottom = np.zeros(len(shown))
    for kind, label, colour in _PART_KINDS:
        share = np.array([sum(v for p, v in m["shares"].items() if p.split()[0] == kind) for m in shown])
        if np.any(share > 0):
            bars.bar(x, share, bottom=bottom, color=colour, label=label, width=0.8)
            bottom += share
    bars.set_xticks(x, [f"{m['frequency_hz']:.3g} Hz  {_short(m['name'])}" for m in shown], rotation=55,
                    ha="right", fontsize=7, rotation_mode="anchor")
    bars.set_ylim(0, 1.0)
    bars.set_ylabel("share of the mode's kinetic energy\n(first order: of its scaled state) [-]")
    bars.set_title(f"accumulators connected: modes {F_MIN_HZ:g} to {F_MAX_HZ:g} Hz by part")
    bars.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle(title, fontsize=10)
    return fig
