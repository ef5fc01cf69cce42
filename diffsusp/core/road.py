"""Road profiles and wheel inputs (docs/model.md section 2).

ISO 8608 road (one-sided displacement PSD, n in cycles/m)::

    Gd(n) = Gd(n0) (n / n0)^-w,   n0 = 0.1 /m,  w = 2,  Gd(n0) = 16e-6 * 4^i m^3 for classes A..H

(class mean values).  Band variance, closed form for w = 2::

    sigma^2 = integral_{n1}^{n2} Gd dn = Gd(n0) n0^2 (1/n1 - 1/n2)   (class B, 0.011..2.83 /m: 7.61 mm RMS)

Generation, O(N log N): the N needed samples (spacing ds) are the head of one period of
M = next_pow2(max(N, 4 / (n1 ds))) points, so dn = 1/(M ds) <= n1/4 resolves the low band edge.
Bin k covers [(k - 1/2) dn, (k + 1/2) dn] and gets the power P_k = integral of Gd over the bin
intersected with the band (exact, so E[h^2] = sum P_k = sigma^2 exactly, not just as dn -> 0)::

    h_j = sum_k sqrt(P_k) (a_k cos(2 pi k j / M) - b_k sin(2 pi k j / M)),   a_k, b_k ~ N(0, 1)

drawn from a ``jax.random`` key and summed by one irfft (DC and Nyquist bins are real, weight M, the
others M/2: this is where a factor 2 is easily lost).  The slope dh/ds is the exact spectral derivative
(coefficients times 2 pi i n_k) of the same sum.  Left and right tracks are independent.

Surface mode (``surface=True``): isotropic 2D two-sided PSD G2(n) = Gd(n0) n0^2 / (4 |n|^3), whose band
variance (n1 < |n| < n2) is pi/2 sigma^2.  The tracks are its sections y = -/+ track/2.  A stationary
Gaussian field restricted to two parallel lines is fully described by the auto-spectrum along a line,
G1(nx) = 2 int G2 dny (closed form, integrated exactly over each bin, so the expected variance is exactly
pi/2 sigma^2), and the cross-spectrum 2 int G2 cos(2 pi ny track) dny (real by symmetry).  So instead of
gridding the surface in y we sample those two lines exactly in distribution: per bin the two tracks are
u sqrt(P(1+rho)/2) +/- v sqrt(P(1-rho)/2) with independent u, v.  The only grid is the ny quadrature of the
coherence rho (cells of 0.002 /m with exact G2 weights, 3 Gauss points per nx bin; error < 1e-3 against
the Bessel-J0 form), which is numpy work at trace time, cached.  The surface keeps its DC bin: for nx -> 0
the field still varies across y, so each track gets a (faded-in) random offset.

Lead-in: the road is flat (0) for s < 0 (s = distance travelled by the front axle) and is faded in over
[0, fade_m) by h *= 0.5 (1 - cos(pi s / fade_m)); dh includes the fade's derivative, so h and dh are 0 at s=0.

Wheel inputs: ``WheelInput`` holds h and dh on a uniform grid; ``evaluate`` returns the elevation and its
time derivative at every cylinder's wheel at time t: on a road, axle line i at s = v t - (x_1 - x_i) (its
distance behind the first line, docs/model.md section 9), left wheels on track 0, right on track 1; or explicit
per-cylinder histories in time (speed 1).
"""
# Annotations are evaluated (no ``from __future__ import annotations``), so that help() shows their shapes.
import dataclasses
import functools
import math
from typing import Annotated

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConfigError
from ..shapes import Array, Grid, PerRun
from . import route as RT

N0_PER_M = 0.1
ISO_CLASSES: dict[str, float] = {c: 16e-6 * 4.0**i for i, c in enumerate("ABCDEFGH")}
_CSV_KEY = "road.profile_csv"
_CSV_HEADER = "s_m,left_mm,right_mm"
_MAX_PROFILE_SPAN_M = 1e9  # a million km: beyond, float64 positions lose the millimetre
_MAX_PROFILE_POINTS = 200_001


