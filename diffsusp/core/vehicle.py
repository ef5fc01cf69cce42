"""Vehicle: rigid platform on 2N suspensions, unsprung masses, tyres, external load (seed Eqs. 21-25,
docs/model.md section 9).

Platform heave Z, roll theta_x, pitch theta_y about the sprung mass's centre of gravity; cylinder i = 1..2N
line by line from the front, left before right (arrays index 0..2N-1). ISO 8855 axes from the vehicle's
reference point: suspension i at (x_i, y_i), x_i its line's ``axle_x_m``, y_i = +track/2 on the left and
-track/2 on the right. With the lever arms ``a_i = y_i - y_cg`` and ``b_i = -(x_i - x_cg)``:

- attachment heights ``z_i0 = Z + a_i theta_x + b_i theta_y`` (theta_x > 0 lifts the left, theta_y > 0 the
  rear);
- ``M Z'' = sum G_i - M g - F_ext``, ``I_x theta_x'' = sum a_i G_i - F_ext a_F``,
  ``I_y theta_y'' = sum b_i G_i - F_ext b_F`` (F_ext presses down at (``impact.longitudinal_m``,
  ``impact.lateral_m``), lever arms a_F, b_F as for a suspension);
- ``m_i z_i'' = F_tyre_i - G_i - m_i g`` (seed Eq. 24 read as a mass-spring-damper equation),
  ``F_tyre_i = max(0, k_t (delta_st,i + y_i - z_i) + c_t (y_i' - z_i'))`` with the max made smooth
  (``0.5 (x + sqrt(x^2 + eps^2))``, eps = ``tyre_smoothing_N``) so that lift-off stays differentiable.
Heights are measured from the static equilibrium: z_i = Z = 0 at rest on flat ground.

Per-cylinder arrays have the cylinder on axis 0 and any batch axes trailing; a per-line parameter (batch
axes leading, line last, see :mod:`diffsusp.params`) is moved to that layout by :func:`per_cylinder`.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..units import GRAVITY


def per_cylinder(per_line):
    """A per-line array (..., N) as the per-cylinder array (2N, ...) of its lines' two suspensions."""
    return jnp.moveaxis(jnp.repeat(jnp.asarray(per_line), 2, axis=-1), -1, 0)


