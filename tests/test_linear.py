"""The linear analysis (``diffsusp.linear``) against things computed without it: closed-form modes, a dense
solve, the road bins' closed-form variance, the time-domain simulation, the fixed point's own equation, a finer
quadrature, finite differences and a Monte Carlo of a Gaussian process.

The closed forms are assembled from docs/model.md (sections 3-5 and 9) and the parameters; the model code they read
is only the linkage's lever ratio r(u) = L1/L2 (``kinematics.stroke_and_ratio``, dr/du by ``jax.grad``), the
lever arms about the centre of gravity (``vehicle.lever_arms``) and the static loads (``model.statics``).
"""

import dataclasses
import functools
import json
import math
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.setup import config as C
from diffsusp.setup import build
from diffsusp.core import kinematics, road
from diffsusp.studies.paper import study as paper
from diffsusp.core import linear as L
from diffsusp.core import model as M
from diffsusp.core import vehicle as V
from diffsusp.core.params import Options
from diffsusp.core.params import replace as _replace
from diffsusp.units import GRAVITY, KMH, P_ATM

SIX_LINES = str(pathlib.Path(__file__).resolve().parent.parent / "configs" / "module_6_lines.toml")
VEHICLES = ("default", "6-line")
SPEED_MPS = 10.0 * KMH

_state_space = jax.jit(L.state_space, static_argnums=1)
_frequency_response = jax.jit(L.frequency_response)


def replace(params, **changes):
    """``params.replace`` with float64 array values (a Python float is a weakly typed leaf: another compile)."""
    return _replace(params, **{k: jnp.asarray(v, dtype=float) for k, v in changes.items()})


@functools.lru_cache(maxsize=None)
def vehicle(name, links=False):
    """(params, opts, cfg) of the default vehicle or the 6-line config, with links of 1 m or none."""
    cfg = C.load_config(SIX_LINES if name == "6-line" else None,
                        ["hydraulics.link_length_m=1.0"] if links else [])
    return build.to_params(cfg), build.to_options(cfg, dt_s=1e-3), cfg


@functools.lru_cache(maxsize=None)
def state_space(name, links=False, connected=1.0, tau_s=None):
    """(params, opts, ``linear.state_space``) of :func:`vehicle` with the valves and the gas's thermal time
    constant (s) set, computed once per process."""
    params, opts, _ = vehicle(name, links)
    params = replace(params, accumulator__connected=connected)
    if tau_s is not None:
        params = replace(params, accumulator__thermal_time_constant_s=tau_s)
    return params, opts, _state_space(params, opts)


# ------------------------------------------------------------------------------------- 1. modes, closed forms
def mechanical_eigenvalues(params, opts):
    """Eigenvalues (1/s) of the mechanical model with the accumulators isolated, assembled from docs/model.md.

    q = (Z, theta_x, theta_y, z_1..z_n); u_i = z_i - (Z + a_i theta_x + b_i theta_y) compresses suspension i
    (stroke x = -r u, r = L1/L2), whose force on wheel (down) and platform (up) is G_i = p_g A r(u_i) + c_s u_i'.
    The valves closed, group g's node is an oil spring: p_g = p_g0 + K_eff / V_g sum_{i in g} A r u_i with
    V_g = n_g (V_dead + A x0). Linearised, dG = Ks u + c_s u' with Ks = p A dr/du on the diagonal (the geometric
    stiffness) plus A^2 r^2 K_eff / V_g between the cylinders of a group. With T (n x 3) the rows (1, a_i, b_i):
    M q'' + C q' + K q = 0, K = [[T' Ks T, -T' Ks], [-Ks T, k_t I + Ks]] less M g h on the roll and pitch diagonal
    (the weight h = cg_z_m above the ground, docs/model.md section 10), C the same with c_s for Ks and c_t on the
    wheels; returned as the eigenvalues of its state-space form."""
    veh, cyl, oil = params.vehicle, params.cylinder, params.oil
    n = opts.n_cylinders
    area = math.pi * float(cyl.bore_m) ** 2 / 4.0

    def ratio(u):
        return kinematics.stroke_and_ratio(u, params.linkage)[1]

    r, dr = float(ratio(0.0)), float(jax.grad(ratio)(0.0))
    arms = V.lever_arms(veh)
    load = np.asarray(M.statics(params, opts).load, dtype=float)
    pressure = load / (area * r)
    v_cyl = float(cyl.dead_volume_m3) + area * float(cyl.oil_column_m)
    ks = np.diag(pressure * area * dr)
    for g in opts.groups:
        idx = np.asarray(g)
        ks[np.ix_(idx, idx)] += float(oil.bulk_modulus_Pa) / (len(g) * v_cyl) * (area * r) ** 2
    T = np.stack([np.ones(n), np.asarray(arms.a, dtype=float), np.asarray(arms.b, dtype=float)], axis=1)
    kt, ct, cs = (float(veh.tyre_stiffness_N_per_m), float(veh.tyre_damping_Ns_per_m),
                  float(veh.seal_damping_Ns_per_m))
    stiffness = np.block([[T.T @ ks @ T, -T.T @ ks], [-ks @ T, kt * np.eye(n) + ks]])
    tilt = float(veh.sprung_mass_kg) * GRAVITY * float(veh.cg_z_m)  # the tilted weight's moment per radian
    stiffness[1, 1] -= tilt
    stiffness[2, 2] -= tilt
    damping = np.block([[cs * T.T @ T, -cs * T.T], [-cs * T, (ct + cs) * np.eye(n)]])
    mass = np.array([float(veh.sprung_mass_kg), float(veh.roll_inertia_kgm2), float(veh.pitch_inertia_kgm2)]
                    + [float(veh.unsprung_mass_kg)] * n)
    dof = 3 + n
    a = np.block([[np.zeros((dof, dof)), np.eye(dof)],
                  [-stiffness / mass[:, None], -damping / mass[:, None]]])
    return np.linalg.eigvals(a)


