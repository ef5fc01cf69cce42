"""Eigenfrequencies of the model linearised at rest (``model.linearise``) against closed forms.

The scaling of the state is diagonal (a similarity transform), so the eigenvalues of the scaled Jacobian are
those of the SI model. The closed forms are derived here from the spec, not from the model's code; the only
model function they use is the linkage's lever ratio r(u) = L1/L2 (``kinematics.stroke_and_ratio``, and
dr/du by ``jax.grad``), the kinematics being checked in its own tests.

Linear quasi-static suspension (derivation). With u_i = z_i - (attachment height) the wheel's travel
relative to the platform (u > 0 compresses, dx = -r du), cylinder force G = p A r(u), the oil pushed into a
node is A r du per cylinder, and a node of compliance C_g (m^3/Pa) gets dp_g = A r sum_{i in g} du_i / C_g.
So dG_i = sum_j Ks_ij du_j with

    Ks = A^2 r^2 / C_g (for i, j in the same group g)  +  p A dr/du (on the diagonal: the geometric term),

C_g = V_node / K_eff, V_node = n_g (V_dead + A x0), plus n_g V_g / (gamma p_gas_abs) per connected
accumulator (the gas spring, seed Eq. 20, as a volume compliance in parallel: in series with the oil as a
spring). With T (4 x 3) mapping (Z, theta_x, theta_y) to the attachment heights (seed Eq. 22), the 7
mechanical degrees of freedom obey  diag(M, I_x, I_y, m, m, m, m) q'' = -K q  with

    K = [[T' Ks T, -T' Ks], [-Ks T, k_t I + Ks]],

exact for isolated accumulators, and for connected ones in the low-frequency limit where the accumulator
line's inertance and resistance do not matter (omega^2 I C_gas ~ 5e-4 and omega R C_gas ~ 1e-3 at the
platform modes). For a 4-point support this splits into heave, roll and pitch pairs and a warp mode
(z_i ~ sx_i sy_i) that moves no platform coordinate: the wheel hop with the platform held,
omega^2 = (k_t + k_h) / m with k_h = K A^2 r^2 / V_cyl + p A dr/du.

(The brief's suggestion of holding the platform by making M huge does not work here: the static pressure
is M g / (4 A r), so a huge M makes p, and the geometric term, huge. The warp mode gives the held-platform
limit exactly at the default masses instead.)

The static pressure p = (M g / 4) / (A r) is the seed's 21.3 MPa; seal and tyre damping are set to 0 where
undamped frequencies are compared (the eigenvalues are then purely imaginary).
"""

import math

import jax
import numpy as np
import pytest

import diffsusp
from diffsusp.core import kinematics
from diffsusp.core.params import FOUR_POINT, THREE_POINT, Options

from ._common import replace

G_ACC, P_ATM = 9.81, 1.01325e5
SX = np.array([-1.0, 1.0, -1.0, 1.0])
SY = np.array([-1.0, -1.0, 1.0, 1.0])

_linearise = jax.jit(diffsusp.linearise, static_argnums=1)


def undamped(**changes):
    return replace(
        diffsusp.default_params(), vehicle__seal_damping_Ns_per_m=0.0, vehicle__tyre_damping_Ns_per_m=0.0, **changes
    )


def eigenvalues(params, groups):
    return np.linalg.eigvals(np.asarray(_linearise(params, Options(groups=groups))))


def oscillatory(ev, below=1e3):
    """|lambda| (rad/s) of the oscillatory eigenvalues (Im > 0) below ``below``, ascending; drops the
    numerically split zero eigenvalues (|lambda| < 1e-3: the conserved oil volume of each group)."""
    ev = ev[(ev.imag > 1e-6 * np.abs(ev)) & (np.abs(ev) > 1e-3) & (np.abs(ev) < below)]
    return np.sort(np.abs(ev))


