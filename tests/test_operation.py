"""Lifting, lowering and levelling (docs/model.md section 11): the supply circuit against its closed forms, the
levelling loop's stability, the event metrics and their gradients, and the refusals of a circuit that cannot
work. Runs are short (a few seconds at 2.5 ms) and share one set of options where the physics allows."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffsusp.core import hydraulics as H
from diffsusp.core import kinematics as K
from diffsusp.core import model
from diffsusp.core import operation as OP
from diffsusp.core import params as P
from diffsusp.core import road as R
from diffsusp.core.simulate import simulate
from diffsusp.errors import ConfigError
from diffsusp.setup import build
from diffsusp.setup import config as C
from diffsusp.units import BAR, LITRE, MM

DT = 2.5e-3
OPTS = P.Options(dt_s=DT, duration_s=4.0, save_every=4, operation=True)
# One compiled program each for the frame and the linearisation of OPTS (op by op they take seconds per call).
frame = jax.jit(model.frame, static_argnums=4)
linearise = jax.jit(model.linearise, static_argnums=1)


def lift(params=None, start=0.5, height=0.02, rate=0.02, mode="compensated", gains=(0.0, 0.0), **changes):
    """The params with one event and the accumulators' mode (connected, isolated, compensated)."""
    p = P.default_params() if params is None else params
    iso, comp = {"connected": (0.0, 0.0), "isolated": (1.0, 0.0), "compensated": (1.0, 1.0)}[mode]
    f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
    return P.replace(p, operation__event_start_s=f([start]), operation__event_height_m=f([height]),
                     operation__event_rate_mps=f([rate]), operation__isolate=f(iso), operation__compensate=f(comp),
                     operation__k_p_per_s=f(gains[0]), operation__k_i_per_s2=f(gains[1]), impact__force_N=f(0.0),
                     **changes)


def test_the_command_changes_the_height_by_exactly_the_events_with_a_smooth_velocity():
    op = lift(height=0.1, rate=0.01).operation
    t = np.linspace(0.0, 20.0, 20001)
    z, v = (np.asarray(a) for a in OP.command(jnp.asarray(t), op))
    end = 0.5 + 10.0 + 2.0  # start + |h| / rate + blend
    assert float(OP.event_ends(op)[0]) == pytest.approx(end)
    assert z[t >= end] == pytest.approx(0.1, abs=1e-12) and np.all(z[t <= 0.5] == 0)
    assert np.max(v) == pytest.approx(0.01, rel=1e-12)  # the hold at the rate
    np.testing.assert_allclose(np.gradient(z, t), v, atol=1e-6)  # v is z's rate
    assert np.max(np.abs(np.diff(v))) < 0.01 * np.pi / 4.0 * 1e-3 * 1.01  # no velocity step: a blend of 2 s
    short = lift(height=0.005, rate=0.01).operation  # shorter than its blend: never at full rate, same height
    zs, vs = OP.command(jnp.asarray([30.0]), short)
    assert float(zs[0]) == pytest.approx(0.005, abs=1e-12) and float(OP.event_ends(short)[0]) == pytest.approx(3.0)


@pytest.mark.parametrize("preset", [None, pytest.param("configs/module_6_lines.toml", marks=pytest.mark.slow)])
def test_without_levelling_events_and_relief_flow_todays_runs_are_unchanged(preset):
    """The circuit with its valves shut adds states that stay at rest: the two-line default and the 6-line preset
    (slow; the same code as the default's) give today's metrics (to 1e-12 of the static pressure) on a road."""
    for cfg in (C.load_config(preset),):
        params, opts = build.to_params(cfg), dataclasses.replace(build.to_options(cfg, dt_s=DT), duration_s=2.0,
                                                                   save_every=0, metrics_from_s=0.5)
        assert not opts.operation  # no [operation] asked for: the circuit is not in the model
        params = P.replace(params, impact__time_s=jnp.asarray(1.0))
        wheel = R.iso8608_road(jax.random.PRNGKey(0), "C", length_m=10.0, speed_mps=3.0)
        base = simulate(params, wheel, opts).metrics
        on = simulate(params, wheel, dataclasses.replace(opts, operation=True)).metrics
        for k, v in base.items():
            np.testing.assert_allclose(on[k], v, atol=1e-12 * 300.0, rtol=0, err_msg=k)
        assert np.all(np.asarray(on["relief_oil_L"]) < 1e-12)


