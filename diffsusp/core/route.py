"""The route (docs/model.md section 10): grades, cross-slopes, curves and speed changes along the distance s
travelled by axle line 1, prescribed before the run.

A route is K segments, each with a length, a grade (fraction, + uphill), a cross-slope (fraction, + left side
higher), a curvature (1/m, + left turn) and the speed reached at its end. Grade, cross-slope and curvature go
from one segment's value to the next over a raised-cosine transition of length ``transition_m`` centred on the
segment boundary; transitions that overlap (a transition longer than a segment) add, so the property still
moves smoothly from each segment's value to the next. Before s = 0 and after the last segment the first and
last segments' values go on. The speed changes at constant acceleration along each segment (linearly in time),
from the previous segment's end speed (the first from ``start_speed_mps``); a segment that starts and ends at
rest is where the vehicle stands for the rest of the run, and past the last segment it goes on at the last
speed. So the route fixes s(t), v(t), a_x(t) = dv/dt and a_y(t) = v^2 kappa(s) before the run: none of them is
a state.

Every function broadcasts: the segment arrays may carry leading batch axes ``(..., K)``, which line up with the
trailing axes of the times or distances they are evaluated at. In a native batch each field has the batch's
axis or not, on its own (:func:`batch_axes`): a batch whose trajectories differ in speed only shares the route's
geometry, and one :class:`Table` then serves every trajectory.
"""
# Annotations are evaluated (no ``from __future__ import annotations``), so that help() shows their shapes.
import dataclasses
import functools