def _sides(like, n_cylinders):
    """+1 on the left (even cylinders), -1 on the right, shaped (2N, 1, ...) against like's batch axes."""
    sides = jnp.tile(jnp.asarray([1.0, -1.0], dtype=jnp.result_type(like)), n_cylinders // 2)
    return sides.reshape((n_cylinders,) + (1,) * jnp.ndim(like))


class Arms(NamedTuple):
    """The lever arms about the centre of gravity, ``a_i = y_i - y_cg`` and ``b_i = -(x_i - x_cg)``, m, each
    (2N, *batch), and the same arms split as ``a_i = side_i track/2 - y_cg`` and
    ``b_i = -(mid - x_cg) - half xi_i`` (side +-1, xi_i in [-1, 1] the line's place between the first line
    (+1) and the last (-1), mid and half the middle and half-length of that span). The moments are summed in
    the split form: for the two-line vehicle it is the sum the model has always made (a sign times the
    half-track, the half-wheelbase), so that its results stay the same to the last bit."""

    a: jax.Array
    b: jax.Array
    side: jax.Array
    xi: jax.Array
    half: jax.Array
    mid: jax.Array


def lever_arms(veh) -> Arms:
    """:class:`Arms` of a vehicle's layout."""
    x = per_cylinder(veh.axle_x_m)
    side = _sides(veh.cg_y_m, x.shape[0])
    mid, half = 0.5 * (x[0] + x[-1]), 0.5 * (x[0] - x[-1])
    return Arms(side * (0.5 * veh.track_m) - veh.cg_y_m, -(x - veh.cg_x_m), side, (x - mid) / half, half, mid)


def line_lags(veh):
    """Distance of each cylinder's axle line behind the first, ``x_1 - x_i``, m, (2N, *batch): the delay in
    distance with which it meets the road (docs/model.md section 9)."""
    x = per_cylinder(veh.axle_x_m)
    return x[0] - x


def attachment_heights(Z, theta_x, theta_y, arms):
    """Heights of the suspension points on the platform, m (also for velocities):
    ``z_i0 = Z + a_i theta_x + b_i theta_y``. Z, theta_x, theta_y: scalars or arrays of a batch shape;
    arms: :func:`lever_arms`; the result is (2N, *batch)."""
    return Z + arms.a * theta_x + arms.b * theta_y


def smooth_relu(x, eps):
    """``max(0, x)`` with a smooth corner of width eps: ``0.5 (x + sqrt(x^2 + eps^2))``."""
    return 0.5 * (x + jnp.sqrt(x * x + eps * eps))


def static_tyre_deflection(load, veh):
    """delta_st (m) such that the smooth tyre force at rest equals G + m g exactly, for the static
    suspension load G (N) of each cylinder."""
    F = load + veh.unsprung_mass_kg * GRAVITY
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


def lateral_positions(veh, arms):
    """y of each suspension point, m (2N, *batch): + track/2 on the left, - on the right."""
    return arms.side * (0.5 * veh.track_m)


def accelerations(G, F_tyre, F_ext, veh, imp, arms, theta=None, accel=None):
    """Seed Eqs. 23-24 about the centre of gravity: (Z'', theta_x'', theta_y'', z_i'') from the suspension
    forces G and tyre forces, (2N, *batch) each; arms: :func:`lever_arms`. With ``theta`` (theta_x, theta_y) the
    platform's attitude and ``accel`` (a_x, a_y) the route's accelerations (None: 0), the horizontal tyre forces
    that react them and the tilted weight act h = ``cg_z_m`` below the centre of gravity: ``M h (a_y + g
    theta_x)`` in roll and ``M h (g theta_y - a_x)`` in pitch (docs/model.md section 10)."""
    total = jnp.sum(G, axis=0)
    Zdd = (total - F_ext) / veh.sprung_mass_kg - GRAVITY
    # sum a_i G_i and sum b_i G_i in the split form of Arms.
    roll = 0.5 * veh.track_m * jnp.sum(arms.side * G, axis=0) - veh.cg_y_m * total
    pitch = arms.half * jnp.sum(-arms.xi * G, axis=0) + (veh.cg_x_m - arms.mid) * total
    if theta is not None:
        ax, ay = (0.0, 0.0) if accel is None else accel
        mh = veh.sprung_mass_kg * veh.cg_z_m
        roll = roll + mh * (ay + GRAVITY * theta[0])
        pitch = pitch + mh * (GRAVITY * theta[1] - ax)
    load_a = imp.lateral_m - veh.cg_y_m
    load_b = -(imp.longitudinal_m - veh.cg_x_m)
    thxdd = (roll - F_ext * load_a) / veh.roll_inertia_kgm2
    thydd = (pitch - F_ext * load_b) / veh.pitch_inertia_kgm2
    zdd = (F_tyre - G) / veh.unsprung_mass_kg - GRAVITY
    return Zdd, thxdd, thydd, zdd


def static_group_loads(arms, groups, mass_kg):
    """The force G_g on every suspension of each group at rest, N (docs/model.md section 9), (n_groups,), for one
    vehicle (a native batch vmaps it).

    The G_g satisfy the three equilibrium equations of the level platform, ``sum_i G_i = M g``,
    ``sum_i a_i G_i = 0``, ``sum_i b_i G_i = 0``, and among those minimise ``sum_g n_g G_g^2`` (the rigid
    platform on equally compliant cylinders): with C the 3 x n_groups matrix of (n_g, sum a, sum b) per
    group and W = diag(n_g), ``G = W^-1 C^T (C W^-1 C^T)^-1 (M g, 0, 0)``; for three groups that is the
    unique solution ``C^-1 (M g, 0, 0)``. ``groups``: static tuples of cylinder indices.
    """
    count = jnp.asarray([float(len(g)) for g in groups], dtype=jnp.result_type(arms.a))
    C = jnp.stack([count] + [jnp.stack([sum(v[i] for i in g) for g in groups]) for v in (arms.a, arms.b)])
    CW = C / count  # C W^-1
    rhs = jnp.stack([mass_kg * GRAVITY, jnp.zeros_like(mass_kg), jnp.zeros_like(mass_kg)])
    return CW.T @ jnp.linalg.solve(CW @ C.T, rhs)


def support_vertices(veh, arms, groups, support):
    """The load centres of the ``support`` groups (their cylinders' mean plan position), in that order: (x, y),
    m, each (len(support), *batch)."""
    x = per_cylinder(veh.axle_x_m)
    y = lateral_positions(veh, arms)
    centre = lambda v, g: sum(v[i] for i in groups[g]) / len(groups[g])  # noqa: E731
    return jnp.stack([centre(x, g) for g in support]), jnp.stack([centre(y, g) for g in support])


def resultant_point(veh, theta, accel):
    """Where the resultant of gravity and the sprung mass's inertia meets the ground, P = (x, y) in m of the
    vehicle's plan (docs/model.md section 10); ``theta`` = (roll, pitch), ``accel`` = (a_x, a_y) or None."""
    h = veh.cg_z_m
    ax, ay = (0.0, 0.0) if accel is None else accel
    return veh.cg_x_m + h * (theta[1] - ax / GRAVITY), veh.cg_y_m - h * (theta[0] + ay / GRAVITY)


def stability_angles(veh, arms, groups, support, theta, accel):
    """The stability angle of every edge of the support polygon (deg, (edges, *batch); > 0 inside), docs/model.md
    section 10: the resultant of gravity and the sprung mass's inertia meets the ground at
    ``P = (x_cg + h (theta_y - a_x / g), y_cg - h (theta_x + a_y / g))``; an edge's angle is atan(d / h), d the
    signed distance of P inside it (the polygon's orientation taken from its signed area)."""
    h = veh.cg_z_m
    px, py = resultant_point(veh, theta, accel)
    vx, vy = support_vertices(veh, arms, groups, support)
    # A batch's shared layout has no batch axis of its own: one against the trajectories' (B,) points.
    against = lambda v: v.reshape(v.shape + (1,) * max(0, jnp.ndim(px) - (v.ndim - 1)))  # noqa: E731
    vx, vy = against(vx), against(vy)
    ex, ey = jnp.roll(vx, -1, axis=0) - vx, jnp.roll(vy, -1, axis=0) - vy
    area = jnp.sum(vx * jnp.roll(vy, -1, axis=0) - jnp.roll(vx, -1, axis=0) * vy, axis=0)
    d = jnp.sign(area) * (ex * (py - vy) - ey * (px - vx)) / jnp.sqrt(ex * ex + ey * ey)
    return jnp.degrees(jnp.arctan2(d, h))

