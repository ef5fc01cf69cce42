"""Range of validity: the linkage's travel and stroke range against a brute-force scan, and every warning of
report.validity on a run built to trigger it (one batch of short runs, one compile), on its threshold and on
a batch of runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.setup import config
from diffsusp.io import report
from diffsusp.core import kinematics as K
from diffsusp.core import metrics as M
from diffsusp.core import road as R
from diffsusp import units as U
from diffsusp.core.params import CORNERS

DT, SECONDS = 1e-3, 2.0


# ------------------------------------------------------------------------------------------- linkage range
def _linkage(a_deg=75.0, j_deg=60.5, b_deg=0.0, L_AB=0.70, L_BC=0.30, L_BD=0.70):
    return diffsusp.replace(diffsusp.default_params(), linkage__a_rad=jnp.asarray(a_deg * U.DEG),
                            linkage__j_rad=jnp.asarray(j_deg * U.DEG), linkage__b_rad=jnp.asarray(b_deg * U.DEG),
                            linkage__L_AB_m=jnp.asarray(L_AB), linkage__L_BC_m=jnp.asarray(L_BC),
                            linkage__L_BD_m=jnp.asarray(L_BD)).linkage


def _block(valid, grid):
    """The ends of the run of valid grid points that contains the grid point nearest 0."""
    i0 = int(np.argmin(np.abs(grid)))
    assert valid[i0]
    bad = np.flatnonzero(~valid)
    left, right = bad[bad < i0], bad[bad > i0]
    return grid[left[-1] + 1 if left.size else 0], grid[right[0] - 1 if right.size else -1]


GEOMETRIES = {
    "default": {},  # L1 -> 0 ends the compression, L2 -> 0 the extension
    "L1 ends the extension": {"a_deg": 120.0, "j_deg": 100.0},
    "mounting offset": {"b_deg": 10.0},
    "other arms": {"a_deg": 60.0, "j_deg": 40.0, "L_AB": 0.5, "L_BC": 0.35, "L_BD": 0.8},
}


@pytest.mark.parametrize("name", GEOMETRIES)
def test_travel_range_matches_a_brute_force_scan(name):
    """travel_range: the wheel travel u (scanned every 10 um through arm_rotation and lever_arms) over which
    both lever arms exist and are positive; stroke_range: the stroke at the ends of the arm rotations c
    (scanned every 10 urad) with L1, L2 > 0."""
    link = _linkage(**GEOMETRIES[name])
    du = 1e-5
    u = np.arange(-2.0, 2.0, du)
    L1, L2 = (np.asarray(v) for v in K.lever_arms(K.arm_rotation(jnp.asarray(u), link), link))
    valid = np.isfinite(L1) & np.isfinite(L2) & (L1 > 0) & (L2 > 0)
    lo, hi = _block(valid, u)
    u_low, u_high = (float(v) for v in K.travel_range(link))
    assert u_low == pytest.approx(lo, abs=2 * du) and u_high == pytest.approx(hi, abs=2 * du)

    dc = 1e-5
    c = np.arange(-np.pi, np.pi, dc)
    L1, L2 = (np.asarray(v) for v in K.lever_arms(jnp.asarray(c), link))
    c_lo, c_hi = _block((L1 > 0) & (L2 > 0), c)
    x = np.asarray(K.cylinder_length(jnp.asarray([c_lo, c_hi]), link) - K.cylinder_length(jnp.asarray(0.0), link))
    x_min, x_max = (float(v) for v in K.stroke_range(link))
    assert x_min == pytest.approx(x.min(), abs=1e-5) and x_max == pytest.approx(x.max(), abs=1e-5)
    # The ends in u and in c are the same limits (the stroke at the travel ends).
    x_ends = np.sort(np.asarray(K.stroke(jnp.asarray([u_low, u_high]), link)))
    np.testing.assert_allclose(x_ends, [x_min, x_max], atol=1e-9)


def test_travel_range_of_the_default_vehicle():
    """The default linkage: the wheel may rise 784.5 mm (A, B, C collinear: AC = L_AB - L_BC) and drop 524.7 mm
    (the arm BD vertical: L2 = 0); the stroke then spans -286.5 to +285.9 mm (the issue's "roughly +-280 mm" is
    the stroke, not the wheel travel). NumPy in, NumPy out; jnp under jit gives the same."""
    link = jax.tree.map(np.asarray, diffsusp.default_params().linkage)
    a, j, ab, bc, bd = np.radians(75.0), np.radians(60.5), 0.70, 0.30, 0.70
    ac0 = np.sqrt(ab**2 + bc**2 - 2 * ab * bc * np.cos(a))
    u_low, u_high = K.travel_range(link)
    x_min, x_max = K.stroke_range(link)
    assert isinstance(x_min, np.floating)
    assert u_high == pytest.approx(bd * (np.sin(a - j) + np.sin(j)), rel=1e-12)  # a + c = 0
    assert u_low == pytest.approx(bd * (np.sin(a - j) - 1.0), rel=1e-12)  # a + c - j = 90 deg
    assert x_min == pytest.approx(ab - bc - ac0, rel=1e-12)
    assert x_max == pytest.approx(np.sqrt(ab**2 + bc**2 - 2 * ab * bc * np.cos(np.pi / 2 + j)) - ac0, rel=1e-12)
    assert (round(u_low * 1e3, 1), round(u_high * 1e3, 1)) == (-524.7, 784.5)
    assert (round(x_min * 1e3, 1), round(x_max * 1e3, 1)) == (-286.5, 285.9)
    jitted = jax.jit(lambda lk: K.travel_range(lk) + K.stroke_range(lk))(diffsusp.default_params().linkage)
    np.testing.assert_allclose(jitted, [u_low, u_high, x_min, x_max], rtol=1e-12)


# --------------------------------------------------------------------------------------- warnings of runs
def _profile(kind, t):
    """Wheel inputs (4, N), m, of the cases: all corners alike unless stated."""
    flat = np.zeros_like(t)
    ramp = lambda h, t0=0.5, rise=0.05: h * np.clip((t - t0) / rise, 0.0, 1.0)  # noqa: E731
    if kind == "flat":
        return np.stack([flat] * 4)
    if kind == "step up 0.1 m":
        return np.stack([ramp(0.1)] * 4)
    if kind == "step down 0.3 m":
        return np.stack([ramp(-0.3)] * 4)
    if kind == "articulation 0.48 m":  # front axle twisted slowly: FL down, FR up, oil moves from FR to FL
        twist = ramp(0.48, 0.2, 1.5)
        return np.stack([-twist, twist, flat, flat])
    if kind == "class B road":
        speed = 10 * U.KMH
        wheel = R.iso8608_road(jax.random.PRNGKey(3), "B", length_m=R.road_length_m(SECONDS, speed), speed_mps=speed)
        y, _ = R.evaluate(wheel, jnp.asarray(t)[:, None], diffsusp.model.statics(diffsusp.default_params(), diffsusp.Options()).lag)
        return np.asarray(y).T
    raise KeyError(kind)


def _cases():
    """name -> (params changes, wheel profile, the checks expected to fire: first words of the lines)."""
    p = diffsusp.default_params()
    acc = p.accumulator
    static = float(diffsusp.static_pressure(p)[0])
    # Empty at rest with the gas 2 % of V0 of stop stiffness above the node: the stop overrun is 2 % of V0.
    overrun = static + 2 * report.STOP_OVERRUN * float(acc.stop_stiffness_Pa)
    # Charged isothermally below the full stop: at rest the gas would be 90 % of V_min.
    bottomed = 0.9 * float(acc.min_gas_fraction) * (static + U.P_ATM) - U.P_ATM
    return {
        "flat road": ({}, "flat", set()),
        "class B road": ({}, "class B road", set()),
        "step up 0.1 m": ({}, "step up 0.1 m", {"cavitation"}),
        # The 300 bar: the accumulators stay empty (build.run says so) 0.4 % of V0 past the stop.
        "300 bar precharge": ({"accumulator__precharge_Pa": 300 * U.BAR}, "flat", set()),
        "empty stop overrun": ({"accumulator__precharge_Pa": overrun}, "flat", {"accumulator empty"}),
        "bottomed": ({"accumulator__precharge_Pa": bottomed}, "flat", {"accumulator bottomed"}),
        "step down 0.3 m": ({}, "step down 0.3 m", {"cavitation", "tyre lift-off"}),
        "articulation 0.48 m": ({}, "articulation 0.48 m", {"linkage near", "cylinder near"}),
    }


def _kind(line):
    return next(k for k in ("cavitation", "accumulator empty", "accumulator bottomed", "tyre lift-off",
                            "linkage near", "cylinder near") if line.startswith(k))


@pytest.fixture(scope="module")
def runs():
    """The cases as one batch of 2 s runs (per-run params leaves, wheel inputs sampled every step)."""
    t = np.arange(int(round(SECONDS / DT)) + 1) * DT
    cases = _cases()
    base = diffsusp.default_params()
    params = [diffsusp.replace(base, **{k: jnp.asarray(v) for k, v in c[0].items()}) for c in cases.values()]
    wheels = [R.corner_history(_profile(c[1], t), DT) for c in cases.values()]
    stack = lambda *a: jnp.stack(a)  # noqa: E731
    batch_params, batch_wheel = jax.tree.map(stack, *params), jax.tree.map(stack, *wheels)
    res = diffsusp.simulate(batch_params, batch_wheel, diffsusp.Options(duration_s=SECONDS, dt_s=DT, save_every=1))
    assert np.all(np.asarray(res.diverged_step) < 0)
    cfg = config.defaults()
    cfg["solver"]["duration_s"] = SECONDS
    metrics = {k: np.asarray(v) for k, v in res.metrics.items()}
    return cases, params, batch_params, metrics, cfg, {k: np.asarray(v) for k, v in res.trace.items()}


def test_validity_metrics_equal_offline_ones(runs):
    """The whole-run metrics of validity, reduced online at every step, equal the same reductions of the
    every-step trace, lift-off included (0.7 s on the 0.3 m step down)."""
    cases, _, _, metrics, _, trace = runs
    np.testing.assert_allclose(metrics["min_accumulator_oil_L"], trace["accumulator_oil_L"].min(axis=1), rtol=1e-12)
    np.testing.assert_allclose(metrics["max_accumulator_oil_L"], trace["accumulator_oil_L"].max(axis=1), rtol=1e-12)
    np.testing.assert_allclose(metrics["min_stroke_mm"], trace["stroke_mm"].min(axis=1), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(metrics["max_stroke_mm"], trace["stroke_mm"].max(axis=1), rtol=1e-12, atol=1e-12)
    veh = diffsusp.default_params().vehicle
    static_kN = (0.25 * float(veh.sprung_mass_kg) + float(veh.unsprung_mass_kg)) * U.GRAVITY / U.KN
    lifted = (trace["tyre_force_kN"] < M.LIFT_OFF_FRACTION * static_kN).sum(axis=1) * DT
    np.testing.assert_allclose(metrics["lift_off_time_s"], lifted, rtol=1e-12)
    assert metrics["lift_off_time_s"][list(cases).index("step down 0.3 m")].min() > 0.5


def _one(metrics, i):
    return {k: v[i] for k, v in metrics.items()}


@pytest.mark.parametrize("name", list(_cases()))
def test_each_warning_fires_on_its_case(runs, name):
    """Each case gives exactly its warnings (a default run on a flat or a class B road: none), one line
    each, naming a cylinder and the threshold; the accumulator checks only with the accumulators connected
    (in the config and in the params)."""
    cases, params, _, metrics, cfg, _ = runs
    i = list(cases).index(name)
    lines = report.validity(_one(metrics, i), params[i], cfg)
    assert {_kind(x) for x in lines} == cases[name][2], lines
    assert len(lines) == len(cases[name][2])
    for line in lines:
        assert "\n" not in line and not line.lower().startswith("warning")
        assert any(c in line for c in CORNERS)
    if name == "step up 0.1 m":
        assert f"below {report.CAVITATION_BAR:.2f} bar gauge" in lines[0]
    if cases[name][2] & {"accumulator empty", "accumulator bottomed"}:
        isolated = dict(cfg, accumulator=dict(cfg["accumulator"], connected=False))
        assert report.validity(_one(metrics, i), params[i], isolated) == []
        valve_shut = diffsusp.replace(params[i], accumulator__connected=jnp.asarray(0.0))
        assert report.validity(_one(metrics, i), valve_shut, cfg) == []


def test_batch_counts_the_runs(runs):
    """A batch (metrics (B, 4), per-run params) gives one line a check counting the runs it fired on, and
    the worst run's value and cylinder."""
    cases, params, batch_params, metrics, cfg, _ = runs
    single = [{_kind(x) for x in report.validity(_one(metrics, i), params[i], cfg)} for i in range(len(cases))]
    lines = report.validity(metrics, batch_params, cfg)
    assert len(lines) == len(set().union(*single))
    for line in lines:
        n = sum(_kind(line) in s for s in single)
        assert f" on {n} of {len(cases)} roads:" in line, line
    cavitation = next(x for x in lines if x.startswith("cavitation"))
    worst = np.unravel_index(np.argmin(metrics["min_pressure_bar"]), metrics["min_pressure_bar"].shape)
    assert f"{metrics['min_pressure_bar'][worst]:.3g} bar gauge (at {CORNERS[worst[1]]} of road {worst[0]})" \
        in cavitation
    n = sum("cavitation" in s for s in single)
    assert report.validity(metrics, batch_params, cfg, runs="designs")[0].startswith(
        f"cavitation on {n} of {len(cases)} designs: ")


