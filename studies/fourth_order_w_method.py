"""Would a fourth-order linearly implicit method take a larger step at the same accuracy? ROS34PW2 (diffsusp's
"rosenbrock") against ROS34PW3 of the same paper (Rang & Angermann, BIT 45, 2005: 4 stages, order 4 with the
exact Jacobian, order 3 as a W-method, strongly A-stable with R(inf) = 0.63, not stiffly accurate), with
diffsusp's Jacobian approximation (the hydraulic sub-system exact, the mechanics left out: docs/model.md
section 6). Both cost the same per step (4 stages, one W-matrix); ROS34PW3 reads the road at 4 distinct stage
times against ROS34PW2's 3.

For each case (studies/step_choice.py's, on its first 8 roads) and step: the largest error over roads and
cylinders of the pressure band, peak, minimum and impact pressure against a 0.25 ms ROS34PW2 reference, as a
chosen step runs them (extremes from the cubic between steps). The measurement swaps the tableau of
``diffsusp.core.integrate`` in this process only; diffsusp ships ROS34PW2 (docs/performance.md says why).

    python studies/fourth_order_w_method.py [--steps-ms 1 2.5 3.03 4] [--cases NAME ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import sys

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import diffsusp  # noqa: E402

diffsusp.configure()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from diffsusp.core import integrate as I  # noqa: E402
from diffsusp.core.simulate import simulate, simulate_at  # noqa: E402
from studies.step_choice import REFERENCE_DT_S, cases, first  # noqa: E402

METRICS = ("pressure_band_bar", "peak_pressure_bar", "min_pressure_bar", "impact_pressure_bar")

# ROS34PW3 in the transformed form integrate.py uses (a = alpha Gamma^-1, c = diag(1/gamma) - Gamma^-1,
# m = b Gamma^-1), from the (alpha, Gamma, b) of Rang & Angermann (2005), Table 4.
PW3_GAMMA = 1.0685790213016289
PW3_A = np.array([[0.0, 0.0, 0.0, 0.0],
                  [2.3541034887609085, 0.0, 0.0, 0.0],
                  [2.1274518517432335, 0.7018666706430658, 0.0, 0.0],
                  [1.6573541366907125, 0.37998365119129385, 0.7677537933767512, 0.0]])
PW3_C = np.array([[0.0, 0.0, 0.0, 0.0],
                  [-2.20302237067446, 0.0, 0.0, 0.0],
                  [-2.750060114993467, -0.8408569631081119, 0.0, 0.0],
                  [-3.0077871973155896, -0.7070774625618249, -1.1874362749274354, 0.0]])
PW3_NODES = np.array([0.0, 2.5155456020628817, 1.2577728010314408, 0.6288864005157204])
PW3_M = np.array([2.5468758076906703, 0.5527809704437551, 0.920521963049926, 0.7201674983256354])


def use_pw3():
    """Swap ROS34PW3 in for "rosenbrock" in this process; the programs traced before are dropped (same options)."""
    jax.clear_caches()
    I._GAMMA = PW3_GAMMA  # the W-matrix's 1 / (dt gamma), which the solvers read
    I.NODES["rosenbrock"] = tuple(float(a) for a in PW3_NODES)  # the road and valves read at its stage times
    step = functools.partial(I.rosenbrock_step, tableau=(PW3_A, PW3_C, PW3_NODES, PW3_M))
    I.rosenbrock_step = I.STEPPERS["rosenbrock"] = step


def errors(params, wheels, opts, dt_s, ref):
    res = simulate(params, wheels, dataclasses.replace(opts, dt_s=dt_s, cubic_extremes=True))
    stable = bool(np.all(np.asarray(res.diverged_step) < 0))
    return stable, {m: float(np.max(np.abs(np.asarray(res.metrics[m]) - ref[m]))) for m in METRICS}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps-ms", type=float, nargs="+", default=[1.0, 2.5, 3.03, 4.0], help="steps (ms)")
    ap.add_argument("--cases", nargs="*", default=["default (B, 10 km/h)", "1 mm orifice, C, 15 km/h"],
                    help="studies/step_choice.py's case names (default %(default)s)")
    args = ap.parse_args(argv)
    chosen = {name: (p, first(w, 8), dataclasses.replace(o, method="rosenbrock"))
              for name, (p, w, o) in cases(8).items() if name in args.cases}
    # Every ROS34PW2 run (the reference too) before the swap: the programs are traced with the tableau in force.
    refs, rows = {}, []
    for name, (p, w, o) in chosen.items():
        r = simulate_at(p, w, dataclasses.replace(o, dt_s=REFERENCE_DT_S), REFERENCE_DT_S)
        refs[name] = {m: np.asarray(r.metrics[m]) for m in METRICS}
        rows += [("ROS34PW2", name, dt, *errors(p, w, o, dt * 1e-3, refs[name])) for dt in args.steps_ms]
    use_pw3()
    for name, (p, w, o) in chosen.items():
        rows += [("ROS34PW3", name, dt, *errors(p, w, o, dt * 1e-3, refs[name])) for dt in args.steps_ms]
    print("| method | case | dt (ms) | stable | band | peak | min | impact |")
    print("|---|---|---|---|---|---|---|---|")
    for method, name, dt, stable, err in rows:
        cells = " | ".join(f"{err[m]:.2g}" for m in METRICS)
        print(f"| {method} | {name} | {dt:g} | {'yes' if stable else 'no'} | {cells} |")
    print("errors in bar against the 0.25 ms ROS34PW2 reference, the largest over 8 roads and the cylinders")
    return 0


if __name__ == "__main__":
    sys.exit(main())
