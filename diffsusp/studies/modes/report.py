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

import numpy as np

from ...core import linear as L
from ...core.metrics import wk_response
from ...core.params import cylinder_labels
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


# ---------------------------------------------------------------------------------------------- figures


