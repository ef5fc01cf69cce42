"""The benchmark's machinery (benchmarks/): fits, the targets file and PASS/MISS, the window of the band, bad
input, and two cheap sections end to end. The whole benchmark (--quick) runs in a slow test; the tests that
read jaxprs or compiler settings are in tests/compiler/test_benchmark_programs.py."""

import json
import os
import pathlib
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from benchmarks import benchmark, profile_step, programs, report, timing

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_fit_exponent_recovers_power_laws():
    x = np.array([5.0, 10.0, 20.0, 40.0])
    assert timing.fit_exponent(x, 3.0 * x) == pytest.approx(1.0, abs=1e-12)
    assert timing.fit_exponent(x, 7.0 * np.sqrt(x)) == pytest.approx(0.5, abs=1e-12)
    assert timing.fit_exponent(x, 1.0 + 0 * x) == pytest.approx(0.0, abs=1e-12)


def test_band_window_is_simulates_metric_window():
    """t_k = k dt for k < n_steps with t_k >= 5 s (20 s runs): the samples simulate's band sees."""
    t = programs.window_times(20.0)
    assert t[0] == pytest.approx(5.0) and t[-1] == pytest.approx(19.999) and len(t) == 15000
    opts = programs.scenario_options(20.0)
    assert opts.metrics_from_s == 5.0 and opts.save_every == 0 and opts.n_steps == 20000
    assert float(programs.scenario_params(20.0).impact.time_s) == 10.0
    assert programs.window_times(2.0)[0] == pytest.approx(0.5)  # short runs: a quarter of the run


def test_knot_times_are_front_and_rear_crossings():
    t = programs.knot_times(2.0, 200, 0.05, 5.0)
    assert np.all(np.diff(t) > 1e-9) and t[0] > 0 and t[-1] < 2.0
    assert t[0] == pytest.approx(0.05 / programs.SPEED_MPS)
    # the rear knots (s + 5 m) fall on front knots (5 m = 100 grid steps): only the front ones are left
    assert len(t) == int(np.floor(2.0 * programs.SPEED_MPS / 0.05))
    t = programs.knot_times(2.0, 200, 0.05, 5.01)  # rear wheels between front knots: s_k + 5.01 m < 5.56 m, k <= 10
    assert len(t) == int(np.floor(2.0 * programs.SPEED_MPS / 0.05)) + 11


