"""Malformed and extreme input through the real command line, in subprocesses: an exit code, exactly one line on
stderr naming the key, no traceback, no file written, refused in seconds (before any simulation is compiled).

Each class of failure has its cases: work and memory bounded before they are spent, numbers beyond the float
range, advice that fits the cause (an unstable design), output checked before computing, one line means one
line, and the small things (BOM, trailing spaces, TOML spelling, the shared metric window). The physics-
validity warnings and the divergence causes, which need a simulation, are tested in-process below.

``python tests/test_robustness.py`` prints the table of every case: what it gives and how long it took.
"""

import concurrent.futures
import math
import os
import subprocess
import sys
import tempfile
import time

import jax.numpy as jnp
import pytest

from diffsusp import cli, errors

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HUGE_INT = "9" * 400
WIDE_CSV = "s_m,left_mm,right_mm\n-1e308,0,0\n0,1,1\n1e308,0,0\n"
MC = ["--set", "montecarlo.figures=false"]

# name: (arguments, files to create {name: text}, exit code, a text the one stderr line must contain)
CASES = {
    # 1. work and memory bounded before they are spent
    "duration 1e9 s": (["simulate", "--set", "solver.duration_s=1e9"], {}, 2, "solver.duration_s"),
    "speed 1e12 km/h": (["simulate", "--set", "road.speed_kmh=1e12"], {}, 2, "road.speed_kmh"),
    "n_min 1e-9 /m": (["simulate", "--set", "road.n_min_per_m=1e-9"], {}, 2, "road.n_min_per_m"),
    "dt 1e-12 s": (["simulate", "--set", "solver.dt_s=1e-12"], {}, 2, "solver.dt_s"),
    "dt 1e-8 s (time)": (["simulate", "--set", "solver.dt_s=1e-8"], {}, 2, "--yes"),
    "duration 1e6 s": (["simulate", "--set", "solver.duration_s=1e6"], {}, 2, "solver.duration_s"),
    "optimize 1e9 s": (["optimize", "--set", "solver.duration_s=1e9"], {}, 2, "solver.duration_s"),
    "calibrate 1e7 s": (["calibrate", "--trace", "t.csv", "--set", "solver.duration_s=1e7"],
                        {"t.csv": "t_s,p_FL_bar\n0,200\n1,201\n"}, 2, "solver.duration_s"),
    "paper 1e8 seeds": (["paper", "--seeds", "100000000"], {}, 2, "--seeds"),
    "paper 1e5 s": (["paper", "--set", "solver.duration_s=1e5"], {}, 2, "solver.duration_s"),
    "montecarlo 1e12 roads": (["montecarlo", "--set", "montecarlo.n_roads=1000000000000"], {}, 2,
                              "montecarlo.n_roads"),
    "montecarlo 1e6 roads (time)": (["montecarlo", "--set", "montecarlo.n_roads=1000000"], {}, 2, "--yes"),
    "montecarlo speed 1e12": (["montecarlo", "--set", "montecarlo.speeds_kmh=[1e12]"], {}, 2,
                              "montecarlo.speeds_kmh"),
    "montecarlo chunk 1e7": (["montecarlo", "--set", "montecarlo.n_roads=10000000", "--set",
                              "montecarlo.chunk_size=10000000"], {}, 2, "montecarlo."),
    # 2. numbers too large for Python's float
    "400-digit mass": (["simulate", "--set", f"vehicle.sprung_mass_kg={HUGE_INT}"], {}, 2, "vehicle.sprung_mass_kg"),
    "400-digit mass in TOML": (["simulate", "--config", "c.toml"], {"c.toml": f"[vehicle]\nsprung_mass_kg = {HUGE_INT}\n"},
                               2, "vehicle.sprung_mass_kg"),
    "5000-digit integer in TOML": (["simulate", "--config", "c.toml"], {"c.toml": f"[vehicle]\nsprung_mass_kg = {'9' * 5000}\n"},
                                   2, "--config"),
    "1e400 mass": (["simulate", "--set", "vehicle.sprung_mass_kg=1e400"], {}, 2, "1e400"),
    "1e400 in TOML": (["simulate", "--config", "c.toml"], {"c.toml": "[vehicle]\nsprung_mass_kg = 1e400\n"}, 2,
                      "vehicle.sprung_mass_kg"),
    "-1e400 speed": (["simulate", "--set", "road.speed_kmh=-1e400"], {}, 2, "road.speed_kmh"),
    "profile spanning 2e308 m": (["simulate", "--set", "road.kind=profile", "--set", "road.profile_csv=w.csv"],
                                 {"w.csv": WIDE_CSV}, 2, "road.profile_csv"),
    "seed 2^64": (["simulate", "--set", "road.seed=18446744073709551616"], {}, 2, "road.seed"),
    "n_roads 400 digits": (["montecarlo", "--set", f"montecarlo.n_roads={HUGE_INT}"], {}, 2, "montecarlo.n_roads"),
    # 3. advice that fits the cause: an unstable design is said to be one
    "unstable design (soft tyres)": (["simulate", "--set", "vehicle.tyre_stiffness_N_per_m=1e4"], {}, 2,
                                     "unstable at rest"),
    "unstable design in montecarlo": (["montecarlo", "--set", "vehicle.tyre_stiffness_N_per_m=1e4"], {}, 2,
                                      "unstable at rest"),
    # 4. the output folder checked before computing
    "--out empty": (["simulate", "--out", ""], {}, 2, "--out"),
    "--out under /proc": (["simulate", "--out", "/proc/x/y"], {}, 2, "--out"),
    "--out is a file": (["simulate", "--out", "f.txt"], {"f.txt": "x"}, 2, "--out"),
    "simulate.png is a folder": (["simulate", "--out", "o"], {"o/simulate.png/keep": ""}, 2, "simulate.png"),
    # 7. one line means one line
    "dt 0.02 s (no warning before the error)": (["simulate", "--set", "solver.dt_s=0.02"], {}, 2, "solver.dt_s"),
    # 8. small things
    "top-level key": (["simulate", "--config", "c.toml"], {"c.toml": "sprung_mass_kg = 5\n"}, 2, "[vehicle]"),
    "key with a trailing space": (["simulate", "--config", "c.toml"], {"c.toml": '[vehicle]\n"sprung_mass_kg " = 5\n'},
                                  2, "spaces"),
    "true for a number": (["simulate", "--set", "solver.dt_s=true"], {}, 2, "solver.dt_s = true"),
    "[montecarlo] given to simulate": (["simulate", "--config", "c.toml"], {"c.toml": "[montecarlo]\nn_roads = 5\n"},
                                       2, "diffsusp montecarlo"),
    "[design] given to paper": (["paper", "--config", "c.toml"], {"c.toml": "[design]\nn_roads = 5\n"}, 2,
                                "diffsusp optimize"),
    "config --markdown with a bad --set": (["config", "--markdown", "--set", "road.class=Z"], {}, 2, "road.class"),
    "run shorter than the metric window": (["simulate", "--set", "solver.duration_s=2"], {}, 2,
                                           "solver.metrics_from_s"),
    "optimize shorter than the window": (["optimize", "--set", "solver.duration_s=2"], {}, 2,
                                         "solver.metrics_from_s"),
    "old montecarlo.metrics_from_s": (["montecarlo", "--set", "montecarlo.metrics_from_s=1"], {}, 2,
                                      "solver.metrics_from_s"),
    "negative window": (["simulate", "--set", "solver.metrics_from_s=-1"], {}, 2, "solver.metrics_from_s"),
    "NaN window": (["simulate", "--set", "solver.metrics_from_s=nan"], {}, 2, "solver.metrics_from_s"),
    "config is a folder": (["simulate", "--config", "d"], {"d/keep": ""}, 2, "--config"),
    "config not UTF-8": (["simulate", "--config", "c.toml"], {"c.toml": b"[vehicle]\nsprung_mass_kg = 5\xff\n"}, 2,
                         "--config"),
    "unknown corner in groups": (["simulate", "--set", "hydraulics.groups=[[1, 2, 3, 4, 5]]"], {}, 2,
                                 "hydraulics.groups"),
    "method in capitals": (["simulate", "--set", "solver.method=RK4"], {}, 2, "solver.method"),
    "--max-chunks 0": (["montecarlo", "--max-chunks", "0"], {}, 2, "--max-chunks"),
    "--seeds 0": (["paper", "--seeds", "0"], {}, 2, "--seeds"),
    "iterations 1e5": (["optimize", "--set", "design.iterations=100000"], {}, 2, "design.iterations"),
    "200 axle lines": (["simulate", "--set", "vehicle.axle_x_m=[" + ", ".join(f"{50 - 0.5 * i:g}" for i in range(200))
                        + "]"], {}, 2, "vehicle.axle_x_m: 200 axle lines given; allowed: a list of 2 to 24"),
    "dense method, 1e6 s": (["simulate", "--set", "solver.method=rosenbrock-dense", "--set", "solver.duration_s=1e5"],
                            {}, 2, "--yes"),
}