def class_roughness(road_class: str) -> float:
    """Gd(n0) in m^3 of ISO 8608 class "A".."H" (case-insensitive)."""
    name = road_class.strip().upper() if isinstance(road_class, str) else None
    if name not in ISO_CLASSES:
        raise ConfigError("road.class", road_class, "one of A, B, C, D, E, F, G, H (ISO 8608)")
    return ISO_CLASSES[name]


def band_variance(gd_n0_m3, n_min_per_m=0.011, n_max_per_m=2.83):
    """Closed-form variance (m^2) of the w = 2 road between n_min and n_max (cycles/m); gd_n0_m3 in m^3."""
    return gd_n0_m3 * N0_PER_M**2 * (1.0 / n_min_per_m - 1.0 / n_max_per_m)


@functools.partial(jax.tree_util.register_dataclass, data_fields=["h", "dh", "step", "origin", "speed", "route"],
                   meta_fields=["tracks", "interp"])
@dataclasses.dataclass(frozen=True)
class WheelInput:
    """Elevation samples on a uniform grid plus how the cylinders' wheels read them.

    h, dh: elevation (m) and its derivative w.r.t. the grid coordinate (dimensionless for roads, m/s for
    time histories); step, origin: grid spacing and coordinate of sample 0 (m or s); speed: m/s, the front
    axle is at coordinate speed * t (1.0 for time histories).
    tracks: None for a road (two tracks, left row 0 and right row 1, every axle line reading them at its
    distance behind the first), or the row of each cylinder of an explicit history (no delay);
    interp: "hermite" (cubic from h and dh, C1) or "linear" (in h; slope piecewise constant).
    route: None, or a :class:`diffsusp.core.route.Route` (a road only): the front axle is then at the route's
    distance s(t) instead of speed * t, and the route's ground (grade, cross-slope) adds to the tracks.
    """
    h: Grid
    dh: Grid
    step: PerRun
    origin: PerRun
    speed: PerRun
    tracks: tuple | None = None
    interp: str = "hermite"
    route: RT.Route | None = None


def segment_table(wheel: WheelInput):
    """Each grid segment's interpolant as the coefficients of a polynomial in its local coordinate tau in
    [0, 1], side by side: (..., n_tracks, N - 1, 4) with (c_0, c_1, c_2, c_3) of
    ``h(tau) = c_0 + tau (c_1 + tau (c_2 + tau c_3))`` for "hermite" (the cubic of h_k, h_k+1 and the slopes
    m = dh * step at both ends), (..., n_tracks, N - 1, 2) with (h_k, h_k+1 - h_k) for "linear". Built once
    per simulation for :func:`evaluate`: a lookup gathers one contiguous row rather than four, and evaluates
    the cubic and its slope by Horner's rule (12 operations, against 35 from the Hermite basis functions; the
    same values to rounding)."""
    h = wheel.h
    if wheel.interp == "linear":
        return jnp.stack([h[..., :-1], h[..., 1:] - h[..., :-1]], axis=-1)
    m = wheel.dh * jnp.reshape(wheel.step, jnp.shape(wheel.step) + (1, 1))
    h0, h1, m0, m1 = h[..., :-1], h[..., 1:], m[..., :-1], m[..., 1:]
    rise = h1 - h0
    return jnp.stack([h0, m0, 3.0 * rise - 2.0 * m0 - m1, m0 + m1 - 2.0 * rise], axis=-1)


