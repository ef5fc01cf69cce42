"""Accumulator sizing (diffsusp.design, its optimiser and figures): the optimiser on problems with known
answers, the [design] config section, derivatives through the simulation against finite differences,
reproducibility, the map's chunk store, bad input and infeasible settings (exit code 2, a message, no NaN).

The simulation-based tests share one small problem (2 roads, 2 s, RK4) so that its evaluator compiles once.
"""

import json
import os

import numpy as np
import pytest

from diffsusp import cli
from diffsusp.setup import schema
from diffsusp.setup import config as C
from diffsusp.studies.design import study as D
from diffsusp.studies.design import report as DR
from diffsusp.studies.design import optimiser as O
from diffsusp.studies.design import plots as DP
from diffsusp.errors import ConfigError

BOX = (np.array([-5.0, -5.0]), np.array([5.0, 5.0]))


def load(path=None, sets=()):
    """The config of `diffsusp optimize`: the core sections and [design]."""
    return C.load_config(path, sets, sections=(D.SECTION,))


def analytic(fun, m=len(D.CONSTRAINTS)):
    """Evaluation function of an analytic problem fun(z) -> (f, g) in numpy. Its gradients are central
    differences, exact (to rounding) for the quadratic objectives and linear constraints used here."""

    def vec(z):
        f, g = fun(np.asarray(z, dtype=float))
        g = np.atleast_1d(np.asarray(g, dtype=float))
        return np.concatenate([[float(f)], g, -np.ones(m - g.size)])

    def evaluate(z):
        z = np.asarray(z, dtype=float)
        o = vec(z)
        h = 1e-5
        j = np.stack([(vec(z + h * e) - vec(z - h * e)) / (2 * h) for e in np.eye(z.size)], axis=1)
        return O.Evaluation(z.copy(), float(o[0]), o[1:], j[0], j[1:])

    return evaluate


# ---------------------------------------------------------------------------------------- known answers
def test_lands_on_an_active_linear_constraint():
    """min (z1-2)^2 + (z2-1)^2 s.t. z1 + z2 <= 1: the answer is the projection (1, 0) onto the constraint,
    with multiplier 2 (gradient of f there: (-2, -2) = -2 x (1, 1)); reached to 1e-6, on the constraint."""
    ev = analytic(lambda z: (1.0 + (z[0] - 2) ** 2 + (z[1] - 1) ** 2, z[0] + z[1] - 1.0))
    out = O.minimise(ev, np.array([-3.0, 2.5]), *BOX, iterations=60, tolerance=1e-7)
    assert out.status == "converged", out.message
    np.testing.assert_allclose(out.best.z, [1.0, 0.0], atol=1e-5)
    assert abs(out.best.g[0]) < 1e-4  # on the constraint, not near it
    f_ref = 1.0 + 25 + 2.25  # the multiplier is in units of f / f(start)
    assert out.lam[0] * f_ref == pytest.approx(2.0, rel=1e-2)


def test_lands_on_bound_and_constraint_together():
    """min (z1-3)^2 + (z2+2)^2 in the box z1 <= 1 with z2 >= -1 as a constraint: answer (1, -1)."""
    ev = analytic(lambda z: ((z[0] - 3) ** 2 + (z[1] + 2) ** 2, -1.0 - z[1]))
    out = O.minimise(ev, np.array([0.0, 0.0]), np.array([-4.0, -4.0]), np.array([1.0, 4.0]), iterations=60,
                     tolerance=1e-7)
    assert out.status == "converged", out.message
    np.testing.assert_allclose(out.best.z, [1.0, -1.0], atol=1e-5)