@pytest.mark.parametrize("name", VEHICLES)
def test_isolated_modes_match_the_mechanical_closed_form(name):
    """1a. Accumulators isolated: every oscillatory eigenvalue of the closed form (3 + n of them) matches the
    nearest eigenvalue of ``state_space(...).a`` to 1e-6 relative (measured 4e-8: the tyre's smooth max(0, F)
    has slope 1 - 8e-8 at the static load), and the model has no other oscillatory modes. The model's zero
    eigenvalues (conserved oil and gas) come out of LAPACK as real numbers of 1e-15 on some CPUs and as pairs
    like -3e-15 +- 5e-15j on others: this test's own filter counts an eigenvalue as oscillatory only above
    1e-8 ||a||_1 (the smallest real rate, 0.24/s, is 1e5 times that)."""
    params, opts, ss = state_space(name, connected=0.0)
    want = mechanical_eigenvalues(params, opts)
    want = want[want.imag > 0]
    a = np.asarray(ss.a)
    got = np.linalg.eigvals(a)
    oscillatory = got[(got.imag > 1e-6 * np.abs(got)) & (np.abs(got) > 1e-8 * np.linalg.norm(a, 1))]
    nearest = np.array([got[np.argmin(np.abs(got - w))] for w in want])
    rel = np.abs(nearest - want) / np.abs(want)
    print(name, "worst relative difference", rel.max(), "of", want.size)
    assert want.size == 3 + opts.n_cylinders
    assert oscillatory.size == want.size
    np.testing.assert_array_less(rel, 1e-6)


def test_anti_phase_accumulator_line_mode():
    """1b. The front group FL+FR, accumulators connected: oil swinging between the two accumulators with the node
    pressure constant, ``I lambda^2 + R lambda + 1 / C_g = 0``, C_g = V_g / (gamma p_abs) (adiabatic gas at
    V_g = V0 p0_abs / p_abs). Against the mode of that name: 0.5 % in frequency and 2 % in damping at the
    default tau = 3 s, and 1e-6 with tau = 1e12 s (adiabatic: the closed form is then exact). The gas's heat
    exchange shifts the frequency by 7e-6 and the damping ratio by +0.9 % (measured)."""
    params, opts, _ = vehicle("default")
    acc, oil = params.accumulator, params.oil
    inertance = float(oil.density_kg_m3) * float(acc.line_length_m) / (math.pi * float(acc.line_bore_m) ** 2 / 4)
    resistance = 128 * float(oil.viscosity_Pa_s) * float(acc.line_length_m) / (math.pi * float(acc.line_bore_m) ** 4)
    front = opts.groups[0]
    assert front == (0, 1)
    area = math.pi * float(params.cylinder.bore_m) ** 2 / 4
    ratio = float(kinematics.stroke_and_ratio(0.0, params.linkage)[1])
    p_abs = float(M.statics(params, opts).load[0]) / (area * ratio) + P_ATM
    v_gas = float(acc.volume_m3) * (float(acc.precharge_Pa) + P_ATM) / p_abs
    compliance = v_gas / (float(acc.gamma) * p_abs)
    lam = np.roots([inertance, resistance, 1.0 / compliance])
    lam = lam[lam.imag > 0][0]
    f_want, zeta_want = abs(lam) / (2 * math.pi), -lam.real / abs(lam)

    def named(tau_s):
        p, o, ss = state_space("default", tau_s=tau_s)
        found = [m for m in L.modes(p, o, ss.a)
                 if m.name in ("accumulator line FL, FR (anti-phase)", "accumulator line FR, FL (anti-phase)")]
        assert len(found) == 1, [m.name for m in L.modes(p, o, ss.a)]
        return found[0]

    mode, adiabatic = named(None), named(1e12)
    print("closed form", f_want, zeta_want, "model", mode.frequency_hz, mode.damping_ratio,
          "adiabatic model", adiabatic.frequency_hz, adiabatic.damping_ratio,
          "heat exchange", mode.frequency_hz / adiabatic.frequency_hz - 1,
          mode.damping_ratio / adiabatic.damping_ratio - 1)
    assert mode.frequency_hz == pytest.approx(f_want, rel=5e-3)
    assert mode.damping_ratio == pytest.approx(zeta_want, rel=2e-2)
    assert adiabatic.frequency_hz == pytest.approx(f_want, rel=1e-6)
    assert adiabatic.damping_ratio == pytest.approx(zeta_want, rel=1e-6)


