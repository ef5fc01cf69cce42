"""Linear analysis at the static state: state space, modes, frequency responses, and the response to an ISO 8608
road spectrum (docs/model.md, "Linear analysis").

The model is linearised at rest on flat ground (``model.frame``, forward mode): ``y' = A y + B u``,
``out = C y + D u``, with y the integrator's scaled deviation state (mm, mrad, cm/s, bar, L/s, L, K; the
scaling is a similarity transform, so the eigenvalues are the SI model's) and u each wheel's road elevation
(m) and its rate (m/s) and the impact force (N). The outputs (SI) are :data:`OUTPUTS`.

Road input: axle line i reads its track (left wheels the left track, right the right) ``lag_i / v`` later,
so a track's transfer function is ``sum_i (B_y,i + s B_ydot,i) exp(-s lag_i / v)`` over its wheels.

Road spectrum: the ISO 8608 band split into log-spaced wavenumber bins whose powers are exact integrals of
the spectrum (:func:`diffsusp.road.band_bins`: independent tracks, or the isotropic surface's left/right
coherence), each bin's |H|^2 read at its centre (temporal frequency f = v n). The variance of an output is
``sum_k Gd P_k (|H_L|^2 + |H_R|^2 + 2 rho_k Re(H_L conj(H_R)))``.

The orifice's drop ``k Q |Q|`` has a zero tangent at Q = 0: the spectral estimate replaces it by the
equivalent (statistical, Booton) linear resistance at the flow's own RMS, ``R_eq = E[dp'(Q)] =
sqrt(8 / pi) k sigma_Q`` for a Gaussian flow, found by a fixed-point iteration (:func:`equivalent_resistance`).

Expected band over a window T (Rice's crossing rate, Davenport's Gaussian extreme-value formula, Der
Kiureghian's bandwidth correction): with the window variance ``m0 = sum S (1 - sinc^2(f T))`` (the variance about
the window's own mean), the moments ``m1 = sum S w (1 - sinc^2)``, ``m2 = sum S w^2``, the mean-level up-crossing
rate ``nu0 = sqrt(m2 / m0) / 2 pi`` and the bandwidth ``q = sqrt(1 - m1^2 / (m0 m2))``, ``E[max] = sqrt(m0)
(x + 0.5772 / x)``, ``x = sqrt(2 ln(nu_e T))``, ``nu_e = nu0 (1.63 q^0.45 - 0.38)`` for q < 0.69 (a narrow-band
process crosses in clumps), nu0 above (nu_e T clamped at >= 2: the formula is for many crossings); the band
``max - min = 2 E[max]``.

Everything here is jit-, vmap- and grad-compatible except :func:`modes` (NumPy eigenvectors, for tables).
"""

# Annotations are evaluated (no ``from __future__ import annotations``), so that help() shows their shapes.
import dataclasses
import functools
import math
from typing import Annotated, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..shapes import Array
from ..units import BAR, LITRE, MM
from . import hydraulics as H
from . import metrics as MT
from . import model as M
from . import road as R
from . import vehicle as V
from .params import Options, Params, cylinder_labels, replace

PER_CYLINDER_OUTPUTS = ("pressure_Pa", "tyre_force_N", "stroke_m", "oil_m3", "flow_m3ps")
PLATFORM_OUTPUTS = ("heave_m", "roll_rad", "pitch_rad", "accel_mps2")
EULER_GAMMA = 0.5772156649
MIN_CROSSINGS = 2.0  # nu0 T is clamped here: Rice's formula is for windows with many mean-level crossings
BINS = 256  # log-spaced base nodes of the spectral quadrature (docs/model.md: RMS within 2.5 % of 65536 nodes)
COARSE_BINS = 32  # base nodes of the fixed-point iteration of the orifice's equivalent resistance
PEAKS = 8  # oscillatory modes (the lowest) with quadrature nodes of their own
NODES_PER_DELAY = 4.0  # uniform nodes per period of the delays' oscillation in n
MODE_NODES = 17  # nodes per mode
# An eigenvalue within ZERO_RTOL ||a||_1 of 0 is a zero (a conserved quantity: a group's oil volume) that LAPACK
# returned with rounding, as a real number or as a tiny complex pair depending on the CPU's kernels; the
# smallest genuine rate (the gas's heat exchange, 0.24/s) is 1e4 times above it on the vehicles shipped.
ZERO_RTOL = 1e-10
REAL_RTOL = 1e-8  # |Im| within this of |lambda| (plus the zero tolerance): a real eigenvalue split by rounding
COARSE_MODE_NODES = 9  # nodes per mode in the fixed-point iteration
MODE_SPREAD = 1.45  # the mode nodes' reach: tan(1.45) = 8.2 half-power widths
ITERATIONS = 6  # fixed-point iterations (tests/test_linear.py: converged to 1e-3 for the shipped vehicles)
PULSE_DT_S = 1.0e-3  # sampling of the impact's pulse response (the seed's 1 ms)
_R_FLOOR = 1e-3  # of the laminar resistance: keeps log(R_eq) finite for isolated branches (no flow)