def test_interior_optimum_unconstrained():
    """A quadratic with its minimum inside the box and an inactive constraint: the minimum, multiplier 0."""
    ev = analytic(lambda z: (2.0 + (z[0] - 0.3) ** 2 + 3 * (z[1] + 0.2) ** 2 + z[0] * z[1], z[0] - 4.0))
    out = O.minimise(ev, np.array([2.0, 2.0]), *BOX, iterations=60, tolerance=1e-7)
    # grad = 0: 2 (z1 - 0.3) + z2 = 0, 6 (z2 + 0.2) + z1 = 0
    want = np.linalg.solve([[2.0, 1.0], [1.0, 6.0]], [0.6, -1.2])
    np.testing.assert_allclose(out.best.z, want, atol=1e-5)
    assert out.lam[0] == 0.0


def test_no_drift_along_a_flat_direction():
    """f depends on z1 + z2 only (like the band on V0 x p0): the iterates never move along z1 - z2, and a bound
    on z1 fixes the answer. Minimum of f: z1 + z2 = 2 with z1 <= 0.5, start z1 - z2 = -1."""
    ev = analytic(lambda z: (1.0 + (z[0] + z[1] - 2.0) ** 2, z[0] - 10.0))
    out = O.minimise(ev, np.array([-0.5, 0.5]), np.array([-5.0, -5.0]), np.array([0.5, 5.0]), iterations=40)
    diffs = [r.z[0] - r.z[1] for r in out.history if r.z[0] < 0.5 - 1e-9]
    np.testing.assert_allclose(diffs, -1.0, atol=1e-12)
    assert out.best.z.sum() == pytest.approx(2.0, abs=1e-5)