@pytest.mark.parametrize("connected", [1.0, 0.0], ids=["connected", "isolated"])
@pytest.mark.parametrize("name", VEHICLES)
def test_platform_modes_are_named_as_the_papers(name, connected):
    """1c. The lowest three oscillatory modes are heave, roll and pitch in some order, and
    ``paper.modes`` (its own eigen-decomposition and naming rule) gives each the same motion at the same
    frequency (1e-9 relative). A zero eigenvalue is never among them, on any CPU (``linear.modes`` returns it
    as exactly 0)."""
    params, opts, ss = state_space(name, connected=connected)
    ours = [m for m in L.modes(params, opts, ss.a) if m.eigenvalue.imag > 1e-9 * abs(m.eigenvalue)][:3]
    print(name, connected, [(m.name, m.frequency_hz) for m in ours])
    assert sorted(m.name for m in ours) == ["heave", "pitch", "roll"]
    theirs = paper.modes(params, opts, connected=bool(connected))
    for m in ours:
        other = min(theirs, key=lambda t: abs(t["natural_frequency_hz"] - m.frequency_hz))
        assert other["natural_frequency_hz"] == pytest.approx(m.frequency_hz, rel=1e-9)
        assert other["motion"] == m.name


@pytest.mark.parametrize("name", VEHICLES)
def test_real_eigenvalues_are_named_first_order(name):
    """1c. A mode whose eigenvalue is real to rounding (|Im| < 1e-9 |lambda|: the 6-line vehicle's twelve gas
    relaxations share one rate, and LAPACK splits some of them into pairs with Im ~ 1e-14) is named as a
    first-order (or neutral) mode, not as an oscillation."""
    params, opts, ss = state_space(name)
    wrong = [(m.name, m.eigenvalue) for m in L.modes(params, opts, ss.a)
             if abs(m.eigenvalue.imag) < 1e-9 * abs(m.eigenvalue)
             and not m.name.startswith(("first order", "neutral"))]
    assert wrong == []


def with_zero_block(a, block):
    """``a`` with its null space's action replaced by the small real matrix ``block`` (k x k, k the nullity):
    ``a + N block M^T`` with N the right null space and M^T the left one scaled so that M^T N = I. The other
    eigenvalues stay (their eigenvectors are orthogonal to M), and the zeros become ``block``'s eigenvalues:
    what another CPU's LAPACK may return for them, built on purpose."""
    u, sv, vt = np.linalg.svd(a)
    k = block.shape[0]
    assert sv[-k] < 1e-10 * sv[0] < sv[-k - 1], "the block's size is the nullity"
    right, left = vt[-k:].T, u[:, -k:].T
    return a + right @ block @ np.linalg.solve(left @ right, left)


