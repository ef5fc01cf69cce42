"""Tests of the command line (diffsusp.cli): bad input -> one line and exit 2, nothing written; a short run."""

import csv
import json
import os
import pathlib
import subprocess
import sys
import tomllib

import jax.numpy as jnp
import pytest

from diffsusp import cli
from diffsusp.setup import config as C

CSV_HEADER = "s_m,left_mm,right_mm"
PROFILES = {
    "good.csv": f"{CSV_HEADER}\n0,0,0\n5,2,-2\n10,0,0\n",
    "bad_header.csv": "s,left,right\n0,0,0\n10,0,0\n",
    "one_row.csv": f"{CSV_HEADER}\n0,0,0\n",
    "non_numeric.csv": f"{CSV_HEADER}\n0,0,0\n5,abc,0\n10,0,0\n",
    "decreasing.csv": f"{CSV_HEADER}\n0,0,0\n5,0,0\n4,0,0\n",
    "empty.csv": "",
}
PROFILE = '[road]\nkind = "profile"\nprofile_csv = "{}"\n'

# (config file text or None, extra arguments, key the message must name)
BAD = {
    "unknown section": ("[accumulators]\nvolume_L = 1.0\n", [], "accumulators"),
    "unknown key": ("[accumulator]\nvolume_l = 1.0\n", [], "accumulator.volume_l"),
    "lift of no rate": (None, ["--set", "operation.events=[{start_s=1.0, height_mm=50.0, rate_mm_s=0.0}]"],
                        "operation.events[0].rate_mm_s"),
    "route segment of no length": ("[route]\nsegments = [{length_m = 0.0}]\n", [], "route.segments[0].length_m"),
    "route grade too steep": (None, ["--set", "route.segments=[{length_m=10.0, grade_percent=40.0}]"],
                              "route.segments[0].grade_percent"),
    "wrong type (array)": ("[accumulator]\nvolume_L = [1.0]\n", [], "accumulator.volume_L"),
    "wrong type (groups)": ("[hydraulics]\ngroups = 3\n", [], "hydraulics.groups"),
    "string for number": ('[vehicle]\nsprung_mass_kg = "68000"\n', [], "vehicle.sprung_mass_kg"),
    "bool for number": ("[accumulator]\nvolume_L = true\n", [], "accumulator.volume_L"),
    "NaN": ("[oil]\ndensity_kg_m3 = nan\n", [], "oil.density_kg_m3"),
    "inf": ("[oil]\nbulk_modulus_Pa = inf\n", [], "oil.bulk_modulus_Pa"),
    "negative mass": ("[vehicle]\nunsprung_mass_kg = -600\n", [], "vehicle.unsprung_mass_kg"),
    "negative inertia": ("[vehicle]\nroll_inertia_kgm2 = -1\n", [], "vehicle.roll_inertia_kgm2"),
    "zero volume": ("[accumulator]\nvolume_L = 0.0\n", [], "accumulator.volume_L"),
    "negative bore": ("[cylinder]\nbore_mm = -151.2\n", [], "cylinder.bore_mm"),
    "zero orifice": ("[accumulator]\norifice_mm = 0\n", [], "accumulator.orifice_mm"),
    "gamma <= 1": ("[accumulator]\ngamma = 1.0\n", [], "accumulator.gamma"),
    "Cd > 1": ("[accumulator]\ndischarge_coefficient = 1.2\n", [], "accumulator.discharge_coefficient"),
    "corner twice": ("[hydraulics]\ngroups = [[1, 2], [2, 3], [4]]\n", [], "hydraulics.groups"),
    "corner 5": ("[hydraulics]\ngroups = [[1, 2], [3, 4], [5]]\n", [], "hydraulics.groups"),
    "missing corner": ("[hydraulics]\ngroups = [[1, 2], [3]]\n", [], "hydraulics.groups"),
    "unknown road class": ('[road]\nclass = "Z"\n', [], "road.class"),
    "unknown road kind": ('[road]\nkind = "gravel"\n', [], "road.kind"),
    "n_min >= n_max": ("[road]\nn_min_per_m = 3.0\n", [], "road.n_min_per_m"),
    "profile without csv": ('[road]\nkind = "profile"\n', [], "road.profile_csv"),
    "missing csv": (PROFILE.format("nope.csv"), [], "road.profile_csv"),
    "malformed csv header": (PROFILE.format("bad_header.csv"), [], "road.profile_csv"),
    "too-short csv": (PROFILE.format("one_row.csv"), [], "road.profile_csv"),
    "non-numeric csv": (PROFILE.format("non_numeric.csv"), [], "road.profile_csv"),
    "decreasing csv": (PROFILE.format("decreasing.csv"), [], "road.profile_csv"),
    "empty csv": (PROFILE.format("empty.csv"), [], "road.profile_csv"),
    "dt too large (rk4)": ('[solver]\ndt_s = 0.05\nmethod = "rk4"\n', [], "solver.dt_s"),
    "dt too large (rosenbrock)": ("[solver]\ndt_s = 0.02\n", [], "solver.dt_s"),
    "dt does not divide": ("[solver]\ndt_s = 0.003\n", [], "solver.dt_s"),
    "negative duration": ("[solver]\nduration_s = -20\n", [], "solver.duration_s"),
    "negative impact duration": ("[impact]\nduration_s = -0.1\n", [], "impact.duration_s"),
    "invalid geometry": ("[linkage]\nj_deg = -30.0\n", [], "linkage.j_deg"),
    "float seed": ("[road]\nseed = 1.5\n", [], "road.seed"),
    "unknown method": ('[solver]\nmethod = "euler"\n', [], "solver.method"),
    "unparseable TOML": ("[accumulator\nvolume_L = 1\n", [], "--config"),
    "duplicate TOML key": ("[oil]\ndensity_kg_m3 = 870\ndensity_kg_m3 = 880\n", [], "--config"),
    "missing config file": (None, ["--config", "missing.toml"], "--config"),
    "bad --set syntax (no =)": (None, ["--set", "accumulator.volume_L"], "--set"),
    "bad --set syntax (no section)": (None, ["--set", "volume_L=1.0"], "--set"),
    "--set unknown key": (None, ["--set", "accumulator.volume=1.0"], "accumulator.volume"),
    "--set bad value": (None, ["--set", "accumulator.volume_L=1,0"], "accumulator.volume_L"),
    "--set bad class": (None, ["--set", "road.class=Z"], "road.class"),
    "--set negative tau": (None, ["--set", "accumulator.thermal_time_constant_s=-3"],
                           "accumulator.thermal_time_constant_s"),
}


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    for name, text in PROFILES.items():
        (tmp_path / name).write_text(text)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _args(workdir, text, extra):
    args = []
    if text is not None:
        (workdir / "bad.toml").write_text(text)
        args += ["--config", str(workdir / "bad.toml")]
    return ["simulate", *args, *extra, "--out", str(workdir / "out")]


