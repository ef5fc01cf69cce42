"""Fit what the paper does not give to what it reports: can a plausible vehicle show all three at once?

The paper reports, for one cylinder at 10 km/h with the 1e4 N impact at 10 s (section 5, Figs. 16-17):
a pressure band of 20 bar with the accumulator off (207-227 bar), 7 bar with it on, and an impact pressure
reduced by up to 12 bar. It does not give the road's roughness (only "class B"), the tyre stiffness, the
orifice diameter or the effective bulk modulus. This study fits those four by gradient descent through the
model (diffsusp.calibration: bounded log-sigmoid coordinates, forward-mode gradients, optax) to the three
reported numbers, with the accumulator of the paper (0.75 L at 30 bar):

    loss = sum_k ((m_k - target_k) / target_k)^2,   m = (band off, band on, impact off - impact on)

where each m_k is the mean over ``--roads`` ISO 8608 roads of the smooth metric of cylinder ``--corner``
(log-sum-exp extremes, 0.05 bar), both designs on the same roads. One road's band is a rough function of
the parameters (a lightly damped heave mode moves across the peaks of that road's spectrum), so the mean
over roads is fitted, and Adam (robust to the remaining roughness) is used rather than a line search. At
the end the fitted vehicle is run on ``--check-roads`` other roads (hard metrics) to show how far the fit
holds beyond the roads it saw.

Physically plausible bounds (``--bounds plausible``, the default: ``diffsusp.calibration.DEFAULT_BOUNDS``),
per suspension:

==============================  ==================  ===========================================================
parameter                       bounds              why
==============================  ==================  ===========================================================
road.roughness_scale            0.125 .. 8          Gd(n0) over the class B mean 64e-6 m^3: ISO 8608 class A
                                                    lower bound (8e-6) to class C upper bound (512e-6)
vehicle.tyre_stiffness_N_per_m  1.0e6 .. 1.2e7 N/m  one soft pneumatic tyre to a pair of stiff heavy tyres
accumulator.orifice_mm          1.5 .. 10 mm        a throttle below the 12 mm line bore
oil.bulk_modulus_Pa             3e8 .. 1.8e9 Pa     mineral oil 1.4-1.8 GPa; hoses and entrained air lower it
==============================  ==================  ===========================================================

``--bounds wide`` opens each range by a factor 10 on both sides (not a real vehicle: it asks whether the
model can show the three numbers at all). Outputs in ``--out`` (default results/calibrate_seed/):
``calibrate_seed.json`` (bounds, start, fitted values, the three metrics and their residuals, the check on
other roads, the iteration history; rewritten after every iteration, so an interrupted run keeps its work
and ``--resume`` continues from its last iterate, with a fresh Adam state) and ``calibrate_seed.png``, the
final pair written together. The check's runs are one batch of :func:`diffsusp.paper.run_chunk`.

    python studies/calibrate.py [--out DIR] [--roads 4] [--steps 30] [--corner FL] [--bounds plausible]
                                [--start KEY=VALUE ...] [--resume]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import diffsusp
from diffsusp.studies.calibration import study as calibration
from diffsusp.setup import config as C
from diffsusp.setup import build
from diffsusp.io import files
from diffsusp.studies.paper import study as paper
from diffsusp.core.params import CORNERS
from diffsusp.units import BAR, LITRE

TARGETS = {  # the paper's reported numbers (bar)
    "band_off_bar": 20.0,  # 207..227 bar, accumulator off (field)
    "band_on_bar": 7.0,  # "fluctuates within 7 bar", accumulator on (field)
    "impact_reduction_bar": 12.0,  # "the maximum reduction is 12 bar"
}
FREE = ("road.roughness_scale", "vehicle.tyre_stiffness_N_per_m", "accumulator.orifice_mm", "oil.bulk_modulus_Pa")
PLAUSIBLE = {k: calibration.DEFAULT_BOUNDS[k] for k in FREE}
WIDE = {k: (lo / 10, hi * 10) for k, (lo, hi) in PLAUSIBLE.items()}
WIDE["accumulator.orifice_mm"] = (0.5, 12.0)  # beyond the line bore the orifice is no throttle at all


def paper_objective(params, wheels, opts, free, corner):
    """u -> (loss, aux) of the three reported numbers; ``wheels`` stacked roads (leading axis)."""
    i = CORNERS.index(corner)

    def objective(u):
        theta = calibration.to_theta(free, u)

        def one(wheel, connected):
            p, w = calibration.apply(free, theta, params, wheel)
            res = diffsusp.simulate(diffsusp.replace(p, accumulator__connected=connected), w, opts)
            return res.smooth["pressure_band_bar"][i], res.smooth["impact_pressure_bar"][i], res.diverged_step

        band, impact, diverged = jax.vmap(jax.vmap(one, (0, None)), (None, 0))(wheels, jnp.array([0.0, 1.0]))
        m = {"band_off_bar": jnp.mean(band[0]), "band_on_bar": jnp.mean(band[1]),
             "impact_reduction_bar": jnp.mean(impact[0] - impact[1])}
        loss = sum(((m[k] - t) / t) ** 2 for k, t in TARGETS.items())
        loss = jnp.where(jnp.any(diverged >= 0), jnp.inf, loss)
        return loss, {"metrics": m, "band": band, "impact": impact, "diverged": diverged}

    return objective


def check_on_roads(cfg, free, theta, corner, roads, first_seed, log):
    """Hard metrics of the fitted vehicle (off and on) on ``roads`` other roads, one batched call."""
    cfg = C.with_values(cfg, {"road.seed": first_seed})
    run = build.run(cfg, warn=lambda m: None, save_every=100)
    params, opts = run.params, run.opts
    wheels, seeds = paper.road_batch(cfg, roads)
    params, wheels = calibration.apply(free, theta, params, wheels)  # the roughness scales every stacked road
    v0, p0 = cfg["accumulator"]["volume_L"], cfg["accumulator"]["precharge_bar"]
    n = len(seeds)
    t0 = time.perf_counter()
    metrics, _, diverged = jax.device_get(paper.run_chunk(
        params, jnp.full(2 * n, v0 * LITRE), jnp.full(2 * n, p0 * BAR), jnp.repeat(jnp.array([0.0, 1.0]), n),
        wheels, jnp.tile(jnp.arange(n, dtype=jnp.int32), 2), opts))
    log(f"      {2 * n} check runs in {time.perf_counter() - t0:.1f} s")
    i = CORNERS.index(corner)
    band, impact = np.asarray(metrics["pressure_band_bar"])[:, i], np.asarray(metrics["impact_pressure_bar"])[:, i]
    return {"road_seeds": seeds, "band_off_bar": band[:n].tolist(), "band_on_bar": band[n:].tolist(),
            "impact_reduction_bar": (impact[:n] - impact[n:]).tolist(),
            "mean": {"band_off_bar": float(np.mean(band[:n])), "band_on_bar": float(np.mean(band[n:])),
                     "impact_reduction_bar": float(np.mean(impact[:n] - impact[n:]))},
            "diverged_runs": int(np.sum(np.asarray(diverged) >= 0))}


def figure(doc):
    from diffsusp.io.plots import figure as new_figure

    hist = doc["history"]
    it = [h["iteration"] for h in hist]
    fig, ax = new_figure(12.0, 8.0, 2, 2)
    names = {"band_off_bar": "band, accumulator off", "band_on_bar": "band, accumulator on",
             "impact_reduction_bar": "impact reduction (off - on)"}
    colours = {"band_off_bar": "#d62728", "band_on_bar": "#1f77b4", "impact_reduction_bar": "#2ca02c"}
    for k, t in TARGETS.items():
        ax[0, 0].plot(it, [h["metrics"][k] for h in hist], "o-", markersize=3, color=colours[k], label=names[k])
        ax[0, 0].axhline(t, color=colours[k], linestyle="--", linewidth=1.0)
    ax[0, 0].set_ylabel(f"cylinder {doc['corner']}, mean over {doc['roads']} roads [bar]")
    ax[0, 0].set_title("metrics (dashed: the paper's numbers)", loc="left", fontsize=10)
    ax[0, 0].legend(fontsize=8)
    ax[0, 1].semilogy(it, [h["loss"] for h in hist], "o-", markersize=3, color="k")
    ax[0, 1].set_ylabel("loss: sum of squared relative residuals [-]")
    ax[0, 1].set_title("loss", loc="left", fontsize=10)
    for j, p in enumerate(doc["parameters"]):
        lo, hi = p["lower_bound"], p["upper_bound"]
        x = [(np.log(h["theta"][j]) - np.log(lo)) / (np.log(hi) - np.log(lo)) for h in hist]
        ax[1, 0].plot(it, x, "o-", markersize=3, label=f"{p['key']} [{lo:g}, {hi:g}] -> {p['fitted']:.4g}")
    ax[1, 0].set_ylim(-0.05, 1.05)
    ax[1, 0].set_ylabel("position within the bounds, log scale [-]")
    ax[1, 0].set_title("parameters (0: lower bound, 1: upper bound)", loc="left", fontsize=10)
    ax[1, 0].legend(fontsize=7.5, loc="best")
    chk = doc.get("check")
    if chk:
        x = np.arange(len(chk["road_seeds"]))
        ax[1, 1].plot(x, chk["band_off_bar"], "o", color=colours["band_off_bar"], label="band off")
        ax[1, 1].plot(x, chk["band_on_bar"], "s", color=colours["band_on_bar"], label="band on")
        ax[1, 1].plot(x, chk["impact_reduction_bar"], "^", color=colours["impact_reduction_bar"],
                      label="impact reduction")
        for k, t in TARGETS.items():
            ax[1, 1].axhline(t, color=colours[k], linestyle="--", linewidth=1.0)
        ax[1, 1].set_xlabel("check road (not used in the fit)")
        ax[1, 1].set_ylabel(f"cylinder {doc['corner']} [bar] (hard metrics)")
        ax[1, 1].set_title("the fitted vehicle on other roads", loc="left", fontsize=10)
        ax[1, 1].legend(fontsize=8)
    for a in ax.flat:
        a.grid(True, alpha=0.35)
    before = doc.get("iterations_before", 0)
    for a in (ax[0, 0], ax[0, 1], ax[1, 0]):
        a.set_xlabel("Adam iteration" + (f" (after {before} earlier ones, --resume)" if before else ""))
    fig.suptitle(f"fit to the paper's reported numbers, {doc['bounds']} bounds; loss {doc['loss_fitted']:.3g}",
                 fontsize=11)
    return fig


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/calibrate_seed", help="output folder")
    ap.add_argument("--roads", type=int, default=4, help="roads in the fit (mean over them), default 4")
    ap.add_argument("--check-roads", type=int, default=16, help="other roads for the check, default 16")
    ap.add_argument("--steps", type=int, default=30, help="Adam iterations, default 30")
    ap.add_argument("--learning-rate", type=float, default=0.15, help="Adam step in u, default 0.15")
    ap.add_argument("--corner", default="FL", choices=CORNERS, help="the cylinder, default FL")
    ap.add_argument("--bounds", default="plausible", choices=("plausible", "wide"))
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override of the base vehicle (diffsusp config keys)")
    ap.add_argument("--start", action="append", default=[], metavar="KEY=VALUE",
                    help="start value of a free parameter instead of the base vehicle's (e.g. "
                         "vehicle.tyre_stiffness_N_per_m=1e7): the loss has more than one basin")
    ap.add_argument("--resume", action="store_true", help="start from the last iterate in --out")
    args = ap.parse_args(argv)
    diffsusp.configure()  # float64 and the XLA:CPU options, before the first computation

    t_start = time.perf_counter()
    log = lambda s: print(s, flush=True)  # noqa: E731
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "calibrate_seed.json")
    log(f"[1/4] base vehicle and {args.roads} roads")
    cfg = C.load_config(None, args.set)
    run = build.run(cfg, save_every=0)
    params, opts = run.params, run.opts
    wheels, seeds = paper.road_batch(cfg, args.roads)
    wheels = jax.tree.map(lambda a: a[: len(seeds)], wheels)  # without the flat road
    bounds = PLAUSIBLE if args.bounds == "plausible" else WIDE
    free = calibration.free_parameters(FREE, cfg, bounds)
    start = [f.start for f in free]
    for text in args.start:
        key, _, value = text.partition("=")
        if key not in FREE:
            ap.error(f"--start {text}: the key must be one of {', '.join(FREE)}")
        k = FREE.index(key)
        start[k] = float(value)
        if not free[k].lo <= start[k] <= free[k].hi:
            ap.error(f"--start {text}: outside the bounds [{free[k].lo:g}, {free[k].hi:g}]")
    settings = {"roads": args.roads, "road_seeds": seeds, "corner": args.corner, "bounds": args.bounds,
                "set": args.set, "start": args.start, "learning_rate": args.learning_rate}
    first_start = list(start)
    resumed = None
    if args.resume and os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if {k: old.get(k) for k in settings} == settings and old.get("history"):
            start = old["history"][-1]["theta"]
            resumed = {"iterations_before": old.get("iterations_before", 0) + old["history"][-1]["iteration"],
                       "theta": dict(zip(FREE, start)), "loss": old["history"][-1]["loss"]}
            log(f"      resuming after {resumed['iterations_before']} iterations of {path}")
    log("      " + "; ".join(f"{f.key} in [{f.lo:g}, {f.hi:g}] from {v:g}" for f, v in zip(free, start)))

    doc = {**settings, "targets": TARGETS, "method": opts.method, "duration_s": opts.duration_s,
           "iterations_before": resumed["iterations_before"] if resumed else 0, "resumed_from": resumed,
           "accumulator": {"volume_L": cfg["accumulator"]["volume_L"],
                           "precharge_bar": cfg["accumulator"]["precharge_bar"]}}
    objective = paper_objective(params, wheels, opts, free, args.corner)

    def on_step(history):  # rewrite the file after every iteration: an interrupted run keeps its work
        doc["history"] = history
        files.write_text(path, files.to_json(doc))

    log(f"[2/4] fitting {len(free)} parameters, {args.steps} Adam iterations of {2 * args.roads} runs each "
        "(forward-mode gradients; the first iteration compiles)")
    result = calibration.fit(objective, free, calibration.to_u(free, start), args.steps, method="adam",
                             learning_rate=args.learning_rate, log=log, on_step=on_step,
                             keep_aux=lambda aux: {"metrics": {k: float(v) for k, v in aux["metrics"].items()}})
    best_m = {k: float(v) for k, v in result.aux_best["metrics"].items()}
    doc.update({
        "parameters": [{"key": f.key, "start": s0, "fitted": float(v), "lower_bound": f.lo, "upper_bound": f.hi,
                        "at_bound": bool(min(v / f.lo, f.hi / v) < 1.01)}
                       for f, v, s0 in zip(free, result.theta, first_start)],
        "loss_fitted": result.loss, "metrics_fitted": best_m,
        "residuals_fitted_bar": {k: best_m[k] - t for k, t in TARGETS.items()},
        "band_off_per_road_bar": np.asarray(result.aux_best["band"])[0].tolist(),
        "band_on_per_road_bar": np.asarray(result.aux_best["band"])[1].tolist(),
        "stopped": result.stopped, "fit_wall_time_s": result.wall_s,
    })
    files.write_text(path, files.to_json(doc))
    log(f"[3/4] checking the fitted vehicle on {args.check_roads} other roads")
    doc["check"] = check_on_roads(cfg, free, result.theta, args.corner, args.check_roads,
                                  cfg["road"]["seed"] + 1000, log)
    doc["wall_time_s"] = time.perf_counter() - t_start
    log(f"[4/4] writing {args.out}{os.sep}")
    with files.Outputs(args.out) as out:
        out.json(os.path.basename(path), doc)
        figure_path = out.figure("calibrate_seed.png", figure(doc), dpi=120)
    log(f"      {'':<34}{'paper':>8}{'fit':>8}{'check':>8}  (bar, cylinder {args.corner})")
    for k, t in TARGETS.items():
        log(f"      {k:<34}{t:8.2f}{best_m[k]:8.2f}{doc['check']['mean'][k]:8.2f}")
    for p in doc["parameters"]:
        log(f"      {p['key']:<34} {p['start']:.4g} -> {p['fitted']:.4g}  [{p['lower_bound']:g}, "
            f"{p['upper_bound']:g}]{'  AT A BOUND' if p['at_bound'] else ''}")
    log(f"      {path}\n      {figure_path}\ndone in {doc['wall_time_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
