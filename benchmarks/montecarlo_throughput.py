"""The default Monte-Carlo study's throughput against the benchmark's forward program, side by side: one process
on every CPU core (a device each, as the command line), the study's chunk of roads through
``MC.compute_items`` (roads drawn, simulated, metrics to the host) in float64 and in float32
(``montecarlo.arithmetic``), and the benchmark's forward program (:func:`benchmarks.programs.forward_program`)
at the study's step, method and batch in both arithmetics; the calls in rotation, medians over the rounds,
compilation excluded.

    python benchmarks/montecarlo_throughput.py                 # the default study (its step chosen), 9 rounds
    python benchmarks/montecarlo_throughput.py --repeats 15 --chunk 512

The forward program is the benchmark's scenario (the default vehicle on class B roads at 10 km/h), which is the
default study's: so the study is the default one, its chunk the only setting.
"""

import argparse
import os
import sys

if __package__ in (None, ""):  # run as a script: the repository root holds the benchmarks package
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9, help="rounds of calls in rotation (default 9)")
    ap.add_argument("--chunk", type=int, default=None, metavar="N",
                    help="roads a call (montecarlo.chunk_size; default the study's default)")
    args = ap.parse_args(argv)

    import diffsusp
    from diffsusp import runtime

    diffsusp.configure(cpu_devices=runtime.default_cpu_devices())
    runtime.enable_compilation_cache()
    import jax
    import jax.numpy as jnp

    from benchmarks import programs
    from benchmarks.timing import print_rotation, rotated_calls
    from diffsusp.core import model
    from diffsusp.studies.montecarlo import study as MC

    quiet = lambda text: None  # noqa: E731
    sets = [f"montecarlo.chunk_size={args.chunk}"] if args.chunk else []
    studies = {a: MC.load(None, [*sets, f"montecarlo.arithmetic={a}"], warn=quiet) for a in ("float64", "float32")}
    s64 = studies["float64"]
    chunk, duration, dt, method = s64.mc["chunk_size"], s64.opts.duration_s, s64.opts.dt_s, s64.opts.method
    # The chunk's items are roads 0 .. chunk - 1 of the study's one case, drawn from their keys as in any study
    # (a road index past montecarlo.n_roads is another road of the same kind).
    n_dev = len(jax.devices())
    keys = programs.road_keys(chunk)
    params = programs.scenario_params(duration)
    calls, labels = [], []
    for name, study in studies.items():
        items = np.arange(chunk)
        labels.append(f"diffsusp montecarlo's chunk, {name} ({study.arithmetic})")
        calls.append((lambda st=study, it=items: MC.compute_items(st, it), ()))
    for dtype in (None, jnp.float32):
        prog = programs.forward_program(duration, method, n_dev, dtype=dtype, dt_s=dt, peaks=True)
        p = params if dtype is None else model.as_float32(params)
        labels.append(f"benchmark forward program, {'float64' if dtype is None else 'float32'}")
        calls.append((prog.fn, prog.place((keys,), (p,))))
    for fn, a in calls:  # compile and warm up
        jax.block_until_ready(fn(*a))
    walls = rotated_calls(calls, args.repeats)
    print(f"{chunk} roads of {duration:g} s a call ({method}, dt {dt * 1e3:.4g} ms), {n_dev} device(s), "
          f"{args.repeats} rounds in rotation, medians")
    print_rotation(labels, walls, chunk * duration, "the forward program, float64", base=2, as_ratio=True)
    choice = s64.step
    if choice is not None and choice.float32_difference_bar is not None:
        print(f"the pilot's float32 - float64 difference at the chosen step: {choice.float32_difference_bar:.2g} bar")


if __name__ == "__main__":
    main()
