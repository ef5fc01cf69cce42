"""Designs evaluated per second: the linear estimate (``diffsusp.linear.estimate``) against the time-domain runs
(``diffsusp.simulate`` on a batch of roads), side by side in one process, for the default vehicle and the
6-line layout; and the gradient of the estimated band with respect to volume and precharge (forward mode,
as ``diffsusp optimize`` uses it). Medians over repeats, compilation excluded (and printed).

    python benchmarks/linear_estimate.py                 # 32 designs, 16 roads per time-domain design
    python benchmarks/linear_estimate.py --designs 64 --roads 16 --repeats 5
"""

import argparse
import dataclasses
import statistics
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
from diffsusp.units import BAR, LITRE


def timed(fn, args, repeats):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs), compile_s


def bench(path, designs, roads, repeats, dt_s):
    cfg = C.load_config(path, [])
    params, opts = build.to_params(cfg), build.to_options(cfg, dt_s=dt_s)
    opts = dataclasses.replace(opts, save_every=0)
    spectrum = build.road_spectrum(cfg)
    volumes = jnp.linspace(0.5, 2.0, designs) * LITRE
    precharge = jnp.full(designs, cfg["accumulator"]["precharge_bar"] * BAR)

    def linear(v, p):
        return jax.vmap(lambda a, b: L.estimate(P.replace(params, accumulator__volume_m3=a,
                                                           accumulator__precharge_Pa=b), opts,
                                                 spectrum)["pressure_band_bar"])(v, p)

    lin_s, lin_c = timed(linear, (volumes, precharge), repeats)

    def band(z):
        q = P.replace(params, accumulator__volume_m3=z[0] * LITRE, accumulator__precharge_Pa=z[1] * BAR)
        return L.estimate(q, opts, spectrum)["pressure_band_bar"][0]

    z0 = jnp.asarray([cfg["accumulator"]["volume_L"], cfg["accumulator"]["precharge_bar"]])
    grad_s, grad_c = timed(jax.jacfwd(band), (z0,), repeats)
    g = np.asarray(jax.jacfwd(band)(z0))
    h = 1e-4 * np.asarray(z0)
    fd = [(float(band(z0.at[i].add(h[i]))) - float(band(z0.at[i].add(-h[i])))) / (2 * h[i]) for i in range(2)]

    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(roads)])
    wheels = jax.vmap(lambda k: build.wheel_input(cfg, key=k))(keys)

    def one_design(v):  # one design on the road batch, as the paper's study runs it
        return simulate(P.replace(params, accumulator__volume_m3=v), wheels, opts).metrics["pressure_band_bar"]

    td_s, td_c = timed(one_design, (volumes[0],), repeats)
    return {"layout": path or "default", "linear_designs_per_s": designs / lin_s, "linear_compile_s": lin_c,
            "time_domain_designs_per_s": 1.0 / td_s, "time_domain_compile_s": td_c, "roads": roads,
            "ratio": (designs / lin_s) * td_s, "gradient_s": grad_s, "gradient_compile_s": grad_c,
            "gradient": g.tolist(), "finite_difference": fd}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--designs", type=int, default=32, help="designs per linear call (vmapped)")
    ap.add_argument("--roads", type=int, default=16, help="roads per time-domain design (the paper study's default)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dt", type=float, default=1e-3, help="time step of the time-domain runs, s")
    args = ap.parse_args(argv)
    diffsusp.configure()
    print(f"| layout | linear [designs/s] | time domain, {args.roads} roads, dt {args.dt:g} s [designs/s] | ratio | "
          "d band / d V0, d p0: forward mode [bar/L, bar/bar] | central differences | gradient [s] | compile lin / td [s] |")
    print("|---|---|---|---|---|---|---|---|")
    for path in (None, "configs/module_6_lines.toml"):
        r = bench(path, args.designs, args.roads, args.repeats, args.dt)
        print(f"| {r['layout']} | {r['linear_designs_per_s']:.1f} | {r['time_domain_designs_per_s']:.3f} | "
              f"{r['ratio']:.0f} | {r['gradient'][0]:.4f}, {r['gradient'][1]:.5f} | {r['finite_difference'][0]:.4f}, "
              f"{r['finite_difference'][1]:.5f} | {r['gradient_s']:.3f} | {r['linear_compile_s']:.1f} / "
              f"{r['time_domain_compile_s']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