def test_thresholds(runs):
    """Each check fires just past its threshold and not just before it (the flat-road run's metrics, one
    value moved), and a check whose metrics are missing is skipped."""
    cases, params, _, metrics, cfg, _ = runs
    rest, p = _one(metrics, list(cases).index("flat road")), params[0]
    v0 = float(p.accumulator.volume_m3) / U.LITRE
    full = (1.0 - float(p.accumulator.min_gas_fraction)) * v0
    low, high = (float(x) / U.MM for x in K.stroke_range(p.linkage))
    margin = report.LINKAGE_MARGIN * (high - low)
    x0 = float(p.cylinder.oil_column_m) / U.MM
    eps = 1e-6
    moves = {
        "cavitation": ("min_pressure_bar", report.CAVITATION_BAR, -1),
        "accumulator empty": ("min_accumulator_oil_L", -report.STOP_OVERRUN * v0, -1),
        "accumulator bottomed": ("max_accumulator_oil_L", full - report.STOP_OVERRUN * v0, 1),
        "tyre lift-off": ("lift_off_time_s", report.LIFT_OFF_SHARE * SECONDS, 1),
        "linkage near": ("max_stroke_mm", high - margin, 1),
        "cylinder near": ("min_stroke_mm", -(1.0 - report.CYLINDER_MARGIN) * x0, -1),
    }
    assert report.CAVITATION_BAR == pytest.approx(0.1 - 1.01325)
    assert report.validity(rest, p, cfg) == []
    for kind, (key, threshold, sign) in moves.items():
        for beyond in (False, True):
            moved = dict(rest, **{key: np.where(np.arange(4) == 2, threshold + sign * eps * (1 if beyond else -1),
                                                rest[key])})
            lines = report.validity(moved, p, cfg)
            assert [_kind(x) for x in lines] == ([kind] if beyond else []), (kind, beyond, lines)
            if beyond:
                assert " at RL:" in lines[0] and "(at RL)" in lines[0]
    low_stroke = dict(rest, min_stroke_mm=np.full(4, low + margin - eps))
    assert [_kind(x) for x in report.validity(low_stroke, p, cfg)] == ["linkage near", "cylinder near"]
    assert report.validity({"static_pressure_bar": rest["static_pressure_bar"]}, p, cfg) == []


def test_validity_compiles_nothing(runs, caplog):
    """report.validity is NumPy: a batch's lines cost no JAX compilation (params with JAX leaves included)."""
    cases, params, batch_params, metrics, cfg, _ = runs
    with caplog.at_level("DEBUG", logger="jax"), jax.log_compiles(True):
        lines = report.validity(metrics, batch_params, cfg)
    assert lines and not [r for r in caplog.records if "Compiling" in r.getMessage()]