def _state_with(opts, params, **entries):
    lay = model.layout(opts)
    x = model.static_state(params, opts)
    for name, value in entries.items():
        x = x.at[getattr(lay, name)].set(value)
    return x


def test_a_constant_valve_flow_into_a_blocked_node_raises_its_pressure_at_k_q_over_v():
    """Cylinders held, accumulators shut off: dp/dt = K_eff Q_v / V_node in the group the valve feeds."""
    params = P.replace(P.default_params(), accumulator__connected=jnp.asarray(0.0))
    q = 20.0 * LITRE / 60.0
    x = _state_with(OPTS, params, valve_flow=jnp.asarray([q, 0.0, 0.0]))
    fr = frame(jnp.asarray(0.0), x, params, R.flat_road(), OPTS)
    lay = model.layout(OPTS)
    v_node = H.node_volumes(jnp.zeros(4), params.cylinder, OPTS.corner_group, 3)
    expected = params.oil.bulk_modulus_Pa * q / v_node[0]
    np.testing.assert_allclose(fr.rates[lay.pressure], [expected, 0.0, 0.0], rtol=1e-9, atol=1e-9 * expected)


def test_a_relief_valve_holds_its_set_pressure_plus_the_override_at_its_rated_flow():
    op = P.Operation()
    at = jnp.asarray([op.relief_Pa + op.relief_override_Pa])
    assert float(OP.relief_flow(at, op)[0]) == pytest.approx(op.relief_flow_m3s, rel=1e-9)
    assert float(OP.relief_flow(jnp.asarray([op.relief_Pa - 5 * BAR]), op)[0]) == 0.0  # shut below
    # the equilibrium of a node fed its rated flow: the relief's flow out equals it
    params = P.replace(P.default_params(), accumulator__connected=jnp.asarray(0.0),
                       operation__pump_flow_m3s=jnp.asarray(1.0))  # no sharing of the pump's flow
    p_hold = op.relief_Pa + op.relief_override_Pa
    x = _state_with(OPTS, params, valve_flow=jnp.full(3, op.relief_flow_m3s), pressure=jnp.full(3, p_hold))
    fr = frame(jnp.asarray(0.0), x, params, R.flat_road(), OPTS)
    rates = fr.rates[model.layout(OPTS).pressure] / (params.oil.bulk_modulus_Pa / 4e-3)
    assert np.max(np.abs(np.asarray(rates))) < 1e-3 * op.relief_flow_m3s  # the pump still delivers at 310 bar


def test_the_compensated_accumulator_follows_its_cylinder_with_the_stated_time_constant():
    """Adiabatic gas (no wall exchange): dp_acc/dt = (p_node - p_acc) / compensation_s while an event isolates
    the accumulators; with the wall exchange at its default 3 s the rate differs by the heat term only."""
    params = lift(mode="compensated", accumulator__thermal_time_constant_s=jnp.asarray(1e12))
    lay = model.layout(OPTS)
    x = model.static_state(params, OPTS)
    x = x.at[lay.pressure].add(5.0 * BAR)  # a step of the nodes above the accumulators
    t = jnp.asarray(1.0)  # inside the event
    fr = frame(t, x, params, R.flat_road(), OPTS)
    acc = model.statics(params, OPTS).accumulator
    vg, T = x[lay.gas_volume], x[lay.temperature]
    p_acc = lambda v, T: H.accumulator_pressure(v, T, acc)  # noqa: E731
    dp_acc = jax.jvp(p_acc, (vg, T), (fr.rates[lay.gas_volume], fr.rates[lay.temperature]))[1]
    expected = (fr.corner_pressure - fr.accumulator_pressure) / params.operation.compensation_s
    np.testing.assert_allclose(dp_acc, expected, rtol=1e-9)
    assert float(H.valve_open(t, params.accumulator, params.operation)) == 0.0  # the 2/2 valve is shut