def _assert_input_error(rc, out, err, key, out_dir):
    assert rc == 2, (out, err)
    assert "Traceback" not in out + err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, err
    assert key in errors[0], errors[0]
    assert not out_dir.exists()


def test_malformed_inputs_cover_every_config_section():
    """Every section of the config schema has at least one malformed case here that names one of its keys,
    so that a section added to the schema without a bad-input case fails this test."""
    named = {key.split(".")[0] for _, _, key in BAD.values() if "." in key}
    assert set(C.SECTIONS) <= named, sorted(set(C.SECTIONS) - named)


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_exits_2_in_process(case, workdir, capsys):
    text, extra, key = BAD[case]
    rc = cli.main(_args(workdir, text, extra))
    captured = capsys.readouterr()
    _assert_input_error(rc, captured.out, captured.err, key, workdir / "out")
    assert captured.err.strip().startswith("error: ") and captured.err.strip().count("\n") == 0
    assert f"error: {key}" in captured.err  # the message starts with the key


def _run(args, cwd):
    env = {**os.environ, "MPLBACKEND": "Agg", "JAX_PLATFORMS": "cpu"}
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=120, env=env)


def _entry_point():
    script = pathlib.Path(sys.executable).with_name("diffsusp")
    return [str(script)] if script.exists() else [sys.executable, "-m", "diffsusp"]


@pytest.mark.parametrize("case, runner", [
    ("unknown key", "module"),
    ("malformed csv header", "module"),
    ("unparseable TOML", "entry"),
    ("bad --set syntax (no =)", "entry"),
])
def test_bad_input_exits_2_as_a_process(case, runner, workdir):
    text, extra, key = BAD[case]
    exe = [sys.executable, "-m", "diffsusp"] if runner == "module" else _entry_point()
    proc = _run(exe + _args(workdir, text, extra), workdir)
    _assert_input_error(proc.returncode, proc.stdout, proc.stderr, key, workdir / "out")


