"""Multi-axle vehicles (docs/model.md section 9): the two-line default unchanged, the static load split, the road's
delays, links within a group, gradients through the layout, and the refusals of a bad layout.

The eigenfrequencies of N-line vehicles against closed forms are in tests/validation/test_eigen.py.
"""

import json
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp import cli
from diffsusp.core import model
from diffsusp.core import hydraulics as H
from diffsusp.core import road as R
from diffsusp.core.params import PRESETS, Options, cylinder_labels, four_point, three_point
from diffsusp.units import BAR, GRAVITY

REFERENCE = pathlib.Path(__file__).parent / "data" / "two_line_reference.json"


def replace(params, **changes):
    """``params.replace`` with float64 array values (a Python float would be a weakly typed leaf)."""
    return diffsusp.replace(params, **{k: jnp.asarray(v, dtype=float) for k, v in changes.items()})


def lines(n_lines, spacing_m=1.5):
    """x of N axle lines ``spacing_m`` apart, centred on the reference point, front first."""
    return spacing_m * ((n_lines - 1) / 2 - np.arange(n_lines))


def vehicle(n_lines, cg=(0.0, 0.0), track_m=1.8, **changes):
    """An N-line vehicle carrying 17 t per suspension, its centre of gravity at ``cg`` (x, y), m."""
    return replace(diffsusp.default_params(), vehicle__axle_x_m=lines(n_lines), vehicle__track_m=track_m,
                   vehicle__sprung_mass_kg=2 * n_lines * 17e3, vehicle__cg_x_m=cg[0], vehicle__cg_y_m=cg[1],
                   **changes)


def two_line_cases():
    """(name, params, wheel, opts) of the cases whose metrics tests/data/two_line_reference.json holds."""
    p, o = diffsusp.default_params(), Options()
    speed = 10 / 3.6
    yield "default", p, R.iso8608_road(jax.random.PRNGKey(0), "B", length_m=R.road_length_m(20.0, speed),
                                       speed_mps=speed), o
    yield "flat", p, R.flat_road(), o
    t = np.arange(0, 20.0 + 1e-9, 1e-3)
    bump = np.where((t > 2) & (t < 2.2), 0.05 * np.sin(np.pi * (t - 2) / 0.2) ** 2, 0.0)
    yield "bump", p, R.corner_history(np.stack([bump, 0 * bump, np.roll(bump, 1800), 0 * bump]), 1e-3), o
    sine = 0.01 * np.sin(2 * np.pi * 1.5 * t)
    yield "sine", p, R.corner_history(np.stack([sine, -sine, sine, -sine]), 1e-3), o


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_two_line_default_is_todays_vehicle():
    """The two lines at +-2.5 m give the numbers of the four-corner model before the layout became data:
    every summary metric of the default, flat, bump and sine cases to 1e-12 relative (1e-9 absolute for
    values at rounding level, e.g. a stroke of 1e-14 mm on the flat road)."""
    ref = json.loads(REFERENCE.read_text())["cases"]
    for name, p, wheel, opts in two_line_cases():
        got = diffsusp.simulate(p, wheel, opts).metrics
        assert set(got) >= set(ref[name])
        for key, want in ref[name].items():
            np.testing.assert_allclose(got[key], want, rtol=1e-12, atol=1e-9, err_msg=f"{name} {key}")