def test_a_slow_isolated_lift_takes_the_valve_flow_of_its_cylinders_oil_per_lift():
    """At the event's full rate r, each group's valve delivers n_g A (L1/L2) r (accumulators isolated)."""
    params = lift(start=0.2, height=0.03, rate=0.02, mode="isolated", operation__blend_s=jnp.asarray(0.5))
    res = simulate(params, R.flat_road(), OPTS)
    tr = res.trace
    t = np.asarray(tr["t_s"])
    mid = np.argmin(np.abs(t - 1.2))  # the middle of the hold at the full rate, from 0.7 to 1.7 s
    _, v_ref = OP.command(jnp.asarray(t[mid]), params.operation)
    assert float(v_ref) == pytest.approx(0.02, rel=1e-9)
    stroke = np.asarray(tr["stroke_mm"][mid]) * MM
    area = float(H.piston_area(params.cylinder))
    ratios = []
    for x_i in stroke:  # the lever ratio at the present stroke: invert x(u) by bisection
        lo, hi = -0.2, 0.2
        for _ in range(60):
            mid_u = 0.5 * (lo + hi)
            lo, hi = (mid_u, hi) if float(K.stroke_and_ratio(mid_u, params.linkage)[0]) > x_i else (lo, mid_u)
        ratios.append(float(K.stroke_and_ratio(0.5 * (lo + hi), params.linkage)[1]))
    groups = OPTS.groups
    expected = [sum(area * ratios[i] for i in g) * float(v_ref) / LITRE * 60.0 for g in groups]
    np.testing.assert_allclose(tr["valve_flow_L_per_min"][mid], expected, rtol=0.02)


def test_the_default_levelling_loop_is_stable_with_the_documented_poles():
    params = lift(gains=(1.0 / 3.0, 1.0 / 27.0))
    lam = np.linalg.eigvals(np.asarray(linearise(params, OPTS)))
    assert np.max(lam.real) <= 1e-9 * np.max(np.abs(lam))  # the relief oil's integrators: zeros, to rounding
    slow = lam[(np.abs(lam) > 0.1) & (np.abs(lam) < 0.6)]
    assert np.any(np.isclose(slow, -0.37 + 0.12j, atol=0.03)) and np.any(np.isclose(slow, -0.22, atol=0.03))
    loud = P.replace(params, operation__k_p_per_s=jnp.asarray(30.0))
    assert np.max(np.linalg.eigvals(np.asarray(linearise(loud, OPTS))).real) > 0.1  # beyond ~14 /s


def test_an_isolated_lift_reconnects_with_a_step_and_a_compensated_one_without():
    """The seed's second claim on the default vehicle: the isolated gas keeps its pressure while the lift changes
    the lever ratio and the static pressure, so the valve reopens across a step; compensated, there is none."""
    out = {mode: simulate(lift(height=0.05, rate=0.05, mode=mode), R.flat_road(), OPTS).metrics
           for mode in ("isolated", "compensated")}
    iso, comp = (np.abs(np.asarray(out[m]["reconnect_step_bar"])) for m in ("isolated", "compensated"))
    assert np.all(iso > 0.5) and np.all(comp < 0.1 * iso)
    assert np.all(np.asarray(out["compensated"]["reconnect_surge_bar"]) <
                  0.2 * np.asarray(out["isolated"]["reconnect_surge_bar"]))


# Slow (about 30 s of compilation); the fast siblings: the closed forms of the circuit above, and
# tests/test_simulate.py::test_gradients_match_central_differences for the gradient through a run.
@pytest.mark.slow
def test_the_event_metrics_have_the_gradients_of_their_finite_differences():
    """d/d(k_p, V0) of the reconnection step and surge and of the attitude error of an off-centre lift."""
    base = lift(P.replace(P.default_params(), vehicle__cg_y_m=jnp.asarray(0.1)), height=0.02, rate=0.04,
                mode="isolated", gains=(1.0 / 3.0, 1.0 / 27.0))
    opts = dataclasses.replace(OPTS, duration_s=3.5, save_every=0)
    keys = ("reconnect_step_bar", "reconnect_surge_bar", "event_attitude_error_mrad")

    def f(theta):
        p = P.replace(base, operation__k_p_per_s=theta[0], accumulator__volume_m3=theta[1])
        m = simulate(p, R.flat_road(), opts).smooth
        return jnp.stack([m[keys[0]][0], m[keys[1]][0], m[keys[2]]])

    theta = jnp.asarray([1.0 / 3.0, 0.75e-3])
    J = np.asarray(jax.jacfwd(f)(theta))
    for j, h in enumerate((1e-3, 1e-7)):
        e = jnp.zeros(2).at[j].set(h)
        fd = (np.asarray(f(theta + e)) - np.asarray(f(theta - e))) / (2 * h)
        np.testing.assert_allclose(J[:, j], fd, rtol=2e-3, atol=1e-6 * np.max(np.abs(fd)) + 1e-9, err_msg=str(j))