@pytest.mark.parametrize("method", ["bfgs", "adam"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_respected_at_every_evaluation(method, seed):
    """Random quadratics whose minima lie outside the box: every evaluated point is inside the box."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3))
    H = A @ A.T + 0.1 * np.eye(3)
    c = rng.normal(scale=4.0, size=3)
    lo, hi = -np.ones(3), np.ones(3)
    seen = []

    ev0 = analytic(lambda z: (1.0 + (z - c) @ H @ (z - c), z[0] + z[1] + z[2] - 2.0))

    def ev(z):
        seen.append(np.array(z))
        return ev0(z)

    out = O.minimise(ev, rng.uniform(-1, 1, 3), lo, hi, iterations=30, method=method)
    zs = np.array(seen)
    assert np.all(zs >= lo) and np.all(zs <= hi)
    assert all(np.all(r.z >= lo) and np.all(r.z <= hi) for r in out.history)
    assert out.best.f <= out.history[0].f + 1e-12 or np.max(out.history[0].g) > 0


def test_infeasible_box_ends_with_a_status_not_a_nan():
    """g = 1 - z1 <= 0 needs z1 >= 1, the box stops at 0: status infeasible, the message names the constraint."""
    ev = analytic(lambda z: (1.0 + z[0] ** 2 + z[1] ** 2, 1.0 - z[0]))
    out = O.minimise(ev, np.array([-0.5, 0.3]), np.array([-1.0, -1.0]), np.array([0.0, 1.0]), iterations=30,
                     names=D.CONSTRAINTS)
    assert out.status == "infeasible"
    assert "impact" in out.message  # the first constraint slot is the impact pressure
    assert np.all(np.isfinite(out.best.z)) and np.isfinite(out.best.f)
    assert out.best.z[0] == pytest.approx(0.0, abs=1e-9)  # as close to feasible as the box allows


def test_cvar_closed_form():
    import jax.numpy as jnp

    v = jnp.arange(1.0, 11.0)
    assert float(D.cvar(v, 0.25)) == pytest.approx((10 + 9 + 0.5 * 8) / 2.5)
    assert float(D.cvar(v, 1.0)) == pytest.approx(5.5)
    assert float(D.cvar(v, 0.1)) == pytest.approx(10.0)


# ---------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize("sets, key", [
    (["design.n_road=3"], "design.n_road"),
    (["design.n_roads=0"], "design.n_roads"),
    (["design.n_roads=2.5"], "design.n_roads"),
    (["design.objective=comfort"], "design.objective"),
    (["design.volume_bounds_L=[2.0, 1.0]"], "design.volume_bounds_L"),
    (["design.volume_bounds_L=[0, 1.0]"], "design.volume_bounds_L"),
    (["design.precharge_bounds_bar=30"], "design.precharge_bounds_bar"),
    (['design.free=["accumulator.volume"]'], "design.free"),
    (['design.free=[]'], "design.free"),
    (['design.constraints=["impact", "impact"]'], "design.constraints"),
    (["design.pressure_ratio_max=1"], "design.pressure_ratio_max"),
    (["design.precharge_fraction=1.5"], "design.precharge_fraction"),
    (["design.map_points=1"], "design.map_points"),
    (["design.tolerance=nan"], "design.tolerance"),
    (["accumulator.volum_L=1"], "accumulator.volum_L"),
])
def test_bad_design_input_names_the_key(sets, key):
    with pytest.raises(ConfigError) as e:
        load(None, sets)
    assert str(e.value).startswith(key)


def test_config_file_with_design_section(tmp_path):
    """The TOML's [design] table goes to the design section, the rest to the core config (paths relative to
    the file's folder); --set wins over the file for both."""
    (tmp_path / "road.csv").write_text("s_m,left_mm,right_mm\n0,0,0\n10,1,1\n")
    cfg_file = tmp_path / "d.toml"
    cfg_file.write_text('[accumulator]\nvolume_L = 1.5\n[road]\nprofile_csv = "road.csv"\n'
                        '[design]\nn_roads = 3\nobjective = "cvar"\n')
    cfg = load(str(cfg_file), ["design.n_roads=5", "accumulator.precharge_bar=40"])
    des = cfg["design"]
    assert cfg["accumulator"]["volume_L"] == 1.5 and cfg["accumulator"]["precharge_bar"] == 40
    assert cfg["road"]["profile_csv"] == os.path.join(str(tmp_path), "road.csv")
    assert des["n_roads"] == 5 and des["objective"] == "cvar"
    assert des["volume_bounds_L"] == [0.1, 4.0]  # default
    (tmp_path / "bad.toml").write_text("[desing]\nn_roads = 3\n")
    with pytest.raises(ConfigError, match="desing"):
        load(str(tmp_path / "bad.toml"))


def csv_rows(path):
    import csv

    with open(path, newline="") as f:
        yield from csv.DictReader(f)


def _main(capsys, args):
    code = cli.main(args)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.parametrize("sets, key", [
    # the lowest precharge exceeds 0.9 x the static pressure (213 bar): the precharge rule fails everywhere
    (["design.precharge_bounds_bar=[195, 200]", "accumulator.precharge_bar=196"], "design.precharge_bounds_bar"),
    # the highest precharge is below static / 8: the pressure ratio fails everywhere
    (["design.precharge_bounds_bar=[5, 20]", "accumulator.precharge_bar=10"], "design.precharge_bounds_bar"),
    (["design.precharge_fraction=0.1"], "design.precharge_fraction"),
    (["accumulator.volume_L=5"], "accumulator.volume_L"),
    (["accumulator.connected=false"], "accumulator.connected"),
    (["design.n_roads=2", "road.kind=flat"], "design.n_roads"),
    (["solver.metrics_from_s=30"], "solver.metrics_from_s"),
])
def test_cli_infeasible_or_bad_settings_exit_2_before_running(capsys, tmp_path, sets, key):
    args = ["optimize", "--out", str(tmp_path / "o")] + [x for s in sets for x in ("--set", s)]
    code, out, err = _main(capsys, args)
    assert code == 2
    lines = [x for x in err.strip().splitlines() if not x.startswith("warning: ")]
    assert len(lines) == 1 and lines[0].startswith(f"error: {key}"), err
    assert "nan" not in err.lower()
    assert not (tmp_path / "o").exists()


@pytest.mark.slow  # a whole search (30 s); the fast sibling: test_infeasible_box_ends_with_a_status_not_a_nan
def test_an_infeasible_search_says_so_in_one_line(capsys, tmp_path):
    """Limits no design in the box can meet: exit 2, one line on stderr naming the constraint and the bounds
    the search ended against; the constraint table on stdout; nothing written."""
    args = ["optimize", "--estimate", "linear", "--out", str(tmp_path / "o"), "--set", "solver.duration_s=2",
            "--set", "solver.metrics_from_s=0.5", "--set", "impact.time_s=1", "--set", "design.map_points=0",
            "--set", "design.impact_limit_bar=0.01", "--set", "design.height_limit_mm=0.01"]
    code, out, err = _main(capsys, args)
    lines = [x for x in err.strip().splitlines() if x.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: no design in the bounds"), err
    assert "VIOLATED" in out and "time with an empty accumulator" in out
    assert not (tmp_path / "o").exists()


def test_figures_from_a_synthetic_map(tmp_path):
    """plot_map / plot_history draw contours, constraint boundaries and the path from given arrays (no run)."""
    free = (D.FREE[D.VOLUME], D.FREE[D.PRECHARGE])
    lower, upper = np.log([0.1, 5.0]), np.log([4.0, 200.0])
    prob = D.Problem(None, free, None, None, {}, lower, upper, np.log([0.75, 30.0]), schema.defaults(D.SECTION), {},
                     213.0)
    axes = np.exp([np.linspace(lower[i], upper[i], 5) for i in range(2)])
    X, Y = np.meshgrid(*axes, indexing="ij")
    m = len(D.CONSTRAINTS)
    vals = -np.ones((5, 5, 1 + m))
    vals[..., 0] = 100 / (X * Y)
    vals[..., 4] = Y / 150 - 1  # a precharge-like boundary
    recs = [O.Record(i, prob.start + 0.3 * i, 10.0 - i, -np.ones(m), 0.0, i != 1, np.zeros(m), 0.01, 0.5, 0.3,
                     0.0, 0.0, "") for i in range(3)]
    best = O.Evaluation(recs[-1].z, 8.0, -np.ones(m), np.zeros(2), np.zeros((m, 2)))
    out = O.Outcome(best, recs, np.zeros(m), 0.01, "converged", "", 3)
    DP.plot_map(prob, out, axes, vals, extra_points=[(1.0, 50.0, "grid best", "D")]).savefig(tmp_path / "p.png")
    DP.plot_history(prob, out).savefig(tmp_path / "h.png")
    assert (tmp_path / "p.png").stat().st_size > 10_000 and (tmp_path / "h.png").stat().st_size > 10_000


# ----------------------------------------------------------------------------- through the simulation
# A given step (the optimiser is under test here, not the step chooser: no pilot).
TINY = ["solver.duration_s=2", "solver.dt_s=0.001", "solver.method=rk4", "impact.time_s=1.0",
        "solver.metrics_from_s=0.5", "design.n_roads=2", "design.map_points=0", "design.start=config"]


def test_auto_step_is_chosen_on_every_corner_of_the_free_box(monkeypatch):
    """An "auto" step of a sizing is chosen on the start design and every corner of the free box: the stiffest
    design (least gas) is the smallest volume and precharge together, which neither range's ends alone hold."""
    seen = []

    class Stop(Exception):
        pass

    def build(cfg, warn, variants=None, **options):
        seen.extend(variants)
        raise Stop

    monkeypatch.setattr(D.build, "run", build)
    with pytest.raises(Stop):
        D.make_problem(load(None, ["solver.dt_s=\"auto\"", "design.start=config"]))
    cfg = load(None, [])
    (v_lo, v_hi), (p_lo, p_hi) = cfg["design"]["volume_bounds_L"], cfg["design"]["precharge_bounds_bar"]
    acc = {(v["accumulator"]["volume_L"], v["accumulator"]["precharge_bar"]) for v in seen}
    start = (cfg["accumulator"]["volume_L"], cfg["accumulator"]["precharge_bar"])
    assert acc == {start, (v_lo, p_lo), (v_lo, p_hi), (v_hi, p_lo), (v_hi, p_hi)}, acc


@pytest.fixture(scope="module")
def tiny():
    prob = D.make_problem(load(None, TINY + ["design.iterations=6"]))
    fn, _ = D.evaluator(prob, derivatives=True)
    return prob, D.evaluation_of(fn)


def test_gradients_match_finite_differences(tiny):
    """Forward-mode derivatives of the objective and of every constraint through the simulation agree with
    central differences of the same evaluator (step 1e-4 in log units) to 1e-4 relative."""
    prob, ev = tiny
    z0 = np.log([0.6, 40.0])
    e = ev(z0)
    h = 1e-4
    for i in range(2):
        dz = np.zeros(2)
        dz[i] = h
        ep, em = ev(z0 + dz), ev(z0 - dz)
        fd_f = (ep.f - em.f) / (2 * h)
        assert e.df[i] == pytest.approx(fd_f, rel=1e-4), f"objective, variable {i}"
        fd_g = (ep.g - em.g) / (2 * h)
        for j in range(4):  # impact, height, ratio, precharge (the empty constraint is flat at -1 here)
            assert e.dg[j, i] == pytest.approx(fd_g[j], rel=1e-4, abs=1e-7), f"constraint {D.CONSTRAINTS[j]}, variable {i}"
    assert abs(e.df[0]) > 1e-3 and abs(e.df[1]) > 1e-3  # the test can fail: the slopes are not zero


def test_same_seed_same_answer_and_box_kept(tiny):
    """Two runs of the same problem give identical histories; another road seed gives other roads; every
    evaluated design lies in its catalogue box."""
    prob, _ = tiny
    a, _ = D.run(prob)
    b, _ = D.run(prob)
    assert len(a.history) == len(b.history) > 2
    for ra, rb in zip(a.history, b.history):
        np.testing.assert_array_equal(ra.z, rb.z)
        assert ra.f == rb.f
    np.testing.assert_array_equal(a.best.z, b.best.z)
    zs = np.array([r.z for r in a.history])
    assert np.all(zs >= prob.lower - 1e-15) and np.all(zs <= prob.upper + 1e-15)
    other, _ = D.run(D.make_problem(load(None, TINY + ["design.iterations=1", "road.seed=7"])))
    assert other.history[0].f != a.history[0].f


@pytest.mark.slow  # 15 s: the chunk store's resume (test_store) and the paper's killed run stay in the fast suite; `make test-all` runs it
def test_map_resumes_from_its_chunk_store(tiny, tmp_path):
    """A map kept in a chunk store: a second run reads the finished chunks back instead of computing them, a
    removed chunk is recomputed to the same numbers, and another problem's store refuses the chunks."""
    import dataclasses

    prob, _ = tiny
    points = 6  # 36 designs: two chunks of 32 designs x 2 roads
    folder = str(tmp_path / "map")
    calls = []
    store = D.map_store(prob, points, folder)
    axes, full, _, _ = D.grid(prob, points, progress=lambda *a: calls.append(a), store=store)
    assert len(store.chunks) == 2 and len(store.files()) == 2 and len(calls) == 2
    assert np.isfinite(full).all()
    os.remove(store.files()[1])
    calls.clear()
    _, again, _, _ = D.grid(prob, points, progress=lambda *a: calls.append(a), store=D.map_store(prob, points, folder))
    assert len(calls) == 1  # only the removed chunk
    np.testing.assert_array_equal(again, full)
    other = dataclasses.replace(prob, design={**prob.design, "objective": "rms"})
    with pytest.raises(ConfigError, match="another study"):
        D.map_store(other, points, folder).done()


def test_cli_run_writes_outputs(capsys, tmp_path):
    """A short `diffsusp optimize` with a start scan: exit 0, the history (one row per evaluation), the answer
    with every constraint's value and state, the degeneracy statement, and both figures."""
    out = tmp_path / "run"
    sets = TINY + ["design.iterations=4", "design.start=scan", "design.scan_points=2"]
    code, stdout, err = _main(capsys, ["optimize", "--out", str(out)] + [x for s in sets for x in ("--set", s)])
    assert code == 0, err
    assert "answer:" in stdout and "V0 x p0 degeneracy" in stdout
    assert "start scan: the config's design and 4 cell centres" in stdout
    doc = json.loads((out / "answer.json").read_text())
    names = [r["name"] for r in doc["constraints"]]
    assert names[:len(D.CONSTRAINTS)] == list(D.CONSTRAINTS) and "accumulator.volume_L bounds" in names
    assert all(isinstance(r["active"], bool) for r in doc["constraints"])
    # every value is there but the stability angle's, absent (null) without vehicle.cg_z_m, and the reconnection
    # surge's, absent without lift or lower events
    assert [r["name"] for r in doc["constraints"] if r["value"] is None] == ["stability", "reconnect"]
    assert set(doc["design"]) == {"accumulator.volume_L", "accumulator.precharge_bar"}
    assert "pressure_band_bar" in doc["metrics"]["hard"] and "fixed_by" in doc["degeneracy"]
    rows = (out / "history.csv").read_text().strip().splitlines()
    assert rows[0].startswith("evaluation,accepted,simulations") and "objective_bar" in rows[0]
    assert len(rows) - 1 == doc["run"]["evaluations"]
    assert doc["run"]["simulations"] == 2 * (doc["run"]["evaluations"] + 5)  # 2 roads; 5 scan designs counted
    scan = doc["run"]["scan"]
    chosen = scan["chosen"]
    ok = [v <= 1e-3 for v in scan["max_violation"]]
    # the start is the feasible scan design with the lowest objective, else the least violated one
    if any(ok):
        assert scan["objective"][chosen] == min(f for f, o in zip(scan["objective"], ok) if o)
    else:
        assert scan["max_violation"][chosen] == min(scan["max_violation"])
    first = next(iter(csv_rows(out / "history.csv")))
    assert float(first["volume_L"]) == pytest.approx(scan["designs"][chosen]["accumulator.volume_L"], rel=1e-7)
    assert (out / "path.png").stat().st_size > 10_000 and (out / "history.png").stat().st_size > 10_000


def test_cli_constraint_no_design_meets_exits_2(capsys, tmp_path):
    """An impact limit of 0.01 bar cannot be met by any design: exit 2 with the constraint named, no NaN,
    nothing written."""
    out = tmp_path / "run"
    sets = TINY + ["design.iterations=3", "design.impact_limit_bar=0.01"]
    code, stdout, err = _main(capsys, ["optimize", "--out", str(out)] + [x for s in sets for x in ("--set", s)])
    assert code == 2
    first = [x for x in err.strip().splitlines() if not x.startswith("warning: ")][0]
    assert first.startswith("error: no design in the bounds met every constraint") and "impact" in first
    assert "nan" not in err.lower()
    assert not out.exists()


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_per_group_variables_and_constraints(tiny):
    """design.per_group on the 4-point support: one volume and one precharge per group (8 variables); with
    every group at the same values the objective and constraints equal those of the shared design, and
    with one group's precharge raised by half the precharge rule worsens by that group alone while the
    pressure ratio stays that of the other groups; the answer and history name the groups."""
    prob, ev = tiny
    shared = ev(np.log([0.6, 40.0]))
    per = D.make_problem(load(None, TINY + ["design.per_group=true", "hydraulics.groups=\"4-point\"",
                                            "accumulator.volume_L=[0.75, 0.75, 0.75, 0.75]"]))
    assert [f.title for f in per.free][:2] == ["accumulator.volume_L[1]", "accumulator.volume_L[2]"]
    assert len(per.free) == 8 and per.static_bar.shape == (4,)
    fn, _ = D.evaluator(per, derivatives=False)
    four = D.make_problem(load(None, TINY + ["hydraulics.groups=\"4-point\""]))
    base, _ = D.evaluator(four, derivatives=False)
    out_shared = np.asarray(base(np.log([0.6, 40.0]))[0])
    out_per = np.asarray(fn(np.log([0.6] * 4 + [40.0] * 4))[0])
    np.testing.assert_allclose(out_per, out_shared, rtol=1e-10)
    out_one = np.asarray(fn(np.log([0.6] * 4 + [40.0, 40.0, 40.0, 60.0]))[0])
    i_ratio, i_pre = 1 + D.CONSTRAINTS.index("ratio"), 1 + D.CONSTRAINTS.index("precharge")
    assert out_one[i_pre] > out_per[i_pre] + 0.05  # group 4 p0 / p_min rose by half
    assert out_one[i_ratio] == pytest.approx(out_per[i_ratio], abs=0.02)  # still the other groups' (~unchanged)
    assert np.isfinite(shared.f)
    head, _ = DR.history_rows(per, D.Outcome(shared, [], np.zeros(len(D.CONSTRAINTS)), 0.0, "", "", 0))
    assert "volume_L_group4" in head and "precharge_bar_group1" in head


def test_lbfgs_method_through_the_simulation(tiny):
    """design.method = "lbfgs" reaches the optimiser through design.run: the history is the line search's
    (accepted and rejected trials with their step t), every trial is counted as an evaluation, every design
    lies in its box, and a second run repeats the first bit for bit."""
    prob, _ = tiny
    lb = D.make_problem(load(None, TINY + ["design.iterations=6", "design.method=lbfgs"]))
    a, timing = D.run(lb)
    b, _ = D.run(lb)
    assert lb.design["method"] == "lbfgs"
    assert all("(t " in r.note for r in a.history[1:]) and len(a.history) > 2
    assert timing["evaluations"] == a.evaluations == len(a.history)
    zs = np.array([r.z for r in a.history])
    assert np.all(zs >= lb.lower) and np.all(zs <= lb.upper)
    np.testing.assert_array_equal(np.array([r.z for r in b.history]), zs)
    bfgs, _ = D.run(prob)
    assert not np.array_equal(np.array([r.z for r in bfgs.history])[1:3], zs[1:3])  # another inner solver ran


@pytest.mark.slow  # a gradient program of its own (11 s); the fast siblings: test_gradients_match_finite_differences
# (the other constraints) and tests/test_route.py's refusal of the constraint without vehicle.cg_z_m
def test_the_stability_constraint_bounds_the_smallest_angle_from_below():
    """design.constraints with "stability" on a bend (vehicle.cg_z_m given): g = 1 - (smooth angle - tau log n) /
    route.stability_limit_deg, its guaranteed value at most the hard smallest angle of every road, and its
    derivative with respect to the accumulator volume that of central differences."""
    bend = ["vehicle.cg_z_m=2.5", "impact.force_N=0", "route.segments=[{length_m=1.0}, {length_m=100.0, radius_m=15.0}]",
            "route.stability_limit_deg=12", 'design.constraints=["impact", "stability"]', "design.free=[\"accumulator.volume_L\"]"]
    prob = D.make_problem(load(None, TINY + bend))
    fn, _ = D.evaluator(prob, derivatives=True)
    ev = D.evaluation_of(fn)
    e = ev(prob.start)
    row = next(r for r in DR.constraint_table(prob, e) if r["name"] == "stability")
    k = D.CONSTRAINTS.index("stability")
    assert row["enforced"] and row["relation"] == ">=" and row["limit"] == 12.0
    assert row["value_guaranteed"] <= row["value"] < 12.0  # a lower bound, and this bend violates the limit
    assert e.g[k] > 0 and abs(e.g[k] - (1 - row["value_guaranteed"] / 12.0)) < 0.05  # one road of two is the worst
    h = 1e-4
    fd = (ev(prob.start + h).g[k] - ev(prob.start - h).g[k]) / (2 * h)
    assert e.dg[k, 0] == pytest.approx(fd, rel=1e-4, abs=1e-7) and abs(fd) > 1e-4
