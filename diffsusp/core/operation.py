"""Lifting, lowering and levelling: the supply circuit of the seed's section 3 (docs/model.md section 11).

Everything here is a function of time or of the node pressures and valve flows; :func:`diffsusp.core.model.frame`
puts it into the node equations. Per-group arrays have the groups on axis 0 (batch axes trailing); the events'
arrays of :class:`diffsusp.params.Operation` have the events on their LAST axis, (E,) or (B, E).

- The command Z_ref(t): each event's velocity rises from 0 to its rate over ``blend_s`` (a raised cosine),
  holds, and falls back over ``blend_s``; written as the difference of two raised-cosine steps D = |h| / rate
  apart, so that the height changes by exactly h and the event lasts D + ``blend_s`` (a short event never
  reaches its rate).
- The supply: each valve section delivers its flow while the load-sensing pump's pressure exceeds its group's
  by the compensator's drop, smoothly less below; raising sections share the pump's flow by one common factor;
  lowering to tank is compensated down to ``lowering_min_Pa``; each group's relief valve passes its rated flow
  at ``relief_override_Pa`` above its set pressure. Smooth clips everywhere (quadratic corners, continuous with
  their slopes and exact away from them), so that gradients pass.
"""

import jax.numpy as jnp

from ..units import BAR

PRESSURE_SMOOTHING_PA = 0.5 * BAR  # the load-sensing pump's smooth max and min of pressures
CLIP_WIDTH = 0.02  # the smooth clips' corner, as a fraction of their range
FLOW_SIGN_WIDTH = 1.0e-3  # the width of the raising/lowering split, as a fraction of the section's rated flow
LEVEL_TOLERANCE_M = 1.0e-3  # |h_mean - Z_ref| below this counts as settled (event_settle_s)
EVENT_TAIL_S = 2.0  # an event's window for its errors runs until this long after its end
SURGE_WINDOW_S = 1.0  # the surge at reconnection is looked for over this long after the valve reopens


def _smooth_step(tau, blend):
    """A raised-cosine step from 0 (tau <= 0) to 1 (tau >= blend)."""
    u = jnp.clip(tau / blend, 0.0, 1.0)
    return 0.5 - 0.5 * jnp.cos(jnp.pi * u)


def _smooth_ramp(tau, blend):
    """The integral of :func:`_smooth_step` from 0 to tau: 0 before, tau - blend / 2 after the blend."""
    u = jnp.clip(tau / blend, 0.0, 1.0)
    inside = 0.5 * blend * (u - jnp.sin(jnp.pi * u) / jnp.pi)
    return inside + jnp.maximum(tau - blend, 0.0)


def durations(op):
    """Each event's time at full rate D = |h| / rate (s): the event lasts D + ``blend_s``."""
    return jnp.abs(op.event_height_m) / op.event_rate_mps


def event_ends(op):
    """When each event ends (s), the instant the 2/2 valve reopens after it."""
    return op.event_start_s + durations(op) + op.blend_s


def command(t, op):
    """(Z_ref, dZ_ref/dt) at time t (m, m/s): the sum of the finished and running events' profiles. t: a scalar
    or any array; the events' axis (last) is summed over."""
    t = jnp.asarray(t)[..., None]
    sign = jnp.sign(op.event_height_m)
    rate, blend = op.event_rate_mps, op.blend_s
    if jnp.ndim(blend):  # one blend per trajectory, against the events' axis
        blend = jnp.asarray(blend)[..., None]
    start, end_hold = t - op.event_start_s, t - op.event_start_s - durations(op)
    height = sign * rate * (_smooth_ramp(start, blend) - _smooth_ramp(end_hold, blend))
    speed = sign * rate * (_smooth_step(start, blend) - _smooth_step(end_hold, blend))
    return jnp.sum(height, axis=-1), jnp.sum(speed, axis=-1)