def _run_cfg(tmp_path, events, **operation):
    path = tmp_path / "lift.toml"
    rows = ", ".join("{" + ", ".join(f"{k} = {v}" for k, v in e.items()) + "}" for e in events)
    extra = "".join(f"{k} = {v}\n" for k, v in operation.items())
    path.write_text(f'[road]\nkind = "flat"\n[solver]\nduration_s = 20.0\ndt_s = 0.0025\n[impact]\nforce_N = 0.0\n'
                    f"[operation]\nevents = [{rows}]\n{extra}")
    return str(path)


@pytest.mark.parametrize("events, operation, key", [
    ([{"start_s": 1.0, "height_mm": 50.0, "rate_mm_s": -5.0}], {}, "operation.events[0].rate_mm_s"),
    ([{"start_s": 1.0, "height_mm": 0.0, "rate_mm_s": 5.0}], {}, "operation.events[0].height_mm"),
    ([{"start_s": 15.0, "height_mm": 50.0, "rate_mm_s": 10.0}], {}, "operation.events[0].start_s"),
    ([{"start_s": 1.0, "height_mm": 50.0, "rate_mm_s": 10.0}, {"start_s": 5.0, "height_mm": -50.0, "rate_mm_s": 10.0}],
     {}, "operation.events[1].start_s"),
    ([{"start_s": 1.0, "height_mm": -400.0, "rate_mm_s": 50.0}], {}, "operation.events[0].height_mm"),
    ([{"start_s": 1.0, "height_mm": 50.0, "rate_mm_s": 10.0}], {"relief_bar": 150.0}, "operation.relief_bar"),
    ([{"start_s": 1.0, "height_mm": 50.0, "rate_mm_s": 10.0}], {"levelling": "true", "k_p_per_s": 40.0},
     "operation.k_p_per_s"),
])
def test_a_circuit_that_cannot_work_is_refused_naming_the_key(tmp_path, events, operation, key):
    with pytest.raises(ConfigError) as err:
        build.run(C.load_config(_run_cfg(tmp_path, events, **operation)), warn=lambda m: None)
    assert err.value.key == key and "\n" not in str(err.value), str(err.value)


# Slow (a batched program of its own); the fast siblings: tests/test_simulate.py's native batch against vmap, and
# the Monte-Carlo study below, which runs its roads as one native batch with the events.
@pytest.mark.slow
def test_a_native_batch_of_lifts_gives_each_lifts_metrics():
    """Events per trajectory ((B, E)) in one native batch: each trajectory's event metrics are its single run's
    (to 1e-9 bar: the batch and the single run are different programs)."""
    p = lift(height=0.02, rate=0.04, mode="isolated")
    heights = (0.02, 0.03)
    batch = P.replace(p, operation__event_height_m=jnp.asarray([[h] for h in heights]),
                      operation__event_start_s=jnp.asarray([[0.5], [0.5]]),
                      operation__event_rate_mps=jnp.asarray([[0.04], [0.04]]))
    opts = dataclasses.replace(OPTS, save_every=0)
    out = simulate(batch, jax.tree.map(lambda a: jnp.stack([a, a]), R.flat_road()), opts).metrics
    for i, h in enumerate(heights):
        one = simulate(P.replace(p, operation__event_height_m=jnp.asarray([h])), R.flat_road(), opts).metrics
        for k in ("reconnect_step_bar", "reconnect_surge_bar", "event_attitude_error_mrad", "event_height_error_mm"):
            np.testing.assert_allclose(out[k][i], one[k], atol=1e-9, rtol=1e-9, err_msg=k)
    assert float(out["reconnect_step_bar"][1][0]) > 1.5 * float(out["reconnect_step_bar"][0][0])  # a taller lift


