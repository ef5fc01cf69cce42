"""Vehicle: rigid platform on four suspensions, unsprung masses, tyres, external load (seed Eqs. 21-25).

Platform heave Z, roll theta_x, pitch theta_y; corner i = 1..4 (FL, FR, RL, RR; arrays index 0..3) with
lateral sign sx = (-1, +1, -1, +1) and longitudinal sign sy = (-1, -1, +1, +1). Attachment heights
(seed Eq. 22): ``z_i0 = Z + sx_i (track/2) theta_x + sy_i (wheelbase/2) theta_y``.

- ``M Z'' = sum G_i - M g - F_ext``, ``I_x theta_x'' = (track/2) sum sx_i G_i - F_ext r_x``,
  ``I_y theta_y'' = (wheelbase/2) sum sy_i G_i - F_ext r_y`` (seed Eq. 23, with gravity and an off-centre load).
- ``m_i z_i'' = F_tyre_i - G_i - m_i g`` (seed Eq. 24 read as a mass-spring-damper equation),
  ``F_tyre_i = max(0, k_t (delta_st + y_i - z_i) + c_t (y_i' - z_i'))`` with the max made smooth
  (``0.5 (x + sqrt(x^2 + eps^2))``, eps = ``tyre_smoothing_N``) so that lift-off stays differentiable.
Heights are measured from the static equilibrium: z_i = Z = 0 at rest on flat ground.
"""

import jax.numpy as jnp

from .units import GRAVITY

# Python tuples, turned into arrays of the state's dtype where used (float32 runs stay float32).
SX = (-1.0, 1.0, -1.0, 1.0)
SY = (-1.0, -1.0, 1.0, 1.0)


def _signs(signs, like, per_corner=False):
    """The four corner signs as an array of like's dtype, shaped (4, 1, ...) to broadcast against trailing
    batch axes: like is a per-trajectory scalar (shape = batch) or, with per_corner, a (4, *batch) array."""
    batch_ndim = jnp.ndim(like) - (1 if per_corner else 0)
    return jnp.asarray(signs, dtype=jnp.result_type(like)).reshape((4,) + (1,) * batch_ndim)


def attachment_heights(Z, theta_x, theta_y, veh):
    """Seed Eq. 22: heights of the four suspension points on the platform, m (also for velocities).

    Z, theta_x, theta_y: scalars, or arrays of a batch shape; the result is (4, *batch)."""
    return Z + _signs(SX, Z) * (0.5 * veh.track_m) * theta_x + _signs(SY, Z) * (0.5 * veh.wheelbase_m) * theta_y


def smooth_relu(x, eps):
    """``max(0, x)`` with a smooth corner of width eps: ``0.5 (x + sqrt(x^2 + eps^2))``."""
    return 0.5 * (x + jnp.sqrt(x * x + eps * eps))


def static_corner_load(veh):
    """Load G on each suspension at rest: the platform's weight shared by four corners, N."""
    return 0.25 * veh.sprung_mass_kg * GRAVITY


def static_tyre_deflection(veh):
    """delta_st (m) such that the smooth tyre force at rest equals G + m g exactly."""
    F = static_corner_load(veh) + veh.unsprung_mass_kg * GRAVITY
    eps = veh.tyre_smoothing_N
    # Inverse of smooth_relu: 0.5 (x + sqrt(x^2 + e^2)) = F  <=>  x = F - e^2 / (4 F).
    return (F - eps * eps / (4.0 * F)) / veh.tyre_stiffness_N_per_m


def tyre_force(deflection, rate, veh):
    """Vertical tyre force, N (>= 0: the tyre lifts off instead of pulling)."""
    raw = veh.tyre_stiffness_N_per_m * deflection + veh.tyre_damping_Ns_per_m * rate
    return smooth_relu(raw, veh.tyre_smoothing_N)


def impact_force(t, imp):
    """Downward external load on the platform at time t, N: a pulse of ``force_N`` from ``time_s`` for
    ``duration_s``; rectangular when ``rise_s`` = 0, else with raised-cosine edges of that length."""
    rise = jnp.maximum(imp.rise_s, 1e-12)

    def edge(x):
        return 0.5 * (1.0 - jnp.cos(jnp.pi * jnp.clip(x, 0.0, 1.0)))

    on = edge((t - imp.time_s) / rise) - edge((t - imp.time_s - imp.duration_s) / rise)
    return imp.force_N * on


def accelerations(G, F_tyre, F_ext, veh, imp):
    """Seed Eqs. 23-24: (Z'', theta_x'', theta_y'', z_i'') from suspension forces G and tyre forces.

    G and F_tyre: (4,) per corner, or (4, *batch) for a batch with trailing axes."""
    Zdd = (jnp.sum(G, axis=0) - F_ext) / veh.sprung_mass_kg - GRAVITY
    thxdd = (0.5 * veh.track_m * jnp.sum(_signs(SX, G, True) * G, axis=0) - F_ext * imp.lateral_m) / veh.roll_inertia_kgm2
    thydd = (
        0.5 * veh.wheelbase_m * jnp.sum(_signs(SY, G, True) * G, axis=0) - F_ext * imp.longitudinal_m
    ) / veh.pitch_inertia_kgm2
    zdd = (F_tyre - G) / veh.unsprung_mass_kg - GRAVITY
    return Zdd, thxdd, thydd, zdd