def _fake_results(**values):
    """A results dict with one row per section, the numbers given (defaults meet every target)."""
    v = dict(sim=5000.0, diffrax_sim=500.0, scipy_s=60.0, grad_ratio=2.0, mem_exp=0.3, rss=1.5e9, compile_fwd=3.0,
             compile_grad=10.0, roads_s=0.2, d_exp=1.0, b_exp=1.0, grad_diff=1e-5, default_sim=12000.0,
             default_err=0.02, accuracy_dfx_sim=500.0)
    v.update(values)
    fw = {"method": "rosenbrock", "devices": 2, "batch": 1024, "duration_s": 20.0, "wall_s": 1024 * 20.0 / v["sim"],
          "sim_s_per_wall_s": v["sim"], "compile_total_s": v["compile_fwd"], "band_error_bar": 1e-4}
    fw_rk4 = dict(fw, method="rk4")
    ds = [{"method": m, "devices": 1, "batch": 256, "sim_s_per_wall_s": 5000.0, "band_error_bar": 1e-4}
          for m in ("rosenbrock", "rk4")]
    default = dict(fw, dt_s=4e-3, tolerance_bar=0.05, sim_s_per_wall_s=v["default_sim"], default_over_1ms=2.4,
                   road_errors_bar=[0.01, v["default_err"], 0.01, 0.01], error_bar=v["default_err"])
    # diffsusp at 0.05 bar (error 0.02): diffrax's rtol 1e-5 is as accurate and counts, the faster 1e-3 is not
    accuracy = [{"method": "diffsusp rosenbrock", "tolerance_bar": 0.05, "rtol": None, "dt_s": 4e-3, "batch": 256,
                 "error_bar": 0.02, "road_errors_bar": [0.02], "sim_s_per_wall_s": 5000.0},
                {"method": "diffrax Tsit5", "tolerance_bar": None, "rtol": 1e-3, "batch": 256, "error_bar": 0.1,
                 "sim_s_per_wall_s": 1e5},
                {"method": "diffrax Tsit5", "tolerance_bar": None, "rtol": 1e-5, "batch": 256, "error_bar": 0.01,
                 "sim_s_per_wall_s": v["accuracy_dfx_sim"]}]
    return {"settings": {}, "sections": {
        "forward": {"rows": [fw, fw_rk4], "default_rows": [default]},
        "accuracy": {"rows": accuracy},
        "diffrax": {"rows": [{"method": "diffrax Tsit5 PID", "rtol": 1e-6, "sim_s_per_wall_s": v["diffrax_sim"],
                              "band_error_bar": 1e-4},
                             {"method": "diffrax Tsit5 constant", "rtol": None, "sim_s_per_wall_s": 1e6,
                              "band_error_bar": 1.0}],
                    "diffsusp_same_batch": ds},
        "scipy": {"rows": [{"wall_per_trajectory_s": v["scipy_s"], "duration_s": 20.0}]},
        "gradient": {"rows": [{"label": "reverse, checkpointed", "mode": "reverse", "sensitivity": "exact",
                               "checkpoint": True, "batch": 64, "duration_s": 20.0, "grad_over_forward": 9.0,
                               "grad_wall_s": 1.0, "rss_peak_bytes": 1.0e9, "grad_compile_total_s": 30.0,
                               "grad_memory": {"peak_bytes": 1e8}, "grad_rel_diff": 0.0},
                              {"label": "forward, W held", "mode": "forward", "sensitivity": "w-method",
                               "checkpoint": True, "batch": 64, "duration_s": 20.0, "grad_over_forward": v["grad_ratio"],
                               "grad_wall_s": 1.0, "rss_peak_bytes": v["rss"], "grad_compile_total_s": v["compile_grad"],
                               "grad_memory": {"peak_bytes": 1e8}, "grad_rel_diff": v["grad_diff"]}],
                     "memory_exponent": {"forward, W held": v["mem_exp"], "reverse, checkpointed": 0.5,
                                         "reverse, not checkpointed": 1.0}},
        "roads": {"rows": [{"wall_s": v["roads_s"], "devices": 1, "length_m": 56.6}]},
        "scaling": {"duration_exponent": v["d_exp"], "batch_exponent": v["b_exp"], "batch_fit_range": [64, 1024],
                    "duration_rows": [{"duration_s": 5.0}, {"duration_s": 40.0}]},
    }}


def test_every_target_passes_when_met_and_misses_when_not():
    targets = report.evaluate_targets(_fake_results(), benchmark.Settings())
    assert len(targets) == 16
    assert [t["status"] for t in targets] == ["PASS"] * 16, targets
    assert [t["target"] for t in targets[:7]] == [
        "forward throughput (batch 1024, rosenbrock)", "forward throughput (batch 1024, rk4)",
        "default settings throughput (batch 1024)",
        "forward vs diffrax at equal accuracy (rosenbrock)", "forward vs diffrax at equal accuracy (rk4)",
        "forward vs diffrax at equal accuracy (default tolerance)", "error at the default tolerance"]
    # diffrax: the inaccurate constant-step row (1e6 sim s/s) does not count; 10 x the accurate one
    assert targets[3]["measured"] == pytest.approx(10.0) and targets[4]["measured"] == pytest.approx(10.0)
    # the default settings: their own row; diffrax's rtol 1e-3 row is less accurate and does not count
    assert targets[2]["measured"] == 12000.0 and "2.40x the 1 ms row" in targets[2]["note"]
    assert targets[5]["measured"] == pytest.approx(10.0) and "rtol 1e-05" in targets[5]["note"]
    assert targets[6]["measured"] == 0.02
    per_traj = 20.0 / 5000.0
    assert targets[7]["measured"] == pytest.approx(60.0 / per_traj)
    bad = _fake_results(sim=2999.0, diffrax_sim=5000.0, scipy_s=1.0, grad_ratio=3.5, mem_exp=0.7, rss=2.5e9,
                        compile_fwd=6.0, compile_grad=16.0, roads_s=1.5, d_exp=1.2, b_exp=0.8, default_sim=9999.0,
                        default_err=0.06, accuracy_dfx_sim=1000.0)
    assert [t["status"] for t in report.evaluate_targets(bad, benchmark.Settings())] == ["MISS"] * 16
    # a gradient row whose derivatives are off the exact ones does not count: the exact reverse row is judged
    off = {t["target"]: t for t in report.evaluate_targets(_fake_results(grad_diff=0.01), benchmark.Settings())}
    assert off["gradient time / forward time"]["measured"] == 9.0
    assert off["gradient time / forward time"]["status"] == "MISS"
    assert off["gradient memory vs steps (exponent)"]["measured"] == 0.5