# Slow (a minute on a route); the fast sibling: the loop's stability at rest above.
@pytest.mark.slow
def test_levelling_on_a_steady_cross_slope_levels_the_platform_and_the_strokes_take_the_slope():
    """3 % cross-slope reached over 4 m at 3 km/h, levelling on: the platform ends level (roll below 0.1 mrad) and
    each stroke is the linkage's at the ground's height under its wheel, u_i = slope y_i, to the 0.3 mm that the
    remaining 0.1 mrad of attitude allows at the 2.5 m lever arm of the lines."""
    cfg = C.load_config(None, ["road.kind=flat", "impact.force_N=0", "solver.duration_s=60", "solver.dt_s=0.005",
                               "operation.levelling=true", "road.speed_kmh=3", "route.transition_m=4",
                               "route.segments=[{length_m=4.0}, {length_m=200.0, cross_slope_percent=3.0}]"])
    params, opts = build.to_params(cfg), dataclasses.replace(build.to_options(cfg), save_every=400)
    res = simulate(params, build.wheel_input(cfg), opts)
    assert int(res.diverged_step) < 0
    assert abs(float(res.trace["roll_mrad"][-1])) < 0.1
    lateral = np.array([1.2, -1.2, 1.2, -1.2])
    expected = np.asarray(K.stroke_and_ratio(jnp.asarray(0.03 * lateral), params.linkage)[0]) / MM
    np.testing.assert_allclose(res.trace["stroke_mm"][-1], expected, atol=0.3)


def test_the_files_and_figure_of_a_lift(tmp_path):
    """timeseries.csv names the commanded height and each group's valve flow with their units; summary.json's
    units know L/min; lift.png draws (synthetic trace, no run); configs/lift.toml loads with its one event."""
    from diffsusp.io import files, plots, report

    n = 300
    t = np.linspace(0.0, 24.0, n)
    command = np.clip((t - 2.0) * 10.0, 0.0, 100.0)
    trace = {"t_s": t, "pressure_bar": np.full((n, 4), 210.0), "height_mm": 0.1 * np.sin(t), "roll_mrad": 0.01 * t,
             "pitch_mrad": np.zeros(n), "height_command_mm": command,
             "valve_flow_L_per_min": np.stack([np.gradient(command, t)] * 3, axis=1)}
    names, data = report.timeseries_columns(trace)
    assert {"height_command_mm", "valve_flow_G1_L_per_min", "valve_flow_G3_L_per_min"} <= set(names)
    assert data.shape == (n, len(names)) and files.unit_of("valve_flow_G1_L_per_min") == "L/min"
    metrics = {"reconnect_step_bar": np.full(4, 3.0), "reconnect_surge_bar": np.full(4, 1.4),
               "event_attitude_error_mrad": np.asarray(0.15), "event_height_error_mm": np.asarray(0.5)}
    plots.plot_lift(trace, metrics, [(2.0, 14.0)], tmp_path / "lift.png", mode="isolated", groups=OPTS.groups)
    assert (tmp_path / "lift.png").stat().st_size > 20_000
    cfg = C.load_config("configs/lift.toml")
    assert len(cfg["operation"]["events"]) == 1 and build.to_options(cfg, dt_s=DT).operation
    assert C.event_end_s(cfg["operation"]["events"][0], cfg["operation"]["blend_s"]) <= cfg["solver"]["duration_s"]


_MC = ["road.class=A", "road.speed_kmh=0.5", "impact.force_N=0", "solver.duration_s=4", "solver.dt_s=0.0025",
       "solver.metrics_from_s=0.5", "montecarlo.n_roads=2", 'montecarlo.classes=["A"]',
       "operation.events=[{start_s=0.5, height_mm=20.0, rate_mm_s=20.0}]",
       'montecarlo.metrics=["reconnect_step_bar", "reconnect_surge_bar", "event_attitude_error_mrad"]']


# Slow (a study's program of its own); the fast siblings: the refusals below and tests/test_montecarlo.py's studies.
@pytest.mark.slow
def test_a_montecarlo_study_reports_the_event_metrics_of_each_design(tmp_path):
    """Designs may set [operation] keys and the study reports the event metrics per road: on a smooth road at
    walking pace the isolated lift's reconnection step is the larger on every road; the step's worst cylinder is
    the signed value of the largest magnitude."""
    from diffsusp.studies.montecarlo import study as MC
    from diffsusp.studies.montecarlo.section import worst

    designs = ('montecarlo.designs=[{name = "iso", "operation.accumulators" = "isolated"}, '
               '{name = "comp", "operation.accumulators" = "compensated"}]')
    study = MC.load(None, _MC + [designs], warn=lambda m: None)
    assert study.opts.operation
    out = MC.run(study, str(tmp_path / "mc"), log=lambda text: None).results
    steps = np.asarray(out["reconnect_step_bar"])  # (cases, roads, cylinders)
    assert np.all(np.max(np.abs(steps[0]), -1) > 3 * np.max(np.abs(steps[1]), -1)), steps  # isolated, compensated
    assert worst("reconnect_step_bar", np.array([[1.0, -3.0, 2.0]]))[0] == -3.0