# These run as processes, where the whole of stderr (XLA's own C++ log lines too, which capsys cannot see) and
# the real entry point are under test: a refusal while parsing, before JAX starts, and one after JAX's first
# programs (the rest-stability check). The rest run
# in-process through cli.main, the same code without a Python and JAX start each.
AS_PROCESS = ("400-digit mass in TOML", "unstable design (soft tyres)")
IN_PROCESS = tuple(name for name in CASES if name not in AS_PROCESS)


def run_case(name: str, timeout: float = 120.0) -> dict:
    """Run one case in a fresh folder; what it printed, its exit code, its seconds and the files it left."""
    args, made, _, _ = CASES[name]
    with tempfile.TemporaryDirectory() as d:
        _make(d, made)
        before = _listing(d)
        extra = [] if "--out" in args or args[0] == "config" else ["--out", os.path.join(d, "out")]
        env = {**os.environ, "MPLBACKEND": "Agg", "JAX_PLATFORMS": "cpu", "PYTHONPATH": ROOT}
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "diffsusp", *args, *extra], cwd=d, capture_output=True,
                              text=True, timeout=timeout, env=env)
        seconds = time.perf_counter() - t0
        return {"rc": proc.returncode, "stderr": proc.stderr, "stdout": proc.stdout, "seconds": seconds,
                "new_files": sorted(_listing(d) - before)}


