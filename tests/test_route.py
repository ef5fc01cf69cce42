"""Routes and the centre of gravity's height (docs/model.md section 10): a level straight route at the road's
speed is today's road; the steady bend, camber and braking load the groups as the three-group lever rule with
the moments M h (a_y + g theta_x) and M h (g theta_y - a_x); the route's motion and ground against closed forms;
bad segments refused in one line; the smooth stability angle's gradient against finite differences."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.core import model
from diffsusp.core import road as R
from diffsusp.core import route as RT
from diffsusp.core import vehicle as V
from diffsusp.errors import ConfigError
from diffsusp.setup import build
from diffsusp.setup import config as C
from diffsusp.units import GRAVITY

SPEED = 10 / 3.6
OPTS = diffsusp.Options(duration_s=2.0, dt_s=2e-3, save_every=50, metrics_from_s=0.5, method="rk4")  # the least to compile


def _level(speed=SPEED, length=1e3):
    """One level, straight segment at constant speed: today's road."""
    return RT.make([length], [0.0], [0.0], [0.0], [speed], speed, 5.0)


def test_the_motion_and_ground_of_a_route_are_the_closed_forms():
    """Constant acceleration along each segment (s, v, a from the speeds at its ends), standing once at rest, and
    the ground the integral of the grade with the raised-cosine transitions (their integral in closed form)."""
    r = RT.make([100.0, 50.0], [0.0, 0.08], [0.0, 0.02], [0.0, 0.01], [SPEED, 0.0], SPEED, 10.0)
    s, v, a = (np.asarray(q) for q in RT.motion(r, jnp.asarray([10.0, 36.0 + 10.0, 1e3])))
    t1 = 100.0 / SPEED  # the first segment at constant speed, then 50 m to rest: a = -v^2 / 100
    assert np.allclose([s[0], v[0], a[0]], [SPEED * 10.0, SPEED, 0.0], rtol=1e-14)
    dt = 46.0 - t1
    decel = SPEED**2 / 100.0
    np.testing.assert_allclose([s[1], v[1], a[1]], [100 + SPEED * dt - 0.5 * decel * dt**2, SPEED - decel * dt, -decel],
                               rtol=1e-12)
    np.testing.assert_allclose([s[2], v[2]], [150.0, 0.0], atol=1e-9)  # stood since reaching the end
    # Past the transition the ground is the grade's integral from its midpoint: z = 0.08 (s - 100) + y cross.
    z, slope, cross = (np.asarray(q) for q in RT.ground(r, jnp.asarray([50.0, 120.0, 200.0]), 1.2))
    np.testing.assert_allclose(z, [0.0, 0.08 * 20 + 1.2 * 0.02, 0.08 * 100 + 1.2 * 0.02], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(slope, [0.0, 0.08, 0.08], atol=1e-15)
    assert float(RT.curvature(r, 100.0)) == pytest.approx(0.005, rel=1e-12)  # halfway through the transition


@pytest.mark.parametrize("road", ["iso8608", pytest.param("flat", marks=pytest.mark.slow)])  # flat: the same path
def test_a_level_straight_route_at_the_roads_speed_is_todays_road(road):
    """No route, or one level straight segment at the road's speed, gives the same metrics and trace to 1e-12."""
    p = diffsusp.replace(diffsusp.default_params(), impact__time_s=jnp.asarray(1.0))
    if road == "flat":
        wheel = R.flat_road()
    else:
        wheel = R.iso8608_road(jax.random.PRNGKey(3), "B", length_m=R.road_length_m(2.0, SPEED), speed_mps=SPEED)
    today = diffsusp.simulate(p, wheel, OPTS)
    routed = diffsusp.simulate(p, dataclasses.replace(wheel, route=_level()), OPTS)
    for key, value in today.metrics.items():
        np.testing.assert_allclose(routed.metrics[key], value, rtol=1e-12, atol=1e-12, err_msg=key)
    for key, value in today.trace.items():
        np.testing.assert_allclose(routed.trace[key], value, rtol=1e-12, atol=1e-12, err_msg=key)
    assert {"ground_mm", "a_x_mps2", "a_y_mps2"} <= set(routed.trace) and not set(today.trace) & {"ground_mm"}


def _steady_state(params, wheel, opts, t=5.0):
    """The root of the right-hand side at time t (the route's accelerations steady there) that keeps the
    quantities the model conserves (each group's oil: the left null vectors of its Jacobian at rest) at their
    rest values: Newton's method on the scaled state; (state, its largest scaled rate)."""
    x0 = x = model.static_state(params, opts)
    rates = jax.jit(lambda x: model.frame(jnp.asarray(t), x, params, wheel, opts).rates)
    jac = jax.jit(jax.jacfwd(lambda x: model.frame(jnp.asarray(t), x, params, wheel, opts).rates))
    scale = np.asarray(model.state_scale(model.layout(opts), x.dtype))
    J0 = np.asarray(jac(x0)) * scale[None, :] / scale[:, None]
    u, sv, _ = np.linalg.svd(J0)
    # Rows c with c J = 0 (c y constant in time): one per group's oil. Their singular values are rounding (1e-18 of
    # the largest here), the smallest others 1e-8 of it: the threshold sits in the middle of that gap.
    kept = u[:, sv < 1e-13 * sv[0]].T
    assert len(kept) == len(opts.groups), sv[-5:] / sv[0]
    for _ in range(15):
        f = np.asarray(rates(x)) / scale
        if np.max(np.abs(f)) < 1e-11:
            break
        J = np.asarray(jac(x)) * scale[None, :] / scale[:, None]
        drift = kept @ ((np.asarray(x) - np.asarray(x0)) / scale)
        step = np.linalg.lstsq(np.vstack([J, kept]), -np.concatenate([f, drift]), rcond=1e-12)[0]
        x = x + step * scale
    return x, float(np.max(np.abs(np.asarray(rates(x)) / scale)))


@pytest.mark.parametrize("case", ["bend", "camber", "braking"])
def test_steady_group_loads_are_the_lever_rule_with_the_height_moments(case):
    """At the model's steady state (the root of its right-hand side) in a steady bend (a_y = v^2 / R), on a
    steady cross-slope, and braking at a constant a_x, the suspensions carry the weight and the extra moments
    M h (a_y + g theta_x) and M h (g theta_y - a_x), theta the steady attitude, to 1e-9; the groups' loads are
    the three-group lever rule with those moments to 1 % (docs/model.md section 10)."""
    h = 2.5
    p = diffsusp.replace(diffsusp.default_params(), impact__force_N=jnp.asarray(0.0), vehicle__cg_z_m=jnp.asarray(h),
                         vehicle__cg_y_m=jnp.asarray(0.05))
    opts = diffsusp.Options()
    speed = 15 / 3.6
    segments = {  # one segment from s = 0 on, so that nothing changes along it
        "bend": ([1e4], [0.0], [0.0], [1 / 40.0], [speed], speed),
        "camber": ([1e4], [0.0], [0.04], [0.0], [0.0], 0.0),  # standing on the slope
        "braking": ([100.0], [0.0], [0.0], [0.0], [0.0], speed),  # 100 m to rest: a steady deceleration for 48 s
    }[case]
    wheel = dataclasses.replace(R.flat_road(), route=RT.make(*segments, 0.0))
    x, residual = _steady_state(p, wheel, opts)
    assert residual < 1e-9, residual
    fr = model.frame(jnp.asarray(5.0), x, p, wheel, opts)
    st = model.statics(p, opts)
    G = np.asarray(fr.suspension_force)
    theta_x, theta_y = float(x[1]), float(x[2])
    s, v, ax = (float(q) for q in RT.motion(wheel.route, 5.0))
    ay = v * v * float(RT.curvature(wheel.route, s))
    veh = p.vehicle
    M, a, b = float(veh.sprung_mass_kg), np.asarray(st.arms.a), np.asarray(st.arms.b)
    # The platform at rest in the moving frame: weight, the suspensions' forces and the moments of the horizontal
    # tyre forces h below the centre of gravity, exactly (to 1e-9 of M g and of M g times the track).
    W = M * GRAVITY
    np.testing.assert_allclose(G.sum(), W, rtol=1e-9)
    np.testing.assert_allclose((a * G).sum(), -M * h * (ay + GRAVITY * theta_x), atol=1e-9 * W * 2.4)
    np.testing.assert_allclose((b * G).sum(), -M * h * (GRAVITY * theta_y - ax), atol=1e-9 * W * 2.4)
    # The lever rule of the three groups' load centres with those moments: the groups' loads to 1 %, the
    # difference being the two suspensions of a group at different strokes (the linkage's ratio L1/L2 changes
    # with the stroke, so their forces differ at one pressure); the rule itself holds for equal forces.
    C3 = np.array([[len(g), sum(a[i] for i in g), sum(b[i] for i in g)] for g in opts.groups]).T
    rhs = [W, -M * h * (ay + GRAVITY * theta_x), -M * h * (GRAVITY * theta_y - ax)]
    per_suspension = np.linalg.solve(C3, rhs)
    got = np.array([G[list(g)].mean() for g in opts.groups])
    np.testing.assert_allclose(got, per_suspension, rtol=1e-2)
    # The case does tilt the platform the way it should (theta_x > 0 lifts the left side: the inner side of a left bend; theta_y > 0 the rear: braking).
    moved = {"bend": ay > 0.4 and theta_x > 0, "camber": theta_x > 0.02, "braking": ax < -0.05 and theta_y > 0}[case]
    assert moved, (ay, theta_x, theta_y, ax)


def test_bad_route_segments_are_refused_in_one_line():
    """Each with the key of the segment and what is allowed (the command line turns it into exit 2)."""
    base = ["vehicle.cg_z_m=2.0"]
    cases = {
        "route.segments[0].length_m": "route.segments=[{length_m=0.0}]",
        "route.segments[1].length_m": "route.segments=[{length_m=10.0}, {length_m=-5.0}]",
        "route.segments[0].grade_percent": "route.segments=[{length_m=10.0, grade_percent=31.0}]",
        "route.segments[0].cross_slope_percent": "route.segments=[{length_m=10.0, cross_slope_percent=nan}]",
        "route.segments[0].speed_kmh": "route.segments=[{length_m=10.0, speed_kmh=-1.0}]",
        "route.segments[0].radius_m": "route.segments=[{length_m=10.0, radius_m=1.0}]",
        "route.segments[0].curve": "route.segments=[{length_m=10.0, curve=1.0}]",
        "route.transition_m": "route.transition_m=-1.0",
        "vehicle.cg_z_m": "vehicle.cg_z_m=-0.5",
    }
    for key, text in cases.items():
        with pytest.raises(ConfigError) as e:
            C.load_config(None, base + [text])
        assert e.value.key == key, (key, e.value.key, str(e.value))
    steep = C.load_config(None, base + ["route.segments=[{length_m=10.0, grade_percent=20.0}]"])
    assert any("grade_percent = 20" in w and "small-angle" in w for w in C.implausible(steep))


def test_the_route_of_a_config_and_its_road_length():
    """Speeds default to the previous segment's (the first to road.speed_kmh); the random road covers the
    distance the route reaches in the run, and the stability needs the centre of gravity's height."""
    cfg = C.load_config(None, ["route.segments=[{length_m=20.0, speed_kmh=5.0}, {length_m=30.0, grade_percent=8}]",
                               "solver.duration_s=40", "vehicle.cg_z_m=2.0"])
    assert [s["speed_kmh"] for s in C.route_segments(cfg)] == [5.0, 5.0]
    route = build.route_of(cfg)
    np.testing.assert_allclose(np.asarray(route.grade), [0.0, 0.08])
    travel = build.travel_m(cfg)
    t20 = 20.0 / ((10.0 + 5.0) / 2 / 3.6)  # the first segment at its mean speed
    assert travel == pytest.approx(20.0 + 5 / 3.6 * (40.0 - t20), rel=1e-12)
    wheel = build.wheel_input(cfg, warn=lambda m: None)
    assert float(wheel.step) * (wheel.h.shape[-1] - 1) >= travel
    assert build.to_options(cfg, dt_s=1e-3).support != ()
    assert build.to_options(C.load_config(None, []), dt_s=1e-3).support == ()


@pytest.mark.slow  # a gradient program of its own (30 s); the fast sibling: test_the_stability_angle_of_a_vehicle_at_rest_is_the_static_geometrys
def test_the_smooth_stability_angle_has_the_gradient_of_its_finite_differences():
    """d(smooth smallest stability angle) / d(cg_z_m, the bend's end speed, the accumulator volume) against
    central differences on a short run in a bend."""
    opts = dataclasses.replace(OPTS, support=(0, 2, 1), duration_s=1.0)  # (FL+FR) (RR) (RL) counter-clockwise

    def angle(h, speed, volume):
        p = diffsusp.replace(diffsusp.default_params(), vehicle__cg_z_m=h, accumulator__volume_m3=volume,
                             impact__force_N=jnp.asarray(0.0))
        r = RT.make([3.0, 100.0], [0.0, 0.0], [0.0, 0.02], [0.0, 1 / 30.0], [SPEED, 0.0], SPEED, 2.0)
        r = dataclasses.replace(r, speed_mps=jnp.stack([jnp.asarray(SPEED, dtype=float), speed]))
        return diffsusp.simulate(p, dataclasses.replace(R.flat_road(), route=r), opts).smooth["min_stability_angle_deg"]

    x0 = (jnp.asarray(2.0), jnp.asarray(8 / 3.6), jnp.asarray(0.75e-3))
    grads = jax.grad(angle, argnums=(0, 1, 2))(*x0)
    f = jax.jit(angle)
    for i, (g, step) in enumerate(zip(grads, (1e-4, 1e-4, 1e-8))):
        up = list(x0); up[i] = x0[i] + step  # noqa: E702
        dn = list(x0); dn[i] = x0[i] - step  # noqa: E702
        fd = (float(f(*up)) - float(f(*dn))) / (2 * step)
        assert abs(float(g) - fd) <= 1e-4 * max(abs(fd), 1e-3), (i, float(g), fd)
    assert float(grads[0]) < 0  # a taller load is less stable


def test_the_stability_angle_of_a_vehicle_at_rest_is_the_static_geometrys():
    """Standing level, P is the centre of gravity: the angles are those of layout.py's support polygon."""
    from diffsusp.core import layout

    p = diffsusp.replace(diffsusp.default_params(), vehicle__cg_z_m=jnp.asarray(2.0), vehicle__cg_x_m=jnp.asarray(0.3))
    opts = diffsusp.Options()
    centres = layout.group_centres([2.5, -2.5], 2.4, opts.groups)
    order = tuple(layout.hull_order(centres))
    st = model.statics(p, opts)
    got = np.asarray(V.stability_angles(p.vehicle, st.arms, opts.groups, order, (0.0, 0.0), None))
    static = layout.stability_angles(layout.support_polygon(centres), (0.3, 0.0), 2.0)
    np.testing.assert_allclose(np.sort(got), np.sort(np.asarray(static.angle_deg)), rtol=1e-12)


@pytest.mark.slow  # four programs (two batches, blocks, single: 40 s); the fast sibling: tests/test_shapes.py's route shapes
def test_a_batch_of_routes_equals_the_single_runs():
    """A native batch of two routes (different speeds: the route's leaves with a batch axis) gives each run's
    metrics, the stability's included, to 1e-9 of the single runs; so does a batch that shares the route's ground
    (only the speeds with a batch axis: one table over the faster run's span, whose cubic differs from each run's
    own by far less than the tolerance), whole and in native blocks of one."""
    opts = dataclasses.replace(OPTS, duration_s=1.0, metrics_from_s=0.25, support=(0, 2, 1))
    p = diffsusp.replace(diffsusp.default_params(), vehicle__cg_z_m=jnp.asarray(2.0), impact__time_s=jnp.asarray(0.5))
    base = R.iso8608_road(jax.random.PRNGKey(1), "B", length_m=R.road_length_m(1.0, 2 * SPEED), speed_mps=SPEED)
    wheels = [dataclasses.replace(base, route=RT.make([2.0, 50.0], [0.0, 0.05], [0.0, 0.03], [0.0, 1 / 30],
                                                      [v, 0.5 * v], v, 2.0)) for v in (SPEED, 1.5 * SPEED)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *wheels)
    shared = dataclasses.replace(stacked, route=dataclasses.replace(
        wheels[0].route, speed_mps=stacked.route.speed_mps, start_speed_mps=stacked.route.start_speed_mps))
    assert RT.geometry_batched(stacked.route) and not RT.geometry_batched(shared.route)
    batches = [diffsusp.simulate(p, w, o) for w, o in ((stacked, opts), (shared, opts),
                                                      (shared, dataclasses.replace(opts, batch_block=1)))]
    for b, wheel in enumerate(wheels):
        for key, value in diffsusp.simulate(p, wheel, opts).metrics.items():
            for batch in batches:
                np.testing.assert_allclose(batch.metrics[key][b], value, rtol=1e-9, atol=1e-9, err_msg=key)


def test_the_route_table_the_steps_read_is_the_route():
    """The run looks the route's ground up in a table sampled once (route.table, cubic Hermite) instead of
    evaluating its transitions at every step: on a 70 m ramp with 5 m transitions the table's height is within
    1e-8 m of the closed form, its grade and cross-slope within 1e-6, and its curvature within 1e-6 of 1/30 m."""
    r = RT.make([20.0, 30.0, 200.0], [0.0, 0.08, -0.02], [0.0, 0.02, 0.0], [0.0, 1 / 30, 0.0], [3.0] * 3, 3.0, 5.0)
    s = jnp.linspace(-7.9, 60.9, 7001)

    @jax.jit  # the table, its lookup and the closed form in one program
    def table_and_closed_form(r, s):
        return RT.lookup(RT.table(r, -8.0, 61.0), s), RT.surface(r, s) + (RT.curvature(r, s),)

    got, closed = table_and_closed_form(r, s)
    for value, want, tol in zip(got, closed, (1e-8, 1e-6, 1e-6, 1e-4, 1e-6 / 30)):
        assert float(jnp.max(jnp.abs(value - want))) < tol


def _steady_bend(h=2.5, speed=15 / 3.6, radius=40.0):
    """(params, wheel, opts with the support, the steady state) of the default vehicle in a steady left bend."""
    from diffsusp.core import layout

    p = diffsusp.replace(diffsusp.default_params(), impact__force_N=jnp.asarray(0.0), vehicle__cg_z_m=jnp.asarray(h),
                         vehicle__cg_y_m=jnp.asarray(0.05))
    order = tuple(int(g) for g in layout.hull_order(layout.group_centres([2.5, -2.5], 2.4, diffsusp.Options().groups)))
    opts = diffsusp.Options(support=order)
    wheel = dataclasses.replace(R.flat_road(), route=RT.make([1e4], [0.0], [0.0], [1 / radius], [speed], speed, 0.0))
    x, residual = _steady_state(p, wheel, opts)
    assert residual < 1e-9, residual
    return p, wheel, opts, x


def test_the_stability_angle_of_a_steady_bend_is_the_static_geometrys_at_p():
    """At the model's steady state in a bend its stability angle is layout.py's static one with P at the steady
    attitude, P = (x_cg + h (theta_y - a_x / g), y_cg - h (theta_x + a_y / g)) (docs/model.md section 10), to
    1e-9 deg; P moved by h a_y / g alone (the rigid vehicle) misses it by more than 0.1 deg."""
    from diffsusp.core import layout

    h, speed = 2.5, 15 / 3.6
    p, wheel, opts, x = _steady_bend(h, speed)
    theta_x, theta_y, ay = float(x[1]), float(x[2]), speed * speed / 40.0
    st = model.statics(p, opts)
    steady = float(jnp.min(V.stability_angles(p.vehicle, st.arms, opts.groups, opts.support, (x[1], x[2]), (0.0, ay))))
    poly = layout.support_polygon(layout.group_centres([2.5, -2.5], 2.4, opts.groups))
    P = (h * theta_y, 0.05 - h * (theta_x + ay / GRAVITY))
    assert steady == pytest.approx(layout.stability_angles(poly, P, h).min_angle_deg, abs=1e-9)
    rigid = layout.stability_angles(poly, (0.0, 0.05 - h * ay / GRAVITY), h).min_angle_deg
    assert abs(rigid - steady) > 0.1  # the platform's own roll moves P too


@pytest.mark.slow  # a 30 s run (8 s); the fast siblings: the steady state's loads and angle above
def test_a_run_in_a_steady_bend_approaches_its_steady_state():
    """Entering the bend at speed (a_y a step at t = 0) rings the lightly damped platform modes (heave's damping
    ratio is 0.4 %); 30 s later the groups' loads are within 0.5 % of the steady state's and the stability
    angle within 0.02 deg (the road flat: only the bend moves it)."""
    from diffsusp.core import hydraulics as H

    p, wheel, opts, x = _steady_bend()
    st = model.statics(p, opts)
    steady = float(jnp.min(V.stability_angles(p.vehicle, st.arms, opts.groups, opts.support, (x[1], x[2]),
                                              (0.0, (15 / 3.6) ** 2 / 40.0))))
    fr = model.frame(jnp.asarray(5.0), x, p, wheel, opts)
    static = H.group_sum(st.load + p.vehicle.unsprung_mass_kg * GRAVITY, opts.corner_group, len(opts.groups))
    loads = np.asarray(H.group_sum(fr.tyre_force, opts.corner_group, len(opts.groups)) / static)
    run = diffsusp.simulate(p, wheel, dataclasses.replace(opts, duration_s=30.0 + 4e-3, dt_s=4e-3, method="rosenbrock",
                                                          save_every=7500, metrics_from_s=1.0))
    assert float(run.trace["t_s"][-1]) == pytest.approx(30.0)
    np.testing.assert_allclose(np.asarray(run.trace["group_load_fraction"])[-1], loads, rtol=5e-3)
    assert float(run.trace["stability_angle_deg"][-1]) == pytest.approx(steady, abs=0.02)


def test_a_montecarlo_study_scales_the_routes_speeds_and_reports_its_stability():
    """montecarlo.speeds_kmh scales a route's whole speed profile (every segment's speed times speed /
    road.speed_kmh); the road covers the fastest case's distance; the stability criterion runs per road, a
    faster bend the less stable (one program for both cases)."""
    from diffsusp.studies.montecarlo import study as MC

    extra = ["vehicle.cg_z_m=2.0", "road.speed_kmh=10", "solver.duration_s=2", "solver.dt_s=0.002",
             "solver.method=rk4", "solver.metrics_from_s=0.5", "impact.force_N=0", "montecarlo.n_roads=2",
             "route.segments=[{length_m=3.0, speed_kmh=10.0}, {length_m=200.0, radius_m=20.0, speed_kmh=20.0}]",
             "montecarlo.speeds_kmh=[5, 10]", 'montecarlo.criteria=["min_stability_angle_deg < 7"]']
    study = MC.load(None, extra, warn=lambda text: None)
    speeds = np.asarray(study.route_of_case.speed_mps) * 3.6
    np.testing.assert_allclose(speeds, [[5.0, 10.0], [10.0, 20.0]], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(study.route_of_case.start_speed_mps) * 3.6, [5.0, 10.0], rtol=1e-12)
    assert study.road_length_m >= build.travel_m(C.at_speed(study.cfg, 10.0))
    # The cases differ in their speeds only: the batch shares the route's ground (one table of it)
    varied = MC.road_program(study).route_varied
    assert varied == tuple(f.name in ("speed_mps", "start_speed_mps") for f in dataclasses.fields(RT.Route))
    out = MC.compute_items(study, np.arange(4))  # item = road * n_cases + case
    angle = out["min_stability_angle_deg"].reshape(2, 2)  # (road, case)
    assert np.all(np.isfinite(angle)) and np.all(angle[:, 1] < angle[:, 0] - 0.1), angle


def test_stability_criteria_and_constraints_need_the_centre_of_gravitys_height():
    """Listing min_stability_angle_deg in a Monte-Carlo study, or the stability constraint in a sizing,
    without vehicle.cg_z_m is refused naming cg_z_m; designs whose routes differ in their number of segments
    are refused naming route.segments."""
    from diffsusp.studies.design import study as D
    from diffsusp.studies.montecarlo import study as MC

    with pytest.raises(ConfigError) as e:
        MC.load(None, ['montecarlo.criteria=["min_stability_angle_deg < 7"]'], warn=lambda text: None)
    assert e.value.key == "vehicle.cg_z_m" and "min_stability_angle_deg" in str(e.value)
    tall = MC.load(None, ["solver.dt_s=0.001", 'montecarlo.criteria=["min_stability_angle_deg < 7"]',
                          'montecarlo.designs=[{name="tall", "vehicle.cg_z_m"=2.0}]'], warn=lambda text: None)
    assert tall.opts.support  # the base config's height is 0, the design's is not
    assert not MC.load(None, ["solver.dt_s=0.001", "vehicle.cg_z_m=2.0"], warn=lambda text: None).opts.support
    with pytest.raises(ConfigError) as e:
        MC.load(None, ["vehicle.cg_z_m=2.0", "route.segments=[{length_m=10.0}]", "solver.dt_s=0.001",
                       'montecarlo.designs=[{name="a"}, {name="b", "route.segments"=[{length_m=5.0}, {length_m=5.0}]}]'],
                warn=lambda text: None)
    assert e.value.key == "route.segments" and "'b'" in str(e.value)
    cfg = C.load_config(None, ['design.constraints=["impact", "stability"]'], sections=(D.SECTION,))
    with pytest.raises(ConfigError) as e:
        D.make_problem(cfg, warn=lambda text: None)
    assert e.value.key == "vehicle.cg_z_m" and "stability" in str(e.value)


def test_the_files_and_figures_of_a_run_with_stability(tmp_path):
    """summary.json lists the groups (G1..) beside the per-group metrics and names the weakest edge by its two
    groups; timeseries.csv labels the per-group columns G1..; the figures draw (synthetic trace, no run)."""
    from diffsusp.io import layout_plots, plots, report

    opts = diffsusp.Options(support=(0, 2, 1))
    n = 200
    t = np.linspace(0.0, 20.0, n)
    metrics = {"static_pressure_bar": np.full(4, 60.0), "min_stability_angle_deg": np.asarray(9.5),
               "min_stability_time_s": np.asarray(12.0), "min_stability_edge": np.asarray(1.0),
               "min_group_load_fraction": np.array([0.9, 0.8, 0.95])}
    doc = report.summary(metrics, {}, {}, {}, opts)
    assert doc["groups"] == ["G1", "G2", "G3"] and doc["metrics"]["min_stability_edge"] == ["G3", "G2"]
    trace = {"t_s": t, "pressure_bar": np.full((n, 4), 60.0), "height_mm": np.zeros(n),
             "stability_angle_deg": 10 + np.cos(t), "group_load_fraction": np.ones((n, 3)),
             "route_s_m": 2.0 * t, "speed_kmh": np.full(n, 7.2), "resultant_x_m": 0.1 * np.sin(t),
             "resultant_y_m": 0.05 * np.cos(t)}
    names, _ = report.timeseries_columns(trace)
    assert {"group_load_G1_fraction", "group_load_G3_fraction", "stability_angle_deg"} <= set(names)
    plots.plot_simulation(trace, metrics, tmp_path / "s.png", segment_ends_m=[10.0, 50.0], stability_limit_deg=7.0)
    plots.plot_route(RT.make([10.0, 30.0], [0.0, 0.08], [0.0, 0.02], [0.0, 1 / 30], [2.0, 2.0], 2.0, 5.0), trace,
                     tmp_path / "r.png")
    layout_plots.plan_view([2.5, -2.5], 2.4, opts.groups, (0.0, 0.0), ["FL", "FR", "RL", "RR"], 2.0,
                           resultant=(trace["resultant_x_m"], trace["resultant_y_m"], trace["stability_angle_deg"]),
                           limit_deg=7.0).savefig(tmp_path / "l.png")
    assert all((tmp_path / f).stat().st_size > 20_000 for f in ("s.png", "r.png", "l.png"))


@pytest.mark.parametrize("name", ["ramp", "bend"])
def test_the_shipped_route_examples_load_as_documented(name):
    """configs/ramp.toml and bend.toml: the 6-line module with the 150 t transformer (3.0 m), a 3-point support
    whose weakest side is 8.4 deg at rest, the ramp's 8 % up to a stop, the bend's 25 m radius on 1 % camber."""
    import pathlib

    from diffsusp.core import layout

    path = pathlib.Path(__file__).resolve().parent.parent / "configs" / f"{name}.toml"
    cfg = C.load_config(str(path), [])
    veh = cfg["vehicle"]
    assert veh["cg_z_m"] == 3.0 and veh["sprung_mass_kg"] == 204000.0 and len(veh["axle_x_m"]) == 6
    groups = [tuple(i - 1 for i in g) for g in C.groups_of(cfg)]
    st = layout.layout_stability(veh["axle_x_m"], veh["track_m"], groups, (veh["cg_x_m"], veh["cg_y_m"]), veh["cg_z_m"])
    assert st.min_angle_deg == pytest.approx(8.37, abs=0.01)
    segments = C.route_segments(cfg)
    if name == "ramp":
        assert [g["grade_percent"] for g in segments] == [0.0, 8.0, 8.0] and segments[-1]["speed_kmh"] == 0.0
        assert build.travel_m(cfg) == pytest.approx(38.0, abs=1e-9)  # it stops at the route's end and stands
    else:
        assert segments[1]["radius_m"] == 25.0 and segments[1]["cross_slope_percent"] == 1.0


def test_a_last_good_state_outside_the_support_is_diagnosed_as_tipped():
    """diagnose() on a state rolled 0.3 rad to the right with a tall load in a bend (no run): the cause is the
    tipping, over the right edge, naming vehicle.cg_z_m and route.segments; upright, it is not."""
    from diffsusp.core.simulate import TIPPED, diagnose

    from diffsusp.core import layout

    p = diffsusp.replace(diffsusp.default_params(), vehicle__cg_z_m=jnp.asarray(2.5))
    order = tuple(int(g) for g in layout.hull_order(layout.group_centres([2.5, -2.5], 2.4, diffsusp.Options().groups)))
    opts = diffsusp.Options(support=order)
    wheel = dataclasses.replace(R.flat_road(), route=RT.make([1e4], [0.0], [0.0], [1 / 40.0], [SPEED], SPEED, 0.0))
    x = model.static_state(p, opts)
    x_tipped = x.at[1].set(-0.3)  # > 0 lifts the left: -0.3 rad lifts the right side, P far to the right

    def result(state):
        zeros = {}
        return diffsusp.Result(zeros, zeros, {}, state, jnp.asarray(10), jnp.asarray(0))

    cause, advice = diagnose(result(x_tipped), p, opts, wheel)
    assert cause == TIPPED and "vehicle.cg_z_m" in advice and "route.segments" in advice, advice
    assert diagnose(result(x), p, opts, None)[0] != TIPPED


@pytest.mark.slow  # a 6-line run to its divergence (10 s); the fast sibling: the diagnosis of a tipped state above
def test_a_vehicle_that_tips_over_in_a_bend_is_diagnosed_as_tipped():
    """configs/bend.toml at 14 km/h tips over (the platform rolls until the linkage runs out): the divergence's
    cause is the tipping, over the edge it tipped, with the keys that change it, not the linkage or the road."""
    import pathlib

    from diffsusp.core.simulate import TIPPED, SimulationError, check, diagnose, simulate

    path = pathlib.Path(__file__).resolve().parent.parent / "configs" / "bend.toml"
    cfg = C.load_config(str(path), ["road.speed_kmh=14", "solver.dt_s=0.001", "solver.duration_s=6",
                                    "road.kind=flat"])
    run = build.run(cfg, lambda text: None)
    result = simulate(run.params, run.wheel, dataclasses.replace(run.opts, save_every=0))
    cause, advice = diagnose(result, run.params, run.opts, run.wheel)
    assert cause == TIPPED and "G3-G1" in advice and "vehicle.cg_z_m" in advice and "route.segments" in advice
    with pytest.raises(SimulationError, match="tipped over"):
        check(result, run.opts, run.params, run.wheel)
