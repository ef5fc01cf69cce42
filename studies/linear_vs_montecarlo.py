"""The linear estimate (road spectrum, statistical linearisation, Rice's band) against Monte-Carlo with the
time-domain model on the same road class and speed: per cylinder pressure RMS and band, accumulators isolated
and connected, with the ratio and its sampling uncertainty (docs/validation.md quotes the table).

    python studies/linear_vs_montecarlo.py --roads 256
    python studies/linear_vs_montecarlo.py --roads 256 --config configs/module_6_lines.toml
    python studies/linear_vs_montecarlo.py --roads 64 --set solver.duration_s=60 --set solver.metrics_from_s=40

The impact is switched off (the estimate's road part is under test). The RMS of a road is taken about its
own mean over the metrics' window, from the pressure every 5 steps (unbiased for a mean square), and compared
with the estimate's window RMS; the band is the hard metric. Uncertainties are one standard error over roads.
"""

import argparse
import dataclasses
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

import diffsusp
from diffsusp.setup import config as C
from diffsusp.setup import build
from diffsusp.core import linear as L
from diffsusp.core import params as P
from diffsusp.core.simulate import simulate
from diffsusp.units import BAR

SAVE_EVERY = 5


def roads(cfg, keys):
    """The config's ISO 8608 road for each key (``build.wheel_input``, the road ``diffsusp simulate`` drives)."""
    return jax.vmap(lambda k: build.wheel_input(cfg, key=k))(keys)


def monte_carlo(params, opts, cfg, n_roads, chunk):
    """Per road: pressure window RMS (bar, per cylinder), pressure band (bar), height change (mm), Wk RMS."""
    run = jax.jit(lambda p, w: simulate(p, w, opts))
    out = {"rms": [], "band": [], "height": [], "wk": []}
    seed = cfg["road"]["seed"]
    for start in range(0, n_roads, chunk):
        keys = jnp.stack([jax.random.PRNGKey(seed + i) for i in range(start, min(start + chunk, n_roads))])
        res = run(params, roads(cfg, keys))
        if int(np.max(np.asarray(res.diverged_step))) >= 0:
            raise SystemExit("a road diverged: pin a smaller solver.dt_s")
        t = np.asarray(res.trace["t_s"][0])
        p = np.asarray(res.trace["pressure_bar"])[:, t >= opts.metrics_from_s - 1e-9]
        out["rms"].append(np.sqrt(np.mean((p - p.mean(axis=1, keepdims=True)) ** 2, axis=1)))
        out["band"].append(np.asarray(res.metrics["pressure_band_bar"]))
        out["height"].append(np.asarray(res.metrics["height_change_mm"]))
        out["wk"].append(np.asarray(res.metrics["wk_rms_accel_mps2"]))
        print(f"  roads {start + len(keys)}/{n_roads}", flush=True)
    return {k: np.concatenate(v) for k, v in out.items()}


def mean_se(x):
    return float(np.mean(x)), float(np.std(x, ddof=1) / math.sqrt(len(x)))


def rms_se(rms_per_road):
    """RMS over roads (sqrt of the mean of the mean squares) and its standard error (delta method)."""
    ms, se = mean_se(rms_per_road**2)
    return math.sqrt(ms), se / (2 * math.sqrt(ms))


