"""Tests of diffsusp.batch on a toy local program (no simulation): padding, the divergence fallback, pytree
outputs, the program cache, and the same numbers on three devices (a subprocess with fake CPU devices)."""

import dataclasses
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from diffsusp.io import batch as B


@dataclasses.dataclass(frozen=True)
class Toy:
    """y = table[index] * x * opts; an item "diverges" at step 7 where x * opts > limit."""

    limit: float

    def __call__(self, opts, x, index, table):
        y = table[index] * x * opts
        return {"y": y, "inner": {"x2": x * x}, "diverged_step": jnp.where(x * opts > self.limit, 7, -1)}


X = np.arange(5.0)
INDEX = np.array([0, 1, 0, 1, 1], dtype=np.int32)
TABLE = np.array([10.0, 100.0])


def test_batch_sizes():
    assert [B.padded_batch(n, 4) for n in (1, 4, 5, 8)] == [4, 4, 8, 8]
    assert [B.fallback_batch(n, 2) for n in (1, 2, 3, 5, 9)] == [2, 2, 4, 8, 16]


def test_results_padding_and_fallback():
    plain = B.run(Toy(2.5), (X, INDEX), (TABLE,), 1.0)
    np.testing.assert_array_equal(plain["y"], TABLE[INDEX] * X)
    np.testing.assert_array_equal(plain["inner"]["x2"], X * X)
    assert plain["diverged_step"].tolist() == [-1, -1, -1, 7, 7] and plain["fallback"].tolist() == [0] * 5
    padded = B.run(Toy(2.5), (X, INDEX), (TABLE,), 1.0, batch=8)
    for k in ("y", "diverged_step", "fallback"):
        np.testing.assert_array_equal(padded[k], plain[k])
    mixed = B.run(Toy(2.5), (X, INDEX), (TABLE,), 1.0, fallback_opts=0.5)
    np.testing.assert_array_equal(mixed["y"], TABLE[INDEX] * X * np.array([1, 1, 1, 0.5, 0.5]))
    assert mixed["diverged_step"].tolist() == [-1] * 5 and mixed["fallback"].tolist() == [0, 0, 0, 1, 1]
    with pytest.raises(ValueError):
        B.run(Toy(2.5), (X, INDEX), (TABLE,), 1.0, batch=4)


def test_equal_programs_share_one_compilation():
    assert B.program(Toy(2.5), 1.0) is B.program(Toy(2.5), 1.0)
    assert B.program(Toy(2.5), 1.0) is not B.program(Toy(3.0), 1.0)


THREE_DEVICES = """
import numpy as np, jax
from diffsusp.io import batch as B
import test_batch as T
assert jax.device_count() == 3
out = B.run(T.Toy(2.5), (T.X, T.INDEX), (T.TABLE,), 1.0, fallback_opts=0.5)
print(out["y"].tolist(), out["fallback"].tolist(), B.program(T.Toy(2.5), 1.0).n_devices)
"""


def test_three_devices_give_the_same_numbers():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=3", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", THREE_DEVICES], env=env, capture_output=True, text=True,
                          cwd=os.path.dirname(__file__), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    one = B.run(Toy(2.5), (X, INDEX), (TABLE,), 1.0, fallback_opts=0.5)
    assert proc.stdout.split("\n")[-2] == f"{one['y'].tolist()} {one['fallback'].tolist()} 3"