import jax
import jax.numpy as jnp


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=["length_m", "grade", "cross_slope", "curvature_per_m", "speed_mps", "start_speed_mps",
                                "transition_m"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Route:
    """K segments (each field (..., K) but the last two, (...)): length (m), grade and cross-slope (fractions:
    percent / 100), curvature (1/m, + left; 0 straight), end speed (m/s); the speed at s = 0 (m/s) and the
    length of the transitions between segments (m, 0: steps)."""

    length_m: jax.Array
    grade: jax.Array
    cross_slope: jax.Array
    curvature_per_m: jax.Array
    speed_mps: jax.Array
    start_speed_mps: jax.Array
    transition_m: jax.Array


_PER_SEGMENT = ("length_m", "grade", "cross_slope", "curvature_per_m", "speed_mps")  # (K,) each in one route
_GEOMETRY = ("length_m", "grade", "cross_slope", "curvature_per_m", "transition_m")  # what the ground depends on


def batch_axes(route: Route) -> Route:
    """vmap's in_axes of a route in a native batch: 0 for a field with the batch's axis (first), None for one
    the batch shares (a field of one route's shape: (K,) per segment, () for the start speed and transitions)."""
    return Route(**{f.name: 0 if jnp.ndim(getattr(route, f.name)) > (f.name in _PER_SEGMENT) else None
                    for f in dataclasses.fields(Route)})


def geometry_batched(route: Route) -> bool:
    """Whether the route's ground differs between the trajectories of a batch (a :class:`Table` per trajectory)."""
    axes = batch_axes(route)
    return any(getattr(axes, name) is not None for name in _GEOMETRY)


def make(length_m, grade, cross_slope, curvature_per_m, speed_mps, start_speed_mps, transition_m=0.0) -> Route:
    """A :class:`Route` of arrays (float of the default precision) from sequences or arrays."""
    f = lambda v: jnp.asarray(v, dtype=jnp.result_type(float))  # noqa: E731
    return Route(f(length_m), f(grade), f(cross_slope), f(curvature_per_m), f(speed_mps), f(start_speed_mps),
                 f(transition_m))


def boundaries(route: Route):
    """The distance (m) at which each segment starts, (..., K): 0 for the first."""
    ends = jnp.cumsum(route.length_m, axis=-1)
    return ends - route.length_m


def _start_speeds(route: Route):
    """Each segment's speed at its start (m/s), (..., K): the previous segment's end speed."""
    first = jnp.expand_dims(route.start_speed_mps, -1)
    return jnp.concatenate([first, route.speed_mps[..., :-1]], axis=-1)


def schedule(route: Route):
    """(start time (s), start speed (m/s), acceleration (m/s^2), start distance (m)) of each segment and of the
    tail past the last one (which keeps the last speed), (..., K + 1) each. A segment that starts and ends at
    rest never ends: the segments after it start at t = infinity."""
    v0, v1 = _start_speeds(route), route.speed_mps
    moving = v0 + v1 > 0
    duration = jnp.where(moving, 2.0 * route.length_m / jnp.where(moving, v0 + v1, 1.0), jnp.inf)
    accel = jnp.where(moving, (v1 * v1 - v0 * v0) / (2.0 * route.length_m), 0.0)
    ends = jnp.cumsum(duration, axis=-1)  # inf from a segment that never ends on
    start = jnp.concatenate([jnp.zeros_like(ends[..., :1]), ends], axis=-1)
    s0 = boundaries(route)
    return (start, jnp.concatenate([v0, v1[..., -1:]], axis=-1),
            jnp.concatenate([accel, jnp.zeros_like(accel[..., -1:])], axis=-1),
            jnp.concatenate([s0, s0[..., -1:] + route.length_m[..., -1:]], axis=-1))


def motion(route: Route, t):
    """(s, v, a_x) at times t: the distance of line 1 along the route (m), its speed (m/s) and acceleration
    (m/s^2). Shape: t's broadcast against the route's batch axes."""
    start, v0, accel, s0 = schedule(route)
    t = jnp.asarray(t)
    # The segment under way: the last whose start time has passed (the first before t = 0), picked by a loop
    # over the few segments that keeps t's axes innermost (elementwise and vectorised), not by a gather, which
    # is slow inside a loop, nor along a short trailing segment axis.
    at = lambda a, k: a[..., k]  # noqa: E731
    t0, vk, ak, sk = at(start, 0), at(v0, 0), at(accel, 0), at(s0, 0)
    for k in range(1, start.shape[-1]):
        later = t >= at(start, k)
        t0, vk, ak, sk = (jnp.where(later, at(a, k), b) for a, b in ((start, t0), (v0, vk), (accel, ak), (s0, sk)))
    dt = t - t0
    return sk + dt * (vk + 0.5 * ak * dt), vk + ak * dt, ak


def _step(x, width):
    """The raised-cosine step from 0 (x <= -width / 2) to 1 (x >= width / 2), and its derivative in x."""
    w = jnp.maximum(width, 1e-9)
    inside = jnp.abs(x) < 0.5 * width
    u = jnp.clip(x / w, -0.5, 0.5)
    value = jnp.where(inside, 0.5 * (1.0 + jnp.sin(jnp.pi * u)), (x > 0).astype(jnp.result_type(x)))
    slope = jnp.where(inside, 0.5 * jnp.pi / w * jnp.cos(jnp.pi * u), 0.0)
    return value, slope


def _ramp(x, width):
    """The integral of :func:`_step` from -infinity to x: 0 before the transition, x after it."""
    w = jnp.maximum(width, 1e-9)
    inside = jnp.abs(x) < 0.5 * width
    u = jnp.clip(x / w, -0.5, 0.5)
    return jnp.where(inside, 0.5 * (x + 0.5 * w) - w / (2.0 * jnp.pi) * jnp.cos(jnp.pi * u), jnp.maximum(x, 0.0))


def _profile(values, route: Route, s):
    """A segment property at distances s: (its value, its derivative in s, its integral from 0 to s)."""
    jumps = values[..., 1:] - values[..., :-1]
    at = boundaries(route)[..., 1:]
    width = route.transition_m[..., None]
    x = jnp.asarray(s)[..., None] - at
    step, slope = _step(x, width)
    ramp = _ramp(x, width) - _ramp(-at, width)  # from s = 0
    first = values[..., 0]
    s = jnp.asarray(s)
    return (first + jnp.sum(jumps * step, axis=-1), jnp.sum(jumps * slope, axis=-1),
            first * s + jnp.sum(jumps * ramp, axis=-1))


def surface(route: Route, s):
    """(height of the centre line z(s) (m), grade (-), cross-slope (-), its rate along s (1/m)) at distance s."""
    grade, _, z = _profile(route.grade, route, s)
    cross, dcross, _ = _profile(route.cross_slope, route, s)
    return z, grade, cross, dcross


def ground(route: Route, s, y_m):
    """(height (m), slope along s (-), cross-slope (-)) of the route's ground at distance s and lateral position
    y_m (+ left): ``z(s) + y cross_slope(s)``, z the integral of the grade from s = 0."""
    z, grade, cross, dcross = surface(route, s)
    return z + y_m * cross, grade + y_m * dcross, cross


def curvature(route: Route, s):
    """The route's curvature at distance s (1/m, + left)."""
    return _profile(route.curvature_per_m, route, s)[0]


TABLE_POINTS = 4097  # samples of a run's route table (its spacing: the distance covered over 4096)


@functools.partial(jax.tree_util.register_dataclass, data_fields=["origin_m", "step_m", "values", "curvature"],
                   meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Table:
    """The route's centre-line height z, cross-slope c and curvature kappa sampled on a uniform grid before a run,
    for the steps' lookups (no transcendental function in the step): each grid segment's cubic Hermite of the
    three, through their values and exact derivatives along s at its ends, as polynomial coefficients in the
    segment's coordinate tau in [0, 1]: ``values`` (..., TABLE_POINTS - 1, 8), (c_0..c_3) of z and of c, which
    every wheel reads, and ``curvature`` (..., TABLE_POINTS - 1, 4) of kappa, which only the centre of gravity
    reads. A lookup gathers one contiguous row and evaluates it by Horner's rule (as the road's segment table)."""

    origin_m: jax.Array
    step_m: jax.Array
    values: jax.Array
    curvature: jax.Array


def _coefficients(f, m, step):
    """(c_0, c_1, c_2, c_3) of each segment's cubic Hermite through values f and slopes m (per metre) at its ends."""
    f0, f1, m0, m1 = f[:-1], f[1:], m[:-1] * step, m[1:] * step
    rise = f1 - f0
    return f0, m0, 3.0 * rise - 2.0 * m0 - m1, m0 + m1 - 2.0 * rise


def table(route: Route, start_m, end_m) -> Table:
    """The :class:`Table` of one route (unbatched) over [start_m, end_m] (m; behind the rearmost line at the start,
    past the front line at the end; a native batch vmaps it). Its cubic reproduces the raised-cosine transitions to
    about (step / transition)^4 of their rise: 2e-9 m for an 8 % grade change over 5 m at 0.1 m spacing."""
    step = (end_m - start_m) / (TABLE_POINTS - 1)
    grid = start_m + step * jnp.arange(TABLE_POINTS)
    z, grade, cross, dcross = surface(route, grid)
    kappa, dkappa, _ = _profile(route.curvature_per_m, route, grid)
    rows = [c for f, m in ((z, grade), (cross, dcross)) for c in _coefficients(f, m, step)]
    return Table(jnp.asarray(start_m), jnp.asarray(step), jnp.stack(rows, axis=-1),
                 jnp.stack(_coefficients(kappa, dkappa, step), axis=-1))


def lookup(tab: Table, s, curvature: bool = True, ground: bool = True):
    """(z, grade, c, dc/ds, kappa) at distances s from a :class:`Table` (its cubic, clamped to its range); the
    table's batch axes line up with the trailing axes of s. ``curvature`` False: kappa is None (not gathered);
    ``ground`` False: z, grade, c and dc/ds are None (the accelerations read the curvature alone)."""
    u = jnp.clip((s - tab.origin_m) / tab.step_m, 0.0, TABLE_POINTS - 1.0)
    k0 = jnp.clip(jnp.floor(u), 0, TABLE_POINTS - 2)
    tau = u - k0
    k = k0.astype(jnp.int32)

    def rows(v):
        if v.ndim == 2:
            return v[k]
        # one table per trajectory (B, points - 1, width), against s (..., B): one flat gather of whole rows
        return v.reshape(-1, v.shape[-1])[jnp.arange(v.shape[0]) * v.shape[1] + k]

    def horner(c):
        value = c[..., 0] + tau * (c[..., 1] + tau * (c[..., 2] + tau * c[..., 3]))
        slope = (c[..., 1] + tau * (2.0 * c[..., 2] + tau * (3.0 * c[..., 3]))) / tab.step_m
        return value, slope

    z = grade = c = dc = None
    if ground:
        row = rows(tab.values)
        z, grade = horner(row[..., 0:4])
        c, dc = horner(row[..., 4:8])
    kappa = horner(rows(tab.curvature))[0] if curvature else None
    return z, grade, c, dc, kappa