def _make(folder: str, made: dict):
    """The case's files; a name ending in "/keep" makes only its folder."""
    for rel, text in made.items():
        path = os.path.join(folder, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        if not rel.endswith("/keep"):
            with open(path, "wb") as f:
                f.write(text if isinstance(text, bytes) else text.encode())


def _listing(folder):
    return {os.path.relpath(os.path.join(r, n), folder) for r, ds, fs in os.walk(folder) for n in ds + fs}


@pytest.fixture(scope="module")
def results():
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip(AS_PROCESS, pool.map(run_case, AS_PROCESS)))


@pytest.mark.parametrize("name", AS_PROCESS)
def test_refused_in_one_line(name, results):
    _check(name, results[name])


@pytest.mark.parametrize("name", IN_PROCESS)
def test_refused_in_one_line_in_process(name, tmp_path, monkeypatch, capsys):
    args, made, _, _ = CASES[name]
    _make(str(tmp_path), made)
    monkeypatch.chdir(tmp_path)
    before = _listing(tmp_path)
    t0 = time.perf_counter()
    rc = cli.main([*args, *([] if "--out" in args or args[0] == "config" else ["--out", str(tmp_path / "out")])])
    seconds = time.perf_counter() - t0
    captured = capsys.readouterr()
    _check(name, {"rc": rc, "stderr": captured.err, "stdout": captured.out, "seconds": seconds,
                  "new_files": sorted(_listing(tmp_path) - before)})


def _check(name, r):
    _, _, code, text = CASES[name]
    lines = [line for line in r["stderr"].splitlines() if line.strip()]
    assert "Traceback" not in r["stderr"] + r["stdout"], r["stderr"][-2000:]
    assert r["rc"] == code, r["stderr"]
    assert len(lines) == 1 and lines[0].startswith("error: "), r["stderr"]
    assert text in lines[0], lines[0]
    assert r["new_files"] == [], r["new_files"]
    # Refused before any simulation is compiled: seconds, however large the request (a bound, not a timing).
    assert r["seconds"] < 60, r["seconds"]


def test_every_class_has_cases():
    assert len(CASES) >= 45 and set(AS_PROCESS) <= set(CASES)


