"""Hydraulic impact (seed Eqs. 7-14, docs/model.md section 4): closed forms and the segmented line.

"A sudden flow stop in it must give a surge within 5 % of rho c v and a period of 4 l / c."
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.core import hydraulics as H
from diffsusp.core import integrate

RHO, K_EFF = 870.0, 1.2e9  # the default oil of the spec's table (section 8), typed in here on purpose
C_DEFAULT = math.sqrt(K_EFF / RHO)  # 1174.44 m/s

LENGTH_M, BORE_M, V0_MPS, P_IN_PA = 10.0, 0.020, 1.0, 100e5
PERIODS = 3.0  # simulated time, in units of 4 l / c


def test_wave_speed_and_surge_closed_forms():
    """wave_speed, joukowsky_surge and linked_cylinder_surge of the default oil against numbers computed here
    from rho = 870 kg/m^3 and K = 1.2e9 Pa: c = sqrt(K / rho) = 1174.44 m/s, dP = rho c v
    (1.0218 MPa = 10.22 bar per m/s), two linked cylinders dP = 0.5 rho c dY/dt. Relative 1e-12."""
    oil = diffsusp.default_params().oil
    assert abs(C_DEFAULT - 1174.4404) < 1e-3
    assert float(H.wave_speed(oil)) == pytest.approx(C_DEFAULT, rel=1e-12)
    assert float(H.joukowsky_surge(1.0, oil)) == pytest.approx(RHO * C_DEFAULT, rel=1e-12)
    assert float(H.joukowsky_surge(0.37, oil)) == pytest.approx(RHO * C_DEFAULT * 0.37, rel=1e-12)
    assert float(H.linked_cylinder_surge(0.8, oil)) == pytest.approx(0.5 * RHO * C_DEFAULT * 0.8, rel=1e-12)
    # the seed's Eq. 14 with the effective modulus of another oil: c scales as sqrt(K)
    oil2 = diffsusp.replace(diffsusp.default_params(), oil__bulk_modulus_Pa=1.6e9).oil
    assert float(H.wave_speed(oil2)) == pytest.approx(math.sqrt(1.6e9 / RHO), rel=1e-12)


@functools.lru_cache(maxsize=None)
def valve_closure(n_segments, method, dt):
    """Valve pressure after a sudden stop: (t, p_valve, p_valve(0)) for the segmented line fed at 100 bar.

    Initial state: the steady flow q0 = A v0 in every segment, node pressures falling linearly by the laminar
    drop (p_k = p_in - k R q0), so that nothing moves until the outlet flow is set to 0 at t = 0.
    """
    oil = diffsusp.default_params().oil
    const = H.line_segments(LENGTH_M, BORE_M, n_segments, oil)
    q0 = math.pi * BORE_M**2 / 4.0 * V0_MPS
    y0 = jnp.concatenate([jnp.full(n_segments, q0), P_IN_PA - const[2] * q0 * jnp.arange(1, n_segments + 1)])

    def f(t, y):
        return H.segmented_line_rates(y, P_IN_PA, 0.0, const)

    n_steps = int(round(PERIODS * 4.0 * LENGTH_M / C_DEFAULT / dt))
    J = jax.jacfwd(f, argnums=1)(0.0, y0)  # the line is linear: one Jacobian serves every step

    @jax.jit
    def run(y, J):  # J an argument: closed over as a constant, XLA runs the dense solves ~80x slower
        def body(y, k):
            t = k * dt
            if method == "rosenbrock":
                y = integrate.rosenbrock_step(f, t, y, dt, J=J)
            else:
                y = integrate.rk4_step(f, t, y, dt)
            return y, y[-1]

        return jax.lax.scan(body, y, jnp.arange(n_steps))[1]

    p = np.asarray(run(y0, J))
    return dt * np.arange(1, n_steps + 1), p, float(y0[-1])


def surge_and_period(t, p, p_start):
    """(plateau rise over the first half period, peak rise, period from the zero crossings of p - p_in)."""
    half = 2.0 * LENGTH_M / C_DEFAULT
    plateau = (p[(t > 0.1 * half) & (t < 0.9 * half)] - p_start).mean()
    d = p - P_IN_PA
    i = np.nonzero(np.sign(d[:-1]) != np.sign(d[1:]))[0]
    crossings = t[i] - d[i] * (t[i + 1] - t[i]) / (d[i + 1] - d[i])
    return plateau, (p - p_start).max(), 2.0 * np.mean(np.diff(crossings)), crossings


@pytest.mark.parametrize(
    "n_segments, method, dt",
    [
        (100, "rk4", 1.0e-5),
        (100, "rosenbrock", 2.0e-5),
        pytest.param(200, "rk4", 5.0e-6, marks=pytest.mark.slow),
    ],
)
def test_sudden_valve_closure(n_segments, method, dt):
    """l = 10 m, 20 mm bore, v0 = 1 m/s from a 100 bar reservoir, outlet closed at t = 0, 3 periods.

    Surge: the mean rise of the valve pressure over (0.1, 0.9) x 2 l / c (the plateau before the reflected
    wave returns) within 5 % of rho c v0 = 10.22 bar (measured +1.5 %: line packing from the laminar drop of
    0.32 bar; 1e-5 with zero viscosity).
    The peak is not the criterion: a lumped LC ladder rings at its cut-off 2 N c / l at the wave front
    (measured peak +43 %). Period: twice the mean spacing of the zero crossings of p_valve - p_in (the
    pressure swings between p_in +- rho c v0) within 5 % of 4 l / c = 34.06 ms (measured +0.6 % with
    N = 100, +0.3 % with 200: the lumped line's dispersion). RK4 dt = 10 us (the ladder's fastest mode is
    2 N c / l = 2.3e4 /s: |lambda| dt = 0.23); ROS34PW2 (``integrate.rosenbrock_step``, exact Jacobian) at
    dt = 20 us gives the same numbers; the slow variant uses N = 200.
    """
    t, p, p_start = valve_closure(n_segments, method, dt)
    plateau, peak, period, crossings = surge_and_period(t, p, p_start)
    surge = float(H.joukowsky_surge(V0_MPS, diffsusp.default_params().oil))
    t4 = 4.0 * LENGTH_M / C_DEFAULT
    print(f"N={n_segments} {method}: plateau/rho c v0 - 1 = {plateau / surge - 1:+.4f}, "
          f"peak {peak / surge - 1:+.3f}, period/(4l/c) - 1 = {period / t4 - 1:+.4f}, {len(crossings)} crossings")
    assert len(crossings) >= 2 * PERIODS - 1
    assert abs(plateau / surge - 1.0) < 0.05
    assert abs(period / t4 - 1.0) < 0.05
    # the first crossing is the return of the reflected wave, at 2 l / c
    assert abs(crossings[0] / (0.5 * t4) - 1.0) < 0.05