def ingredients(params):
    """The numbers of the closed forms, SI."""
    v, cyl, acc, oil = params.vehicle, params.cylinder, params.accumulator, params.oil
    area = math.pi * float(cyl.bore_m) ** 2 / 4.0

    def ratio(u):
        return kinematics.stroke_and_ratio(u, params.linkage)[1]

    r, dr = float(ratio(0.0)), float(jax.grad(ratio)(0.0))
    p = 0.25 * float(v.sprung_mass_kg) * G_ACC / (area * r)
    p_abs = p + P_ATM
    return dict(
        A=area, r=r, dr=dr, p=p, p_abs=p_abs,
        V_cyl=float(cyl.dead_volume_m3) + area * float(cyl.oil_column_m),
        V_gas=float(acc.volume_m3) * (float(acc.precharge_Pa) + P_ATM) / p_abs,  # isothermal charge
        K=float(oil.bulk_modulus_Pa), kt=float(v.tyre_stiffness_N_per_m), m=float(v.unsprung_mass_kg),
        M=float(v.sprung_mass_kg), Ix=float(v.roll_inertia_kgm2), Iy=float(v.pitch_inertia_kgm2),
        a=0.5 * float(v.track_m), b=0.5 * float(v.axle_x_m[0] - v.axle_x_m[-1]),
    )  # fmt: skip


def closed_form_frequencies(params, groups, gas_gamma=None):
    """The 7 undamped frequencies (rad/s, ascending) of the quasi-static model of the module docstring;
    gas_gamma None: accumulators isolated, else connected with that polytropic exponent."""
    c = ingredients(params)
    ks = c["p"] * c["A"] * c["dr"] * np.eye(4)
    for g in groups:
        compliance = len(g) * c["V_cyl"] / c["K"]
        if gas_gamma is not None:
            compliance += len(g) * c["V_gas"] / (gas_gamma * c["p_abs"])
        for i in g:
            for j in g:
                ks[i, j] += c["A"] ** 2 * c["r"] ** 2 / compliance
    T = np.stack([np.ones(4), SX * c["a"], SY * c["b"]], axis=1)
    K = np.block([[T.T @ ks @ T, -T.T @ ks], [-ks @ T, c["kt"] * np.eye(4) + ks]])
    mass = np.array([c["M"], c["Ix"], c["Iy"]] + [c["m"]] * 4)
    w2 = np.linalg.eigvals(K / mass[:, None])
    assert np.all(np.abs(w2.imag) < 1e-9 * np.abs(w2)) and np.all(w2.real > 0)
    return np.sort(np.sqrt(w2.real))


def test_static_pressure_is_the_seeds():
    """p = (M g / 4) / (A L1/L2) = 21.3 MPa (seed: 21.3 MPa, F = 382.5 kN) and the model's static pressure
    equals it (relative 1e-12): the closed forms below start from the same working point."""
    c = ingredients(diffsusp.default_params())
    assert c["p"] == pytest.approx(21.3e6, rel=2e-3)
    assert 0.25 * c["M"] * G_ACC / c["r"] == pytest.approx(382.5e3, rel=1e-3)
    np.testing.assert_allclose(diffsusp.static_pressure(diffsusp.default_params()), c["p"], rtol=1e-12)


def test_rigid_suspension_platform_modes():
    """(a) Rigid limit: K_eff = 1e14 Pa, accumulators isolated, no damping. Each wheel then moves with its
    attachment point and the platform rides on the four tyres:
    heave omega^2 = 4 k_t / (M + 4 m), roll 4 k_t a^2 / (I_x + 4 m a^2), pitch 4 k_t b^2 / (I_y + 4 m b^2)
    (a, b half track and wheelbase). 4-point support: those three are the oscillatory modes below 1e3 rad/s.
    3-point: heave and pitch are the same (symmetric motions move no oil between FL and FR), and the front
    pair's antisymmetric travel w is free but for the geometric stiffness k_g = p A dr/du, which leaves a
    2-DOF roll system (theta, w):
        (I_x + 2 m a^2) theta'' = -2 k_t a^2 theta + 2 a k_g (w - a theta),  m w'' = -k_t w - k_g (w - a theta).
    Tolerance 1e-3 (the limit's error is of order k_t / k_hydraulic: measured 9e-7)."""
    params = undamped(oil__bulk_modulus_Pa=1e14, accumulator__connected=0.0)
    c = ingredients(params)
    kt, m, a, b = c["kt"], c["m"], c["a"], c["b"]
    heave = math.sqrt(4 * kt / (c["M"] + 4 * m))
    roll = math.sqrt(4 * kt * a**2 / (c["Ix"] + 4 * m * a**2))
    pitch = math.sqrt(4 * kt * b**2 / (c["Iy"] + 4 * m * b**2))
    got4 = oscillatory(eigenvalues(params, FOUR_POINT))
    want4 = np.sort([heave, roll, pitch])
    print("rigid 4-point", got4, want4, got4 / want4 - 1)
    assert got4.shape == (3,)
    np.testing.assert_allclose(got4, want4, rtol=1e-3)

    kg = c["p"] * c["A"] * c["dr"]
    K2 = np.array([[2 * kt * a**2 + 2 * a**2 * kg, -2 * a * kg], [-kg * a, kt + kg]])
    M2 = np.array([c["Ix"] + 2 * m * a**2, m])
    roll_pair = np.sqrt(np.linalg.eigvals(K2 / M2[:, None]).real)
    got3 = oscillatory(eigenvalues(params, THREE_POINT))
    want3 = np.sort(np.concatenate([[heave, pitch], roll_pair]))
    print("rigid 3-point", got3, want3, got3 / want3 - 1)
    assert got3.shape == (4,)
    np.testing.assert_allclose(got3, want3, rtol=1e-3)