# ------------------------------------------------------------------------------------------ in process
def test_budget_estimates_grow_with_the_request():
    from diffsusp.setup import budget
    from diffsusp.setup import config as C

    base = budget.size(C.defaults())
    longer = budget.size(C.load_config(None, ["solver.duration_s=200"]))
    assert longer.steps == 10 * base.steps and longer.memory_bytes > base.memory_bytes
    assert longer.seconds == pytest.approx(10 * base.seconds)
    assert base.memory_bytes < 100 * 2**20  # the default run: well under 100 MiB
    budget.check(C.defaults(), base)  # the default run passes
    with pytest.raises(errors.ConfigError, match="solver.duration_s"):
        budget.check(C.defaults(), base, available=base.memory_bytes)  # a machine too small for it


def test_build_refuses_what_cannot_fit_for_library_users():
    from diffsusp.setup import config as C
    from diffsusp.setup import build

    cfg = C.load_config(None, ["road.n_min_per_m=1e-9"])
    with pytest.raises(errors.ConfigError, match="road.n_min_per_m"):
        build.run(cfg)


def test_values_are_shown_in_toml_spelling():
    assert str(errors.ConfigError("a.b", True, "x")) == "a.b = true: x"
    assert str(errors.ConfigError("a.b", "C", "x")) == 'a.b = "C": x'
    assert str(errors.ConfigError("a.b", [1, 2.5], "x")) == "a.b = [1, 2.5]: x"


def test_utf8_bom_is_accepted_in_toml(tmp_path):
    from diffsusp.setup import config as C

    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf[accumulator]\nvolume_L = 1.5\n")
    assert C.load_config(path)["accumulator"]["volume_L"] == 1.5


def test_profile_span_beyond_the_float_range():
    from diffsusp.core import road as R

    with pytest.raises(errors.ConfigError, match="road.profile"):
        R.profile_from_arrays([-1e308, 0.0, 1e308], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 3.0)


def test_unstable_design_is_refused_the_same_way_by_every_check():
    from diffsusp.setup import config as C
    from diffsusp.setup import build

    import dataclasses

    cfg = C.load_config(None, ["vehicle.tyre_stiffness_N_per_m=1e4"])
    unstable = r"unstable at rest.*\+1\.9"
    with pytest.raises(errors.ConfigError, match=unstable):  # the auto step's chooser, before any pilot run
        build.to_options(cfg)
    params, opts = build.to_params(cfg), build.to_options(cfg, dt_s=1e-3)
    for method in ("rosenbrock", "rk4", "rosenbrock-dense"):
        with pytest.raises(errors.ConfigError, match=unstable):
            build.step_check(params, dataclasses.replace(opts, method=method))


def test_short_run_prints_only_diffsusp_lines(tmp_path, monkeypatch, capsys):
    """A 0.05 s run: matplotlib's warnings (identical axis limits) come out as diffsusp's one-line warnings, and
    the figure's title says there is no impact (the default one, at 10 s, falls after the end)."""
    monkeypatch.chdir(tmp_path)
    titles = []
    from diffsusp.io import plots

    real = plots.plot_simulation

    def spy(trace, metrics, f, title, **kw):
        titles.append(title)
        assert kw["impact_time_s"] is None
        return real(trace, metrics, f, title=title, **kw)

    monkeypatch.setattr(plots, "plot_simulation", spy)
    rc = cli.main(["simulate", "--out", "o", "--set", "solver.duration_s=0.05", "--set", "solver.metrics_from_s=0",
                   "--set", "solver.dt_s=0.001"])
    err = capsys.readouterr().err
    assert rc == 0, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines and all(line.startswith("warning: ") for line in lines), err
    assert "UserWarning" not in err and "no impact within the run" in titles[0]


def test_divergence_at_the_linkage_limit_is_told_apart():
    """Class H at 30 km/h: the wheels reach the end of the arm's travel; the advice is not a smaller step."""
    from diffsusp.setup import config as C
    from diffsusp.setup import build
    from diffsusp.core.simulate import GEOMETRY, SimulationError, check, diagnose, simulate

    cfg = C.load_config(None, ["road.class=H", "road.speed_kmh=30", "solver.duration_s=2", "solver.metrics_from_s=1",
                               "impact.force_N=0", "solver.dt_s=0.001"])  # a given step: the cause is under test
    run = build.run(cfg)
    params, opts, wheel = run.params, run.opts, run.wheel
    res = simulate(params, wheel, opts)
    assert int(res.diverged_step) >= 0
    cause, advice = diagnose(res, params, opts, wheel)
    assert cause == GEOMETRY and "dt_s" not in advice
    with pytest.raises(SimulationError, match="geometric limit"):
        check(res, opts, params, wheel)