@pytest.mark.parametrize("name", VEHICLES)
@pytest.mark.parametrize("connected", [1.0, 0.0], ids=["connected", "isolated"])
def test_zero_eigenvalues_as_a_tiny_complex_pair_are_neutral(name, connected):
    """1c. The model's zero eigenvalues (conserved quantities) perturbed on purpose into a complex pair of
    1e-11 ||a|| (within the zero tolerance), and where there are four or more a second one of 1e-15, as LAPACK
    returns them on some CPUs:
    ``linear.modes`` lists them as neutral with frequency 0 and the same oscillatory modes as before (their
    frequencies to 1e-9; the names of repeated eigenvalues' modes are not compared, their eigenvectors being
    any combination), and the quadrature's mode nodes (``linear.nodes``) are the same nodes."""
    params, opts, ss = state_space(name, connected=connected)
    a = np.asarray(ss.a)
    nullity = int(np.sum(np.linalg.svd(a, compute_uv=False) < 1e-10 * np.linalg.norm(a, 2)))
    block = np.zeros((nullity, nullity))
    norm = np.linalg.norm(a, 1)
    scale = 1e-11 * norm  # above LAPACK's rounding of these zeros (1e-16 ||a||), below the zero tolerance
    block[:2, :2] = [[-0.5 * scale, scale], [-scale, -0.5 * scale]]
    if nullity >= 4:
        block[2:4, 2:4] = [[-2.77e-15, 4.90e-15], [-4.90e-15, -2.77e-15]]
    perturbed = with_zero_block(a, block)
    lam = np.linalg.eigvals(perturbed)
    assert np.any((np.abs(lam) < 1e-10 * norm) & (lam.imag > 0)), "the pair built is a complex pair"
    before, after = L.modes(params, opts, a), L.modes(params, opts, perturbed)
    neutral = [m for m in after if m.name.startswith("neutral")]
    assert len(neutral) == nullity and all(m.frequency_hz == 0.0 and m.eigenvalue == 0 for m in neutral)
    swings = [m for m in before if m.oscillatory]
    lowest = [m.name for m in after if m.oscillatory][:3]
    assert sorted(lowest) == sorted(m.name for m in swings[:3]) == ["heave", "pitch", "roll"]
    np.testing.assert_allclose(sorted(m.frequency_hz for m in after if m.oscillatory),
                               sorted(m.frequency_hz for m in swings), rtol=1e-9)
    spectrum = L.spectrum_of(road.ISO_CLASSES["B"], SPEED_MPS)
    n_before, _ = L.nodes(ss, spectrum)
    n_after, _ = L.nodes(ss._replace(a=jnp.asarray(perturbed)), spectrum)
    np.testing.assert_allclose(n_after, n_before, rtol=1e-7)


def test_eigen_kinds_on_exact_zeros_and_repeated_eigenvalues():
    """1c. ``linear.eigen_kinds`` on matrices with known spectra, in NumPy and in JAX: exact zeros, a zero pair
    of rounding's size, a 4-fold real eigenvalue split by rounding into pairs of 1e-14, a genuine slow
    oscillation (0.01 Hz on a matrix of norm 1e5) and a real rate."""
    lam = np.array([0.0, -3e-15 + 5e-15j, -3e-15 - 5e-15j, -0.24 + 3e-14j, -0.24 - 3e-14j, -0.24, -0.24,
                    -0.001 + 2 * np.pi * 0.01j, -0.001 - 2 * np.pi * 0.01j, -5.0, -1e4 + 1e5j, -1e4 - 1e5j])
    a = np.diag(np.full(lam.size, 1e5))  # only its norm matters: ||a||_1 = 1e5
    for xp in (np, jnp):
        zero, swing = L.eigen_kinds(xp.asarray(lam), xp.asarray(a))
        assert list(np.asarray(zero)) == [True, True, True] + [False] * 9
        assert list(np.asarray(swing)) == [False] * 7 + [True, False, False, True, False]

KERNEL_PROBE = """
import json, sys
sys.path.insert(0, sys.argv[1])
import diffsusp
diffsusp.configure()
import test_linear as T
print(json.dumps(T.mode_summary()))
"""


def mode_summary():
    """{vehicle/valves: (oscillatory frequencies in Hz, neutral count, the three lowest names)} of both
    vehicles, connected and isolated."""
    found = {}
    for name in VEHICLES:
        for connected in (1.0, 0.0):
            params, opts, ss = state_space(name, connected=connected)
            ms = L.modes(params, opts, ss.a)
            swings = [m for m in ms if m.oscillatory]
            found[f"{name}/{connected:g}"] = (sorted(m.frequency_hz for m in swings),
                                              sum(m.name.startswith("neutral") for m in ms),
                                              sorted(m.name for m in swings[:3]))
    return found