def outputs(n_cylinders: int) -> dict:
    """{name: slice} of the output vector: the per-cylinder blocks, then the platform's four."""
    out, start = {}, 0
    for name in PER_CYLINDER_OUTPUTS:
        out[name] = slice(start, start + n_cylinders)
        start += n_cylinders
    for name in PLATFORM_OUTPUTS:
        out[name] = slice(start, start + 1)
        start += 1
    return out


def output_names(n_cylinders: int) -> list:
    """A name with its SI unit for every output entry."""
    labels = cylinder_labels(n_cylinders // 2)
    return [f"{stem}_{c}" for stem in PER_CYLINDER_OUTPUTS for c in labels] + list(PLATFORM_OUTPUTS)


class StateSpace(NamedTuple):
    """The model linearised at rest: ``y' = a y + b_wheel u_wheel + b_force F``, ``out = c y + d_wheel u_wheel +
    d_force F`` (u_wheel: each wheel's elevation, m, and its rate, m/s; F: impact force, N, down)."""

    a: Annotated[Array, "(n_states, n_states)"]
    b_wheel: Annotated[Array, "(n_states, n_cyl, 2)"]
    b_force: Annotated[Array, "(n_states,)"]
    c: Annotated[Array, "(n_out, n_states)"]
    d_wheel: Annotated[Array, "(n_out, n_cyl, 2)"]
    d_force: Annotated[Array, "(n_out,)"]
    static: Annotated[Array, "(n_out,)"]  # the outputs at rest, SI
    lag_m: Annotated[Array, "(n_cyl,)"]  # how far behind the first line each wheel meets the road
    inertance: Annotated[Array, "(n_cyl,)"]  # of each accumulator line, Pa s^2/m^3
    orifice: Annotated[Array, "(n_cyl,)"]  # k of each orifice (drop k Q |Q|), Pa s^2/m^6
    laminar: Annotated[Array, "(n_cyl,)"]  # R of each line, Pa s/m^3
    connected: Annotated[Array, "(n_cyl,)"]  # each branch's valve, 0 or 1
    supply: Annotated[Array, "(n_supply,)"]  # zeros, one per state entry of the supply circuit: its size tells the layout


def state_space(params: Annotated[Params, "()"], opts: Options) -> StateSpace:
    """The model linearised at its static state on flat ground (the orifice at its zero tangent; no lift or lower
    event, the levelling loop with its gains)."""
    params = M.without_events(params)
    lay = M.layout(opts)
    st = M.statics(params, opts)
    ref = M.static_state(params, opts)
    scale = M.state_scale(lay, ref.dtype)
    n = opts.n_cylinders
    acc, oil = st.accumulator, params.oil
    connected = params.accumulator.connected * jnp.ones(n, ref.dtype)
    imp = params.impact
    # The impact force is read inside its pulse, where it is force_N times the pulse's shape there.
    t_mid = imp.time_s + 0.5 * imp.duration_s
    shape = V.impact_force(t_mid, replace(params, impact__force_N=jnp.ones_like(imp.force_N)).impact)
    shape = jnp.where(shape > 0, shape, 1.0)  # a pulse of no duration: the force's column is per N all the same

    def f(y, road_y, road_yd, force):
        p = replace(params, impact__force_N=force / shape)
        x = ref + scale * y
        fr = M.frame(t_mid, x, p, R.flat_road(), opts, road=(road_y, road_yd), valve=connected, statics_=st)
        out = jnp.concatenate([fr.corner_pressure, fr.tyre_force, fr.travel, fr.accumulator_oil, x[lay.flow],
                               x[:3], jnp.reshape(fr.platform_accel, (1,))])
        return fr.rates / scale, out

    zeros = jnp.zeros(n, ref.dtype)
    args = (jnp.zeros(lay.size, ref.dtype), zeros, zeros, jnp.zeros((), ref.dtype))
    (a, by, byd, bf), (c, dy, dyd, df) = jax.jacfwd(f, argnums=(0, 1, 2, 3))(*args)
    static = f(*args)[1]
    return StateSpace(a, jnp.stack([by, byd], axis=-1), bf, c, jnp.stack([dy, dyd], axis=-1), df, static, st.lag,
                      H.line_inertance(acc, oil) * jnp.ones(n, ref.dtype),
                      H.orifice_coefficient(acc, oil) * jnp.ones(n, ref.dtype),
                      H.line_resistance(acc, oil) * jnp.ones(n, ref.dtype), connected,
                      jnp.zeros(lay.size - lay.n_hydraulic, ref.dtype))


def with_resistance(ss: StateSpace, resistance: Annotated[Array, "(n_cyl,)"], opts: Options) -> StateSpace:
    """The state space with a linear resistance (Pa s/m^3) added to each accumulator line: the orifice's
    equivalent. In the scaled state the flow's row and column have the same scale, so the entry is SI."""
    idx = np.arange(M.layout(opts).flow.start, M.layout(opts).flow.stop)
    return ss._replace(a=ss.a.at[idx, idx].add(-ss.connected * resistance / ss.inertance))


def _inputs(ss: StateSpace, s, speed_mps=None):
    """(b, d): input columns (K, n_states, m), (K, n_out, m) at the complex frequencies s (K,). Per wheel
    (m = n_cyl) and the force, or with ``speed_mps`` the two road tracks (each line delayed) and the force."""
    sk = s[:, None, None]
    b = ss.b_wheel[None, ..., 0] + sk * ss.b_wheel[None, ..., 1]  # (K, n_states, n_cyl)
    d = ss.d_wheel[None, ..., 0] + sk * ss.d_wheel[None, ..., 1]
    if speed_mps is not None:
        n = ss.lag_m.shape[0]
        delay = jnp.exp(-s[:, None] * (ss.lag_m / speed_mps)[None, :])  # (K, n_cyl)
        track = jnp.asarray(np.equal.outer(np.arange(n) % 2, np.arange(2)), dtype=s.real.dtype)  # left, right
        b = jnp.einsum("knc,kc,ct->knt", b, delay, track)
        d = jnp.einsum("koc,kc,ct->kot", d, delay, track)
    k = s.shape[0]
    b = jnp.concatenate([b, jnp.broadcast_to(ss.b_force[None, :, None], (k,) + ss.b_force.shape + (1,))], axis=-1)
    d = jnp.concatenate([d, jnp.broadcast_to(ss.d_force[None, :, None], (k,) + ss.d_force.shape + (1,))], axis=-1)
    return b, d


def eliminated(lay: M.Layout) -> np.ndarray:
    """The state entries whose rows are one-state first-order lags of the rest (``x_p' = a_pp x_p + A_pq x_q``,
    a_pp the only entry of the eliminated block): positions (their rates), gas volumes (the line flows) and gas
    temperatures (relaxation and the flow's compression at rest). Eliminated per frequency,
    ``x_p = A_pq x_q / (s - a_pp)``, they leave a system half the size, which the solve costs the cube of
    (tests/test_linear.py checks the structure)."""
    n = lay.n_cylinders
    return np.concatenate([np.arange(3 + n), np.arange(lay.gas_volume.start, lay.gas_volume.stop),
                           np.arange(lay.temperature.start, lay.temperature.stop)])


def _layout_of(ss: StateSpace) -> M.Layout:
    """The state layout from the state's size: 6 + 5 n + G entries, or 6 + 7 n + G with links (G <= n), and the
    supply circuit's 3 G + 4 after them (``ss.supply``'s length)."""
    extra, n = ss.supply.shape[0], ss.lag_m.shape[0]
    size = ss.a.shape[0] - extra
    links = size > 6 + 6 * n
    return M.Layout(size - 6 - (7 if links else 5) * n, n, links, extra > 0)


def _response(ss: StateSpace, s, speed_mps=None, rows=None):
    """H (K, n_out, m) at the complex frequencies s: ``c (s I - a)^-1 b + d`` (``rows``: only those outputs),
    the first-order lags (:func:`eliminated`) solved per frequency in closed form."""
    b, d = _inputs(ss, s, speed_mps)
    c = ss.c if rows is None else ss.c[rows]
    d = d if rows is None else d[:, rows]
    n_states = ss.a.shape[0]
    p = eliminated(_layout_of(ss))
    r = np.setdiff1d(np.arange(n_states), p)
    a = ss.a
    lag = 1.0 / (s[:, None] - jnp.diagonal(a)[p][None, :])  # (K, P)
    a_rp, a_pr = a[np.ix_(r, p)], a[np.ix_(p, r)]
    system = (s[:, None, None] * jnp.eye(len(r), dtype=a.dtype) - a[np.ix_(r, r)]
              - jnp.einsum("ip,kp,pj->kij", a_rp, lag, a_pr))
    b_r = b[:, r] + jnp.einsum("ip,kp,kpm->kim", a_rp, lag, b[:, p])
    # One LAPACK solve per frequency, not one batched call: batched, jaxlib 0.10 fans it out over XLA:CPU's pool
    # and can stall it (docs/model.md, "Linear analysis").
    x = jax.lax.map(lambda sb: jnp.linalg.solve(*sb), (system, b_r))
    c_r = c[None, :, r] + jnp.einsum("op,kp,pj->koj", c[:, p], lag, a_pr)
    d = d + jnp.einsum("op,kp,kpm->kom", c[:, p], lag, b[:, p])
    return jnp.einsum("koj,kjm->kom", c_r, x) + d


def frequency_response(ss: StateSpace, f_hz: Annotated[Array, "(K,)"], speed_mps=None) -> Annotated[Array, "(K, n_out, m)"]:
    """Complex transfer functions from the inputs to every output (SI per SI) at frequencies f_hz: inputs
    each wheel's elevation (m = n_cyl + 1: the wheels in cylinder order, then the force), or with
    ``speed_mps`` the left and the right road track with each axle line's delay (m = 3: left, right, force)."""
    f = jnp.asarray(f_hz, dtype=ss.a.dtype)
    return _response(ss, 2j * jnp.pi * f, speed_mps)


@functools.partial(jax.tree_util.register_dataclass, data_fields=["gd_n0_m3", "speed_mps"],
                   meta_fields=["n_min_per_m", "n_max_per_m", "surface", "track_m", "bins", "span_m"])
@dataclasses.dataclass(frozen=True)
class RoadSpectrum:
    """An ISO 8608 road as a spectrum: roughness Gd(n0) (m^3) and speed (m/s) may be traced; the band (cycles/m),
    the tracks' coherence (independent, or the isotropic surface's at ``track_m``) and the base nodes of the
    quadrature (``bins``) are static."""

    gd_n0_m3: float
    speed_mps: float
    n_min_per_m: float = 0.011
    n_max_per_m: float = 2.83
    surface: bool = False
    track_m: float = 2.4
    bins: int = BINS
    span_m: float = 5.0  # the longest distance between axle lines: the delays' period in wavenumber is 1 / span

    def coarse(self) -> "RoadSpectrum":
        return dataclasses.replace(self, bins=min(self.bins, COARSE_BINS))

    def base_nodes(self) -> np.ndarray:
        """The quadrature's fixed wavenumbers (cycles/m): log-spaced over the band, its edges included (for a
        surface from n_min / 10: its line spectrum has power below n_min)."""
        low = self.n_min_per_m / 10 if self.surface else self.n_min_per_m
        # the delays between lines make the integrand oscillate with period 1 / span_m in n: a uniform part
        # resolves that where the log spacing is coarser
        uniform = int(math.ceil(NODES_PER_DELAY * self.span_m * self.n_max_per_m)) if self.bins > COARSE_BINS else 0
        n = np.concatenate([np.geomspace(low, self.n_max_per_m, self.bins),
                            np.linspace(self.n_min_per_m, self.n_max_per_m, max(uniform, 2))])
        return np.unique(n)

    def density(self, n):
        """(one-sided line spectrum of a track, m^3, and the left/right coherence) at wavenumbers n (cycles/m)."""
        n1, n2 = self.n_min_per_m, self.n_max_per_m
        if not self.surface:
            inside = (n >= n1 * (1 - 1e-12)) & (n <= n2 * (1 + 1e-12))
            return self.gd_n0_m3 * jnp.where(inside, R.N0_PER_M**2 / n**2, 0.0), jnp.zeros_like(n)
        table_n, table_g, table_rho = R.band_density(n1, n2, self.track_m)
        ln = jnp.log(n)
        return (self.gd_n0_m3 * jnp.interp(ln, np.log(table_n), table_g, right=0.0),
                jnp.interp(ln, np.log(table_n), table_rho, right=0.0))


def eigen_kinds(lam, a):
    """(zero, oscillatory) masks of the eigenvalues ``lam`` of ``a`` (NumPy or JAX arrays): zero within
    :data:`ZERO_RTOL` ``||a||_1`` (a conserved quantity, never a mode with a frequency), oscillatory where the
    imaginary part is above :data:`REAL_RTOL` ``|lambda|`` plus that tolerance (a repeated real eigenvalue that
    rounding split into a pair is real), one rule on every machine (docs/model.md, "Linear analysis")."""
    xp = jnp if isinstance(lam, jax.Array) or isinstance(a, jax.Array) else np
    tol = ZERO_RTOL * xp.max(xp.sum(xp.abs(a), axis=-2), axis=-1)[..., None]
    magnitude = xp.abs(lam)
    zero = magnitude <= tol
    oscillatory = ~zero & (xp.imag(lam) > REAL_RTOL * magnitude + tol)
    return zero, oscillatory


def nodes(ss: StateSpace, spectrum: RoadSpectrum):
    """(n, weight), sorted: the quadrature's wavenumbers (cycles/m) and trapezoid weights in ln n (so that
    ``sum(weight * g(n))`` integrates g dn), the base nodes plus :data:`MODE_NODES` around each of the
    :data:`PEAKS` lowest oscillatory modes, spaced by their half-power width (a lightly damped mode, zeta of
    0.4 %, is narrower than the base spacing). The nodes move with the eigenvalues, and derivatives follow
    them (an eigenvalue's derivative is finite where eigenvalues repeat, as in a symmetric layout), so a
    gradient is that of the computed estimate (tests/test_linear.py: central differences to 1e-8)."""
    lam = jnp.linalg.eigvals(ss.a)
    freq = jnp.abs(lam) / (2 * jnp.pi)
    _, oscillatory = eigen_kinds(lam, ss.a)
    k = min(PEAKS, lam.shape[0])
    order = jnp.argsort(jnp.where(oscillatory, freq, jnp.inf))[:k]
    f0, zeta = freq[order], jnp.clip(-jnp.real(lam[order]) / jnp.maximum(jnp.abs(lam[order]), 1e-300), 1e-5, 0.5)
    ok = oscillatory[order]
    base = spectrum.base_nodes()
    # f0 (1 + zeta tan(theta)), theta uniform: uniform in the Lorentzian's own measure, out to +-8 half-widths
    count = MODE_NODES if spectrum.bins > COARSE_BINS else COARSE_MODE_NODES
    offsets = np.tan(np.linspace(-MODE_SPREAD, MODE_SPREAD, count))
    extra = f0[:, None] * jnp.maximum(1.0 + zeta[:, None] * offsets[None, :], 0.5) / spectrum.speed_mps
    extra = jnp.where(ok[:, None], jnp.clip(extra, base[0], base[-1]), base[-1]).ravel()
    n = jnp.sort(jnp.concatenate([jnp.asarray(base), extra]))
    ln = jnp.log(n)
    gaps = jnp.diff(ln)
    weight = 0.5 * (jnp.concatenate([gaps, jnp.zeros(1)]) + jnp.concatenate([jnp.zeros(1), gaps])) * n
    if spectrum.surface:  # the strip [0, n_low] below the first node, at the first node's value
        weight = weight.at[0].add(base[0])
    return n, weight


def spectra(ss: StateSpace, spectrum: RoadSpectrum, rows=None):
    """(f_hz, S) with S (K, n_out): each output's power (SI^2) carried by each quadrature node, from both tracks
    (``sum(S, axis=0)`` is the variance)."""
    n, weight = nodes(ss, spectrum)
    g, rho = spectrum.density(n)
    f = spectrum.speed_mps * n
    h = _response(ss, 2j * jnp.pi * f, spectrum.speed_mps, rows)
    left, right = h[..., 0], h[..., 1]
    mix = jnp.abs(left) ** 2 + jnp.abs(right) ** 2 + 2.0 * rho[:, None] * jnp.real(left * jnp.conj(right))
    return f, (weight * g)[:, None] * mix


def equivalent_resistance(ss: StateSpace, spectrum: RoadSpectrum, opts: Options,
                          iterations: int = ITERATIONS) -> Annotated[Array, "(n_cyl,)"]:
    """Each orifice's equivalent linear resistance ``sqrt(8/pi) k sigma_Q`` (Pa s/m^3) at the RMS flow sigma_Q
    that the road spectrum gives with those resistances: a fixed point, found on the coarse bins by a secant
    step per branch in log space (sigma_Q falls about as a power of R_eq), from half the log-mean of the
    laminar start and its image."""
    coarse = spectrum.coarse()
    rows = np.arange(outputs(opts.n_cylinders)["flow_m3ps"].start, outputs(opts.n_cylinders)["flow_m3ps"].stop)
    floor = _R_FLOOR * ss.laminar

    def image(log_r):  # log of the resistance that the flow at log_r asks for
        _, s = spectra(with_resistance(ss, jnp.exp(log_r), opts), coarse, rows)
        sigma = jnp.sqrt(jnp.sum(s, axis=0))
        return jnp.log(math.sqrt(8.0 / math.pi) * ss.orifice * sigma * ss.connected + floor)

    def secant(_, carry):
        u0, g0, u1 = carry
        g1 = image(u1)
        du = u1 - u0
        moved = jnp.abs(du) > 1e-12
        slope = jnp.where(moved, jnp.clip((g1 - g0) / jnp.where(moved, du, 1.0), -5.0, 0.5), -0.5)
        return u1, g1, (g1 - slope * u1) / (1.0 - slope)

    u0 = jnp.log(ss.laminar)
    g0 = image(u0)
    # a loop, not unrolled: one compiled body (the estimate's compile time is mostly these solves)
    _, _, u = jax.lax.fori_loop(0, iterations - 1, secant, (u0, g0, 0.5 * (u0 + g0)))
    return jnp.exp(u)


def expected_max(var_window, m2, window_s, bandwidth=1.0):
    """Expected maximum over ``window_s`` of a stationary Gaussian process about its window mean, from its
    window variance, the variance of its rate m2 and its spectral bandwidth q (module docstring): Davenport's
    peak factor with Der Kiureghian's effective crossing rate, which counts the clumped crossings of a
    narrow-band process (q < 0.69) once."""
    sigma = jnp.sqrt(var_window)
    nu0 = jnp.sqrt(m2 / jnp.maximum(var_window, 1e-300)) / (2.0 * jnp.pi)
    q = jnp.clip(bandwidth, 1e-6, 1.0)
    clumping = jnp.where(q < 0.69, 1.63 * q**0.45 - 0.38, 1.0)
    x = jnp.sqrt(2.0 * jnp.log(jnp.maximum(nu0 * window_s * clumping, MIN_CROSSINGS)))
    return sigma * (x + EULER_GAMMA / x)


class Statistics(NamedTuple):
    """The road spectrum's statistics of every output (SI; per output entry, :func:`outputs`)."""

    rms: Annotated[Array, "(n_out,)"]  # about the mean, whole band
    rms_window: Annotated[Array, "(n_out,)"]  # about the mean of a window of the metrics' length
    rate_rms: Annotated[Array, "(n_out,)"]  # of the time derivative
    bandwidth: Annotated[Array, "(n_out,)"]  # q = sqrt(1 - m1^2 / (m0 m2)) of the window spectrum: 0 narrow, 1 wide
    band: Annotated[Array, "(n_out,)"]  # expected max - min over the metrics' window
    wk_rms_accel_mps2: Annotated[Array, "()"]  # ISO 2631-1 Wk-weighted RMS of the platform's vertical acceleration
    resistance: Annotated[Array, "(n_cyl,)"]  # the orifices' equivalent resistance, Pa s/m^3


def road_statistics(params: Annotated[Params, "()"], opts: Options, spectrum: RoadSpectrum,
                    window_s=None) -> Statistics:
    """RMS and expected band of every output on the road spectrum, the orifices statistically linearised.
    ``window_s``: the band's window (default the metrics' window, ``opts.duration_s - opts.metrics_from_s``)."""
    return _statistics(state_space(params, opts), opts, spectrum, window_s)


def _statistics(ss: StateSpace, opts: Options, spectrum: RoadSpectrum, window_s=None) -> Statistics:
    window = opts.duration_s - opts.metrics_from_s if window_s is None else window_s
    r_eq = equivalent_resistance(ss, spectrum, opts)
    f, s = spectra(with_resistance(ss, r_eq, opts), spectrum)
    keep = 1.0 - jnp.sinc(f * window) ** 2  # the part of each bin's power seen about a window's mean
    var, var_w = jnp.sum(s, axis=0), jnp.sum(s * keep[:, None], axis=0)
    w = 2.0 * jnp.pi * f
    m1, m2 = jnp.sum(s * (keep * w)[:, None], axis=0), jnp.sum(s * (w**2)[:, None], axis=0)
    q = jnp.sqrt(jnp.maximum(1.0 - m1**2 / jnp.maximum(var_w * m2, 1e-300), 0.0))
    accel = outputs(opts.n_cylinders)["accel_mps2"].start
    wk = jnp.sqrt(jnp.sum(s[:, accel] * keep * MT.wk_gain_squared(f)))
    return Statistics(jnp.sqrt(var), jnp.sqrt(var_w), jnp.sqrt(m2), q, 2.0 * expected_max(var_w, m2, window, q), wk,
                      r_eq)


def _expm(m, squarings: int = 24, terms: int = 12):
    """exp(m) by scaling and squaring a Taylor series, matrix products only, a fixed number of each (so that
    reverse mode runs through it): exact to rounding for ||m|| up to about 2^24 / 10. jax.scipy.linalg.expm
    factorises (LAPACK) alongside the spectra's solves, which XLA:CPU may run concurrently; a batch of 32
    estimates then stalled, the process idle, in every run tried."""
    a = m / 2.0**squarings
    eye = jnp.eye(m.shape[-1], dtype=m.dtype)
    term, total = eye, eye
    for k in range(1, terms + 1):
        term = term @ a / k
        total = total + term
    for _ in range(squarings):
        total = total @ total
    return total


def pulse_response(ss: StateSpace, params: Annotated[Params, "()"], window_s: float = MT.IMPACT_WINDOW_S,
                   dt_s: float = PULSE_DT_S) -> Annotated[Array, "(n_pulse, n_out)"]:
    """The outputs' deviation (SI) every dt_s over ``window_s`` from the impact's start, the road flat: the
    linear model's exact response to the pulse held constant over each step at its mid-step value."""
    n = ss.a.shape[0]
    aug = jnp.zeros((n + 1, n + 1), ss.a.dtype).at[:n, :n].set(ss.a).at[:n, n].set(ss.b_force)
    step = _expm(aug * dt_s)
    phi, gamma = step[:n, :n], step[:n, n]
    imp = params.impact
    k = np.arange(int(round(window_s / dt_s)))
    force = V.impact_force(imp.time_s + (k + 0.5) * dt_s, imp)

    def advance(y, fk):
        y = phi @ y + gamma * fk
        return y, y

    _, ys = jax.lax.scan(advance, jnp.zeros(n, ss.a.dtype), force)
    return ys @ ss.c.T + force[:, None] * ss.d_force[None, :]


def estimate(params: Annotated[Params, "()"], opts: Options, spectrum: RoadSpectrum) -> dict:
    """The metrics of ``simulate`` estimated from the road spectrum (:func:`analysis`, its metrics)."""
    return analysis(params, opts, spectrum)[1]


def analysis(params: Annotated[Params, "()"], opts: Options, spectrum: RoadSpectrum) -> tuple:
    """(:class:`Statistics`, metrics): the road spectrum's statistics and, from them, the metrics of ``simulate`` (:class:`diffsusp.shapes.Metrics`, the same keys and units), estimated from
    the road spectrum and the linear model with no time stepping (docs/model.md, "Linear analysis"):

    - bands (pressure, height, travel): the expected band of the road response over the metrics' window;
      where the impact falls in it, each side is the larger of the road's expected extreme and the linear
      pulse response's;
    - impact pressure: the pulse response's peak plus the road's expected maximum over the 1 s window;
    - peak / minimum pressure, strokes, oil: static value +- the larger of the road's expected extreme over
      the run and the pulse response's; the peak throttle flow likewise, about zero;
    - empty time and lift-off time: the run's duration times the Gaussian probability of being below the
      metrics' thresholds;
    - Wk-weighted RMS acceleration and dynamic tyre load: the road response's RMS (the impact left out);
    - and, beyond simulate's keys, ``pressure_rms_bar``: each cylinder's pressure RMS about a window's mean.
    Only the road's random part and the pulse are linear; the orifice is statistically linearised; lift-off,
    the diaphragm's stops and the linkage's geometry at large strokes are not in it.
    """
    n = opts.n_cylinders
    blocks = outputs(n)
    ss = state_space(params, opts)
    st = _statistics(ss, opts, spectrum)
    pulse = pulse_response(with_resistance(ss, st.resistance, opts), params)
    imp = params.impact
    in_window = ((imp.time_s >= opts.metrics_from_s) & (imp.time_s < opts.duration_s)) * (imp.force_N != 0)
    window = opts.duration_s - opts.metrics_from_s
    var_w, m2 = st.rms_window**2, st.rate_rms**2
    e_window = expected_max(var_w, m2, window, st.bandwidth)
    e_run = expected_max(st.rms**2, m2, opts.duration_s, st.bandwidth)
    e_impact = expected_max(var_w, m2, MT.IMPACT_WINDOW_S, st.bandwidth)
    up, down = jnp.max(pulse, axis=0) * in_window, -jnp.min(pulse, axis=0) * in_window
    band = jnp.maximum(e_window, up) + jnp.maximum(e_window, down)
    hi, lo = jnp.maximum(e_run, up), jnp.maximum(e_run, down)

    def part(name, v):
        return v[blocks[name]]

    p0 = part("pressure_Pa", ss.static)
    oil0 = part("oil_m3", ss.static)
    tyre0 = part("tyre_force_N", ss.static)
    v0 = M.cylinder_accumulator(params.accumulator, opts).volume_m3 * jnp.ones(n)
    below = lambda level, mean, sd: jax.scipy.stats.norm.cdf((level - mean) / jnp.maximum(sd, 1e-300))  # noqa: E731
    oil_sd, tyre_sd = part("oil_m3", st.rms), part("tyre_force_N", st.rms)
    connected = ss.connected
    metrics = {
        "static_pressure_bar": p0 / BAR,
        "pressure_band_bar": part("pressure_Pa", band) / BAR,
        "impact_pressure_bar": (part("pressure_Pa", up) + part("pressure_Pa", e_impact)) * (imp.force_N != 0) / BAR,
        "min_pressure_bar": (p0 - part("pressure_Pa", lo)) / BAR,
        "peak_pressure_bar": (p0 + part("pressure_Pa", hi)) / BAR,
        "height_change_mm": part("heave_m", band)[0] / MM,
        "wk_rms_accel_mps2": st.wk_rms_accel_mps2,
        "dynamic_tyre_load": tyre_sd / tyre0,
        "suspension_travel_mm": part("stroke_m", band) / MM,
        "empty_time_s": opts.duration_s * connected * below(MT.EMPTY_FRACTION * v0, oil0, oil_sd),
        "min_accumulator_oil_L": (oil0 - connected * part("oil_m3", lo)) / LITRE,
        "max_accumulator_oil_L": (oil0 + connected * part("oil_m3", hi)) / LITRE,
        "min_stroke_mm": -part("stroke_m", lo) / MM,
        "max_stroke_mm": part("stroke_m", hi) / MM,
        "lift_off_time_s": opts.duration_s * below(MT.LIFT_OFF_FRACTION * tyre0, tyre0, tyre_sd),
        # the flow is zero at rest: its peak is the larger extreme of either sign
        "peak_accumulator_flow_L_per_min": connected * jnp.maximum(part("flow_m3ps", hi), part("flow_m3ps", lo))
        / (LITRE / 60.0),
        "pressure_rms_bar": part("pressure_Pa", st.rms_window) / BAR,  # beyond the Metrics keys
    }
    return st, metrics


def spectrum_of(road_class_gd_m3, speed_mps, n_min_per_m=0.011, n_max_per_m=2.83, surface=False, track_m=2.4,
                bins: int = BINS, span_m: float = 5.0) -> RoadSpectrum:
    """A :class:`RoadSpectrum` (Gd(n0) in m^3, speed in m/s, band in cycles/m, span: first to last axle line, m)."""
    return RoadSpectrum(road_class_gd_m3, speed_mps, float(n_min_per_m), float(n_max_per_m), bool(surface),
                        float(track_m), int(bins), float(span_m))


# ------------------------------------------------------------------------------------------- modes (NumPy)
class Mode(NamedTuple):
    name: str
    frequency_hz: float  # undamped natural frequency |lambda| / 2 pi
    damping_ratio: float  # -Re(lambda) / |lambda|
    eigenvalue: complex  # 1/s
    shares: dict  # {part: share of the mode's kinetic energy} (oscillatory) or of its scaled state (first order)

    @property
    def oscillatory(self) -> bool:
        """Whether the mode oscillates (one of a conjugate pair); a zero or real eigenvalue's mode does not."""
        return self.eigenvalue.imag > 0


def _energy_weights(params: Params, opts: Options) -> np.ndarray:
    """Kinetic-energy weight of every state's rate (kg, kg m^2, or the line's inertance for a flow); 0 for the
    entries without one."""
    lay = M.layout(opts)
    veh = params.vehicle
    st = M.statics_compiled(params, opts)  # outside a trace (floats below): one program, not one per operation
    n = lay.n_cylinders
    w = np.zeros(lay.size)
    w[3 + n:6 + n] = [float(veh.sprung_mass_kg), float(veh.roll_inertia_kgm2), float(veh.pitch_inertia_kgm2)]
    w[lay.wheel_rates] = np.broadcast_to(np.asarray(veh.unsprung_mass_kg, dtype=float), (n,))
    w[lay.flow] = np.broadcast_to(np.asarray(H.line_inertance(st.accumulator, params.oil), dtype=float), (n,))
    if lay.links:
        w[lay.link_flow] = float(H.line_inertance(params.link, params.oil))
    return w


def _parts(opts: Options) -> list:
    """(part name, state indices) of the mode shapes' parts."""
    lay = M.layout(opts)
    n = lay.n_cylinders
    labels = cylinder_labels(n // 2)
    parts = [("heave", [0, 3 + n]), ("roll", [1, 4 + n]), ("pitch", [2, 5 + n])]
    parts += [(f"wheel {c}", [3 + i, 6 + n + i]) for i, c in enumerate(labels)]
    parts += [(f"line {c}", [lay.flow.start + i]) for i, c in enumerate(labels)]
    if lay.links:
        parts += [(f"link {c}", [lay.link_flow.start + i, lay.cylinder_pressure.start + i]) for i, c in enumerate(labels)]
    parts += [(f"node {g + 1}", [lay.pressure.start + g]) for g in range(lay.n_groups)]
    parts += [(f"gas {c}", [lay.gas_volume.start + i, lay.temperature.start + i]) for i, c in enumerate(labels)]
    return parts


def _name(shares: dict, vec_by_part: dict) -> str:
    """A mode's name from its dominant parts: platform motion, wheel hop, accumulator line, link, gas."""
    kinds = {}
    for part, share in shares.items():
        kind = part.split()[0]
        kinds[kind] = kinds.get(kind, 0.0) + share
    platform = {k: kinds.get(k, 0.0) for k in ("heave", "roll", "pitch")}
    groups = {"platform": sum(platform.values()), "wheel": kinds.get("wheel", 0.0), "line": kinds.get("line", 0.0),
              "link": kinds.get("link", 0.0), "gas": kinds.get("gas", 0.0), "node": kinds.get("node", 0.0)}
    top = max(groups, key=groups.get)
    if top == "platform":
        order = sorted(platform, key=platform.get, reverse=True)
        name = order[0]
        if platform[order[1]] > 0.25 * groups["platform"]:
            name += f"-{order[1]}"
        return name
    members = [p for p in vec_by_part if p in shares and p.split()[0] == top]
    largest = max(shares[p] for p in members)
    # in the layout's order, not by share: a symmetric pair's equal shares differ by rounding only
    big = [p for p in members if shares[p] >= 0.2 * largest]
    what = {"wheel": "wheel hop", "line": "accumulator line", "link": "link", "gas": "gas", "node": "node"}[top]
    labels = [p.split()[1] for p in big]
    name = f"{what} {', '.join(labels)}"
    if len(big) == 2 and top in ("wheel", "line", "link"):
        a, b = vec_by_part[big[0]], vec_by_part[big[1]]
        name += " (in phase)" if np.real(a * np.conj(b)) > 0 else " (anti-phase)"
    return name


def modes(params: Annotated[Params, "()"], opts: Options, a=None) -> list:
    """The modes of the model linearised at rest (``a``: its :func:`state_space` matrix, if at hand): oscillatory
    ones (one per conjugate pair), first-order ones and neutral ones (a zero eigenvalue, returned as exactly 0:
    :func:`eigen_kinds`), sorted by frequency, each named by its dominant parts
    (shares of the kinetic energy ``sum w |lambda v|^2`` over masses, inertias and line inertances for an
    oscillatory mode; of the scaled state's |v|^2 for a first-order one)."""
    a = np.asarray(state_space(params, opts).a if a is None else a, dtype=float)
    lam, vec = np.linalg.eig(a)
    lay = M.layout(opts)
    scale = M._scale_entries(lay)
    weights = _energy_weights(params, opts)
    parts = _parts(opts)
    zero, oscillatory = eigen_kinds(lam, a)
    _, conjugate = eigen_kinds(np.conj(lam), a)
    found = []
    for k in range(len(lam)):
        if zero[k]:
            lk = 0j  # a conserved quantity: no frequency, whatever rounding gave it
        elif oscillatory[k]:
            lk = complex(lam[k])
        elif conjugate[k]:
            continue  # the conjugate of a listed mode
        else:
            lk = complex(lam[k].real, 0.0)  # a real eigenvalue with a rounding's imaginary part
        v = vec[:, k]
        si = v * scale
        if oscillatory[k]:
            energy = weights * np.abs(si) ** 2
            # a displacement entry's energy is its rate's (lambda times it) for the parts weighted by velocity
        else:
            energy = np.abs(v) ** 2
        total = energy.sum() or 1.0
        shares = {p: float(energy[idx].sum() / total) for p, idx in parts}
        if oscillatory[k] and sum(shares.values()) < 1e-6:  # no kinetic part (a pure hydraulic oscillation)
            energy = np.abs(v) ** 2
            shares = {p: float(energy[idx].sum() / energy.sum()) for p, idx in parts}
        shares = {p: s for p, s in shares.items() if s >= 1e-3}
        by_part = {p: v[idx[-1] if p.split()[0] in ("heave", "roll", "pitch", "wheel") else idx[0]] for p, idx in parts}
        magnitude = abs(lk)
        if zero[k]:
            name = f"neutral: {_name(shares, by_part)}"  # rest states along this shape (something is conserved)
        elif oscillatory[k]:
            name = _name(shares, by_part)
        else:
            name = f"first order: {_name(shares, by_part)}"
        found.append(Mode(name, magnitude / (2 * np.pi), float(-lk.real / magnitude) if magnitude > 0 else 1.0,
                          complex(lk), dict(sorted(shares.items(), key=lambda kv: -kv[1]))))
    return sorted(found, key=lambda m: (m.frequency_hz, m.name))