@pytest.mark.parametrize("groups", [FOUR_POINT, THREE_POINT], ids=["4-point", "3-point"])
def test_isolated_accumulators_all_mechanical_modes(groups):
    """(b) Default oil (K = 1.2e9), accumulators isolated, no damping: all 7 mechanical modes against the
    quasi-static closed form (exact here: with the valve closed the node is a pure oil spring). Tolerance
    1e-6 (measured 4e-8: the tyre's smooth max(0, F) has slope 1 - 8e-8 at the static load)."""
    params = undamped(accumulator__connected=0.0)
    got = oscillatory(eigenvalues(params, groups))
    want = closed_form_frequencies(params, groups)
    print(len(groups), "groups isolated", got, want, got / want - 1)
    assert got.shape == (7,)
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_wheel_hop_with_platform_held():
    """(b) 4-point, accumulators isolated, default damping: the warp mode is the wheel hop with the
    platform held, an exact single-degree-of-freedom oscillator: |lambda| = sqrt((k_t + k_h) / m),
    k_h = K A^2 r^2 / V_cyl + p A dr/du, and Re lambda = -(c_t + c_s) / (2 m) (tyre and seal damping both act
    on the wheel's travel). Measured 195.31 rad/s (31.1 Hz); tolerance 1e-6."""
    params = replace(diffsusp.default_params(), accumulator__connected=0.0)
    c = ingredients(params)
    k_h = c["K"] * c["A"] ** 2 * c["r"] ** 2 / c["V_cyl"] + c["p"] * c["A"] * c["dr"]
    omega = math.sqrt((c["kt"] + k_h) / c["m"])
    damping = float(params.vehicle.tyre_damping_Ns_per_m + params.vehicle.seal_damping_Ns_per_m)
    ev = eigenvalues(params, FOUR_POINT)
    lam = ev[np.argmin(np.abs(ev - complex(-damping / (2 * c["m"]), omega)))]
    print("wheel hop", lam, omega, abs(lam) / omega - 1)
    assert abs(lam) == pytest.approx(omega, rel=1e-6)
    assert lam.real == pytest.approx(-damping / (2 * c["m"]), rel=1e-6)


@pytest.mark.parametrize("groups", [FOUR_POINT, THREE_POINT], ids=["4-point", "3-point"])
@pytest.mark.parametrize("tau_s, gamma", [(1e12, 1.4), (1e-6, 1.0)], ids=["adiabatic", "isothermal"])
def test_gas_spring_platform_modes(groups, tau_s, gamma):
    """(c) Accumulators connected, no damping: the three platform modes (the lowest oscillatory ones)
    against the closed form with the gas spring of seed Eq. 20 in series with the oil, adiabatic
    (thermal time constant 1e12 s: gamma = 1.4) or isothermal (1e-6 s: gamma = 1). Tolerance 1 %: the
    line's inertance and resistance, left out of the closed form, shift them by 1e-4..3e-4 (measured). The two
    limits differ by 2.5 %, so the test tells them apart."""
    params = undamped(accumulator__thermal_time_constant_s=tau_s)
    got = oscillatory(eigenvalues(params, groups))[:3]
    want = closed_form_frequencies(params, groups, gas_gamma=gamma)[:3]
    other = closed_form_frequencies(params, groups, gas_gamma=1.4 if gamma == 1.0 else 1.0)[:3]
    print(len(groups), "groups", gamma, got, want, got / want - 1)
    np.testing.assert_allclose(got, want, rtol=0.01)
    assert np.all(np.abs(other / want - 1) > 0.02)


