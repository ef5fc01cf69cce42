"""The XLA:CPU and LLVM options of ``diffsusp.configure()`` (diffsusp.runtime): where they are set, what they
change in the compiled step loop, and that they leave the numbers alone."""

import numpy as np
import pytest

import diffsusp
from diffsusp.core import model


def _in_fresh_process(probe, xla_flags, *args):
    """The stdout lines of the Python code ``probe`` run in a fresh process on the CPU with these XLA_FLAGS
    (diffsusp's options are read once, when JAX starts its backend)."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS=xla_flags, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", probe, *map(str, args)], env=env, capture_output=True, text=True,
                         check=True)
    return out.stdout.strip().splitlines()


_LOOP_PROBE = """
import jax, jax.numpy as jnp, diffsusp, os
diffsusp.configure()
from diffsusp.core import model, road as R
opts = diffsusp.Options(duration_s=0.05, save_every=0, metrics_from_s=0.0)
roads = jax.tree.map(lambda a: jnp.broadcast_to(a, (128,) + a.shape), R.flat_road())  # one block of 128
run = jax.jit(lambda p: diffsusp.simulate(p, roads, opts).final_state)
text = run.lower(diffsusp.default_params()).compile().as_text()
state = f"f64[{model.layout(opts).size},128]"
calls = [line for line in text.splitlines() if "xla_cpu_small_call" in line]
print(os.environ.get("XLA_FLAGS", ""), "|", any(state in line.split(" call(")[0] for line in calls))
"""


@pytest.mark.slow  # 8 s each, the compiled HLO of the step loop; the option's own tests stay in the fast suite
@pytest.mark.parametrize("user_flags", ["", "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0"])
def test_step_loop_compiled_as_one_kernel_unless_the_user_sets_the_option(user_flags):
    """``diffsusp.configure()`` asks XLA:CPU to compile the step loop of a 128-trajectory block as one kernel
    (a call XLA marks ``xla_cpu_small_call``, which returns the (n, 128) state; docs/performance.md, "The step
    loop as one kernel"), and leaves XLA_FLAGS alone where the user already sets ``xla_backend_extra_options``
    (here: the loops kept as separate kernels)."""
    flags, hoisted = _in_fresh_process(_LOOP_PROBE, user_flags)[-1].rsplit("|", 1)
    if user_flags:
        assert flags.strip() == user_flags and hoisted.strip() == "False"
    else:  # on the CPU: with LLVM's unrolling threshold
        assert flags.strip() == diffsusp.runtime.xla_cpu_option() and hoisted.strip() == "True"


_UNROLL_PROBE = """
import jax, numpy as np, os, sys, diffsusp
diffsusp.configure()
from diffsusp.core import road as R
for batch in map(int, sys.argv[1:]):
    keys = jax.random.split(jax.random.PRNGKey(3), batch)
    roads = jax.vmap(lambda k: R.iso8608_road(k, "B", length_m=40.0, speed_mps=10.0))(keys)
    for method in ("rosenbrock", "rk4"):
        opts = diffsusp.Options(duration_s=1.0, method=method, save_every=0, metrics_from_s=0.0)
        final = np.asarray(diffsusp.simulate(diffsusp.default_params(), roads, opts).final_state)
        print(os.environ["XLA_FLAGS"], "|", method, batch, "|", " ".join(repr(float(v)) for v in final.ravel()))
"""


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_llvm_unroll_threshold_leaves_the_numbers():
    """LLVM's unrolling threshold that ``diffsusp.configure()`` sets on the CPU (docs/performance.md, "LLVM's
    loop unrolling") changes the compiled code of a native block, not what it computes: the final states of
    1 s batches of 32 and 128 trajectories (the blocks it changes most and least), ROS34PW2 and RK4, equal
    those compiled with LLVM's default threshold (a user's own backend options, here diffsusp's without the
    threshold) to 1e-12 of the largest entry."""
    batches = (32, 128)

    def run(flags):
        rows = (line.split("|") for line in _in_fresh_process(_UNROLL_PROBE, flags, *batches))
        return {case.strip(): (f.strip(), np.array(v.split(), float)) for f, case, v in rows}

    ours, llvm_default = run(""), run(diffsusp.runtime.xla_cpu_option(unroll_threshold=None))
    n = model.layout(diffsusp.Options()).size
    assert sorted(ours) == sorted(llvm_default) == sorted(f"{m} {b}" for m in ("rosenbrock", "rk4") for b in batches)
    for case, (flags, a) in ours.items():
        b = llvm_default[case][1]
        assert "-unroll-threshold" in flags and "-unroll-threshold" not in llvm_default[case][0]
        assert a.size == n * int(case.split()[1]) and np.all(np.isfinite(a))
        assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(b))


def test_unroll_threshold_only_where_jax_computes_on_the_cpu(monkeypatch):
    """An accelerator's compiler uses LLVM too, so the threshold is left out where JAX_PLATFORMS names another
    platform first, or, unset, where an accelerator plugin is installed; with cpu first it is set."""
    for platforms, on_cpu in (("cuda", False), ("cuda,cpu", False), ("cpu", True), ("CPU,cuda", True)):
        monkeypatch.setenv("JAX_PLATFORMS", platforms)
        assert diffsusp.runtime.computes_on_cpu() is on_cpu
        assert ("-unroll-threshold" in diffsusp.runtime.default_xla_cpu_option()) is on_cpu
    # Unset: an installed plugin (an entry point of JAX's group) means an accelerator may be used.
    import importlib.metadata

    monkeypatch.delenv("JAX_PLATFORMS")
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: ["a plugin"] if group == "jax_plugins" else [])
    assert diffsusp.runtime.computes_on_cpu() is False
    assert "-unroll-threshold" not in diffsusp.runtime.default_xla_cpu_option()
