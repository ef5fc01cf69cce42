"""Linkage kinematics of one suspension: balance arm, cylinder and wheel (seed Eqs. 1-6).

Pivot B of the balance arm sits on the suspension frame, A is the cylinder head on the frame, C the rod eye
and D the wheel axle on the arm. Angles are measured from the frame line BA. With c the arm's rotation from
the static position and b an optional mounting offset (default 0):

- Eq. 1   cylinder length  ``AC(c) = sqrt(L_AB^2 + L_BC^2 - 2 L_AB L_BC cos(a + c - b))``,
          stroke ``x(c) = AC(c) - AC(0)`` (x > 0 extends).
- Eqs. 3-4 lever arm of the cylinder force about B ``L1(c) = L_AB L_BC sin(a + c - b) / AC(c)``.
          (The seed prints ``a + c - b`` in Eqs. 3-4 and ``a + c`` in Eq. 1; one triangle has one angle at B,
          so the same angle is used in all three.)
- Eq. 5   lever arm of the wheel load ``L2(c) = L_BD cos(a + c - j)``. (Eq. 6 prints ``b`` for ``j``: a typo.)
- Eq. 2   ``F L1 = G L2``; virtual work gives the same: ``dx/du = -L1/L2`` with u the wheel's upward
          displacement relative to the frame, ``sin(a + c - j) = sin(a - j) - u / L_BD``.

The linkage exists while both lever arms are positive: :func:`travel_range` gives the wheel travel (and
:func:`stroke_range` the cylinder stroke) at which L2 or L1 reaches 0.

All functions are pure jnp and accept arrays of any shape (one entry per corner); :func:`travel_range` and
:func:`stroke_range` also take plain floats or NumPy arrays and then compute in NumPy (for reports).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero


LINKAGE_MARGIN = 0.10  # share of the linkage's stroke range a run keeps clear at each end (the validity checks)
CYLINDER_MARGIN = 0.10  # share of the oil column x0 kept clear at the cylinder's bottom

def arm_rotation(u, link):
    """Arm rotation c (rad) for a wheel displacement u (m, up relative to the frame)."""
    a, j = link.a_rad, link.j_rad
    return jnp.arcsin(jnp.sin(a - j) - u / link.L_BD_m) - (a - j)


def cylinder_length(c, link):
    """Eq. 1: length AC (m) of the cylinder at arm rotation c (rad)."""
    ang = link.a_rad + c - link.b_rad
    return jnp.sqrt(link.L_AB_m**2 + link.L_BC_m**2 - 2.0 * link.L_AB_m * link.L_BC_m * jnp.cos(ang))


def lever_arms(c, link):
    """Eqs. 3-5: lever arms (L1 of the cylinder force, L2 of the wheel load) about B, m."""
    ang = link.a_rad + c - link.b_rad
    arm_cylinder = link.L_AB_m * link.L_BC_m * jnp.sin(ang) / cylinder_length(c, link)
    arm_load = link.L_BD_m * jnp.cos(link.a_rad + c - link.j_rad)
    return arm_cylinder, arm_load


def stroke(u, link):
    """Cylinder stroke x (m, > 0 extends) for wheel displacement u (m); x(0) = 0."""
    c = arm_rotation(u, link)
    return cylinder_length(c, link) - cylinder_length(jnp.zeros_like(c), link)


@jax.custom_jvp
def stroke_and_ratio(u, link):
    """Stroke x(u) (m) and lever ratio L1/L2 (-), so that dx/du = -L1/L2 and G = F L1/L2 (Eq. 2).

    The same triangle as :func:`arm_rotation`, :func:`cylinder_length` and :func:`lever_arms`, evaluated by
    the angle-sum identities instead of inverse trigonometry (this runs at every stage of every step): with
    ``s = sin(a + c - j) = sin(a - j) - u / L_BD`` and ``k = cos(a + c - j) = sqrt(1 - s^2)`` (the arcsin
    branch, L2 > 0), the cylinder angle ``a + c - b = (a + c - j) + (j - b)`` has
    ``sin = s cos(j - b) + k sin(j - b)`` and ``cos = k cos(j - b) - s sin(j - b)``. Two square roots and no
    arcsin, sin or cos of the state; equal to the direct formulas to rounding (tested). Its derivative in u
    is written out (dx/du = -ratio, and the ratio's slope), computed once for any number of tangents.
    """
    return _stroke_and_ratio(u, link)[0]


def _stroke_and_ratio(u, link):
    """(x, ratio) of :func:`stroke_and_ratio`, and the slope of the ratio d(L1/L2)/du (1/m)."""
    s = jnp.sin(link.a_rad - link.j_rad) - u / link.L_BD_m
    k = jnp.sqrt(1.0 - s * s)
    d = link.j_rad - link.b_rad
    cd, sd = jnp.cos(d), jnp.sin(d)
    sin_ang = s * cd + k * sd
    cos_ang = k * cd - s * sd
    two_ab = 2.0 * link.L_AB_m * link.L_BC_m
    ac = jnp.sqrt(link.L_AB_m**2 + link.L_BC_m**2 - two_ab * cos_ang)
    ac0 = jnp.sqrt(link.L_AB_m**2 + link.L_BC_m**2 - two_ab * jnp.cos(link.a_rad - link.b_rad))
    # x = AC - AC0 written without the cancellation: (AC^2 - AC0^2) / (AC + AC0).
    x = two_ab * (jnp.cos(link.a_rad - link.b_rad) - cos_ang) / (ac + ac0)
    ratio = 0.5 * two_ab * sin_ang / (ac * link.L_BD_m * k)
    # ratio = q sin with q = AB BC / (AC L_BD k). With ds/du = -1/L_BD: dk/du = s / (L_BD k),
    # d sin/du = -cos / (L_BD k) and dAC/du = -ratio, so d ratio/du = -q cos / (L_BD k) + ratio (ratio / AC -
    # s / (L_BD k^2)).
    lk = link.L_BD_m * k
    slope = -0.5 * two_ab * cos_ang / (ac * lk * lk) + ratio * (ratio / ac - s / (k * lk))
    return (x, ratio), slope


def _is_zero(t):
    return isinstance(t, SymbolicZero)


@functools.partial(stroke_and_ratio.defjvp, symbolic_zeros=True)
def _stroke_and_ratio_jvp(primals, tangents):
    """dx = -ratio du and d ratio = slope du: the slope computed once for all tangents (forward-mode sizing
    gradients carry two), where autodiff carried each tangent through every root and division. Tangents of
    the linkage's parameters, if any, by autodiff of the formulas."""
    u, link = primals
    du, dlink = tangents
    (x, ratio), slope = _stroke_and_ratio(u, link)
    if _is_zero(du):
        dx, dratio = jnp.zeros_like(x), jnp.zeros_like(ratio)
    else:
        dx, dratio = -ratio * du, slope * du
    if not all(_is_zero(t) for t in jax.tree.leaves(dlink, is_leaf=_is_zero)):
        dlink = jax.tree.map(lambda t: jnp.zeros(t.shape, t.dtype) if _is_zero(t) else t, dlink, is_leaf=_is_zero)
        _, (dx_link, dratio_link) = jax.jvp(lambda lk: _stroke_and_ratio(u, lk)[0], (link,), (dlink,))
        dx, dratio = dx + dx_link, dratio + dratio_link
    return (x, ratio), (dx, dratio)


def static_cylinder_force(wheel_load_N, link):
    """Eq. 6 at the static position (c = 0): cylinder force F = G L2 / L1, N."""
    # The arms at c = 0 as one scalar whatever the loads' shape: a vectorised sin may differ by an ulp.
    arm_cylinder, arm_load = lever_arms(jnp.zeros((), jnp.result_type(wheel_load_N)), link)
    return wheel_load_N * arm_load / arm_cylinder


def _namespace(link):
    """NumPy for a linkage of floats or NumPy arrays (reports run no JAX), jnp for JAX arrays and tracers."""
    return jnp if any(isinstance(v, jax.Array) for v in jax.tree.leaves(link)) else np


def _limit_angles(link, xp):
    """The arm angles ``phi = a + c - j`` (rad) at the compression and the extension limit of the linkage.

    phi falls as the wheel rises (``sin phi = sin(a - j) - u / L_BD``) and stays in [-pi/2, pi/2] (the
    arcsin branch, L2 = L_BD cos phi >= 0); L1 has the sign of ``sin(phi + j - b)``, whose zeros next to the
    static phi0 = a - j lie at ``k pi - (j - b)`` and ``(k + 1) pi - (j - b)`` with k = floor((a - b) / pi).
    """
    d = link.j_rad - link.b_rad
    k = xp.floor((link.a_rad - link.b_rad) / np.pi)
    half = 0.5 * np.pi
    return xp.maximum(-half, k * np.pi - d), xp.minimum(half, (k + 1.0) * np.pi - d)


def travel_range(link):
    """Wheel displacements (u_low, u_high), m (up relative to the frame, as in :func:`arm_rotation`), at which
    the linkage stops existing: L2 -> 0 (``|sin(a + c - j)| = 1``) or L1 -> 0 (A, B and C collinear),
    whichever comes first on each side. u_low < 0 (extension) < u_high (compression) for a linkage whose
    lever arms are positive at rest; the stroke and lever ratio are singular at both ends.
    """
    xp = _namespace(link)
    compressed, extended = _limit_angles(link, xp)
    s0 = xp.sin(link.a_rad - link.j_rad)
    return link.L_BD_m * (s0 - xp.sin(extended)), link.L_BD_m * (s0 - xp.sin(compressed))


def stroke_range(link):
    """Cylinder strokes (x_min, x_max), m (x > 0 extends, x = 0 at rest), at the ends of :func:`travel_range`:
    Eq. 1 at the limit angles, so that a run's stroke can be compared with the strokes the linkage allows."""
    xp = _namespace(link)
    two_ab, sq = 2.0 * link.L_AB_m * link.L_BC_m, link.L_AB_m**2 + link.L_BC_m**2
    ac0 = xp.sqrt(sq - two_ab * xp.cos(link.a_rad - link.b_rad))
    x_compressed, x_extended = (xp.sqrt(sq - two_ab * xp.cos(phi + link.j_rad - link.b_rad)) - ac0
                                for phi in _limit_angles(link, xp))
    return xp.minimum(x_compressed, x_extended), xp.maximum(x_compressed, x_extended)