@pytest.mark.parametrize("extra, key", [
    (['montecarlo.designs=[{name = "one"}, {name = "two", "operation.events" = '
      '[{start_s=0.5, height_mm=10.0, rate_mm_s=20.0}, {start_s=2.5, height_mm=-10.0, rate_mm_s=20.0}]}]'],
     "montecarlo.designs[1].operation.events[1].start_s"),
    (["operation.events=[]"], "operation.events"),
])
def test_a_montecarlo_study_refuses_events_it_cannot_run(extra, key):
    from diffsusp.studies.montecarlo import study as MC

    with pytest.raises(ConfigError) as err:
        MC.load(None, _MC + extra, warn=lambda m: None)
    assert err.value.key == key, str(err.value)


@pytest.mark.parametrize("extra, key", [
    (['design.constraints=["reconnect"]'], "operation.events"),
    (["design.objective=event_attitude"], "operation.events"),
    (['design.free=["operation.k_p_per_s"]', "operation.events=[{start_s=0.5, height_mm=20.0, rate_mm_s=20.0}]"],
     "operation.levelling"),
])
def test_a_sizing_refuses_lift_constraints_and_gains_it_cannot_use(extra, key):
    """The reconnection constraint and the attitude objective need events; the levelling gains are free variables
    only with levelling on."""
    from diffsusp.studies.design.section import SECTION

    with pytest.raises(ConfigError) as err:
        C.load_config(None, extra, sections=(SECTION,))
    assert err.value.key == key, str(err.value)


def test_levelling_on_a_ramp_steeper_than_the_strokes_allow_warns_naming_the_segment():
    """The 6-line module levelled on a 12 % ramp: its end lines' wheels sit 450 mm above and below the mean plane,
    beyond the -315 mm the strokes have downwards; an 8 % ramp (300 mm) is within them."""
    said = []
    for grade in (12.0, 8.0):
        cfg = C.load_config("configs/ramp.toml", ["operation.levelling=true", "solver.dt_s=0.005",
                                                  f"route.segments=[{{length_m=10.0}}, {{length_m=25.0, grade_percent={grade}}}]"])
        build.operation_check(cfg, build.to_params(cfg), np.full(3, 100.0), said.append)
    assert len(said) == 1 and said[0].startswith("route.segments[1]: levelling on its 12 % grade"), said


def test_the_linear_analysis_sees_the_levelling_loop_and_solves_its_state_space_exactly():
    """With the circuit in the model (levelling on, a lift in the config) the state space is the model at rest
    without the event, its fast frequency response equals the dense transfer function (as tests/test_linear.py
    checks without the circuit), and its slow modes are the loop's."""
    from diffsusp.core import linear as L
    from test_linear import dense_response

    params = lift(start=0.0, gains=(1.0 / 3.0, 1.0 / 27.0))  # an event running at t = 0: not in the linearisation
    ss = jax.jit(L.state_space, static_argnums=1)(params, OPTS)
    assert ss.supply.shape == (13,) and L._layout_of(ss) == model.layout(OPTS)
    a = np.asarray(ss.a)
    J = np.asarray(linearise(params, OPTS))  # the same model at the same rest, another program: to rounding
    np.testing.assert_allclose(a, J, rtol=0, atol=1e-12 * np.abs(J).max())
    p = L.eliminated(model.layout(OPTS))
    block = a[np.ix_(p, p)]
    assert np.count_nonzero(block - np.diag(np.diag(block))) == 0
    f = np.array([0.02, 0.3, 3.3, 50.0])
    got, want = np.asarray(jax.jit(L.frequency_response)(ss, f)), dense_response(ss, f)
    np.testing.assert_array_less(np.abs(got - want) / np.abs(want).max(axis=2, keepdims=True), 1e-9)