def test_every_target_states_its_bounds_in_its_requirement(tmp_path):
    """targets.toml: the numbers in each target's requirement in words are its bounds, and a target without
    a bound is refused."""
    doc = report.load_targets()
    assert len(doc["target"]) == 14 and 0 < doc["gradient_agreement"] < 1
    # the default settings' targets are at diffsusp's default tolerance
    assert {t["tolerance_bar"] for t in doc["target"] if "tolerance_bar" in t} == {benchmark.DEFAULT_TOLERANCE_BAR}
    for t in doc["target"]:
        stated = [float(x) for x in re.findall(r"\d+(?:\.\d+)?", t["required"])]
        assert stated == [t[b] for b in ("min", "max", "below") if b in t], t
    bad = tmp_path / "targets.toml"
    bad.write_text('gradient_agreement = 1e-3\n[[target]]\nmeasure = "compile_forward"\nname = "x"\n'
                   'required = "fast"\nunit = "s"\n')
    with pytest.raises(ValueError, match="one of min, max, below"):
        report.load_targets(bad)


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_gradient_modes_agree_on_a_short_run():
    """The benchmark's forward-mode gradient equals its reverse-mode one (exact derivatives, to 1e-9), and
    holding W moves the derivatives by a small, non-zero amount (0.2 s run, 2 roads)."""
    args = (jnp.asarray(0.75e-3), jnp.asarray(30e5), programs.road_keys(2))
    out = {}
    for mode, sensitivity in (("reverse", "exact"), ("forward", "exact"), ("forward", "w-method")):
        J, _ = programs.objective(0.2, True, sensitivity)
        out[mode, sensitivity] = jax.jit(programs.value_and_gradient(J, mode))(*args)
    (v_r, g_r), (v_f, g_f), (v_w, g_w) = out.values()
    assert float(v_f) == pytest.approx(float(v_r), rel=1e-12) and float(v_w) == pytest.approx(float(v_r), rel=1e-10)
    for a, b, w in zip(g_r, g_f, g_w):
        assert float(b) == pytest.approx(float(a), rel=1e-9)
        assert 0 < abs(float(w) - float(a)) < 1e-3 * abs(float(a))


def test_missing_sections_are_not_run_and_the_table_says_so():
    results = {"settings": {"duration_s": 20.0, "repeats": 5}, "sections": {}}
    results["targets"] = report.evaluate_targets(results, benchmark.Settings())
    assert {t["status"] for t in results["targets"]} == {"NOT RUN"}
    text = report.report(results)
    for t in results["targets"]:
        assert t["target"] in text
    assert text.count("NOT RUN") == 16


@pytest.mark.parametrize("args", [["--repeats", "0"], ["--devices", "0"], ["--sections", "forwards"],
                                  ["--batches", "0"]])
def test_bad_options_exit_2_with_one_line(args, capsys):
    assert benchmark.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --")


