"""``diffsusp modes``: the linear analysis of the configured vehicle (modes, frequency responses, the road
spectrum's statistics), its progress and printed tables; the analysis is :func:`diffsusp.studies.modes.study.run_modes`."""

from __future__ import annotations

import os
import time

from ..errors import EXIT_OK
from . import EXIT_CODES, add_command, check_out, loading, stage

EPILOG = f"""\
The model is linearised at rest on flat ground (no time stepping): its modes with the accumulators connected
and isolated, its frequency responses to the road's two tracks (each axle line delayed by its distance over
road.speed_kmh) and to the impact force, and, for an ISO 8608 road, the RMS and expected band of every
pressure with each orifice replaced by its equivalent linear resistance on that road (statistical
linearisation; Rice's expected extreme over the metrics window). docs/model.md, "Linear analysis".

outputs (in --out DIR, default results/modes/; all of them or, if the run fails, none):
  modes.json              modes with the accumulators connected, isolated, and connected on the road
                          (frequency_hz, damping_ratio, eigenvalue, energy shares, a name); modes below
                          0.01 Hz are counted ("neutral"), not listed
  frequency_response.csv  f_hz (0.1 to 100 Hz, 400 log-spaced) and, magnitude and phase_deg of: each
                          cylinder's pressure per mm of the left and of the right track (bar/mm), heave
                          (mm/mm), roll and pitch (mrad/mm), platform acceleration plain and Wk-weighted
                          ((m/s^2)/mm), each pressure per kN of the impact force (bar/kN), heave (mm/kN);
                          at the orifices' equivalent resistance on the road
  frequency_response.png  magnitude and phase: pressures per mm of the left track, platform motion per mm,
                          pressures per kN of the impact force, the modes as thin vertical lines
  modes.png               damping ratio against frequency of every mode; energy shares of the connected modes
  road_spectrum.json      per cylinder pressure RMS and expected band (bar), equivalent orifice resistance
                          (bar s/L), heave/roll/pitch RMS (mm, mrad), Wk-weighted RMS acceleration (m/s^2),
                          and diffsusp.linear.estimate's metrics (only for road.kind = "iso8608")
  summary.json            the inputs, the state space the responses use, the files, the wall time

A design unstable at rest is analysed here, not refused (exit 0, with one warning): its growing modes are
what the analysis is for (negative damping ratio in modes.json); every other command refuses it (exit 2).

examples:
  diffsusp modes
  diffsusp modes --config configs/module_6_lines.toml
  diffsusp modes --set accumulator.volume_L=2

{EXIT_CODES}"""


def register(sub):
    p = add_command(sub, "modes", help="linear analysis at rest: modes, frequency responses, road-spectrum "
                    "statistics (no time stepping)",
                    description="Linearise the configured vehicle at rest and write its modes, frequency responses "
                    "and its\nstatistics on the configured ISO 8608 road spectrum.",
                    epilog=EPILOG, out=os.path.join("results", "modes"))
    p.set_defaults(func=run)


def run(args) -> int:
    from ..setup import config
    from ..studies.modes import report as linear_report
    from ..studies.modes import study as modes_study

    t0 = time.perf_counter()
    loading(args)
    check_out(args.out, linear_report.OUTPUTS)
    cfg = config.load_config(args.config, args.set)
    for text in config.implausible(cfg):
        config.warn(text)
    road = cfg["road"]
    if road["kind"] == "profile":  # not analysed (the spectrum is ISO 8608's), but a bad file is still refused
        from ..core.road import profile_from_csv
        from ..units import KMH

        profile_from_csv(road["profile_csv"], road["speed_kmh"] * KMH)
        stage("      road.kind = \"profile\": the linear analysis has no road spectrum for a measured profile "
              "(modes and frequency responses only)")
    summary, paths = modes_study.run_modes(cfg, args.out, log=stage)
    modes = summary["modes"]
    for key in ("accumulator_connected", "accumulator_isolated", "accumulator_connected_on_road"):
        if key in modes:
            stage(f"      modes, {linear_report.SET_NAMES[key]} ({modes['neutral'][key]} neutral modes below "
                  f"{linear_report.MIN_MODE_HZ:g} Hz not listed):")
            stage(linear_report.mode_table(modes[key]))
    if summary["road_spectrum"] is not None:
        road = cfg["road"]
        stage(f"      road spectrum: ISO 8608 class {road['class']} at {road['speed_kmh']:g} km/h "
              f"({linear_report.METHOD}):")
        stage(linear_report.road_table(summary["road_spectrum"]))
    for path in paths:
        stage(f"      {path}")
    stage(f"done in {time.perf_counter() - t0:.1f} s")
    return EXIT_OK