def line_vehicle(n_lines, spacing_m=1.5, track_m=1.8, **changes):
    """A symmetric N-line vehicle: lines ``spacing_m`` apart about the centre of gravity, 17 t per suspension."""
    x = spacing_m * ((n_lines - 1) / 2 - np.arange(n_lines))
    return undamped(vehicle__axle_x_m=x, vehicle__track_m=track_m, vehicle__sprung_mass_kg=2 * n_lines * 17e3,
                    vehicle__roll_inertia_kgm2=2 * n_lines * 17e3 * 3.0**2 / 12,
                    vehicle__pitch_inertia_kgm2=2 * n_lines * 17e3 * (n_lines * spacing_m) ** 2 / 12, **changes)


def closed_form_n(params, groups):
    """The 3 + 2N undamped frequencies (rad/s) of the quasi-static model (module docstring) of a symmetric
    N-line vehicle, accumulators isolated: T maps (Z, theta_x, theta_y) to the suspension points
    z_i0 = Z + a_i theta_x + b_i theta_y (a_i = y_i, b_i = -x_i about the centre of gravity at the origin);
    every suspension carries M g / 2N at rest (the symmetric layouts below)."""
    c = ingredients(params)
    v = params.vehicle
    x = np.repeat(np.asarray(v.axle_x_m, dtype=float), 2)
    n = x.size
    y = np.tile([0.5, -0.5], n // 2) * float(v.track_m)
    p = c["M"] / n * G_ACC / (c["A"] * c["r"])
    ks = p * c["A"] * c["dr"] * np.eye(n)
    for g in groups:
        for i in g:
            for j in g:
                ks[i, j] += c["A"] ** 2 * c["r"] ** 2 / (len(g) * c["V_cyl"] / c["K"])
    T = np.stack([np.ones(n), y, -x], axis=1)
    K = np.block([[T.T @ ks @ T, -T.T @ ks], [-ks @ T, c["kt"] * np.eye(n) + ks]])
    mass = np.array([c["M"], c["Ix"], c["Iy"]] + [c["m"]] * n)
    w2 = np.linalg.eigvals(K / mass[:, None])
    assert np.all(np.abs(w2.imag) < 1e-9 * np.abs(w2)) and np.all(w2.real > 0)
    return np.sort(np.sqrt(w2.real))


# Two of the four in the fast suite, each preset and line count once; the other two (the same code) are slow.
@pytest.mark.parametrize("n_lines, preset", [(3, "3-point"), (6, "4-point"),
                                             pytest.param(6, "3-point", marks=pytest.mark.slow),
                                             pytest.param(3, "4-point", marks=pytest.mark.slow)])
def test_n_line_mechanical_modes(n_lines, preset):
    """(c) A symmetric N-line vehicle (docs/model.md section 9), accumulators isolated, no damping: all 3 + 2N
    mechanical modes against the quasi-static closed form (exact with the valves closed). Tolerance 1e-6."""
    params = line_vehicle(n_lines, accumulator__connected=0.0)
    groups = diffsusp.core.params.PRESETS[preset](n_lines)
    got = oscillatory(eigenvalues(params, groups))
    want = closed_form_n(params, groups)
    print(n_lines, preset, got / want - 1)
    assert got.shape == (3 + 2 * n_lines,)
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_n_line_rigid_platform_modes():
    """(c) Rigid limit of a 6-line vehicle with every cylinder its own group (K_eff = 1e14 Pa, accumulators
    isolated): the platform rides on its 12 tyres, heave omega^2 = 2N k_t / (M + 2N m), roll
    k_t sum a^2 / (I_x + m sum a^2), pitch k_t sum b^2 / (I_y + m sum b^2). Tolerance 1e-3 as in (a)."""
    params = line_vehicle(6, oil__bulk_modulus_Pa=1e14, accumulator__connected=0.0)
    c = ingredients(params)
    x = np.repeat(np.asarray(params.vehicle.axle_x_m, dtype=float), 2)
    n = x.size
    a2 = n * (0.5 * float(params.vehicle.track_m)) ** 2
    b2 = float(np.sum(x**2))
    kt, m = c["kt"], c["m"]
    want = np.sort([math.sqrt(n * kt / (c["M"] + n * m)), math.sqrt(kt * a2 / (c["Ix"] + m * a2)),
                    math.sqrt(kt * b2 / (c["Iy"] + m * b2))])
    got = oscillatory(eigenvalues(params, tuple((i,) for i in range(n))))
    print("rigid 6-line", got, want)
    assert got.shape == (3,)
    np.testing.assert_allclose(got, want, rtol=1e-3)