def test_modes_are_the_same_under_another_lapack_kernel():
    """1c. The modes of both vehicles computed again in a process whose OpenBLAS (NumPy's and the one JAX's
    LAPACK calls use) runs one thread and, unless this machine sets ``OPENBLAS_CORETYPE`` itself (then its
    setting is kept: some CPUs need it), the generic SSE3 kernels (``Prescott``): the same oscillatory modes
    (frequencies to 1e-8), the same count of neutral modes and the same three platform modes. The kernels
    round differently: this is how a zero eigenvalue came out as a complex pair on another CPU."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    if not env.get("OPENBLAS_CORETYPE"):
        env["OPENBLAS_CORETYPE"] = "Prescott"
    here = pathlib.Path(__file__).resolve().parent
    proc = subprocess.run([sys.executable, "-c", KERNEL_PROBE, str(here)], env=env, capture_output=True,
                          text=True, timeout=300, cwd=here.parent)
    assert proc.returncode == 0, proc.stderr[-2000:]
    theirs = json.loads(proc.stdout.strip().splitlines()[-1])
    for key, (freqs, neutral, names) in mode_summary().items():
        other_freqs, other_neutral, other_names = theirs[key]
        assert (neutral, names) == (other_neutral, other_names), key
        np.testing.assert_allclose(other_freqs, freqs, rtol=1e-8, err_msg=key)

# ------------------------------------------------------------------------- 2. structure of the fast solve
def dense_response(ss, f_hz):
    """``c (sI - a)^-1 b + d`` per wheel (and the force) by numpy.linalg.solve with two steps of iterative
    refinement on a residual in extended precision: at 0.05 Hz sI - a has a condition number of 1e8 (the neutral
    modes of the groups' oil volumes), and a plain solve errs by 8e-9 of a row's scale with links."""
    a, c = np.asarray(ss.a), np.asarray(ss.c)
    bw, dw = np.asarray(ss.b_wheel), np.asarray(ss.d_wheel)
    out = []
    for f in np.atleast_1d(f_hz):
        s = 2j * np.pi * f
        b = np.concatenate([bw[..., 0] + s * bw[..., 1], np.asarray(ss.b_force)[:, None]], axis=1)
        d = np.concatenate([dw[..., 0] + s * dw[..., 1], np.asarray(ss.d_force)[:, None]], axis=1)
        system = s * np.eye(a.shape[0]) - a
        x = np.linalg.solve(system, b)
        for _ in range(2):
            residual = b.astype(np.clongdouble) - system.astype(np.clongdouble) @ x.astype(np.clongdouble)
            x = x + np.linalg.solve(system, residual.astype(complex))
        out.append(c @ x + d)
    return np.stack(out)


# The default vehicle with links is slow: the 6-line vehicle with links runs the same code on more lines.
@pytest.mark.parametrize("name, links", [("default", False), ("6-line", False), ("6-line", True),
                                         pytest.param("default", True, marks=pytest.mark.slow)],
                         ids=["default-nodes", "6-line-nodes", "6-line-links", "default-links"])
def test_fast_solve_structure_and_dense_response(name, links):
    """2. The rows that the fast solve eliminates are first-order lags: the block of ``a`` on
    ``linear.eliminated`` is diagonal (off-diagonal entries exactly 0); and ``frequency_response`` equals the
    dense transfer function to 1e-9 of each output's largest entry at that frequency (measured 7e-13)."""
    _, opts, ss = state_space(name, links=links)
    a = np.asarray(ss.a)
    p = L.eliminated(M.layout(opts))
    block = a[np.ix_(p, p)]
    assert np.count_nonzero(block - np.diag(np.diag(block))) == 0
    f = np.array([0.05, 0.7, 3.3, 11.0, 50.0])
    got = np.asarray(_frequency_response(ss, f))
    want = dense_response(ss, f)
    assert got.shape == want.shape == (f.size, ss.c.shape[0], opts.n_cylinders + 1)
    scale = np.abs(want).max(axis=2, keepdims=True)
    assert np.all(scale > 0)
    err = np.abs(got - want) / scale
    print(name, links, "worst relative difference per frequency", err.max(axis=(1, 2)))
    np.testing.assert_array_less(err, 1e-9)


# ------------------------------------------------------------------------------------------- 3. road bins
@pytest.mark.parametrize("bins", [L.BINS, 4096])
def test_road_bins_carry_the_band_variance(bins):
    """3. ``road.band_bins``: the powers sum to the closed-form variance per unit Gd(n0), ``band_variance(1, n1,
    n2)`` (1e-9) for a track and pi/2 times it (1e-3) for the isotropic surface; a track's bins have no
    coherence. The surface's left/right coherence is above 0.9 in the bins below n1 (their waves are long
    against the track), and from n1 up it falls until its first zero."""
    n1, n2 = 0.011, 2.83
    want = road.band_variance(1.0, n1, n2)
    n, power, rho = road.band_bins(n1, n2, bins)
    assert power.sum() == pytest.approx(want, rel=1e-9)
    assert np.all(rho == 0)
    n, power, rho = road.band_bins(n1, n2, bins, True, 2.4)
    print(bins, "surface / track variance", power.sum() / want, "coherence", rho[:: max(1, bins // 16)])
    assert power.sum() == pytest.approx(0.5 * math.pi * want, rel=1e-3)
    assert np.all(rho[n < n1] > 0.9)
    rising = rho[n >= n1]
    first_zero = np.argmax(rising < 0)
    assert first_zero > 0 and rising[0] > 0.9
    assert np.all(np.diff(rising[:first_zero]) < 0)


# ------------------------------------------------------------------------------- 4. against the time domain
def ramped_sine(f_hz, amplitude_m, t):
    """(y, dy/dt) of ``amplitude sin(2 pi f t)`` ramped in over 2 s by a raised cosine, 0 for t < 0."""
    t = np.maximum(t, 0.0)
    ramp = np.where(t < 2.0, 0.5 * (1 - np.cos(0.5 * np.pi * t)), 1.0)
    ramp_rate = np.where(t < 2.0, 0.25 * np.pi * np.sin(0.5 * np.pi * t), 0.0)
    w = 2 * np.pi * f_hz
    return (amplitude_m * ramp * np.sin(w * t),
            amplitude_m * (ramp_rate * np.sin(w * t) + ramp * w * np.cos(w * t)))


@pytest.mark.slow  # 11 s: the dense solve's check of the response stays in the fast suite; `make test-all` runs it
def test_frequency_response_matches_the_simulation():
    """4. A 1e-7 m sine on the left track (each left wheel delayed by its lag / speed, the right wheels at 0),
    accumulators connected, at 0.7, 3.3 and 6.1 Hz (away from the lightly damped modes; whole cycles in the
    window): the Hann-windowed demodulation over [10, 30) s of cylinder 1's pressure and the heave, divided by
    the input's, against ``frequency_response(ss, f, speed)[..., 0]``: 1 % in amplitude, 0.01 rad in phase
    (measured 2e-5 and 2e-5 rad). So small an input keeps the orifice's k Q |Q| negligible against the line's
    laminar drop (the linear model has the orifice's zero tangent)."""
    params, _, _ = vehicle("default")
    params = replace(params, impact__force_N=0.0)
    opts = Options(dt_s=1e-3, duration_s=30.0, save_every=1)
    ss = _state_space(params, opts)
    freqs, amplitude = np.array([0.7, 3.3, 6.1]), 1e-7
    t = np.arange(opts.n_steps + 2) * opts.dt_s
    delay = np.asarray(ss.lag_m) / SPEED_MPS
    wheels = []
    for f in freqs:
        y = np.zeros((opts.n_cylinders, t.size))
        yd = np.zeros_like(y)
        for i in range(0, opts.n_cylinders, 2):  # the left wheels
            y[i], yd[i] = ramped_sine(f, amplitude, t - delay[i])
        wheels.append(road.corner_history(y, opts.dt_s, yd))
    wheel = jax.tree.map(lambda *leaves: jnp.stack(leaves), *wheels)
    trace = diffsusp.simulate(params, wheel, opts).trace
    out = L.outputs(opts.n_cylinders)
    rows = {"pressure_Pa": out["pressure_Pa"].start, "heave_m": out["heave_m"].start}
    want = np.asarray(_frequency_response(ss, freqs, SPEED_MPS))[:, :, 0]
    for k, f in enumerate(freqs):
        ts = np.asarray(trace["t_s"][k])
        inside = (ts >= 10.0 - 1e-9) & (ts < 30.0 - 1e-9)
        tw = ts[inside]
        hann = 0.5 * (1 - np.cos(2 * np.pi * (tw - 10.0) / 20.0))
        carrier = hann * np.exp(-2j * np.pi * f * tw)
        reference = np.sum(carrier * amplitude * np.sin(2 * np.pi * f * tw))
        signals = {"pressure_Pa": np.asarray(trace["pressure_bar"][k])[inside, 0] * 1e5,
                   "heave_m": np.asarray(trace["height_mm"][k])[inside] * 1e-3}
        for key, x in signals.items():
            x = x - np.sum(hann * x) / np.sum(hann)
            got = np.sum(carrier * x) / reference
            lin = want[k, rows[key]]
            ratio = got / lin
            print(f, key, "amplitude", abs(ratio) - 1, "phase", np.angle(ratio))
            assert abs(ratio) == pytest.approx(1.0, abs=0.01)
            assert abs(np.angle(ratio)) < 0.01


# ------------------------------------------------------------------------------ 5. statistical linearisation
_equivalent_resistance = jax.jit(L.equivalent_resistance, static_argnums=(1, 2, 3))


@functools.partial(jax.jit, static_argnums=(2, 3))
def _coarse_flow_rms(ss, resistance, opts, spectrum):
    """RMS of each accumulator line's flow (m^3/s) on the coarse bins with the lines' resistances added."""
    block = L.outputs(opts.n_cylinders)["flow_m3ps"]
    _, s = L.spectra(L.with_resistance(ss, resistance, opts), spectrum.coarse(), np.arange(block.start, block.stop))
    return jnp.sqrt(jnp.sum(s, axis=0))


@pytest.mark.parametrize("name", ["default", pytest.param("6-line", marks=pytest.mark.slow)])
def test_equivalent_resistance_is_a_fixed_point(name):
    """5. At the returned R the coarse bins' RMS flow sigma_Q gives back ``sqrt(8/pi) k sigma_Q = R`` (1e-3
    relative; measured 4e-5, the floor of 1e-3 of the laminar resistance), and 12 iterations move R by under
    1e-3 from the default number (measured 1e-5)."""
    _, opts, ss = state_space(name)
    _, _, cfg = vehicle(name)
    spectrum = build.road_spectrum(cfg)
    resistance = np.asarray(_equivalent_resistance(ss, spectrum, opts, L.ITERATIONS))
    more = np.asarray(_equivalent_resistance(ss, spectrum, opts, 12))
    sigma = np.asarray(_coarse_flow_rms(ss, resistance, opts, spectrum))
    image = math.sqrt(8 / math.pi) * np.asarray(ss.orifice) * sigma
    print(name, "R", resistance, "image / R - 1", image / resistance - 1, "12 iterations / R - 1",
          more / resistance - 1)
    np.testing.assert_allclose(image, resistance, rtol=1e-3)
    np.testing.assert_allclose(more, resistance, rtol=1e-3)


# ------------------------------------------------------------------------------------------------- 6. bins
_road_statistics = jax.jit(L.road_statistics, static_argnums=(1, 2))


@pytest.mark.slow  # 10 s: the quadrature's accuracy claim of docs/model.md; `make test-all` runs it
@pytest.mark.parametrize("connected", [1.0, 0.0], ids=["connected", "isolated"])
def test_default_bins_against_4096(connected):
    """6. ``road_statistics`` at ``linear.BINS`` against 4096 bins, default vehicle: the pressure's RMS and
    expected band within 2.5 % (measured: +0.8 to +1.0 % connected, +1.3 to +2.1 % isolated; docs/model.md)."""
    params, opts, cfg = vehicle("default")
    spectrum = build.road_spectrum(cfg)
    assert spectrum.bins == L.BINS
    params = replace(params, accumulator__connected=connected)
    # two programs: independent heavy branches in one jitted program have hung on the 2-core CPU backend
    coarse = _road_statistics(params, opts, spectrum)
    fine = _road_statistics(params, opts, dataclasses.replace(spectrum, bins=4096))
    block = L.outputs(opts.n_cylinders)["pressure_Pa"]
    got = {key: (np.asarray(getattr(coarse, key)[block]), np.asarray(getattr(fine, key)[block]))
           for key in ("rms", "band")}
    for key, (a, b) in got.items():
        print(connected, key, "bar", a / 1e5, b / 1e5, "relative", a / b - 1)
    for a, b in got.values():
        np.testing.assert_allclose(a, b, rtol=2.5e-2)


# --------------------------------------------------------------------------------------------- 7. gradient
@pytest.mark.slow  # over 40 s on the 2-core CI machine; make test-all runs it
def test_pressure_band_gradient():
    """7. d(expected pressure band of cylinder 1)/d(volume, precharge) by ``jax.grad`` against central
    differences (relative step 1e-4); ``jax.jacfwd`` equals it (1e-10); ``jax.vmap`` over three volumes equals
    three calls (1e-10). The quadrature's mode nodes move with the eigenvalues and the derivative follows them
    (measured: 7e-9 apart)."""
    params, opts, cfg = vehicle("default")
    spectrum = build.road_spectrum(cfg)

    def band(x):
        p = replace(params, accumulator__volume_m3=x[0], accumulator__precharge_Pa=x[1])
        return L.estimate(p, opts, spectrum)["pressure_band_bar"][0]

    x0 = jnp.array([float(params.accumulator.volume_m3), float(params.accumulator.precharge_Pa)])
    value_and_grad = jax.jit(jax.value_and_grad(band))
    grad = np.asarray(value_and_grad(x0)[1])
    # a program of its own: grad and jacfwd jitted together have hung on the 2-core CPU backend
    jac = np.asarray(jax.jit(jax.jacfwd(band))(x0))
    np.testing.assert_allclose(jac, grad, rtol=1e-10)
    volumes = x0[0] * jnp.array([0.8, 1.0, 1.3])
    batched = np.asarray(jax.jit(jax.vmap(lambda v: band(jnp.stack([v, x0[1]]))))(volumes))
    single = np.array([float(value_and_grad(jnp.stack([v, x0[1]]))[0]) for v in volumes])
    np.testing.assert_allclose(batched, single, rtol=1e-10)
    fd = np.zeros(2)
    for i in range(2):
        h = 1e-4 * float(x0[i])
        step = jnp.zeros(2).at[i].set(h)
        fd[i] = (float(value_and_grad(x0 + step)[0]) - float(value_and_grad(x0 - step)[0])) / (2 * h)
    print("d band / (volume, precharge): grad", grad, "central differences", fd, "grad / fd - 1", grad / fd - 1)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


# ------------------------------------------------------------------------------------------ 8. Rice formula
def test_expected_max_against_monte_carlo():
    """8. ``expected_max`` against the mean maximum of a simulated Gaussian process: a flat spectrum on
    1-3 Hz as random-amplitude cosines on lines 1 / (16 T) apart (Gaussian at every t), 3000 windows of T with
    nu0 T = 50, 100 samples a second (the sampled maximum errs by about (omega dt)^2 / 24 = 1e-3); the maximum of
    each window about its own mean, against the formula at the window variance sum S (1 - sinc^2(f T)). Within
    3 % (measured -0.7 %, the estimate's standard error 0.3 %)."""
    f1, f2 = 1.0, 3.0
    nu0 = math.sqrt((f2**3 - f1**3) / (3 * (f2 - f1)))  # sqrt(m2 / m0) / 2 pi of the flat band
    window = 50.0 / nu0
    df = 1.0 / (16 * window)
    f = np.arange(math.ceil(f1 / df), math.floor(f2 / df) + 1) * df
    power = np.full(f.size, 1.0 / f.size)  # variance of each line: unit variance in all
    t = np.arange(int(round(window * 100.0))) / 100.0
    phase = 2 * np.pi * np.outer(f, t)
    rng = np.random.default_rng(8)
    maxima = []
    for _ in range(3):
        a, b = (rng.standard_normal((1000, f.size)) * np.sqrt(power) for _ in range(2))
        x = a @ np.cos(phase) + b @ np.sin(phase)
        maxima.append(np.max(x - x.mean(axis=1, keepdims=True), axis=1))
    maxima = np.concatenate(maxima)
    var_window = np.sum(power * (1 - np.sinc(f * window) ** 2))
    m2 = np.sum(power * (2 * np.pi * f) ** 2)
    want = float(L.expected_max(var_window, m2, window))
    print("Monte Carlo", maxima.mean(), "+-", maxima.std() / math.sqrt(maxima.size), "Rice", want,
          maxima.mean() / want - 1)
    assert maxima.mean() == pytest.approx(want, rel=0.03)


def test_the_linearisation_reads_the_structure_alone():
    """``model.linearise`` keys its one program by ``model.structure(opts)`` (groups, links, the supply circuit):
    traced with every other field of the options changed, the Jacobian is the same, so runs of any step,
    length, method or output share the program."""
    p = diffsusp.default_params()
    for base in (diffsusp.Options(), diffsusp.Options(groups=((0,), (1,), (2, 3)), links=True)):
        other = dataclasses.replace(base, method="rk4", duration_s=3.0, dt_s=2e-3, save_every=3,
                                    metrics_from_s=1.0, cubic_extremes=True, smooth_bar=0.1, checkpoint_every=7)
        assert M.structure(other) == M.structure(base) != other
        full = np.asarray(M._linearise.jitted(p, opts=other))
        keyed = np.asarray(M.linearise(p, other))
        np.testing.assert_allclose(full, keyed, rtol=1e-12, atol=1e-12 * np.max(np.abs(keyed)))