def in_event(t, op):
    """1 while some event runs at time t (from its start to its end), else 0."""
    t = jnp.asarray(t)[..., None]
    inside = (t >= op.event_start_s) & (t < event_ends(op))
    return jnp.any(inside, axis=-1).astype(jnp.result_type(float))


def smooth_relu(x, width):
    """max(x, 0) with a quadratic corner |x| <= width wide: 0 below -width, x above +width, (x + w)^2 / (4 w)
    between. Continuous with its slope (so that gradients and the W-method's Jacobian pass), exact away from
    the corner, and cheap: no exponential or logarithm at every stage of every step (docs/performance.md)."""
    inside = (x + width) ** 2 / (4.0 * width)
    return jnp.where(x >= width, x, jnp.where(x <= -width, 0.0, inside))


def smooth_step(x, width):
    """The slope of :func:`smooth_relu`: 0 below -width, 1 above, linear between."""
    return jnp.clip((x + width) / (2.0 * width), 0.0, 1.0)


def smooth_clip(x, lo, hi, width):
    """x clipped to [lo, hi] with :func:`smooth_relu` corners ``width`` wide (hi - lo > 2 width)."""
    return lo + smooth_relu(x - lo, width) - smooth_relu(x - hi, width)


def saturate(q, rated):
    """A section's command limited to +-its rated flow (smooth corners)."""
    return smooth_clip(q, -rated, rated, CLIP_WIDTH * rated)


def pump_pressure(p_node, op):
    """The load-sensing pump's pressure (Pa): the highest group pressure plus the margin, at most the maximum
    (smooth max over the groups, axis 0, and smooth min against the maximum; exact where they differ by more
    than ``PRESSURE_SMOOTHING_PA``)."""
    w = PRESSURE_SMOOTHING_PA
    highest = p_node[0]
    for g in range(1, p_node.shape[0]):  # max(a, b) = b + relu(a - b), pairwise
        highest = p_node[g] + smooth_relu(highest - p_node[g], w)
    wanted = highest + op.pump_margin_Pa
    return wanted - smooth_relu(wanted - op.pump_max_Pa, w)


def relief_flow(p_node, op):
    """Each group's relief flow to tank (m^3/s): 0 below the set pressure, its rated flow at the override above
    (linear beyond a corner 2 % of the override wide)."""
    return op.relief_flow_m3s * smooth_relu(p_node - op.relief_Pa, CLIP_WIDTH * op.relief_override_Pa) / (
        op.relief_override_Pa)


def relief_slope(p_node, op):
    """d relief_flow / d p_node (m^3/s per Pa), for the W-method's hub diagonal."""
    return op.relief_flow_m3s * smooth_step(p_node - op.relief_Pa, CLIP_WIDTH * op.relief_override_Pa) / (
        op.relief_override_Pa)


def delivered(p_node, valve_flow, op):
    """The flow each valve section delivers into its group's node (m^3/s, + raises, - lowers to tank) for its
    spool's flow ``valve_flow``: the compensators' throttling, the pump's flow shared by the raising sections."""
    raising_share = smooth_step(valve_flow, FLOW_SIGN_WIDTH * op.valve_flow_m3s)
    up, down = valve_flow * raising_share, valve_flow * (1.0 - raising_share)  # zero at zero flow, smooth
    drop = (pump_pressure(p_node, op) - p_node) / op.compensator_Pa
    up = up * smooth_clip(drop, 0.0, 1.0, CLIP_WIDTH)
    demand = jnp.sum(up, axis=0) / op.pump_flow_m3s
    share = 1.0 / (1.0 + smooth_relu(demand - 1.0, CLIP_WIDTH))  # 1 / max(demand, 1)
    down = down * smooth_clip(p_node / op.lowering_min_Pa, 0.0, 1.0, CLIP_WIDTH)
    return up * share + down


def supply_flows(p_node, valve_flow, op):
    """(delivered flow, relief flow) of each group (:func:`delivered`, :func:`relief_flow`)."""
    return delivered(p_node, valve_flow, op), relief_flow(p_node, op)