def test_help(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "exit codes" in out and "simulate" in out and "config" in out
    assert cli.main(["simulate", "--help"]) == 0
    out = capsys.readouterr().out
    for word in ("--config", "--set", "--out", "summary.json", "timeseries.csv", "simulate.png", "volume_L",
                 "precharge_bar", "exit codes"):
        assert word in out
    assert cli.main([]) == 0


def test_help_as_a_process(tmp_path):
    """The command as a process (``python -m diffsusp``: :func:`cli.entry`), left without the interpreter's
    teardown: its whole output reaches the pipe, the exit handlers run, the exit code is main's."""
    code = ("import atexit, sys; atexit.register(lambda: print('exit handler ran')); "
            "sys.argv = ['diffsusp'] + sys.argv[1:]; from diffsusp.cli import entry; entry()")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout a buffered pipe, as usual
    proc = subprocess.run([sys.executable, "-c", code, "--help"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120, env={**env, "MPLBACKEND": "Agg", "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0 and "usage: diffsusp" in proc.stdout, proc.stderr
    assert proc.stdout.rstrip().endswith("exit handler ran") and proc.stdout.count("exit handler ran") == 1


def test_a_finished_command_leaves_without_the_teardown_unless_a_thread_of_its_own_runs(monkeypatch):
    import atexit
    import threading

    ran, left = [], []

    class Left(Exception):
        pass

    def leave(how):
        def exit_(code):
            left.append((how, code))
            raise Left
        return exit_

    monkeypatch.setattr(cli, "main", lambda: 3)
    monkeypatch.setattr(atexit, "_run_exitfuncs", lambda: ran.append(1))
    monkeypatch.setattr(os, "_exit", leave("quick"))
    monkeypatch.setattr(sys, "exit", leave("python"))
    with pytest.raises(Left):
        cli.entry()
    assert left == [("quick", 3)] and ran == [1]
    release = threading.Event()
    worker = threading.Thread(target=release.wait)  # not a daemon: Python's exit would wait for it
    worker.start()
    try:
        with pytest.raises(Left):
            cli.entry()
    finally:
        release.set()
        worker.join()
    assert left[-1] == ("python", 3) and ran == [1]


def test_usage_error_is_one_line(capsys):
    assert cli.main(["simulate", "--bogus"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: unrecognized arguments: --bogus") and "\n" not in err


def test_out_is_a_file(workdir, capsys):
    (workdir / "taken").write_text("")
    assert cli.main(["simulate", "--out", str(workdir / "taken")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --out") and err.count("\n") == 1


def test_config_command_prints_the_resolved_defaults(capsys):
    assert cli.main(["config"]) == 0
    out = capsys.readouterr().out
    assert tomllib.loads(out) == C.load_config()
    assert "[accumulator]" in out and "# [bar]" in out
    assert cli.main(["config", "--set", "accumulator.volume_L=2"]) == 0
    assert tomllib.loads(capsys.readouterr().out)["accumulator"]["volume_L"] == 2.0
    assert cli.main(["config", "--markdown"]) == 0
    from diffsusp.cli.config import all_sections

    assert capsys.readouterr().out == C.schema_markdown(all_sections())
    assert cli.main(["config", "--markdown", "--set", "accumulator.volum_L=2"]) == 2  # a bad --set is an error
    assert "accumulator.volum_L" in capsys.readouterr().err


def test_divergence_exits_3(workdir, capsys, monkeypatch):
    sim = sys.modules["diffsusp.core.simulate"]

    def diverging(params, wheel, opts):  # the last good state: at rest; the half step runs through: the step
        step = 1234 if opts.dt_s == 0.001 else -1
        return sim.Result({}, {}, {}, sim.model.static_state(params, opts), jnp.asarray(step), jnp.asarray(14))

    monkeypatch.setattr(sim, "simulate", diverging)
    rc = cli.main(["simulate", "--out", str(workdir / "out"), "--set", "solver.duration_s=2", "--set", "solver.metrics_from_s=1",
                   "--set", "impact.time_s=1", "--set", "solver.dt_s=0.001"])
    err = capsys.readouterr().err
    assert rc == 3 and "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "diverged at t = 1.2340 s" in lines[0] and "p_node1" in lines[0]
    assert "cause: the time step" in lines[0] and "halve solver.dt_s (to 0.0005 s)" in lines[0]
    assert not (workdir / "out").exists()


def test_simulate_end_to_end(workdir, capsys, monkeypatch):
    """The command's files; its run at the chosen step is the pilot's program (``simulate_at``, compiled by the
    pilot), so that ``simulate`` is never called."""
    sim = sys.modules["diffsusp.core.simulate"]

    def no_second_program(*args, **kwargs):
        raise AssertionError("the run compiled a program of its own")

    monkeypatch.setattr(sim, "simulate", no_second_program)
    out_dir = workdir / "run"
    rc = cli.main(["simulate", "--out", str(out_dir), "--set", "solver.duration_s=2", "--set", "impact.time_s=1",
                   "--set", "solver.metrics_from_s=1"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "Traceback" not in captured.err
    for stage in ("[1/3] loading", "[2/3] compiling and running", "wall time", "[3/3] writing"):
        assert stage in captured.out
    assert "static pressure [bar]" in captured.out and "height change [mm]" in captured.out
    assert sorted(p.name for p in out_dir.iterdir()) == ["layout.png", "simulate.png", "summary.json", "timeseries.csv"]

    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["cylinders"] == ["FL", "FR", "RL", "RR"]
    m = summary["metrics"]
    for key in ("static_pressure_bar", "pressure_band_bar", "impact_pressure_bar", "min_pressure_bar"):
        assert len(m[key]) == 4 and all(isinstance(x, float) for x in m[key]), key
    assert isinstance(m["height_change_mm"], float)
    assert m["static_pressure_bar"][0] == pytest.approx(213.03, abs=0.01)
    assert m["impact_pressure_bar"][0] > 0  # the 1e4 N pulse at 1 s raises the pressure
    assert set(m["smooth"]) >= {"pressure_band_bar", "height_change_mm"}
    assert summary["config"]["solver"]["duration_s"] == 2.0 and summary["config"]["impact"]["time_s"] == 1.0
    assert summary["config"].keys() == C.defaults().keys() and summary["units"]["min_pressure_bar"] == "bar"

    with open(out_dir / "timeseries.csv", newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header[:8] == ["t_s", "p_FL_bar", "p_FR_bar", "p_RL_bar", "p_RR_bar", "height_mm", "roll_mrad",
                          "pitch_mrad"]
    assert {"road_FL_mm", "road_RR_mm"} <= set(header)
    # A sample every round(10 ms / dt) steps of the step the run took (chosen from the tolerance here).
    dt = summary["step"]["dt_s"]
    every, n_steps = max(1, round(0.01 / dt)), round(2.0 / dt)
    assert summary["step"]["chosen"] and 1e-4 < dt <= 0.02
    assert len(rows) == 1 + len(range(0, n_steps, every)) and all(len(r) == len(header) for r in rows)
    assert float(rows[2][0]) == pytest.approx(every * dt, abs=1e-4)
    assert float(rows[1][1]) == pytest.approx(213.03, abs=0.01)
    png = (out_dir / "simulate.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    assert not [p for p in out_dir.iterdir() if p.name.startswith(".")]  # no temporary files left


# The cheapest study that writes run.json: one case of two 1 s roads, in one chunk of two (one road per device
# on two cores).
TINY_MC = ["--set", "montecarlo.n_roads=2", "--set", "montecarlo.chunk_size=2", "--set", "solver.duration_s=1",
           "--set", "solver.metrics_from_s=0.5", "--set", "impact.time_s=0.5", "--set", "solver.method=rk4",
           "--set", "montecarlo.figures=false", "--set", 'montecarlo.classes=["A"]',
           "--set", "montecarlo.speeds_kmh=[10.0]", "--set", "solver.dt_s=0.002"]  # a given step: no pilot


@pytest.mark.slow  # a Monte-Carlo process each, 10 s; the device counts' own tests (test_cpu_devices_and_the_users_xla_flags) stay fast
@pytest.mark.parametrize("off", [False, True], ids=["default", "cpu-devices-1"])
def test_montecarlo_runs_on_every_core_by_default(off, tmp_path):
    """``diffsusp montecarlo`` shards over one CPU device per usable core unless ``--cpu-devices 1``, and
    run.json reports the count it ran on."""
    from diffsusp import runtime

    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.update(MPLBACKEND="Agg", JAX_PLATFORMS="cpu")
    args = [sys.executable, "-m", "diffsusp", "montecarlo", "--out", "mc", *TINY_MC]
    args += ["--cpu-devices", "1"] if off else []
    proc = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = json.loads((tmp_path / "mc" / "run.json").read_text())
    expected = 1 if off else runtime.usable_cores()
    assert run["device_count"] == expected >= 1 and len(run["devices"]) == expected
    assert f"{expected} device(s) (cpu)" in proc.stdout


def test_cpu_devices_is_a_shared_option(capsys):
    """Every command takes --cpu-devices, says what it does in its help, and refuses a count below 1."""
    from diffsusp.cli import COMMANDS

    for name in COMMANDS:
        assert cli.main([name, "--help"]) == 0
        assert "--cpu-devices N" in capsys.readouterr().out, name
    assert cli.main(["config", "--cpu-devices", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: argument --cpu-devices: an integer >= 1") and "\n" not in err


@pytest.mark.parametrize("flags, extra, expected", [
    ("--xla_force_host_platform_device_count=3", [], 3),  # the user's count wins over the default
    ("", ["--cpu-devices", "3"], 3),
    ("--xla_force_host_platform_device_count=3", ["--cpu-devices", "1"], 3),  # 1 asks for none
])
def test_cpu_devices_and_the_users_xla_flags(flags, extra, expected, tmp_path):
    """The device count JAX starts with after ``cli.main`` (the config command computes nothing)."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=flags)
    code = f"import jax; from diffsusp import cli; cli.main(['config', *{extra!r}]); print(jax.device_count())"
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                          env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[-1] == str(expected)
