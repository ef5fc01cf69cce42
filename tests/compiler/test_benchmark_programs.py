"""What the benchmark (benchmarks/) reads from JAX and asks of it: the float64 detector's reading of a jaxpr,
the persistent compilation cache left off, and the CPU device count in XLA_FLAGS."""

import os
import pathlib
import subprocess
import sys

import jax.numpy as jnp

from benchmarks import programs
from diffsusp import runtime

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_float64_detector_points_at_the_promoting_line():
    def f(x):
        return x * jnp.ones(3, dtype=jnp.float64)  # a float64 constant promotes the float32 argument

    found = programs.float_promotions(f, (jnp.ones(3, dtype=jnp.float32),))
    assert any("test_benchmark_programs.py" in where for where, _ in found), found
    assert programs.float_promotions(lambda x: 2.0 * x, (jnp.ones(3, dtype=jnp.float32),)) == []


def test_benchmark_compiles_without_the_persistent_cache(tmp_path):
    """With a user's persistent compilation cache on (JAX_COMPILATION_CACHE_DIR), a process that starts with
    benchmark.compile_from_scratch() writes nothing to it (the benchmark's compile times are compilations), and
    the same process without that call does (subprocesses: JAX decides once a process)."""
    code = (
        "import os, sys, jax, jax.numpy as jnp; from benchmarks import benchmark\n"
        "if sys.argv[2] == 'off': benchmark.compile_from_scratch()\n"
        "jax.jit(lambda v: jnp.sin(v) * 2.0)(jnp.ones(3)).block_until_ready()\n"
        "print(len(os.listdir(sys.argv[1])))\n"
    )
    written = {}
    for case in ("off", "on"):
        folder = tmp_path / case
        folder.mkdir()
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(folder), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
        proc = subprocess.run([sys.executable, "-c", code, str(folder), case], capture_output=True, text=True,
                              env=env, cwd=ROOT)
        assert proc.returncode == 0, proc.stderr[-3000:]
        written[case] = int(proc.stdout.split()[-1])
    assert written["off"] == 0 and written["on"] > 0, written


def test_device_count_replaces_the_earlier_one_and_keeps_the_other_flags():
    """``--devices N`` reaches XLA as one host-platform device count (runtime.with_devices), whatever the
    user's XLA_FLAGS asked for before."""
    flags = runtime.with_devices("--xla_foo=1 --xla_force_host_platform_device_count=2", 4)
    assert flags.split() == ["--xla_foo=1", "--xla_force_host_platform_device_count=4"]