def compare(cfg, connected, n_roads, chunk, dt_s):
    params = P.replace(build.to_params(cfg), accumulator__connected=jnp.asarray(float(connected)),
                       impact__force_N=jnp.asarray(0.0))
    opts = dataclasses.replace(build.to_options(cfg, dt_s=dt_s), save_every=SAVE_EVERY)
    spectrum = build.road_spectrum(cfg)
    t0 = time.perf_counter()
    est = jax.jit(L.estimate, static_argnums=1)(params, opts, spectrum)
    stats = jax.jit(L.road_statistics, static_argnums=1)(params, opts, spectrum)
    lin_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    mc = monte_carlo(params, opts, cfg, n_roads, chunk)
    mc_s = time.perf_counter() - t0
    n = opts.n_cylinders
    rows = []
    window_rms = np.asarray(stats.rms_window)[L.outputs(n)["pressure_Pa"]] / BAR
    for i, label in enumerate(P.cylinder_labels(n // 2)):
        r, r_se = rms_se(mc["rms"][:, i])
        b, b_se = mean_se(mc["band"][:, i])
        lr, lb = float(window_rms[i]), float(np.asarray(est["pressure_band_bar"])[i])
        rows.append({"cylinder": label, "rms_mc_bar": r, "rms_mc_se": r_se, "rms_linear_bar": lr,
                     "rms_ratio": lr / r, "rms_ratio_se": lr / r * r_se / r,
                     "band_mc_bar": b, "band_mc_se": b_se, "band_linear_bar": lb,
                     "band_ratio": lb / b, "band_ratio_se": lb / b * b_se / b})
    h, h_se = mean_se(mc["height"])
    w, w_se = mean_se(mc["wk"])
    platform = {"height_mc_mm": h, "height_mc_se": h_se, "height_linear_mm": float(est["height_change_mm"]),
                "wk_mc_mps2": w, "wk_mc_se": w_se, "wk_linear_mps2": float(est["wk_rms_accel_mps2"])}
    return {"connected": connected, "rows": rows, "platform": platform, "linear_s": lin_s, "montecarlo_s": mc_s,
            "equivalent_resistance_bar_s_per_L": (np.asarray(stats.resistance) * 1e-3 / BAR).tolist()}


def table(case) -> str:
    lines = [f"accumulators {'connected' if case['connected'] else 'isolated'}:",
             "| cylinder | RMS MC [bar] | RMS linear [bar] | ratio | band MC [bar] | band linear [bar] | ratio |",
             "|---|---|---|---|---|---|---|"]
    for r in case["rows"]:
        lines.append(f"| {r['cylinder']} | {r['rms_mc_bar']:.2f} +- {r['rms_mc_se']:.2f} | {r['rms_linear_bar']:.2f} | "
                     f"{r['rms_ratio']:.3f} +- {r['rms_ratio_se']:.3f} | {r['band_mc_bar']:.1f} +- {r['band_mc_se']:.1f} | "
                     f"{r['band_linear_bar']:.1f} | {r['band_ratio']:.3f} +- {r['band_ratio_se']:.3f} |")
    p = case["platform"]
    lines.append(f"height change MC {p['height_mc_mm']:.2f} +- {p['height_mc_se']:.2f} mm, linear "
                 f"{p['height_linear_mm']:.2f} mm; Wk RMS MC {p['wk_mc_mps2']:.4f} +- {p['wk_mc_se']:.4f} m/s^2, "
                 f"linear {p['wk_linear_mps2']:.4f}; linear {case['linear_s']:.1f} s (with compilation), "
                 f"Monte-Carlo {case['montecarlo_s']:.1f} s")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None, help="vehicle config (default: the default vehicle)")
    ap.add_argument("--set", action="append", default=[], help="config override, as for diffsusp")
    ap.add_argument("--roads", type=int, default=256, help="Monte-Carlo roads (default 256)")
    ap.add_argument("--chunk", type=int, default=64, help="roads per compiled call (default 64)")
    ap.add_argument("--dt", type=float, default=1e-3, help="time step of the Monte-Carlo runs, s (default 1e-3)")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    args = ap.parse_args(argv)
    diffsusp.configure()
    cfg = C.load_config(args.config, args.set)
    cases = []
    for connected in (False, True):
        case = compare(cfg, connected, args.roads, args.chunk, args.dt)
        print(table(case), flush=True)
        cases.append(case)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"config": args.config or "default", "set": args.set, "roads": args.roads, "dt_s": args.dt,
                       "cases": cases}, fh, indent=1)


if __name__ == "__main__":
    main()
