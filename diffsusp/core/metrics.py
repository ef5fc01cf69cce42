"""Metrics reduced online from every integration step (docs/model.md section 7), hard and smooth.

Like the seed's 1 ms sampling, every metric sees every step, never the decimated outputs. Per cylinder
(all 2N, in cylinder order) unless stated:

- pressure band: max - min of the node pressure over t >= ``metrics_from_s`` (5 s), bar;
- impact pressure: max over [t_imp, t_imp + 1 s] minus the mean over [t_imp - 1 s, t_imp), bar;
- minimum and peak pressure over the whole run, bar;
- platform height change: max - min of Z over t >= 5 s, mm (one number);
- ISO 2631-1 Wk-weighted RMS vertical acceleration of the platform over t >= 5 s, m/s^2 (one number);
- dynamic tyre load coefficient: RMS of the tyre-force fluctuation / static tyre force, over t >= 5 s;
- suspension travel: max - min of the cylinder stroke over t >= 5 s, mm;
- empty time: time with the accumulator's oil below 1% of V0, s;
- range of validity (whole run, for :func:`diffsusp.io.report.validity`): the lowest and highest accumulator
  oil volume ``min_accumulator_oil_L`` / ``max_accumulator_oil_L``, L; the lowest and highest cylinder
  stroke ``min_stroke_mm`` / ``max_stroke_mm``, mm; the lift-off time ``lift_off_time_s``: time with the
  tyre force below 1% of its static value, s;
- the peak flow through the accumulator's line and throttle, ``peak_accumulator_flow_L_per_min``: max |Q| over
  the whole run, L/min (the line's and valve's rating; the throttle's stiffness 2 k |Q| / I, which bounds an
  explicit method's step, grows with it);
- with the supply circuit (``Options.operation``, docs/model.md section 11): the lift and lower events'
  ``event_attitude_error_mrad``, ``event_height_error_mm``, ``event_settle_s`` (one each, the largest over the
  events), ``reconnect_step_bar`` and ``reconnect_surge_bar`` per cylinder, and ``relief_oil_L`` per group.

Above the seed's 1 ms sampling (:data:`WK_DT_S`) the step points alone would miss the crests of the fastest
pressure ringing, so the hard pressure and height extremes (band, peak, minimum, impact maximum, height
change) also take those of the cubic Hermite between consecutive steps, through the values and the rates
the step computes anyway (:func:`hermite_extremes`), and the mean before the impact is the cubic's
integral; the Wk biquads are prewarped (:func:`wk_sections`). ``Options.cubic_extremes`` overrides the rule.

Smooth versions replace max/min by a mean-log-sum-exp ``tau log(mean exp(v / tau))`` (which lies between
``max - tau log n`` and ``max`` and tends to max as tau -> 0; tau = ``Options.smooth_bar`` for pressures,
``smooth_mm`` for heights, travel and stroke, :data:`SMOOTH_OIL_L` for oil volumes, :data:`SMOOTH_FLOW_L_PER_MIN`
for flows) and the empty and
lift-off indicators by logistics of width 0.1% of V0 and of the static tyre force.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..units import BAR, LITRE, MM
from . import operation as OP
from .params import Accumulator

EMPTY_FRACTION = 0.01
LIFT_OFF_FRACTION = 0.01  # a tyre force below this fraction of its static value counts as lifted off
INDICATOR_WIDTH = 1e-3  # width of the smooth indicators' logistics, as a fraction of V0 or of the static force
# Temperature of the soft extremes of the oil volume: the indicators' width at the default V0, in litres.
SMOOTH_OIL_L = INDICATOR_WIDTH * Accumulator().volume_m3 / LITRE
SMOOTH_FLOW_L_PER_MIN = 0.05  # temperature of the soft peak flow: a fraction of a percent of a road's peaks (~10 L/min)
IMPACT_WINDOW_S = 1.0
# The seed's sampling interval: at and below it the step points are the samples of the extremes and the Wk
# biquads are the plain bilinear transform; above it the cubic between steps and prewarped biquads.
WK_DT_S = 1.0e-3
_NONE = 1e30  # the sentinel of an extreme with no sample


def _bilinear(b, a, dt, w0=None):
    """Discrete biquad (b, a) of the analog H(s) = (b0 s^2 + b1 s + b2) / (a0 s^2 + a1 s + a2), prewarped at
    w0 (rad/s: exact there) if given; NumPy for a step given as a number, jax.numpy for a traced one (the step
    chooser's pilot)."""
    xp = np if isinstance(dt, (int, float, np.floating)) else jnp
    k = 2.0 / dt if w0 is None else w0 / xp.tan(0.5 * w0 * dt)
    bz = xp.stack([b[0] * k**2 + b[1] * k + b[2], 2 * (b[2] - b[0] * k**2), b[0] * k**2 - b[1] * k + b[2]])
    az = xp.stack([a[0] * k**2 + a[1] * k + a[2], 2 * (a[2] - a[0] * k**2), a[0] * k**2 - a[1] * k + a[2]])
    return bz / az[0], az / az[0]


def wk_sections(dt):
    """Analog ISO 2631-1 Wk weighting (band limits, a-v transition, upward step) as biquads at step dt: the
    plain bilinear transform up to 1 ms (:data:`WK_DT_S`); above, each biquad prewarped at its natural
    frequency (unwarped, the 100 Hz low pass falls to 85 Hz at 2.5 ms: the gain 3.6 % low at 40 Hz, against
    2.4 % prewarped; tests/test_metrics.py)."""
    w = lambda f: 2 * np.pi * f  # noqa: E731
    q1 = 1 / np.sqrt(2)
    w1, w2, w3, w4, w5, w6 = w(0.4), w(100.0), w(12.5), w(12.5), w(2.37), w(3.35)
    q4, q5, q6 = 0.63, 0.91, 0.91
    analog = [
        ([1.0, 0.0, 0.0], [1.0, w1 / q1, w1**2]),  # high pass
        ([0.0, 0.0, w2**2], [1.0, w2 / q1, w2**2]),  # low pass
        ([0.0, w4**2 / w3, w4**2], [1.0, w4 / q4, w4**2]),  # acceleration-velocity transition
        ([1.0, w5 / q5, w5**2], [1.0, w6 / q6, w6**2]),  # upward step: (f5/f6)^2 below, 1 above
    ]
    natural = (w1, w2, w4, np.sqrt(w5 * w6))
    if not isinstance(dt, (int, float, np.floating)):  # a traced step: the rule chosen in the program
        longer = dt > WK_DT_S * (1.0 + 1e-9)
        return [tuple(jnp.where(longer, warped, plain) for warped, plain in zip(_bilinear(b, a, dt, w0),
                                                                               _bilinear(b, a, dt)))
                for (b, a), w0 in zip(analog, natural)]
    prewarp = dt > WK_DT_S * (1.0 + 1e-9)
    return [_bilinear(b, a, dt, w0 if prewarp else None) for (b, a), w0 in zip(analog, natural)]


def hermite_extremes(v0, d0, v1, d1, h):
    """(highest, lowest) value inside (0, h) of the cubic Hermite through v0 with slope d0 at 0 and v1 with
    slope d1 at h (elementwise); -/+1e30 where the slope keeps its sign (no interior crest or trough).

    With theta = t / h the cubic is ``v0 + theta (b + theta (c + theta d))``, b = h d0, c = 3 (v1 - v0) -
    2 h d0 - h d1, d = -2 (v1 - v0) + h d0 + h d1; its local error is O(h^4), far below the integrator's.
    A slope that changes sign has one root in (0, 1), of ``3 d x^2 + 2 c x + b``: ``b / q`` or ``q / (3 d)``
    with ``q = -(c + sign(c) sqrt(c^2 - 3 b d))`` (no cancellation). A step whose slope keeps its sign but
    turns twice inside it is a wiggle the step does not resolve: it is not looked for.
    """
    b, u1, rise = h * d0, h * d1, v1 - v0
    c = 3.0 * rise - 2.0 * b - u1
    d = -2.0 * rise + b + u1
    crest, trough = (b > 0) & (u1 < 0), (b < 0) & (u1 > 0)
    turns = crest | trough
    q = -(c + jnp.where(c >= 0, 1.0, -1.0) * jnp.sqrt(jnp.where(turns, jnp.maximum(c * c - 3.0 * b * d, 0.0), 1.0)))
    safe = lambda den: jnp.where(jnp.abs(den) > 1e-300, den, 1.0)  # noqa: E731
    first, second = b / safe(q), q / safe(3.0 * d)
    theta = jnp.clip(jnp.where((first >= 0.0) & (first <= 1.0) & (jnp.abs(q) > 1e-300), first, second), 0.0, 1.0)
    theta = jnp.where(turns, theta, 0.5)
    value = v0 + theta * (b + theta * (c + theta * d))
    return jnp.where(crest, value, -_NONE), jnp.where(trough, value, _NONE)


def wk_response(f_hz, xp=np):
    """The analog Wk weighting's complex response at frequencies f (Hz); ``xp``: numpy, or jax.numpy for a
    traced f (the linear estimate's frequencies at a traced speed)."""
    s = 2j * np.pi * xp.asarray(f_hz)
    w = lambda f: 2 * np.pi * f  # noqa: E731
    q1 = 1 / np.sqrt(2)
    w1, w2, w3, w4, w5, w6 = w(0.4), w(100.0), w(12.5), w(12.5), w(2.37), w(3.35)
    h = s**2 / (s**2 + w1 / q1 * s + w1**2) * w2**2 / (s**2 + w2 / q1 * s + w2**2)
    h *= (s + w3) / w3 * w4**2 / (s**2 + w4 / 0.63 * s + w4**2)
    h *= (s**2 + w5 / 0.91 * s + w5**2) / (s**2 + w6 / 0.91 * s + w6**2)
    return h


def wk_gain(f_hz):
    """|Wk| of the analog weighting at frequencies f (Hz), for tests and plots."""
    return np.abs(wk_response(np.asarray(f_hz, dtype=float)))


def wk_gain_squared(f_hz):
    """|Wk|^2 at frequencies f (Hz), traced or not (jax.numpy)."""
    return jnp.abs(wk_response(f_hz, jnp)) ** 2


def wk_step(state, sample, sections):
    """One sample through the Wk biquads (direct form II transposed); state (4, 2). Returns (state, out)."""
    sig = sample
    states = []
    for k, (b, a) in enumerate(sections):
        out = b[0] * sig + state[k, 0]
        states.append(jnp.stack([b[1] * sig - a[1] * out + state[k, 1], b[2] * sig - a[2] * out]))
        sig = out
    return jnp.stack(states), sig


class SoftExtreme(NamedTuple):
    """Running hard max and mean-log-sum-exp of ``v / tau`` over the samples with weight 1."""

    hard: jax.Array
    log_shift: jax.Array
    sum_exp: jax.Array
    count: jax.Array

    @staticmethod
    def start(v, tau):
        v = jnp.asarray(v, dtype=float)
        return SoftExtreme(jnp.full_like(v, -1e30), v / tau, jnp.zeros_like(v), jnp.zeros_like(v))

    def add(self, v, w, tau):
        shift = jnp.maximum(self.log_shift, jnp.where(w > 0, v / tau, self.log_shift))
        return SoftExtreme(
            jnp.maximum(self.hard, jnp.where(w > 0, v, -1e30)),
            shift,
            # v / tau may exceed the shift only where w = 0: keep that exponent finite (no inf * 0).
            self.sum_exp * jnp.exp(self.log_shift - shift) + w * jnp.exp(jnp.where(w > 0, v / tau - shift, -1e3)),
            self.count + w,
        )

    def add_one(self, v, tau):
        """:meth:`add` with weight 1, with one exponential: of minus the distance between v / tau and the shift."""
        d = v / tau - self.log_shift
        e = jnp.exp(-jnp.abs(d))
        return SoftExtreme(jnp.maximum(self.hard, v), jnp.maximum(self.log_shift, v / tau),
                           jnp.where(d > 0, self.sum_exp * e + 1.0, self.sum_exp + e), self.count + 1.0)

    def also(self, v, w):
        """A value between samples (weight w > 0: inside the window) for the hard extreme only: the smooth one
        is a mean over the samples, which more samples would not change. None: nothing."""
        if v is None:
            return self
        return self._replace(hard=jnp.maximum(self.hard, jnp.where(w > 0, v, -_NONE)))

    @staticmethod
    def none(shape):
        """No samples yet and no shift: the first sample sets the shift (for values far from any guess)."""
        return SoftExtreme(*(jnp.full(shape, v, dtype=float) for v in (-1e30, -1e30, 0.0, 0.0)))

    def value(self, tau):
        """(hard, smooth); 0 for an empty window (no samples) rather than -inf."""
        seen = self.count > 0
        soft = tau * (self.log_shift + jnp.log(jnp.maximum(self.sum_exp, 1e-300) / jnp.maximum(self.count, 1.0)))
        return jnp.where(seen, self.hard, 0.0), jnp.where(seen, soft, 0.0)


class Running(NamedTuple):
    p_max: SoftExtreme  # window t >= metrics_from, bar
    p_min: SoftExtreme  # of -p
    p_low: SoftExtreme  # whole run, of -p
    p_peak: SoftExtreme  # whole run
    imp_max: SoftExtreme  # [t_imp, t_imp + 1 s]
    pre_sum: jax.Array  # sum of p over [t_imp - 1 s, t_imp)
    pre_count: jax.Array
    z_max: SoftExtreme  # mm
    z_min: SoftExtreme
    x_max: SoftExtreme  # stroke, mm
    x_min: SoftExtreme
    wk_state: jax.Array  # (4 sections, 2) direct-form-II-transposed states
    wk_sq: jax.Array
    tyre_sq: jax.Array  # (n,) sum of squared relative tyre-force fluctuation
    window_count: jax.Array
    empty_steps: jax.Array  # (n,)
    empty_soft: jax.Array  # (n,)
    # Whole run, (5n,): oil L, -oil L, stroke mm, -stroke mm, |flow| L/min; one reduction, so the scan carries 4
    # more leaves.
    whole: SoftExtreme
    lift: jax.Array  # (2, n): steps with the tyre lifted off, and the sum of their logistic
    # The previous sample, for the cubic between it and this one: (2, n + 1) values and rates of the pressures
    # (bar) and the heave (mm), and its window weights (band, impact, before it).
    last: jax.Array
    last_weights: jax.Array
    # Given Options.support: the stability over the whole run, (1 + G,) of minus the smallest stability angle
    # (deg) and minus each group's load fraction, and (time s, edge) of the smallest angle.
    stability: Optional[SoftExtreme] = None
    stability_at: Optional[jax.Array] = None
    # With the supply circuit (Options.operation): its events' errors and each group's relief oil.
    operation: Optional["Events"] = None


class Events(NamedTuple):
    """The reductions of the lift and lower events (docs/model.md section 11), per event (axis E, after the
    cylinders' axis where there is one; batch axes trailing)."""

    start: jax.Array  # (E,): each event's start, s
    end: jax.Array  # (E,): its end, when the 2/2 valve reopens, s
    following: jax.Array  # (E,): the next event's start (inf for the last), s
    attitude_ref: jax.Array  # (2, E): roll and pitch at the event's start, rad
    lift_ref: jax.Array  # (E,): h_mean - Z_ref at its start, m
    attitude: SoftExtreme  # (E,): |attitude - at start| over the event's window, mrad
    height: SoftExtreme  # (E,): |(h_mean - Z_ref) - at start| over it, mm
    last_off: jax.Array  # (E,): the last time after its end (before the next event) with |h_mean - Z_ref| >= 1 mm
    p_open: jax.Array  # (n, E): each cylinder's pressure as the 2/2 valve reopens, bar
    step: jax.Array  # (n, E): p_acc - p_node then, bar
    surge: SoftExtreme  # (n, E): |p - p_open| over the second after, bar
    relief: jax.Array  # (G,): the oil out through each group's relief valve so far, L


SMOOTH_MRAD = 0.05  # temperature of the event's smooth attitude error
_TINY = 1e-6  # the smooth absolute values' width (in the metric's unit): |x| ~ sqrt(x^2 + tiny^2) - tiny, smooth at 0


def _start_events(n, n_groups, op):
    """The events' reductions before the first sample, with each event's start, end and the next one's start (s)
    from one trajectory's :class:`diffsusp.params.Operation`."""
    start = jnp.asarray(op.event_start_s, dtype=float)
    e = start.shape[-1]
    following = jnp.concatenate([start[1:], jnp.full((1,), jnp.inf)])[:e]
    zeros = lambda *shape: jnp.zeros(shape)  # noqa: E731
    return Events(start, OP.event_ends(op) + 0 * start, following, zeros(2, e), zeros(e), SoftExtreme.none(e),
                  SoftExtreme.none(e), jnp.full(e, -1e30), zeros(n, e), zeros(n, e), SoftExtreme.none((n, e)),
                  zeros(n_groups))


def _smooth_abs(v):
    return jnp.sqrt(v * v + _TINY * _TINY) - _TINY


def _event_update(ev: Events, t, dt, fr, attitude, relief_m3, opts) -> Events:
    """Fold the sample at time t into the events' reductions: ``attitude`` (roll, pitch) in rad, ``relief_m3``
    the relief oil state (G,), m^3."""
    start, end, following = ev.start, ev.end, ev.following
    eps = 1e-9 * opts.dt_s
    first = (t >= start - eps) & (t < start + dt - eps)  # the sample at the event's start sets its references
    opens = (t >= end - eps) & (t < end + dt - eps)  # the valve reopens
    lift = fr.lift - fr.command
    att_ref = jnp.where(first, jnp.stack([attitude[0] + 0 * start, attitude[1] + 0 * start]), ev.attitude_ref)
    lift_ref = jnp.where(first, lift + 0 * start, ev.lift_ref)
    window = jnp.where((t >= start - eps) & (t <= end + OP.EVENT_TAIL_S + eps), 1.0, 0.0)
    roll, pitch = 1e3 * (attitude[0] - att_ref[0]), 1e3 * (attitude[1] - att_ref[1])  # mrad
    d_att = jnp.sqrt(roll * roll + pitch * pitch + _TINY * _TINY) - _TINY  # a norm with a gradient at 0
    d_lift = _smooth_abs((lift - lift_ref) / MM)
    off = (jnp.abs(lift) >= OP.LEVEL_TOLERANCE_M) & (t >= end - eps) & (t < following - eps)
    p, p_acc = fr.corner_pressure / BAR, fr.accumulator_pressure / BAR
    p_open = jnp.where(opens, p[:, None] + 0 * end, ev.p_open)
    step = jnp.where(opens, (p_acc - p)[:, None] + 0 * end, ev.step)
    after = jnp.where((t > end + eps) & (t <= end + OP.SURGE_WINDOW_S + eps), 1.0, 0.0)
    return Events(start, end, following, att_ref, lift_ref, ev.attitude.add(d_att, window, SMOOTH_MRAD),
                  ev.height.add(d_lift, window, opts.smooth_mm), jnp.where(off, t, ev.last_off), p_open, step,
                  ev.surge.add(_smooth_abs(p[:, None] - p_open), after + 0 * p_open, opts.smooth_bar),
                  relief_m3 / LITRE)


def _over_events(hard, smooth, tau, axis=0):
    """The largest over the events: (hard max, mean-log-sum-exp of the smooth values)."""
    count = hard.shape[axis]
    return jnp.max(hard, axis=axis), tau * (jax.nn.logsumexp(smooth / tau, axis=axis) - np.log(count))


def _event_metrics(ev: Events, opts, dt):
    """(hard, smooth) dicts of the event metrics (docs/model.md section 11)."""
    hard = {"relief_oil_L": ev.relief}
    smooth = dict(hard)
    if ev.lift_ref.shape[0] == 0:  # no events: the relief oil alone
        return hard, smooth
    for name, red, tau in (("event_attitude_error_mrad", ev.attitude, SMOOTH_MRAD),
                           ("event_height_error_mm", ev.height, opts.smooth_mm)):
        h, s = red.value(tau)
        hard[name], smooth[name] = _over_events(h, s, tau)
    end = ev.end
    settle = jnp.where(ev.last_off > -1e29, jnp.maximum(ev.last_off + dt - end, 0.0), 0.0)
    hard["event_settle_s"] = smooth["event_settle_s"] = jnp.max(settle, axis=0)  # a time: no smooth version
    h, s = ev.surge.value(opts.smooth_bar)
    hard["reconnect_surge_bar"], smooth["reconnect_surge_bar"] = _over_events(h, s, opts.smooth_bar, axis=1)
    largest = jnp.argmax(jnp.abs(ev.step), axis=1)[:, None]  # per cylinder, the event of the largest step
    hard["reconnect_step_bar"] = smooth["reconnect_step_bar"] = jnp.take_along_axis(ev.step, largest, 1)[:, 0]
    return hard, smooth


SMOOTH_FRACTION = 1e-3  # temperature of the smooth minimum of a group's load fraction


def _stability_tau(opts, ndim=1):
    """Temperatures of the stability reduction's entries: the angle (deg), then the groups' load fractions."""
    tau = np.asarray([opts.smooth_deg] + [SMOOTH_FRACTION] * len(opts.groups))
    return tau.reshape(tau.shape + (1,) * (ndim - 1))


def _whole_tau(opts):
    """Temperatures of the whole-run reduction's 5n entries: oil volumes (L), strokes (mm), then flows (L/min)."""
    return np.repeat([SMOOTH_OIL_L, SMOOTH_OIL_L, opts.smooth_mm, opts.smooth_mm, SMOOTH_FLOW_L_PER_MIN],
                     opts.n_cylinders)


def start(p_bar, z_mm, x_mm, opts, operation=None) -> Running:
    """The reductions before the first sample: p_bar the static pressure of each cylinder (n,), bar;
    ``operation``: the run's :class:`diffsusp.params.Operation` where ``opts.operation``."""
    tb, tm = opts.smooth_bar, opts.smooth_mm
    n = opts.n_cylinders
    p = jnp.asarray(p_bar) * jnp.ones(n)
    return Running(
        SoftExtreme.start(p, tb), SoftExtreme.start(-p, tb), SoftExtreme.start(-p, tb), SoftExtreme.start(p, tb),
        SoftExtreme.start(p, tb), jnp.zeros(n), jnp.zeros(()),
        SoftExtreme.start(z_mm, tm), SoftExtreme.start(-z_mm, tm),
        SoftExtreme.start(x_mm, tm), SoftExtreme.start(-x_mm, tm),
        jnp.zeros((4, 2)), jnp.zeros(()), jnp.zeros(n), jnp.zeros(()), jnp.zeros(n), jnp.zeros(n),
        SoftExtreme.none(5 * n), jnp.zeros((2, n)),
        jnp.zeros((2, n + 1)), jnp.zeros(3),
        SoftExtreme.none(1 + len(opts.groups)) if opts.support else None,
        jnp.zeros(2) if opts.support else None,
        _start_events(n, len(opts.groups), operation) if opts.operation else None,
    )  # fmt: skip


def _neg(v):
    return None if v is None else -v


def dense(opts, dt) -> bool:
    """Whether the extremes take the cubic between steps: ``opts.cubic_extremes`` where set, else for a step
    longer than the seed's 1 ms sampling (:data:`WK_DT_S`), whose samples the step points alone would skip (at
    1 ms and below the step points are the samples, docs/model.md section 7). A traced step (the pilot) always."""
    if not isinstance(dt, (int, float)):
        return True
    return opts.cubic_extremes if opts.cubic_extremes is not None else dt > WK_DT_S * (1.0 + 1e-9)


def impact_windows(t, impact_time_s, dt_s):
    """The weights (1 or 0) of a sample at time t in the impact's window [t_imp, t_imp + 1 s] and in the one
    before it, [t_imp - 1 s, t_imp). Their edges hold within 1e-9 of a step: a step time k dt can land an ulp
    past the window's end (8400 x 20/16800 s is 10.000000000000002), whose sample belongs to it."""
    eps = 1e-9 * dt_s
    imp = jnp.where((t >= impact_time_s - eps) & (t <= impact_time_s + IMPACT_WINDOW_S + eps), 1.0, 0.0)
    pre = jnp.where((t >= impact_time_s - IMPACT_WINDOW_S - eps) & (t < impact_time_s - eps), 1.0, 0.0)
    return imp, pre


def update(r: Running, t, fr, Z, tyre_static_N, v0_m3, impact_time_s, opts, sections, Zd=None, dt=None,
           stability=None, events=None) -> Running:
    """Fold the sample at time t (a :class:`diffsusp.model.Frame`, the heave Z, m, and its rate Zd, m/s) and,
    where :func:`dense`, the cubic since the previous sample, a step ``dt`` earlier (default ``opts.dt_s``),
    into the reductions. ``sections``: :func:`wk_sections` at ``dt``."""
    tb, tm = opts.smooth_bar, opts.smooth_mm
    dt = opts.dt_s if dt is None else dt
    p = fr.corner_pressure / BAR
    z = Z / MM
    x = fr.travel / MM
    win = jnp.where(t >= opts.metrics_from_s - 1e-9 * opts.dt_s, 1.0, 0.0)
    one = jnp.ones(())
    imp, pre = impact_windows(t, impact_time_s, opts.dt_s)

    # The cubic since the previous sample (none before the first) of the pressures and the heave: its interior
    # extremes, each weighted by the window holding both its ends. (The strokes, slower, keep their samples.)
    n = opts.n_cylinders
    p_hi = p_lo = z_hi = z_lo = w_win = w_imp = seen = None  # none between samples (the reductions skip them)
    now, w_pre, pre_add = r.last, pre, pre * p
    if dense(opts, dt):
        zd = jnp.zeros_like(z) if Zd is None else Zd / MM
        now = jnp.stack([jnp.concatenate([p, z[None]]), jnp.concatenate([fr.pressure_rate / BAR, zd[None]])])
        hi, lo = hermite_extremes(r.last[0], r.last[1], now[0], now[1], dt)
        (p_hi, z_hi), (p_lo, z_lo) = ((v[:n], v[n]) for v in (hi, lo))
        seen = jnp.where(t > 0.5 * dt, 1.0, 0.0)
        w_win, w_imp, w_pre = (jnp.where((seen > 0) & (r.last_weights[i] > 0) & w, 1.0, 0.0) for i, w in
                               enumerate((win > 0, imp > 0, t <= impact_time_s + 1e-9 * opts.dt_s)))
        # The mean before the impact by the cubic's integral (4th order) rather than the samples' (1st).
        pre_add = w_pre * (0.5 * (r.last[0][:n] + p) + dt * (r.last[1][:n] - now[1][:n]) / 12.0)

    wk_state, sig = wk_step(r.wk_state, fr.platform_accel, sections)
    oil = fr.accumulator_oil / v0_m3
    oil_L = fr.accumulator_oil / LITRE
    tyre = fr.tyre_force / tyre_static_N
    flow = jnp.abs(fr.accumulator_flow) / (LITRE / 60.0)
    tau_whole = _whole_tau(opts).reshape((5 * opts.n_cylinders,) + (1,) * (x.ndim - 1))  # against any trailing batch axis
    return Running(
        r.p_max.add(p, win, tb).also(p_hi, w_win), r.p_min.add(-p, win, tb).also(_neg(p_lo), w_win),
        r.p_low.add(-p, one, tb).also(_neg(p_lo), seen), r.p_peak.add(p, one, tb).also(p_hi, seen),
        r.imp_max.add(p, imp, tb).also(p_hi, w_imp), r.pre_sum + pre_add, r.pre_count + w_pre,
        r.z_max.add(z, win, tm).also(z_hi, w_win), r.z_min.add(-z, win, tm).also(_neg(z_lo), w_win),
        r.x_max.add(x, win, tm), r.x_min.add(-x, win, tm),
        wk_state, r.wk_sq + win * sig**2,
        r.tyre_sq + win * (fr.tyre_force / tyre_static_N - 1.0) ** 2, r.window_count + win,
        r.empty_steps + jnp.where(oil < EMPTY_FRACTION, 1.0, 0.0),
        r.empty_soft + jax.nn.sigmoid((EMPTY_FRACTION - oil) / INDICATOR_WIDTH),
        r.whole.add_one(jnp.concatenate([oil_L, -oil_L, x, -x, flow]), tau_whole),
        r.lift + jnp.stack([jnp.where(tyre < LIFT_OFF_FRACTION, 1.0, 0.0),
                            jax.nn.sigmoid((LIFT_OFF_FRACTION - tyre) / INDICATOR_WIDTH)]),
        now, jnp.stack([w * jnp.ones_like(z) for w in (win, imp, pre)]) if dense(opts, dt) else r.last_weights,
        *_stability_update(r, t, stability, opts),
        None if r.operation is None else _event_update(r.operation, t, dt, fr, *events, opts),
    )  # fmt: skip


def _stability_update(r: Running, t, stability, opts):
    """(stability, stability_at) with a sample folded in: ``stability`` (angles (edges, *batch) deg, each group's
    load over its static one (G, *batch)), None where the run has no support."""
    if r.stability is None:
        return None, None
    angles, fractions = stability
    worst = jnp.min(angles, axis=0)
    v = jnp.concatenate([-worst[None], -fractions])
    lower = -worst > r.stability.hard[0]
    at = jnp.stack([jnp.where(lower, t, r.stability_at[0]),
                    jnp.where(lower, jnp.argmin(angles, axis=0).astype(worst.dtype), r.stability_at[1])])
    return r.stability.add_one(v, _stability_tau(opts, v.ndim)), at


def finish(r: Running, static_bar, opts, dt=None):
    """(hard, smooth) dicts of metrics in engineering units; keys carry units. ``dt``: the step (default
    ``opts.dt_s``)."""
    tb, tm = opts.smooth_bar, opts.smooth_mm
    dt = opts.dt_s if dt is None else dt
    pre_mean = r.pre_sum / jnp.maximum(r.pre_count, 1.0)
    n = jnp.maximum(r.window_count, 1.0)
    has_imp = r.imp_max.count > 0
    common = {
        "static_pressure_bar": jnp.asarray(static_bar) * jnp.ones(opts.n_cylinders),
        "wk_rms_accel_mps2": jnp.sqrt(r.wk_sq / n),
        "dynamic_tyre_load": jnp.sqrt(r.tyre_sq / n),
    }
    # Each reduction's (hard, smooth) pair; one mapping below names both sets of metrics.
    pairs = zip(r.p_max.value(tb), r.p_min.value(tb), r.p_low.value(tb), r.p_peak.value(tb), r.imp_max.value(tb),
                r.z_max.value(tm), r.z_min.value(tm), r.x_max.value(tm), r.x_min.value(tm),
                (v.reshape(5, -1) for v in r.whole.value(_whole_tau(opts))),  # rows as in update
                (r.empty_steps, r.empty_soft), r.lift)

    def named(pmax, nmin, nlow, peak, imax, zmax, nzmin, xmax, nxmin, whole, empty, lift):
        return dict(
            common,
            pressure_band_bar=pmax + nmin,
            impact_pressure_bar=jnp.where(has_imp, imax - pre_mean, 0.0),
            min_pressure_bar=-nlow,
            peak_pressure_bar=peak,
            height_change_mm=zmax + nzmin,
            suspension_travel_mm=xmax + nxmin,
            empty_time_s=empty * dt,
            min_accumulator_oil_L=-whole[1],
            max_accumulator_oil_L=whole[0],
            min_stroke_mm=-whole[3],
            max_stroke_mm=whole[2],
            peak_accumulator_flow_L_per_min=whole[4],
            lift_off_time_s=lift * dt,
        )

    hard, smooth = (named(*values) for values in pairs)
    if r.stability is not None:  # given Options.support (docs/model.md section 10)
        at = {"min_stability_time_s": r.stability_at[0], "min_stability_edge": r.stability_at[1]}
        for out, v in zip((hard, smooth), r.stability.value(_stability_tau(opts, r.stability.hard.ndim))):
            out.update({"min_stability_angle_deg": -v[0], "min_group_load_fraction": -v[1:], **at})
    if r.operation is not None:  # given Options.operation (docs/model.md section 11)
        for out, extra in zip((hard, smooth), _event_metrics(r.operation, opts, dt)):
            out.update(extra)
    return hard, smooth