def test_an_out_that_cannot_be_a_folder_exits_2_before_anything_runs(tmp_path, capsys):
    """--out is checked as every command checks it (diffsusp.cli.check_out): a file, or a folder under one."""
    (tmp_path / "file").write_text("")
    for out in ("file", "file/sub"):
        assert benchmark.main(["--quick", "--out", str(tmp_path / out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: --out")


def test_roads_and_scipy_sections_end_to_end(tmp_path):
    """Two cheap sections on a 0.3 s run: JSON written, the table lists every target, these two measured."""
    lines = []
    s = benchmark.Settings(duration_s=0.3, repeats=1, road_batch=4, devices=1, sections=("roads", "scipy"))
    results = benchmark.run(s, str(tmp_path), log=lines.append)
    doc = json.loads((tmp_path / "benchmark.json").read_text())
    assert set(doc["sections"]) == {"roads", "scipy"}
    sp = doc["sections"]["scipy"]["rows"][0]
    assert sp["success"] and sp["rhs_evaluations"] > 100 and np.all(np.isfinite(sp["band_bar"]))
    assert sp["band_error_bar"] is None  # no reference section
    roads = doc["sections"]["roads"]["rows"][0]
    assert roads["roads"] == 4 and roads["wall_s"] > 0
    status = {t["target"]: t["status"] for t in doc["targets"]}
    assert status["road generation (4 roads)"] in ("PASS", "MISS")
    assert sum(v == "NOT RUN" for v in status.values()) == 15
    text = "\n".join(lines)
    assert "[targets]" in text and "[roads]" in text and "[scipy]" in text
    assert results["machine"]["device_count"] >= 1


@pytest.mark.slow
def test_quick_benchmark_runs_end_to_end_on_two_devices(tmp_path):
    """``python benchmarks/benchmark.py --quick --devices 2``: starts JAX with two CPU devices, runs every
    section and prints every target with PASS or MISS. It checks the script, not its numbers: its programs
    compile with LLVM's optimisation off, as the fast suite's (tests/conftest.py), unless the caller set a
    level (the quick run 182 s against 384 s, one each, on the 2-core host)."""
    from conftest import FAST_SUITE_XLA_FLAG

    out = tmp_path / "bench"
    script = str(ROOT / "benchmarks" / "benchmark.py")
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        flags = f"{flags} {FAST_SUITE_XLA_FLAG}".strip()
    proc = subprocess.run([sys.executable, script, "--quick", "--devices", "2", "--out", str(out)],
                          capture_output=True, text=True, env=dict(os.environ, MPLBACKEND="Agg", XLA_FLAGS=flags))
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads((out / "benchmark.json").read_text())
    assert set(doc["sections"]) == set(benchmark.SECTIONS)
    assert doc["machine"]["device_count"] == 2
    assert {r["devices"] for r in doc["sections"]["forward"]["rows"]} == {1, 2}
    assert all(t["status"] in ("PASS", "MISS") for t in doc["targets"]), doc["targets"]
    for t in doc["targets"]:
        assert t["target"] in proc.stdout
    assert diffsusp.__version__ == doc["machine"]["diffsusp"]


@pytest.mark.slow  # 11 s: test_batch's three devices stay in the fast suite; `make test-all` runs it
def test_forward_program_on_two_devices_equals_one():
    """The sharded forward program (the batch runner's: a native batch per device under shard_map) on two fake
    CPU devices gives the bands of one device to 1e-12 (a subprocess: the device count is fixed when JAX starts)."""
    code = (
        "import numpy as np, jax, diffsusp; diffsusp.configure(cpu_devices=2)\n"
        "from benchmarks import programs as B\n"
        "keys = B.road_keys(4); p = B.scenario_params(1.0); out = []\n"
        "for n in (1, 2):\n"
        "    prog = B.forward_program(1.0, 'rk4', n); assert prog.n_devices == n\n"
        "    res = prog.fn(*prog.place((keys,), (p,)))\n"
        "    out.append(np.asarray(res['pressure_band_bar'])); assert (np.asarray(res['diverged_step']) < 0).all()\n"
        "np.testing.assert_allclose(out[1], out[0], rtol=1e-12); print('ok', out[0][:, 0])\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("ok")


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_scaling_section_fits_the_times_of_programs_called_in_rotation(tmp_path):
    """The scaling section on tiny runs: every duration and batch row carries its times in rotation (one per
    round), and the exponents are the fits to their medians."""
    s = benchmark.Settings(duration_s=0.2, batches=(2, 4), repeats=2, compile_repeats=1, devices=1,
                           scaling_batch=2, scaling_durations_s=(0.1, 0.2), sections=("forward", "scaling"))
    lines = []
    benchmark.run(s, str(tmp_path), log=lines.append)
    sc = json.loads((tmp_path / "benchmark.json").read_text())["sections"]["scaling"]
    for key, x in (("duration_rows", "duration_s"), ("batch_rows", "batch")):
        rows = sc[key]
        assert len(rows) == 2 and all(len(r["rotated_walls_s"]) == 2 for r in rows)
        medians = [float(np.median(r["rotated_walls_s"])) for r in rows]
        assert [r["rotated_wall_s"] for r in rows] == pytest.approx(medians)
        want = timing.fit_exponent([r[x] for r in rows], medians)
        assert sc["duration_exponent" if x == "duration_s" else "batch_exponent"] == pytest.approx(want)
    assert "in rotation" in "\n".join(lines)


def _sweep_row(rtol, err, speed):
    return {"method": f"diffrax Tsit5 PID rtol {rtol:.0e}", "rtol": rtol, "band_error_bar": err,
            "sim_s_per_wall_s": speed}


def test_diffrax_at_equal_accuracy_reads_the_sweep_at_the_error_asked():
    """On a power law (speed = c err^0.2, the cost of a 5th-order method) the log-log interpolation between
    the bracketing tolerances is exact; a row at least as accurate and faster wins; outside the sweep the
    answer is the nearest row, marked as a bound."""
    speed = lambda e: 1000.0 * e ** 0.2  # noqa: E731
    rows = [_sweep_row(r, e, speed(e)) for r, e in ((1e-4, 1e-2), (1e-5, 1e-3), (1e-6, 1e-4), (1e-7, 1e-5))]
    eq = report.diffrax_at_equal_accuracy(3e-4, rows)
    assert eq["sim_s_per_wall_s"] == pytest.approx(speed(3e-4), rel=1e-12) and eq["bound"] == ""
    assert "interpolated" in eq["how"] and "1e-05" in eq["how"] and "1e-06" in eq["how"]
    eq = report.diffrax_at_equal_accuracy(1e-4, rows)  # exactly a row's error: that row
    assert eq["sim_s_per_wall_s"] == pytest.approx(speed(1e-4), rel=1e-12)
    fast = {"method": "diffrax constant", "rtol": None, "band_error_bar": 1e-9, "sim_s_per_wall_s": 2 * speed(3e-4)}
    assert report.diffrax_at_equal_accuracy(3e-4, rows + [fast])["how"] == "diffrax constant"
    low = report.diffrax_at_equal_accuracy(1e-6, rows)  # more accurate than every row: vs the most accurate
    assert low["bound"] == "lower" and low["sim_s_per_wall_s"] == pytest.approx(speed(1e-5))
    up = report.diffrax_at_equal_accuracy(0.1, rows)  # less accurate than every row: the fastest of them
    assert up["bound"] == "upper" and up["sim_s_per_wall_s"] == pytest.approx(speed(1e-2))
    assert report.diffrax_at_equal_accuracy(None, rows) is None
    assert report.diffrax_at_equal_accuracy(1e-3, [dict(rows[0], band_error_bar=None)]) is None


def test_fastest_as_accurate_counts_only_rows_at_most_as_wrong():
    """The default-tolerance comparison: diffrax's fastest row with an error at most diffsusp's; none as
    accurate: the most accurate, a lower bound; every row as accurate: an upper bound."""
    rows = [{"method": "diffrax Tsit5", "rtol": r, "error_bar": e, "sim_s_per_wall_s": v}
            for r, e, v in ((1e-3, 0.1, 900.0), (1e-5, 0.01, 500.0), (1e-7, 1e-4, 300.0))]
    rows.append({"method": "diffsusp rk4", "rtol": None, "error_bar": 1e-9, "sim_s_per_wall_s": 1e6})
    assert report.fastest_as_accurate(0.02, rows) == ("", rows[1])
    assert report.fastest_as_accurate(1e-6, rows) == ("lower", rows[2])
    assert report.fastest_as_accurate(0.5, rows) == ("upper", rows[0])
    assert report.fastest_as_accurate(None, rows) == (None, None)


def test_sampled_extremes_find_the_crest_between_samples():
    """A 10 bar, 50 Hz ringing sampled every 0.25 ms, its crests between samples: the samples' extremes read
    short by 5e-3 and 7.7e-3 bar, the parabolas' by under 1e-5 bar; a monotone ramp's are its ends."""
    t, on_window = programs.fine_times(2.0)
    assert np.all(np.diff(t) > 0) and t[0] == 0.0 and t[-1] < 2.0
    np.testing.assert_array_equal(t[on_window], programs.window_times(2.0))  # the 1 ms samples, exactly
    w = 2 * np.pi * 50.0
    v = 10.0 * np.cos(w * (t[:, None] - np.array([0.125e-3, 0.9e-3])))
    hi, lo = (np.asarray(x) for x in programs.sampled_extremes(jnp.asarray(v)))
    assert np.max(v) < 10.0 - 4e-3 and np.min(v) > -10.0 + 4e-3
    np.testing.assert_allclose(hi, 10.0, atol=1e-5)
    np.testing.assert_allclose(lo, -10.0, atol=1e-5)
    hi, lo = programs.sampled_extremes(jnp.asarray(t))
    assert float(hi) == t[-1] and float(lo) == 0.0


def test_the_solvers_step_over_the_impact_edges():
    """Restart and grid times: each edge of the pulse replaced by edge -/+ 1 ns, the 1 ms grid elsewhere."""
    p = programs.scenario_params(2.0)
    t0, dur = float(p.impact.time_s), float(p.impact.duration_s)
    m = programs.EDGE_MARGIN_S
    np.testing.assert_allclose(programs.jump_times(p), [t0 - m, t0 + m, t0 + dur - m, t0 + dur + m], rtol=0, atol=1e-15)
    grid = programs.constant_step_times(2.0, p)
    assert grid[0] == 0.0 and grid[-1] == pytest.approx(2.0) and len(grid) == 2001 + 2
    steps = np.diff(grid)
    assert np.sum(np.abs(steps - 1e-3) > 1e-12) == 6  # 2 edges x (short step before, 2 ns across, short after)
    for e in (t0, t0 + dur):
        assert np.min(np.abs(grid - e)) == pytest.approx(m, rel=1e-6)


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_constant_step_diffrax_is_accurate_only_when_it_steps_over_the_edges(monkeypatch):
    """Tsit5 at a constant 1 ms step against the rtol 1e-10 reference (2 s, one road): within 1e-6 bar of
    the band when it steps over the pulse edges; with the edges on step boundaries its stages read the
    pulse on the wrong side there and the band is off by far more (first order in dt)."""
    keys, params = programs.road_keys(1), programs.scenario_params(2.0)
    ref, _ = programs.diffrax_program(2.0, True, step_onto_knots=True)(keys, params, jnp.asarray(1e-10))
    good, steps = programs.diffrax_program(2.0, False)(keys, params, jnp.asarray(0.0))
    assert int(steps[0]) == 2002
    monkeypatch.setattr(programs, "constant_step_times", lambda D, p: programs.DT_S * np.arange(int(round(D / programs.DT_S)) + 1))
    plain, steps = programs.diffrax_program(2.0, False)(keys, params, jnp.asarray(0.0))
    assert int(steps[0]) == 2000
    err_good, err_plain = (float(np.max(np.abs(np.asarray(b) - np.asarray(ref)))) for b in (good, plain))
    print(f"band error: over the edges {err_good:.2e} bar, edges on the grid {err_plain:.2e} bar")
    assert err_good < 1e-6 and err_plain > 100 * err_good


def test_profile_step_counts_the_kernels_of_every_step_only():
    """benchmarks/profile_step.py's aggregation: per-step kernels in ns per trajectory-step, containers (the
    executor, loops, conditionals, Python frames) and kernels that do not run every step left out."""
    n_steps, n_traj = 4, 2
    events = [{"ph": "X", "name": "divide_add_fusion.2", "dur": 3.0} for _ in range(4)]
    events += [{"ph": "X", "name": "divide_add_fusion", "dur": 1.0} for _ in range(4)]
    events += [{"ph": "X", "name": "multiply_fusion", "dur": 0.75} for _ in range(8)]
    events += [{"ph": "X", "name": "while.3", "dur": 100.0} for _ in range(4)]
    events += [{"ph": "X", "name": "cond.1.clone", "dur": 50.0} for _ in range(4)]
    events += [{"ph": "X", "name": "ThunkExecutor::Execute", "dur": 90.0} for _ in range(4)]
    events += [{"ph": "X", "name": "$profiler.py:307 trace", "dur": 900.0}]
    events += [{"ph": "X", "name": "fft.4", "dur": 40.0}]  # once a call (the road), not every step
    events += [{"ph": "i", "name": "divide_add_fusion.2"}, {"ph": "X", "name": "no_duration"}]
    rows = profile_step.kernel_times(events, n_steps, n_traj)
    assert list(rows) == ["divide_add_fusion.2", "multiply_fusion", "divide_add_fusion"]
    assert rows["divide_add_fusion.2"] == pytest.approx((3.0 * 4 * 1e3 / 8, 1.0))
    assert rows["multiply_fusion"] == pytest.approx((0.75 * 8 * 1e3 / 8, 2.0))
    kinds = profile_step.kernel_kinds(rows)
    assert list(kinds) == ["divide_add_fusion", "multiply_fusion"]
    assert kinds["divide_add_fusion"] == pytest.approx((3.0 + 1.0) * 4 * 1e3 / 8)
