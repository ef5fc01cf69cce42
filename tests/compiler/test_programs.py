"""What the traced and compiled programs of a simulation hold: one trace of the model per step, and the
temporary memory of a checkpointed gradient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.core import road as R

SPEED = 10 / 3.6


def _road(key, seconds):
    return R.iso8608_road(key, "B", length_m=R.road_length_m(seconds, SPEED), speed_mps=SPEED)


def _frame_calls(jaxpr, found):
    """The jaxpr objects of every jitted ``frame`` call in ``jaxpr`` and its sub-jaxprs, appended to found."""
    from jax._src import core

    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("jit", "pjit") and eqn.params.get("name") == "frame":
            found.append(eqn.params["jaxpr"])
        for v in eqn.params.values():
            for sub in v if isinstance(v, (list, tuple)) else [v]:
                if isinstance(sub, core.ClosedJaxpr):
                    _frame_calls(sub.jaxpr, found)
                elif isinstance(sub, core.Jaxpr):
                    _frame_calls(sub, found)
    return found


@pytest.mark.parametrize("method", ["rk4", "rosenbrock"])
def test_the_stages_of_a_step_share_one_trace_of_the_model(method):
    """The four stages of a step call the model through one jitted function, so that the program holds one
    trace of it, in the forward pass and in its forward-mode derivative (docs/performance.md, "The stages'
    model frame traced once")."""
    p = diffsusp.default_params()
    wheels = jax.vmap(lambda k: _road(k, 0.5))(jax.random.split(jax.random.PRNGKey(0), 4))
    opts = diffsusp.Options(duration_s=0.5, method=method)

    def band(volume_m3):
        q = diffsusp.replace(p, accumulator__volume_m3=volume_m3)
        return jnp.mean(diffsusp.simulate(q, wheels, opts).smooth["pressure_band_bar"])

    for program in (jax.make_jaxpr(band), jax.make_jaxpr(jax.jacfwd(band))):
        calls = _frame_calls(program(jnp.asarray(1e-3)).jaxpr, [])
        assert len(calls) == 4 and all(c is calls[0] for c in calls)


def _gradient(opts, seconds):
    p = diffsusp.default_params()
    wheel = _road(jax.random.PRNGKey(0), seconds)

    def obj(v, p0):
        pp = diffsusp.replace(p, accumulator__volume_m3=v, accumulator__precharge_Pa=p0)
        return jnp.mean(diffsusp.simulate(pp, wheel, opts).smooth["pressure_band_bar"])

    return jax.jit(jax.grad(obj, argnums=(0, 1))), (p.accumulator.volume_m3, p.accumulator.precharge_Pa)


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_checkpointed_gradient_equals_the_plain_one_in_a_tenth_of_the_memory():
    """The compiled gradient of a 20 s run (20 000 steps) checkpointed (chunks of ~sqrt(N) steps) equals the
    unchecked one to 1e-10, with at most 1/10 of its temporary memory (XLA's memory analysis of the compiled
    program; measured: 0.86 MB against 100 MB)."""
    grads, temps = [], []
    for ck in (0, -1):
        opts = diffsusp.Options(duration_s=20.0, save_every=0, method="rk4", checkpoint_every=ck)
        g, x = _gradient(opts, 20.0)
        compiled = g.lower(*x).compile()
        temps.append(compiled.memory_analysis().temp_size_in_bytes)
        grads.append(np.array(compiled(*x)))
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-10)
    assert temps[0] <= temps[1] / 10, temps