def _positions(params):
    v = params.vehicle
    x = np.repeat(np.asarray(v.axle_x_m, dtype=float), 2)
    y = np.tile([0.5, -0.5], x.size // 2) * float(v.track_m)
    return x, y


def test_static_loads_three_groups_lever_rule():
    """3-point support, payload off centre: the reactions at the three group load centres by the lever rule
    (front centre (x_f, 0), rear ones (x_r, +-t/2)): F_front = M g (x_cg - x_r) / (x_f - x_r),
    F_rear = M g - F_front, F_left - F_right = 2 M g y_cg / t; every suspension of a group carries F_g / n_g.
    The model's split and its static pressure G L2 / (L1 A) agree to 1e-12."""
    n_lines, cg = 6, (0.4, -0.1)
    p = vehicle(n_lines, cg)
    groups = three_point(n_lines)
    st = model.statics(p, Options(groups=groups))
    x, _ = _positions(p)
    weight = float(p.vehicle.sprung_mass_kg) * GRAVITY
    x_f, x_r = np.mean(x[list(groups[0])]), np.mean(x[list(groups[1])])
    front = weight * (cg[0] - x_r) / (x_f - x_r)
    rear = weight - front
    left = 0.5 * (rear + 2 * weight * cg[1] / float(p.vehicle.track_m))
    want = np.array([front, left, rear - left]) / np.array([len(g) for g in groups])
    got = [float(np.asarray(st.load)[g[0]]) for g in groups]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    for k, g in enumerate(groups):
        np.testing.assert_array_equal(np.asarray(st.load)[list(g)], got[k])
    link = p.linkage
    a, j = float(link.a_rad), float(link.j_rad)
    ac = math.sqrt(0.7**2 + 0.3**2 - 2 * 0.7 * 0.3 * math.cos(a))
    ratio = (0.7 * 0.3 * math.sin(a) / ac) / (0.7 * math.cos(a - j))  # L1 / L2 at rest
    area = math.pi * float(p.cylinder.bore_m) ** 2 / 4
    np.testing.assert_allclose(np.asarray(st.group_pressure), want / (area * ratio), rtol=1e-12)


def test_static_loads_four_groups_minimum_energy():
    """4-point support, payload off centre: the loads satisfy the three equilibrium equations and are the
    minimum of sum n_g G_g^2 among their solutions (the rule of section 9): the KKT system solved here by
    NumPy, and the optimality condition sum n_g G_g z_g = 0 for the direction z that keeps equilibrium."""
    n_lines, cg = 5, (-0.3, 0.2)
    p = vehicle(n_lines, cg)
    groups = four_point(n_lines)
    got = np.array([float(np.asarray(model.statics(p, Options(groups=groups)).load)[g[0]]) for g in groups])
    x, y = _positions(p)
    n_g = np.array([len(g) for g in groups], dtype=float)
    C = np.array([n_g, [np.sum(y[list(g)] - cg[1]) for g in groups], [np.sum(cg[0] - x[list(g)]) for g in groups]])
    r = np.array([float(p.vehicle.sprung_mass_kg) * GRAVITY, 0.0, 0.0])
    kkt = np.block([[2 * np.diag(n_g), C.T], [C, np.zeros((3, 3))]])
    want = np.linalg.solve(kkt, np.concatenate([np.zeros(4), r]))[:4]
    np.testing.assert_allclose(got, want, rtol=1e-10)
    np.testing.assert_allclose(C @ got, r, rtol=1e-12, atol=1e-6)
    z = np.linalg.svd(C)[2][-1]  # the one direction of loads that keeps all three equations
    assert abs(np.sum(n_g * got * z)) < 1e-9 * np.sum(n_g * got)
    assert np.ptp(got) > 0.05 * np.mean(got)  # off centre: the groups carry different loads


@pytest.mark.parametrize("preset", [pytest.param("3-point", marks=pytest.mark.slow), "4-point"])  # the same code
def test_off_centre_start_stays_at_rest(preset):
    """A 2 s run on a flat road from the static state of an off-centre payload: the pressure bands stay below
    0.01 bar and the platform within a micrometre (the state is an exact equilibrium)."""
    p = vehicle(6, (0.4, -0.1), impact__force_N=0.0)
    opts = Options(groups=PRESETS[preset](6), duration_s=2.0, metrics_from_s=0.0, save_every=0)
    res = diffsusp.simulate(p, R.flat_road(), opts)
    assert np.max(res.metrics["pressure_band_bar"]) < 0.01
    assert float(res.metrics["height_change_mm"]) < 1e-3
    np.testing.assert_allclose(res.metrics["static_pressure_bar"], np.asarray(model.static_pressure(p, opts)) / BAR)


def test_bump_reaches_line_i_after_its_distance_behind_the_first():
    """A single bump on both tracks reaches axle line i at t = (s_bump + x_1 - x_i) / v: every cylinder's road
    input peaks then (to the sampling of the search)."""
    n_lines, v, s_bump = 4, 2.0, 3.0
    p = vehicle(n_lines)
    s = np.linspace(0.0, 20.0, 4001)
    h = 0.02 * np.exp(-(((s - s_bump) / 0.1) ** 2))
    wheel = R.profile_from_arrays(s, h, h, v)
    t = np.linspace(0.0, 8.0, 80001)
    lag = model.statics(p, Options(groups=three_point(n_lines))).lag
    y, _ = jax.vmap(lambda tt: R.evaluate(wheel, tt, lag))(jnp.asarray(t))
    x = np.repeat(lines(n_lines), 2)
    np.testing.assert_allclose(t[np.argmax(np.asarray(y), axis=0)], (s_bump + x[0] - x) / v, atol=2e-4)


def _bump(n_cylinders, seconds=3.0):
    t = np.arange(0, seconds + 1e-9, 1e-3)
    bump = np.where((t > 0.5) & (t < 0.7), 0.03 * np.sin(np.pi * (t - 0.5) / 0.2) ** 2, 0.0)
    rows = np.zeros((n_cylinders, t.size))
    rows[0], rows[2] = bump, np.roll(bump, 600)
    return R.corner_history(rows, 1e-3)


@pytest.mark.slow  # 9 s: the link's natural frequency (test_link_natural_frequency) stays in the fast suite; `make test-all` runs it
def test_links_converge_to_the_lumped_node():
    """Links on, 4-point support (one cylinder per group): as the links shorten the pressures tend to those
    of the lumped node whose volume holds the manifold's too (dead volume + V_m); the differences shrink
    with the link length (measured: 5e-3, 4e-4, 2e-5 bar at 2, 0.5, 0.02 m)."""
    p, vm = diffsusp.default_params(), 1e-3
    base = Options(groups=diffsusp.FOUR_POINT, duration_s=3.0, metrics_from_s=0.0, save_every=0)
    wheel = _bump(4)
    lumped = diffsusp.simulate(replace(p, cylinder__dead_volume_m3=float(p.cylinder.dead_volume_m3) + vm), wheel, base)
    errors = []
    for length in (2.0, 0.5, 0.02):
        pl = replace(p, link__length_m=length, link__manifold_volume_m3=vm)
        res = diffsusp.simulate(pl, wheel, Options(groups=diffsusp.FOUR_POINT, duration_s=3.0, metrics_from_s=0.0,
                                                   save_every=0, links=True))
        assert int(res.diverged_step) < 0
        errors.append(np.max(np.abs(res.metrics["pressure_band_bar"] - lumped.metrics["pressure_band_bar"])))
    print("link length 2, 0.5, 0.02 m: band differences", errors)
    assert errors[0] > errors[1] > errors[2] and errors[2] < 1e-3 * np.max(lumped.metrics["pressure_band_bar"])


def test_link_natural_frequency():
    """A link between its cylinder (compliance V_c / K) and a manifold (V_m / K), accumulators shut:
    the linearised model has the mode omega^2 = (K / V_c + K / V_m) / I_link (section 9), to 1 % (the
    piston is not quite held by the platform and wheel masses)."""
    p = replace(diffsusp.default_params(), accumulator__connected=0.0, link__length_m=1.0)
    opts = Options(groups=diffsusp.FOUR_POINT, links=True)
    lam = np.linalg.eigvals(np.asarray(model.linearise(p, opts)))
    v_c = float(p.cylinder.dead_volume_m3) + float(H.piston_area(p.cylinder)) * float(p.cylinder.oil_column_m)
    want = 2 * np.pi * float(H.link_frequency_hz(p.link, p.oil, v_c))
    near = lam[np.argmin(np.abs(np.abs(lam) - want))]
    assert abs(near.imag) > 5 * abs(near.real)  # an oscillation, lightly damped by the link's resistance
    assert abs(near) == pytest.approx(want, rel=1e-2)


@pytest.mark.slow  # 12 s: the links' convergence to the lumped node stays in the fast suite; `make test-all` runs it
def test_short_links_pass_the_step_check_and_stay_stable():
    """A 2 cm link has a 1 kHz mode (|lambda| dt = 6.6 at 1 ms): the linearly implicit method integrates it
    stably, so the step check does not refuse it, and the run stays finite."""
    from diffsusp.setup import build

    p = replace(diffsusp.default_params(), link__length_m=0.02)
    opts = Options(groups=diffsusp.FOUR_POINT, links=True, duration_s=2.0, metrics_from_s=0.0, save_every=0)
    assert np.max(np.abs(np.linalg.eigvals(np.asarray(model.linearise(p, opts))))) * opts.dt_s > 5
    assert build.step_check(p, opts, warn=lambda text: None) < 1.0
    assert float(model.step_amplification(p, opts, opts.dt_s)) <= 1 + 1e-9
    assert int(diffsusp.simulate(p, _bump(4, 2.0), opts).diverged_step) < 0


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_gradients_through_the_layout_match_finite_differences():
    """d(smooth pressure band) / d(cg_x_m, axle x of line 1) of a 3-line vehicle on a bump, by jax.grad and by
    central differences, to 1e-5 relative."""
    opts = Options(groups=three_point(3), duration_s=2.0, metrics_from_s=0.0, save_every=0)
    wheel = _bump(6, 2.0)
    base = vehicle(3, (0.2, 0.0))

    def loss(cg_x, x1):
        axle = base.vehicle.axle_x_m.at[0].set(x1)
        p = diffsusp.replace(base, vehicle__cg_x_m=cg_x, vehicle__axle_x_m=axle)
        return jnp.sum(diffsusp.simulate(p, wheel, opts).smooth["pressure_band_bar"])

    args = (jnp.asarray(0.2), jnp.asarray(float(base.vehicle.axle_x_m[0])))
    grads = jax.grad(loss, argnums=(0, 1))(*args)
    f = jax.jit(loss)
    for k, g in enumerate(grads):
        h = 1e-4
        up, down = list(args), list(args)
        up[k], down[k] = args[k] + h, args[k] - h
        fd = (f(*up) - f(*down)) / (2 * h)
        assert float(g) == pytest.approx(float(fd), rel=1e-5), k
        assert abs(float(g)) > 1e-3


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_a_batch_of_layouts_equals_single_runs():
    """A native batch whose trajectories differ in axle positions (B, N) and per-group volumes (B, G)
    equals the single runs to 1e-12."""
    opts = Options(groups=three_point(3), duration_s=1.5, metrics_from_s=0.0, save_every=50)
    base = vehicle(3, (0.2, 0.0))
    axles = jnp.stack([jnp.asarray(lines(3, s)) for s in (1.4, 1.5, 1.6)])
    volumes = jnp.array([[0.5e-3, 0.75e-3, 1e-3], [1e-3, 1e-3, 1e-3], [0.75e-3, 0.6e-3, 0.6e-3]])
    batch = diffsusp.replace(base, vehicle__axle_x_m=axles, accumulator__volume_m3=volumes)
    wheels = jax.tree.map(lambda a: jnp.stack([a] * 3), _bump(6, 1.5))
    got = diffsusp.simulate(batch, wheels, opts)
    for b in range(3):
        one = diffsusp.simulate(diffsusp.replace(base, vehicle__axle_x_m=axles[b], accumulator__volume_m3=volumes[b]),
                                _bump(6, 1.5), opts)
        for key in ("pressure_band_bar", "static_pressure_bar", "min_accumulator_oil_L"):
            np.testing.assert_allclose(got.metrics[key][b], one.metrics[key], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got.trace["pressure_bar"][b], one.trace["pressure_bar"], rtol=1e-12)


def test_labels_and_presets():
    assert cylinder_labels(2) == ("FL", "FR", "RL", "RR")
    assert cylinder_labels(3) == ("1L", "1R", "2L", "2R", "3L", "3R")
    assert three_point(2) == ((0, 1), (2,), (3,)) and four_point(2) == ((0,), (1,), (2,), (3,))
    assert three_point(6) == ((0, 1, 2, 3, 4, 5), (6, 8, 10), (7, 9, 11))
    assert four_point(5) == ((0, 2), (1, 3), (4, 6, 8), (5, 7, 9))


SIX = ["vehicle.axle_x_m=[3.75, 2.25, 0.75, -0.75, -2.25, -3.75]", "vehicle.track_m=1.8",
       "vehicle.sprung_mass_kg=204000"]
BAD = {
    "missing cylinder": ("hydraulics.groups", SIX + ["hydraulics.groups=[[1,2,3,4,5,6],[7,9,11],[8,10]]"]),
    "repeated cylinder": ("hydraulics.groups", SIX + ["hydraulics.groups=[[1,2,3,4,5,6],[7,9,11,12],[8,10,12]]"]),
    "cylinder above 2N": ("hydraulics.groups", ["hydraulics.groups=[[1,2],[3],[4],[5]]"]),
    "two groups": ("hydraulics.groups", ["hydraulics.groups=[[1,3],[2,4]]"]),
    "collinear centres": ("hydraulics.groups", SIX[:1] + ["hydraulics.groups=[[1,2,3,4],[5,6,7,8],[9,10,11,12]]"]),
    "unsorted axles": ("vehicle.axle_x_m", ["vehicle.axle_x_m=[2.5, 3.0]"]),
    "repeated axles": ("vehicle.axle_x_m", ["vehicle.axle_x_m=[2.5, 2.5, -2.5]"]),
    "one axle line": ("vehicle.axle_x_m", ["vehicle.axle_x_m=[2.5]"]),
    "per-group list length": ("accumulator.volume_L", ["accumulator.volume_L=[0.75, 1.0]"]),
    "wheelbase given": ("vehicle.wheelbase_m", ["vehicle.wheelbase_m=5.0"]),
    "cg outside the support": ("vehicle.cg_x_m", ["vehicle.cg_x_m=3.0"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_layout_is_one_line_exit_2_no_files(case, tmp_path, capsys):
    key, sets = BAD[case]
    out = tmp_path / "out"
    argv = ["simulate", "--out", str(out)] + [a for s in sets for a in ("--set", s)]
    argv += ["--set", "solver.duration_s=1", "--set", "solver.metrics_from_s=0"]
    assert cli.main(argv) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and key in err[0], err
    assert not out.exists() or not any(out.iterdir())


def test_wheelbase_error_says_what_to_write(capsys):
    assert cli.main(["simulate", "--out", "unused", "--set", "vehicle.wheelbase_m=6"]) == 2
    assert "axle_x_m = [3, -3]" in capsys.readouterr().err


def test_six_line_run_reports_every_cylinder(tmp_path):
    """diffsusp simulate on a 6-line vehicle with per-group accumulators: summary.json labels all 12
    cylinders, reports the static pressure of each and the layout with its stability angles; the CSV has a
    column per cylinder; the plan view is written."""
    out = tmp_path / "six"
    sets = SIX + ["vehicle.cg_x_m=0.3", "vehicle.cg_z_m=2.0", "accumulator.volume_L=[1.0, 0.75, 0.75]",
                  "solver.duration_s=2", "solver.metrics_from_s=0", "road.class=A",
                  "solver.dt_s=0.001"]  # a given step: the reports are under test here, not the step's pilot
    assert cli.main(["simulate", "--out", str(out)] + [a for s in sets for a in ("--set", s)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cylinders"] == list(cylinder_labels(6))
    static = summary["metrics"]["static_pressure_bar"]
    assert len(static) == 12 and static[0] > static[-1]  # the CG ahead of centre loads the front group more
    layout = summary["layout"]
    assert [g["cylinders"] for g in layout["groups"]] == [["1L", "1R", "2L", "2R", "3L", "3R"], ["4L", "5L", "6L"],
                                                          ["4R", "5R", "6R"]]
    assert 0 < layout["stability"]["min_angle_deg"] < 90
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert "p_6R_bar" in header and "p_FL_bar" not in header
    assert (out / "layout.png").stat().st_size > 10_000