def test_a_divergence_a_smaller_step_does_not_cure_is_not_blamed_on_the_step(monkeypatch):
    """Where the state shows neither the linkage's limit nor a pressure limit, diagnose runs the half step
    (stubbed here to diverge too, and to diverge not): only where the half step runs through is the advice to
    halve the step; otherwise it names the inputs."""
    import importlib

    from diffsusp.setup import config as C
    from diffsusp.setup import build

    S = importlib.import_module("diffsusp.core.simulate")
    cfg = C.load_config(None, ["solver.duration_s=1", "solver.metrics_from_s=0", "impact.force_N=0",
                               "solver.dt_s=0.001", "road.kind=flat"])
    run = build.run(cfg)
    params, opts, wheel = run.params, run.opts, run.wheel
    rest = S.simulate(params, wheel, opts)
    diverged = rest._replace(diverged_step=jnp.asarray(500))
    calls = []
    for half_diverges, cause in ((True, S.INPUT), (False, S.STEP)):
        def half(p, w, o, _d=half_diverges):
            calls.append(o.dt_s)
            return diverged if _d else rest
        monkeypatch.setattr(S, "simulate", half)
        got, advice = S.diagnose(diverged, params, opts, wheel)
        assert got == cause, advice
        assert ("halve solver.dt_s" in advice) == (cause == S.STEP), advice
    assert calls == [opts.dt_s / 2] * 2


def test_an_unmet_tolerance_and_an_unstable_pilot_step_are_told():
    """The pilot's finest step above the tolerance (or diverged) gives a warning with the error reached; a
    chosen step beyond rosenbrock's stability is capped by bisection at once, not in 1e-6 decrements."""
    from diffsusp.setup import config as C
    from diffsusp.setup import build
    from diffsusp.core import stepsize

    choice = stepsize.StepChoice(2.5e-4, math.inf, 0.05, 2.5e-4, math.inf, (), 8)
    text = build.unmet_tolerance(choice)
    assert text.startswith("solver.tolerance_bar = 0.05 bar is not met") and "diverged" in text
    assert "about 0.2 bar" in build.unmet_tolerance(choice._replace(error_bar=0.2))
    assert build.unmet_tolerance(choice._replace(error_bar=0.02)) is None
    cfg = C.load_config(None, ["solver.dt_s=0.001"])
    params, opts = build.to_params(cfg), build.to_options(cfg)
    dt = build.stable_step(params, opts, 0.02)
    assert 0.01 <= dt < 0.0125  # docs/model.md: the default vehicle's limit lies between them
    build.step_check(params, build.to_options(cfg, dt_s=dt), chosen=True)
    with pytest.raises(C.ConfigError, match="does not amplify"):
        build.step_check(params, build.to_options(cfg, dt_s=dt * 1.01), chosen=True)


def test_montecarlo_with_no_valid_road_exits_3(tmp_path, monkeypatch, capsys):
    """Every road diverges (class H at 30 km/h): exit 3 with the cause; the chunks are kept for --resume."""
    monkeypatch.chdir(tmp_path)
    rc = cli.main(["montecarlo", "--out", "mc", "--set", "montecarlo.n_roads=2", "--set", "montecarlo.chunk_size=2",
                   "--set", "road.class=H", "--set", "road.speed_kmh=30", "--set", "solver.duration_s=2",
                   "--set", "solver.metrics_from_s=1", "--set", "impact.force_N=0", "--set", "solver.dt_s=0.001", *MC])
    err = capsys.readouterr().err
    assert rc == errors.EXIT_DIVERGED, err
    assert "no road gave a result" in err and "geometric limit" in err
    assert not (tmp_path / "mc" / "stats.json").exists()
    assert list((tmp_path / "mc" / "chunks").iterdir())


if __name__ == "__main__":
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        for name, r in zip(CASES, pool.map(run_case, CASES)):
            lines = [line for line in r["stderr"].splitlines() if line.strip()]
            print(f"| {name} | {r['rc']} | {len(lines)} | {r['seconds']:.1f} s | "
                  f"{(lines[-1] if lines else '')[:150]} |", flush=True)