def cylinder_rows(wheel: WheelInput, n_cylinders: int):
    """The row of h each cylinder reads (static): left and right tracks of a road, or an explicit history's."""
    if wheel.tracks is None:
        return np.tile([0, 1], n_cylinders // 2)
    if len(wheel.tracks) != n_cylinders:
        raise ValueError(f"an explicit wheel-input history of {len(wheel.tracks)} rows for {n_cylinders} cylinders")
    return np.asarray(wheel.tracks)


def evaluate(wheel: WheelInput, t, lag_m, table=None, lateral_m=None, route_table=None, motion=None):
    """(y, ydot), each (n,), in m and m/s at time t (s) for the n cylinders' wheels; lag_m (n,) or (n, B):
    the distance of each cylinder's axle line behind the first, m (``vehicle.line_lags``; an explicit
    history ignores it but for its length).

    Zero outside the grid range.  Cheap (a gather and a cubic), jit/vmap/grad-compatible. A batch of
    wheel inputs (h, dh: (B, n_tracks, N); step, origin, speed: (B,)) gives (n, B) arrays: the batched
    simulation keeps the batch on the last axis. t may carry leading axes of its own (shape (..., 1) for
    a single input, (..., 1, 1) for a batch): the result then has them too. ``table``: the input's
    :func:`segment_table`, if already built (default: built here). ``lateral_m``: each cylinder's y (m, + left),
    shaped like lag_m, for a wheel input with a route (its cross-slope); ``route_table``: its
    :func:`diffsusp.core.route.table`, if built (the ground looked up rather than evaluated); ``motion``: the
    route's (s, v, a_x) at t (:func:`diffsusp.core.route.motion`), if already computed.
    """
    batch = wheel.h.shape[:-2]
    if len(batch) > 1:
        raise ValueError(f"wheel inputs with batch shape {batch}: at most one batch axis")
    lag = jnp.asarray(lag_m, dtype=jnp.result_type(wheel.h))
    n_cyl = lag.shape[0]
    rows = cylinder_rows(wheel, n_cyl)
    route = wheel.route if wheel.tracks is None else None
    if wheel.tracks is None:
        lag = lag.reshape(lag.shape + (1,) * (1 + len(batch) - lag.ndim))
        if route is None:
            position = wheel.speed * t - lag - wheel.origin
        else:
            s_front, speed, _ = RT.motion(route, t) if motion is None else motion
            position = s_front - lag - wheel.origin
    else:
        position = wheel.speed * t - wheel.origin
    u = position / wheel.step
    n = wheel.h.shape[-1]
    inside = (u >= 0) & (u <= n - 1)
    # The segment is chosen a small fraction of a step ahead (floor(u + nudge)), so that knots are not where
    # the choice flips: the integration times hit knots exactly (every 18 steps at 10 km/h, 5 cm, 1 ms), and
    # XLA may compute u in two fused kernels with rounding that differs by an ulp (vectorised or not); a
    # gather from one and a fraction from the other would then read the wrong segment. With the nudge,
    # tau lies in [-nudge, 1 - nudge) and the cubic is continued by at most that much past its knot.
    nudge = 1e-7 if jnp.result_type(u) == jnp.float64 else 4e-3
    k0 = jnp.clip(jnp.floor(u + nudge), 0, n - 2)
    k = k0.astype(jnp.int32)
    tau = u - k0
    table = segment_table(wheel) if table is None else table
    if batch:
        # One flat gather of whole rows: entry (cylinder i, trajectory b) reads table[b, rows[i], k[i, b]].
        n_tracks = wheel.h.shape[-2]
        flat = (np.arange(batch[0]) * n_tracks)[None, :] + rows[:, None]
        seg = table.reshape(-1, table.shape[-1])[flat * (n - 1) + k]
    else:
        seg = table[rows, k]
    if wheel.interp == "linear":
        y, dydu = seg[..., 0] + tau * seg[..., 1], seg[..., 1]
    else:
        c0, c1, c2, c3 = seg[..., 0], seg[..., 1], seg[..., 2], seg[..., 3]
        y = c0 + tau * (c1 + tau * (c2 + tau * c3))
        dydu = c1 + tau * (2.0 * c2 + tau * (3.0 * c3))
    if route is None:
        ydot = wheel.speed * dydu / wheel.step
        return jnp.where(inside, y, 0.0), jnp.where(inside, ydot, 0.0)
    ydot = speed * dydu / wheel.step
    lateral = jnp.asarray(lateral_m, dtype=lag.dtype)
    lateral = lateral.reshape(lateral.shape + (1,) * (lag.ndim - lateral.ndim))
    if route_table is None:
        height, slope, _ = RT.ground(route, s_front - lag, lateral)
    else:  # one lookup per axle line (its two cylinders are at one distance), then each side's y
        line = s_front - lag[0::2]
        z, grade, cross, dcross = (jnp.repeat(q, 2, axis=-1 - len(batch))
                                   for q in RT.lookup(route_table, line, curvature=False)[:4])
        height, slope = z + lateral * cross, grade + lateral * dcross
    return jnp.where(inside, y, 0.0) + height, jnp.where(inside, ydot, 0.0) + speed * slope


def _grid(length_m, ds_m, n1, n2):
    """Validated (N needed points, M FFT length)."""
    if not ds_m > 0:
        raise ConfigError("road.ds_m", ds_m, "a positive sample spacing in m")
    if not length_m > 0:
        raise ConfigError("road.length_m", length_m, "a positive length in m")
    if not 0 < n1 < n2:
        raise ConfigError("road.n_min_per_m", n1, f"0 < n_min_per_m < n_max_per_m = {n2}")
    if n2 > 0.5 / ds_m:
        raise ConfigError("road.n_max_per_m", n2, f"at most the Nyquist wavenumber 1/(2 ds_m) = {0.5 / ds_m:g} /m")
    n = int(math.ceil(length_m / ds_m - 1e-9)) + 1
    return n, 1 << (max(n, int(math.ceil(4.0 / (n1 * ds_m)))) - 1).bit_length()


def _surface_cumulative(x, n1, n2):
    """int_0^x G1(nx) dnx per unit Gd(n0), G1 the one-sided line spectrum of the 2D band (closed form)."""
    def part(x, a):  # int_0^x -du / (a (sqrt(a^2 - u^2) + a)), x <= a, with u = a sin(t)
        t = np.arcsin(np.minimum(x, a) / a)
        return -(t - np.tan(t / 2)) / a
    xc = np.minimum(x, n2)
    inner = part(np.minimum(xc, n1), n1) + np.where(xc > n1, 1 / np.maximum(xc, n1) - 1 / n1, 0.0)
    return N0_PER_M**2 * (part(xc, n2) - inner)


def _surface_coherence(edges, n1, n2, track_m, dny=0.002, chunk=256):
    """Left/right correlation of each nx bin of the 2D band (quadrature over ny)."""
    g, w = np.polynomial.legendre.leggauss(3)
    ny = np.arange(0.0, n2 + dny, dny)
    lo_e, hi_e = edges[:-1], np.minimum(edges[1:], n2)
    rho = np.zeros(len(lo_e))
    count = int(np.sum(hi_e > lo_e))  # bins above n2 are empty and stay 0
    for i in range(0, count, chunk):
        j = min(i + chunk, count)
        a, b = lo_e[i:j, None], hi_e[i:j, None]
        x = 0.5 * (a + b) + 0.5 * (b - a) * g
        lo, hi = np.sqrt(np.maximum(n1**2 - x**2, 0)), np.sqrt(n2**2 - x**2)
        e = np.clip(ny, lo[..., None], hi[..., None])
        r = np.hypot(x[..., None], e)
        wts = np.diff(-1.0 / (r * (e + r)), axis=-1)  # exact int of |n|^-3 dny per cell, stable at nx -> 0
        cos = np.cos(np.pi * track_m * (e[..., 1:] + e[..., :-1]))
        rho[i:j] = (w * (wts * cos).sum(-1)).sum(-1) / (w * wts.sum(-1)).sum(-1)
    return rho


@functools.lru_cache(maxsize=32)
def _bin_powers(m, ds_m, n1, n2, surface, track_m):
    """(P, rho) for the M/2 + 1 rfft bins: band power per unit Gd(n0) (m^2 / m^3) and left/right correlation."""
    dn = 1.0 / (m * ds_m)
    edges = np.clip((np.arange(m // 2 + 2) - 0.5) * dn, 0.0, m // 2 * dn)  # DC and Nyquist are half bins
    if not surface:
        lo, hi = np.clip(edges[:-1], n1, n2), np.clip(edges[1:], n1, n2)
        return N0_PER_M**2 * (1 / lo - 1 / hi), np.zeros(m // 2 + 1)
    return np.diff(_surface_cumulative(edges, n1, n2)), _surface_coherence(edges, n1, n2, track_m)


@functools.lru_cache(maxsize=32)
def band_bins(n1, n2, bins, surface=False, track_m=2.4):
    """(n, P, rho), each (bins,): log-spaced wavenumber bins of the band for a spectral estimate; n the bins'
    geometric centres (cycles/m), P each bin's exact power per unit Gd(n0) (m^2 / m^3), rho its left/right
    correlation (0 for independent tracks). The bins cover [n1, n2]; a surface's line spectrum has power
    below n1 too (the field varies across y), so there the first bin is [0, n1 / 10] and the rest are
    log-spaced from n1 / 10. sum(P) is the generator's variance per unit Gd(n0) (:func:`band_variance`, pi/2
    times it for a surface)."""
    if not surface:
        edges = np.geomspace(n1, n2, bins + 1)
        lo, hi = edges[:-1], edges[1:]
        return np.sqrt(lo * hi), N0_PER_M**2 * (1 / lo - 1 / hi), np.zeros(bins)
    edges = np.concatenate([[0.0], np.geomspace(n1 / 10, n2, bins)])
    centre = np.sqrt(edges[:-1] * edges[1:])
    centre[0] = 0.5 * edges[1]
    return centre, np.diff(_surface_cumulative(edges, n1, n2)), _surface_coherence(edges, n1, n2, track_m)


@functools.lru_cache(maxsize=8)
def band_density(n1, n2, track_m, bins=4096):
    """(n, G1, rho) tables of the isotropic surface's track spectrum per unit Gd(n0) (m^2 / (m^3 cycles/m)) and
    its left/right coherence at the centres of :func:`band_bins`' surface bins, for interpolation."""
    n, p, rho = band_bins(n1, n2, bins, True, track_m)
    edges = np.concatenate([[0.0], np.geomspace(n1 / 10, n2, bins)])
    return n, p / np.diff(edges), rho


def _normal(key, shape, keep=None):
    """``jax.random.normal(key, shape)[..., :keep]``, drawn key by key (``lax.map``) when vmapped over keys:
    the same numbers, and XLA's CPU compilation of threefry batched over keys takes about 1 s, of a loop 0.2 s.
    The slice sits inside the drawn function, where XLA fuses it into the generator: with JAX's default
    partitionable threefry each number depends on its own index only, so the numbers past ``keep`` are never
    made (the values are those of the full draw whatever the setting)."""

    @jax.custom_batching.custom_vmap
    def draw(k):
        return jax.random.normal(k, shape)[..., :keep]

    @draw.def_vmap
    def _batched(axis_size, in_batched, keys):
        return (jax.lax.map(draw, keys), True) if in_batched[0] else (draw(keys), False)

    return draw(key)


def _spectra(key, gd, m, ds_m, n1, n2, surface, track_m):
    """rfft coefficients X (2, M/2 + 1) of the two tracks, scaled for jnp.fft.irfft(X, n=M)."""
    p, rho = _bin_powers(m, ds_m, n1, n2, surface, track_m)
    weight = np.full(m // 2 + 1, m / 2.0)
    weight[[0, -1]] = m
    imag = np.ones(m // 2 + 1)
    imag[[0, -1]] = 0.0  # DC and Nyquist coefficients of a real signal are real
    common, differ = weight * np.sqrt(p * (1 + rho) / 2), weight * np.sqrt(p * (1 - rho) / 2)
    # Bins past the band's top edge have no power: their numbers are drawn (so the others are the numbers of
    # the full draw) but never made, and their coefficients are exact zeros, which saves half the normals.
    keep = int(np.flatnonzero(p).max()) + 1
    z = _normal(key, (2, 2, m // 2 + 1), keep)
    u, v = z[:, 0] + 1j * imag[:keep] * z[:, 1]
    c, d = common[:keep], differ[:keep]
    x = jnp.sqrt(gd) * jnp.stack([c * u + d * v, c * u - d * v])
    return jnp.pad(x, ((0, 0), (0, m // 2 + 1 - keep)))


def iso8608_tracks(key, road_class="B", *, length_m, ds_m=0.05, n_min_per_m=0.011, n_max_per_m=2.83,
                   fade_m=5.0, gd_n0_m3=None, surface=False, track_m=2.4
                   ) -> tuple[Annotated[Array, "(2, n_road)"], Annotated[Array, "(2, n_road)"]]:
    """(h, dh), tracks left/right at s = ds_m * k, k < n_road = ceil(length_m / ds_m) + 1.

    key: jax.random key; road_class: "A".."H", or gd_n0_m3 (m^3, may be traced) overrides it; length_m,
    ds_m, fade_m, track_m in m; band n_min..n_max in cycles/m; all but key and gd_n0_m3 are static.
    h in m, dh = dh/ds dimensionless.  fade_m <= 0: no lead-in fade.
    """
    n, m = _grid(length_m, ds_m, n_min_per_m, n_max_per_m)
    if surface and not track_m > 0:
        raise ConfigError("road.track_m", track_m, "a positive track width in m")
    gd = class_roughness(road_class) if gd_n0_m3 is None else gd_n0_m3
    x = _spectra(key, jnp.asarray(gd), m, float(ds_m), float(n_min_per_m), float(n_max_per_m), bool(surface),
                 float(track_m))
    n_k = np.arange(m // 2 + 1) / (m * ds_m)
    n_k[-1] = 0.0  # the Nyquist cosine has zero slope at the samples
    h = jnp.fft.irfft(x, n=m)[:, :n]
    dh = jnp.fft.irfft(x * (2j * np.pi * n_k), n=m)[:, :n]
    if fade_m > 0:
        s = ds_m * np.arange(n)
        phase = np.pi * np.minimum(s / fade_m, 1.0)
        fade, dfade = 0.5 * (1 - np.cos(phase)), np.where(s < fade_m, 0.5 * np.pi / fade_m * np.sin(phase), 0.0)
        h, dh = h * fade, dh * fade + h * dfade
    return h, dh


def iso8608_road(key, road_class="B", *, length_m, speed_mps, ds_m=0.05, n_min_per_m=0.011, n_max_per_m=2.83,
                 fade_m=5.0, gd_n0_m3=None, surface=False, track_m=2.4) -> WheelInput:
    """ISO 8608 road as a WheelInput (Hermite); speed_mps in m/s (may be traced); see iso8608_tracks."""
    h, dh = iso8608_tracks(key, road_class, length_m=length_m, ds_m=ds_m, n_min_per_m=n_min_per_m,
                           n_max_per_m=n_max_per_m, fade_m=fade_m, gd_n0_m3=gd_n0_m3, surface=surface,
                           track_m=track_m)
    return WheelInput(h, dh, jnp.asarray(float(ds_m)), jnp.asarray(0.0), jnp.asarray(speed_mps, dtype=h.dtype),
                      None, "hermite")


def flat_road() -> WheelInput:
    """Flat road: all wheel inputs are zero at all times."""
    z = jnp.zeros((2, 2))
    return WheelInput(z, z, jnp.asarray(1.0), jnp.asarray(0.0), jnp.asarray(0.0), None, "linear")


def profile_from_arrays(s_m: Annotated[Array, "(n_points,)"], left_m: Annotated[Array, "(n_points,)"],
                        right_m: Annotated[Array, "(n_points,)"], speed_mps, *, _key="road.profile") -> WheelInput:
    """Explicit profile used as given (no fade): s_m strictly increasing (m), left/right elevations (m).

    Resampled linearly onto a uniform grid spanning [s_m[0], s_m[-1]] whose spacing is at most the smallest
    row spacing (capped at 200 001 points); flat (0) outside.  speed_mps in m/s.
    """
    s, rows = np.asarray(s_m, float), np.stack([np.asarray(left_m, float), np.asarray(right_m, float)])
    if s.ndim != 1 or rows.shape != (2, s.size) or s.size < 2:
        raise ConfigError(_key, f"shapes {s.shape}, {np.shape(left_m)}, {np.shape(right_m)}",
                          "three 1-D arrays of equal length >= 2")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(rows))):
        raise ConfigError(_key, "non-finite value", "finite numbers only")
    with np.errstate(over="ignore"):  # a span beyond the float range is refused below, not warned about
        steps = np.diff(s)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise ConfigError(_key, f"s_m[{i}] = {s[i]:g} after {s[i - 1]:g}", "strictly increasing s_m")
    with np.errstate(over="ignore"):
        span = s[-1] - s[0]
    if not (math.isfinite(span) and span < _MAX_PROFILE_SPAN_M):
        raise ConfigError(_key, f"s_m from {s[0]:g} to {s[-1]:g} m",
                          f"a profile spanning under {_MAX_PROFILE_SPAN_M:g} m")
    n = min(int(math.ceil(span / np.min(steps) - 1e-9)) + 1, _MAX_PROFILE_POINTS)
    step = span / (n - 1)
    grid = s[0] + step * np.arange(n)
    h = np.stack([np.interp(grid, s, r) for r in rows])
    return WheelInput(jnp.asarray(h), jnp.asarray(np.gradient(h, step, axis=1)), jnp.asarray(step),
                      jnp.asarray(s[0]), jnp.asarray(speed_mps, dtype=float), None, "linear")


def profile_from_csv(path, speed_mps) -> WheelInput:
    """Profile from a CSV with header ``s_m,left_mm,right_mm`` (m, mm, mm), see profile_from_arrays."""
    try:
        with open(path, encoding="utf-8-sig") as f:
            lines = f.read().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(_CSV_KEY, str(path), f"a readable UTF-8 CSV file ({type(e).__name__})") from None
    if not lines or lines[0].strip() != _CSV_HEADER:
        raise ConfigError(_CSV_KEY, f"{path} line 1: {lines[0] if lines else '<empty file>'}",
                          f"the header line must be exactly {_CSV_HEADER}")
    rows = []
    for no, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split(",")]
        except ValueError:
            vals = []
        if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
            raise ConfigError(_CSV_KEY, f"{path} line {no}: {line.strip()}",
                              "three finite numbers s_m,left_mm,right_mm")
        if rows and vals[0] <= rows[-1][0]:
            raise ConfigError(_CSV_KEY, f"{path} line {no}: {line.strip()}",
                              f"s_m strictly increasing (previous row has s_m = {rows[-1][0]:g})")
        rows.append(vals)
    if len(rows) < 2:
        raise ConfigError(_CSV_KEY, f"{path}: {len(rows)} data row(s)", "at least 2 data rows")
    a = np.array(rows)
    return profile_from_arrays(a[:, 0], 1e-3 * a[:, 1], 1e-3 * a[:, 2], speed_mps, _key=_CSV_KEY)


def corner_history(y_m: Annotated[Array, "(n_cyl, n_road)"], dt_s,
                   ydot_mps: Annotated[Array, "(n_cyl, n_road)"] | None = None) -> WheelInput:
    """Explicit inputs y_m in m at t = dt_s * k (s), a row for each cylinder's wheel in cylinder order (FL, FR,
    RL, RR for two lines); zero outside [0, (n_road - 1) dt_s].

    ydot_mps in m/s gives a C1 Hermite input; without it ydot = np.gradient-style differences and the input
    is linear between samples (its slope the segment slope, consistent with y).
    """
    y = jnp.asarray(y_m, dtype=float)
    if y.ndim != 2 or y.shape[0] < 4 or y.shape[0] % 2 or y.shape[1] < 2:
        raise ConfigError("road.corner_history", f"shape {y.shape}",
                          "an array of shape (2 x axle lines, N) with N >= 2")
    if isinstance(dt_s, (int, float)) and not dt_s > 0:
        raise ConfigError("road.corner_history.dt_s", dt_s, "a positive time step in s")
    if ydot_mps is None:
        dh, interp = jnp.gradient(y, dt_s, axis=1), "linear"
    else:
        dh, interp = jnp.asarray(ydot_mps, dtype=y.dtype), "hermite"
        if dh.shape != y.shape:
            raise ConfigError("road.corner_history.ydot", f"shape {dh.shape}", f"the shape of y, {y.shape}")
    return WheelInput(y, dh, jnp.asarray(dt_s, dtype=y.dtype), jnp.asarray(0.0, dtype=y.dtype),
                      jnp.asarray(1.0, dtype=y.dtype), tuple(range(y.shape[0])), interp)


def road_length_m(duration_s, speed_mps, margin_m=1.0) -> float:
    """Road length (m) the front axle needs for duration_s (s) at speed_mps (m/s), plus margin_m (m)."""
    return speed_mps * duration_s + margin_m
