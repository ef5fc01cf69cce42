"""Tests of diffsusp.montecarlo: config checks, Wilson intervals, kill-and-resume, chunk-size and device-count
invariance, chunk-file checks, and the per-road metrics against direct simulate() calls.

The study is small (8 cases x 3 roads of 2 s, RK4 with the default 4 mm orifice) and the batched model is
compiled twice: here with chunks of 4 on one device, and in a subprocess with 4 fake CPU devices
(``--xla_force_host_platform_device_count``, set before JAX is imported), which runs in parallel with the
in-process tests. On 4 devices chunks of 3 and of 4 are both padded to one road per device, so the
chunk-size check there needs no second compilation; the subprocess also simulates two roads directly.
"""

import csv
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from diffsusp import cli
from diffsusp.io import files
from diffsusp.studies.montecarlo import estimators as E
from diffsusp.studies.montecarlo import study as MC
from diffsusp.core.params import CORNERS
from diffsusp.studies.montecarlo import plots
from diffsusp.errors import ConfigError

STUDY = """\
[solver]
duration_s = 2.0
dt_s = 0.001
metrics_from_s = 0.5
method = "rk4"

[impact]
time_s = 1.0

[montecarlo]
n_roads = 3
chunk_size = 4
seed = 7
classes = ["A", "C"]
speeds_kmh = [5.0, 15.0]
metrics = ["peak_pressure_bar", "impact_pressure_bar", "height_change_mm"]
criteria = ["impact_pressure_bar > 10", "min_pressure_bar < 205"]
figures = false

[[montecarlo.designs]]
name = "off"
"accumulator.connected" = false

[[montecarlo.designs]]
name = "0.75 L"
accumulator.volume_L = 0.75
"""
N_CASES, N_ROADS = 8, 3
TOL = 1e-12  # bar and mm: the same seeds must give the same numbers

# Run in a fresh interpreter with 4 fake CPU devices: the study with chunks of 4 (one road per device per
# call), and two roads computed directly with diffsusp.simulate (no montecarlo code on that path).
DEVICE_SCRIPT = textwrap.dedent("""\
    import sys
    import numpy as np
    import jax
    import diffsusp
    from diffsusp.studies.montecarlo import study as MC
    from diffsusp.core import road as R
    diffsusp.configure()  # float64, as the command line and tests/conftest.py
    config_path, out = sys.argv[1], sys.argv[2]
    assert jax.device_count() == 4, jax.devices()
    for chunk in (4, 3):  # both padded to 4 items per call: one compilation
        study = MC.load(config_path, [f"montecarlo.chunk_size={chunk}"])
        outcome = MC.run(study, out + f"/dev4_c{chunk}", log=lambda text: None)
        assert outcome.run["padded_batch"] == 4 and outcome.computed_chunks == -(-24 // chunk)
        np.savez(out + f"/dev4_c{chunk}.npz", devices=outcome.run["device_count"], **outcome.results)

    # direct: case "off, class C, 15 km/h" road 2 and "0.75 L, class A, 5 km/h" road 1
    opts = diffsusp.Options(duration_s=2.0, method="rk4", save_every=0, metrics_from_s=0.5)
    base = diffsusp.replace(diffsusp.default_params(), impact__time_s=jax.numpy.asarray(1.0))
    length = R.road_length_m(2.0, 15 / 3.6)
    def one(road, gd, speed_mps, connected):
        key = jax.random.fold_in(jax.random.PRNGKey(7), road)
        wheel = R.iso8608_road(key, length_m=length, speed_mps=speed_mps, gd_n0_m3=gd)
        p = diffsusp.replace(base, accumulator__connected=connected)
        return diffsusp.simulate(p, wheel, opts).metrics
    m = jax.jit(jax.vmap(one))(np.array([2, 1]), np.array([256e-6, 16e-6]), np.array([15 / 3.6, 5 / 3.6]),
                               np.array([0.0, 1.0]))
    np.savez(out + "/direct.npz", **{k: np.asarray(v) for k, v in m.items()})
""")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("mc")
    path = root / "study.toml"
    path.write_text(STUDY)
    return root, str(path)


@pytest.fixture(scope="module")
def four_devices(workspace):
    """Start the 4-device subprocess now; ``.wait()`` returns its results."""
    root, path = workspace
    script = root / "devices.py"
    script.write_text(DEVICE_SCRIPT)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, str(script), path, str(root)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)

    class Handle:
        def wait(self):
            out, _ = proc.communicate(timeout=600)
            assert proc.returncode == 0, out[-3000:]
            return {name: dict(np.load(root / f"{name}.npz")) for name in ("dev4_c4", "dev4_c3", "direct")}

    yield Handle()
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def base(workspace, four_devices):
    """The uninterrupted run, through the command line (figures off: they are checked once, below)."""
    root, path = workspace
    out = root / "full"
    assert cli.main(["montecarlo", "--config", path, "--out", str(out)]) == 0
    return out


def _load(path, *extra):
    return MC.load(path, list(extra))


def test_float32_arithmetic_runs_the_same_roads_within_its_rounding(workspace, base):
    """montecarlo.arithmetic = "float32": the same roads (drawn in float64, then rounded) and designs in float32
    arithmetic, every metric within 2e-4 of the float64 run's (bar, mm; measured 4.4e-5; a float32 run whose
    stages took the physical state, not the scaled one, read 1.2e-3 bar: test_simulate's slow float32 tests) and
    not all equal to it (it ran in float32), kept as float64, and another plan (its chunks are not float64's).
    With a given step "auto" is float64: there is no pilot to measure the difference."""
    study64, study32 = _load(workspace[1]), _load(workspace[1], "montecarlo.arithmetic=float32")
    assert study64.mc["arithmetic"] == "auto" and study64.arithmetic == "float64" and study32.arithmetic == "float32"
    assert study32.spec_hash != study64.spec_hash
    items = np.arange(4)  # road 0 of cases 0-3 (item = road * n_cases + case), as the base run has them
    r32, r64 = MC.compute_items(study32, items, batch=4), _results(base)
    differences = []
    for m in study64.metrics:
        assert r32[m].dtype == np.float64, m
        differences.append(float(np.max(np.abs(r32[m] - r64[m][items, 0]))))
        assert differences[-1] < 2e-4, (m, differences[-1])
    print(f"float32 - float64, largest over the metrics: {max(differences):.2e}")
    assert max(differences) > 0
    assert np.all(r32["diverged_step"] < 0)


def test_auto_arithmetic_is_float32_only_within_the_rounding_share():
    """resolve_arithmetic: "auto" is float32 where the step's pilot measured float32 within ROUNDING_SHARE of the
    tolerance of float64, float64 where it measured more, a diverged float32 run (inf), nothing (a given step,
    or a choice without the measurement); a given arithmetic is as given."""
    from diffsusp.core import stepsize

    tol = 0.05
    share = stepsize.ROUNDING_SHARE * tol
    choice = stepsize.StepChoice(2.5e-3, 0.022, tol, 1e-3, 1e-3, (), 8)
    assert MC.resolve_arithmetic("auto", choice._replace(float32_difference_bar=0.8 * share), tol) == "float32"
    for difference in (1.2 * share, math.inf, None):
        assert MC.resolve_arithmetic("auto", choice._replace(float32_difference_bar=difference), tol) == "float64"
    assert MC.resolve_arithmetic("auto", None, tol) == "float64"
    for given in ("float64", "float32"):
        assert MC.resolve_arithmetic(given, choice._replace(float32_difference_bar=1.0), tol) == given
    with pytest.raises(ConfigError, match="montecarlo.arithmetic"):
        _load(None, "montecarlo.arithmetic=float16")


def _results(out):
    with np.load(out / "roads.npz") as z:
        return {k: z[k] for k in z.files}


def _chunk_files(out):
    return sorted(str(p) for p in (out / "chunks").glob("*.npz"))


# ----------------------------------------------------------------------------------------------- config
BAD = {
    "unknown key": ("montecarlo.n_road=10", "montecarlo.n_road"),
    "zero roads": ("montecarlo.n_roads=0", "montecarlo.n_roads"),
    "float roads": ("montecarlo.n_roads=10.5", "montecarlo.n_roads"),
    "zero chunk": ("montecarlo.chunk_size=0", "montecarlo.chunk_size"),
    "seed too big": ("montecarlo.seed=4294967296", "montecarlo.seed"),
    "bad class": ('montecarlo.classes=["B", "Z"]', "montecarlo.classes"),
    "class twice": ('montecarlo.classes=["B", "b"]', "montecarlo.classes"),
    "negative speed": ("montecarlo.speeds_kmh=[5, -1]", "montecarlo.speeds_kmh"),
    "empty speeds": ("montecarlo.speeds_kmh=[]", "montecarlo.speeds_kmh"),
    "unknown metric": ('montecarlo.metrics=["peak_pressure"]', "montecarlo.metrics"),
    "bad criterion": ('montecarlo.criteria=["impact_pressure_bar above 20"]', "montecarlo.criteria[0]"),
    "criterion metric": ('montecarlo.criteria=["impact_bar > 20"]', "montecarlo.criteria[0]"),
    "window after end": ("solver.metrics_from_s=25", "solver.metrics_from_s"),
    "window moved": ("montecarlo.metrics_from_s=1", "montecarlo.metrics_from_s"),
    "precision": ("montecarlo.precision_probability=0", "montecarlo.precision_probability"),
    "figures": ('montecarlo.figures="yes"', "montecarlo.figures"),
    "fallback method": ("montecarlo.fallback_method=euler", "montecarlo.fallback_method"),
    "fallback = method": (("solver.method=rk4", "montecarlo.fallback_method=rk4"), "montecarlo.fallback_method"),
    # "auto" with a given step runs rosenbrock (an "auto" step's pilot leaves the fallback out instead)
    "fallback = provisional": (("solver.dt_s=0.002", "montecarlo.fallback_method=rosenbrock"),
                               "montecarlo.fallback_method"),
    "design solver key": ('montecarlo.designs=[{name="x", "solver.method"="rk4"}]',
                          "montecarlo.designs[0].solver.method"),
    "design unknown key": ('montecarlo.designs=[{name="x", "accumulator.volume"=1.0}]',
                           "montecarlo.designs[0].accumulator.volume"),
    "design bad value": ('montecarlo.designs=[{name="x", "accumulator.volume_L"=-1.0}]',
                         "montecarlo.designs[0].accumulator.volume_L"),
    "design names": ('montecarlo.designs=[{name="x"}, {name="x"}]', "montecarlo.designs[1].name"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_montecarlo_input_names_the_key(case):
    override, key = BAD[case]
    with pytest.raises(ConfigError) as e:
        MC.load(None, list(override) if isinstance(override, tuple) else [override])
    assert e.value.key == key, str(e.value)


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    out = tmp_path / "never"
    assert cli.main(["montecarlo", "--out", str(out), "--set", "montecarlo.chunk_size=-3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: montecarlo.chunk_size = -3")
    assert not out.exists()


def test_profile_road_is_refused():
    with pytest.raises(ConfigError) as e:
        MC.load(None, ["road.kind=flat"])
    assert e.value.key == "road.kind"


def test_config_file_sections_and_precedence(workspace):
    _, path = workspace
    study = _load(path, "montecarlo.n_roads=5", "accumulator.orifice_mm=4.5")
    assert study.n_roads == 5 and study.n_cases == N_CASES
    assert [c.label for c in study.cases[:2]] == ["off, class A, 5 km/h", "off, class A, 15 km/h"]
    assert study.cfg["solver"]["duration_s"] == 2.0 and study.cfg["accumulator"]["orifice_mm"] == 4.5
    assert study.params.accumulator.connected.tolist() == [0.0, 1.0]
    np.testing.assert_allclose(study.params.accumulator.orifice_m, [4.5e-3, 4.5e-3], rtol=1e-15)
    assert "min_pressure_bar" in study.metrics  # a criterion's metric is kept
    # the road count and chunk size do not enter the specification the chunks are checked against
    same = _load(path, "montecarlo.n_roads=9", "montecarlo.chunk_size=2", "accumulator.orifice_mm=4.5")
    assert study.spec_hash == same.spec_hash
    assert study.spec_hash != _load(path, "montecarlo.n_roads=5", "accumulator.orifice_mm=4.5",
                                    "montecarlo.seed=8").spec_hash
    assert study.spec_hash != _load(path, "montecarlo.n_roads=5").spec_hash  # the orifice


# ------------------------------------------------------------------------------------------- statistics
def test_wilson_interval_covers_the_true_probability():
    """Binomial draws: the 95% Wilson interval contains p in about 95% of them (the Wald one does not)."""
    rng = np.random.default_rng(2024)
    draws = 20_000
    coverage = {}
    for n in (100, 1000):
        for p in (0.01, 0.02, 0.05, 0.1, 0.3, 0.5):
            k = rng.binomial(n, p, size=draws)
            lo, hi = E.wilson_interval(k, n)
            assert np.all((0 <= lo) & (lo <= k / n) & (k / n <= hi) & (hi <= 1))
            coverage[n, p] = np.mean((lo <= p) & (p <= hi))
    assert min(coverage.values()) > 0.90, coverage
    assert 0.935 < np.mean(list(coverage.values())) < 0.965, coverage
    # sensitivity: the normal (Wald) interval undercovers for small n p, and this check would see it
    k = rng.binomial(100, 0.01, size=draws)
    half = E.Z95 * np.sqrt(k / 100 * (1 - k / 100) / 100)
    assert np.mean((k / 100 - half <= 0.01) & (0.01 <= k / 100 + half)) < 0.8


def test_wilson_interval_closed_form():
    # k = 0: the upper bound is z^2 / (n + z^2)
    lo, hi = E.wilson_interval(0, 100)
    assert lo == 0.0 and hi == pytest.approx(E.Z95**2 / (100 + E.Z95**2), rel=1e-12)
    assert E.Z95 == pytest.approx(1.959963984540054, rel=1e-12)


def test_roads_needed():
    # classic sample size for +/- 1 point at p = 0.5: z^2 / (4 h^2) = 9604 (Wilson needs a few fewer)
    n = E.roads_for_probability(0.5, 0.01)
    assert abs(n - E.Z95**2 / (4 * 0.01**2)) < 10
    assert E.wilson_halfwidth(0.5, n) <= 0.01 < E.wilson_halfwidth(0.5, n - 1)
    n = E.roads_for_probability(0.05, 0.01)
    assert E.wilson_halfwidth(0.05, n) <= 0.01 < E.wilson_halfwidth(0.05, n - 1)
    assert abs(n - E.Z95**2 * 0.05 * 0.95 / 0.01**2) / n < 0.02
    assert E.roads_for_mean(200.0, 10.0, 0.01) == int(np.ceil((E.Z95 * 10.0 / 2.0) ** 2))
    assert E.roads_for_mean(0.0, 1.0, 0.01) is None


def test_describe_matches_numpy():
    x = np.random.default_rng(1).normal(210.0, 5.0, 500)
    s = E.describe(x, 0.01)
    assert s["mean"] == pytest.approx(np.mean(x), rel=1e-14) and s["std"] == pytest.approx(np.std(x, ddof=1), rel=1e-14)
    for q in E.PERCENTILES:
        assert s[f"p{q}"] == pytest.approx(np.percentile(x, q), rel=1e-14)
    assert s["mean_ci95"][1] - s["mean"] == pytest.approx(E.Z95 * np.std(x, ddof=1) / np.sqrt(500), rel=1e-12)


# ------------------------------------------------------------------------------------- runs and chunks
def test_outputs_agree_with_the_per_road_csv(base):
    stats = json.loads((base / "stats.json").read_text())
    with open(base / "roads.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == N_CASES * N_ROADS
    for name in ("roads.npz", "run.json", "plan.json"):
        assert (base / name).stat().st_size > 0, name
    for i, case in enumerate(stats["cases"]):
        mine = [r for r in rows if int(r["case"]) == i]
        assert {r["design"] for r in mine} == {case["design"]} and len(mine) == N_ROADS
        peak = np.array([max(float(r[f"peak_pressure_{c}_bar"]) for c in CORNERS) for r in mine])
        assert peak.tolist() == [float(r["peak_pressure_worst_bar"]) for r in mine]
        assert case["metrics"]["peak_pressure_bar"]["p50"] == pytest.approx(np.median(peak), rel=1e-14)
        low = np.array([float(r["min_pressure_worst_bar"]) for r in mine])
        assert case["criteria"]["min_pressure_bar < 205"]["count"] == int(np.sum(low < 205))
        assert case["n_diverged"] == 0 and case["n_fallback"] == 0
        assert {r["diverged"] for r in mine} == {"0"} and {r["fallback"] for r in mine} == {"0"}
    # physics sanity: rougher roads and higher speeds give larger peaks (paired roads, class C = 2x class A)
    by = {(c["design"], c["road_class"], c["speed_kmh"]): c["metrics"]["peak_pressure_bar"]["mean"]
          for c in stats["cases"]}
    for d in ("off", "0.75 L"):
        assert by[d, "C", 15.0] > by[d, "A", 15.0] and by[d, "C", 15.0] > by[d, "C", 5.0]


@pytest.mark.slow  # 9 s: the study's figures; the paper's figures (test_paper) stay in the fast suite; `make test-all` runs it
def test_figures(tmp_path):
    """The four kinds of figure, from synthetic per-road numbers (no simulation needed)."""
    study = MC.load(None, ["solver.method=rk4", "solver.duration_s=2.0", "impact.time_s=1.0",
                           "solver.metrics_from_s=0.5", "montecarlo.n_roads=200", 'montecarlo.classes=["C"]',
                           "montecarlo.speeds_kmh=[5, 15]",
                           'montecarlo.designs=[{name="off", "accumulator.connected"=false}, {name="on"}]',
                           'montecarlo.metrics=["impact_pressure_bar"]',
                           'montecarlo.criteria=["impact_pressure_bar > 20"]'])
    rng = np.random.default_rng(0)
    scale = np.array([1.0 + (c.design == "off") + c.speed_kmh / 10 for c in study.cases])
    results = {"impact_pressure_bar": rng.gamma(4.0, 3.0, (study.n_cases, study.n_roads, 4)) * scale[:, None, None],
               "diverged_step": -np.ones((study.n_cases, study.n_roads), dtype=int),
               "fallback": np.zeros((study.n_cases, study.n_roads), dtype=np.int8)}
    results["diverged_step"][-1, :3] = 1500  # three roads lost: the speed charts must say so
    stats = MC.statistics(study, results)
    for name, fn, extra in (("hist.png", plots.plot_histograms, ("impact_pressure_bar",)),
                            ("exceedance.png", plots.plot_exceedance, ()), ("speed.png", plots.plot_speed, ()),
                            ("speed_exceedance.png", plots.plot_speed_exceedance, ())):
        fn(study, results, stats, *extra).savefig(tmp_path / name, format="png", dpi=plots.DPI)
        assert (tmp_path / name).stat().st_size > 20_000, name
    assert stats["cases"][-1]["n_diverged"] == 3 and stats["cases"][-1]["metrics"]["impact_pressure_bar"]["n"] == 197


def test_statistics_of_the_chunks_equal_stats_json(workspace, base):
    _, path = workspace
    study = _load(path)
    store = MC.chunk_store(study, str(base))
    results = MC.assemble(study, store.concatenate(store.done(), study.arrays))
    assert files.to_json(MC.statistics(study, results)) == (base / "stats.json").read_text()


@pytest.mark.slow
def test_fallback_method_recomputes_diverged_roads(tmp_path):
    """RK4 at 1 ms diverges with a 2 mm orifice on a class C road at 15 km/h (alone: no road gives a result);
    with the fallback those roads get the ROS34PW2 numbers, the same as a study run with ROS34PW2 alone."""
    # A given 1 ms step: the automatic one is chosen stable for each method, and RK4 would not diverge at it.
    common = ["solver.duration_s=2.0", "solver.dt_s=0.001", "impact.time_s=1.0", "accumulator.orifice_mm=2.0",
              "solver.metrics_from_s=0.5", "montecarlo.n_roads=4", "montecarlo.chunk_size=4",
              'montecarlo.classes=["C"]', "montecarlo.speeds_kmh=[15]", "montecarlo.figures=false"]
    from diffsusp.core.simulate import SimulationError

    with pytest.raises(SimulationError, match="no road gave a result: all 4 simulations diverged with rk4"):
        MC.run(MC.load(None, common + ["solver.method=rk4"]), str(tmp_path / "rk4"), log=lambda text: None)
    mixed = MC.run(MC.load(None, common + ["solver.method=rk4", "montecarlo.fallback_method=rosenbrock"]),
                   str(tmp_path / "mixed"), log=lambda text: None)
    ref = MC.run(MC.load(None, common + ["solver.method=rosenbrock"]), str(tmp_path / "ros"), log=lambda text: None)
    assert np.all(mixed.results["fallback"] == 1) and np.all(mixed.results["diverged_step"] < 0)
    assert mixed.stats["cases"][0]["n_fallback"] == 4 and mixed.stats["cases"][0]["n_diverged"] == 0
    for m in ("peak_pressure_bar", "impact_pressure_bar", "height_change_mm"):
        np.testing.assert_allclose(mixed.results[m], ref.results[m], rtol=TOL, atol=TOL, err_msg=m)


def test_kill_and_resume_gives_the_same_stats(workspace, base):
    root, path = workspace
    out = root / "resumed"
    args = ["montecarlo", "--config", path, "--out", str(out)]
    assert cli.main(args + ["--max-chunks", "2"]) == 0
    assert len(_chunk_files(out)) == 2 and not (out / "stats.json").exists()
    # a temporary file left by a kill during a write is neither used nor in the way
    (out / "chunks" / ".chunk_000000008-000000012.npz.999.tmp").write_bytes(b"partial")
    assert cli.main(args) == 2  # chunks present: refused without --resume
    assert cli.main(args + ["--resume", "--max-chunks", "1"]) == 0
    assert len(_chunk_files(out)) == 3
    assert not list((out / "chunks").glob(".*.tmp"))
    assert cli.main(args + ["--resume"]) == 0
    assert (out / "stats.json").read_text() == (base / "stats.json").read_text()
    assert (out / "roads.csv").read_text() == (base / "roads.csv").read_text()
    run = json.loads((out / "run.json").read_text())
    assert run["chunks_reused"] == 3 and run["chunks_computed"] == 3


def _fresh_copy(base, root, name):
    out = root / name
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(base / "chunks", out / "chunks")
    return out


def _resume_error(path, out):
    study = _load(path, "montecarlo.figures=false")
    with pytest.raises(ConfigError) as e:
        MC.run(study, str(out), resume=True, log=lambda text: None)
    return str(e.value)


def test_corrupt_chunk_is_refused(workspace, base):
    root, path = workspace
    out = _fresh_copy(base, root, "corrupt")
    victim = _chunk_files(out)[1]
    with open(victim, "r+b") as f:  # truncated: not a readable archive
        f.truncate(os.path.getsize(victim) // 2)
    msg = _resume_error(path, out)
    assert victim in msg and "corrupt or truncated" in msg

    # a valid archive whose numbers were changed after the hash was recorded
    shutil.copy(_chunk_files(base)[1], victim)
    with np.load(victim) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["peak_pressure_bar"] = arrays["peak_pressure_bar"] + 1e-9
    np.savez(victim, **arrays)
    msg = _resume_error(path, out)
    assert victim in msg and "SHA-256" in msg and "corrupt" in msg
    assert not (out / "stats.json").exists()


def test_foreign_and_misaligned_chunks_are_refused(workspace, base):
    root, path = workspace
    # a chunk of another study (other seed): same name, same shapes, different specification
    other = _load(path, "montecarlo.seed=8", "montecarlo.figures=false")
    out = _fresh_copy(base, root, "foreign")
    arrays = {k: v for k, v in np.load(_chunk_files(base)[0]).items() if k not in ("meta", "item")}
    MC.chunk_store(other, str(out)).write(0, 4, arrays)
    msg = _resume_error(path, out)
    assert "chunk_000000000-000000004.npz" in msg and "another study" in msg

    # a chunk of this study cut with another chunk size
    out = _fresh_copy(base, root, "misaligned")
    study = _load(path, "montecarlo.figures=false")
    MC.chunk_store(study, str(out)).write(4, 6, {k: v[:2] for k, v in arrays.items()})
    msg = _resume_error(path, out)
    assert "chunk_000000004-000000006.npz" in msg and "montecarlo.chunk_size" in msg

    # any other file with the chunk extension
    out = _fresh_copy(base, root, "stray")
    np.savez(out / "chunks" / "notes.npz", x=np.zeros(3))
    msg = _resume_error(path, out)
    assert "notes.npz" in msg and "no valid header" in msg


# ------------------------------------------------- the 4-device subprocess (last: these wait for it)
def test_device_count_does_not_change_the_roads(base, four_devices):
    dev4 = four_devices.wait()["dev4_c4"]
    assert int(dev4["devices"]) == 4
    ref = _results(base)
    for m in ("peak_pressure_bar", "impact_pressure_bar", "height_change_mm", "min_pressure_bar"):
        assert dev4[m].shape == ref[m].shape
        np.testing.assert_allclose(dev4[m], ref[m], rtol=TOL, atol=TOL, err_msg=m)


def test_chunk_size_does_not_change_the_roads(base, four_devices):
    runs = four_devices.wait()
    ref = _results(base)
    for m in ("peak_pressure_bar", "impact_pressure_bar", "height_change_mm", "min_pressure_bar"):
        np.testing.assert_allclose(runs["dev4_c3"][m], runs["dev4_c4"][m], rtol=TOL, atol=TOL, err_msg=m)
        np.testing.assert_allclose(runs["dev4_c3"][m], ref[m], rtol=TOL, atol=TOL, err_msg=m)


@pytest.mark.slow
def test_chunk_size_does_not_change_the_roads_on_one_device(workspace, base):
    """Chunks of 3 on one device: another batch size, so another compilation (slow)."""
    root, path = workspace
    study = _load(path, "montecarlo.chunk_size=3")
    outcome = MC.run(study, str(root / "chunk3"), log=lambda text: None)
    ref = _results(base)
    for m in study.metrics:
        np.testing.assert_allclose(outcome.results[m], ref[m], rtol=TOL, atol=TOL, err_msg=m)


def test_roads_equal_direct_simulations(base, four_devices):
    """Road r of a case is simulate() on iso8608_road(fold_in(PRNGKey(seed), r)), built without this module.

    That is another XLA program (no shard_map, no gathers), whose fusions may round differently: it is held
    to 1e-9 relative (measured: 1e-11), the same program under other chunkings and devices to 1e-12.
    """
    direct = four_devices.wait()["direct"]
    ref = _results(base)
    study_cases = [(d, c, v) for d in ("off", "0.75 L") for c in "AC" for v in (5.0, 15.0)]
    picks = [(study_cases.index(("off", "C", 15.0)), 2), (study_cases.index(("0.75 L", "A", 5.0)), 1)]
    for j, (case, road) in enumerate(picks):
        for m in ("peak_pressure_bar", "impact_pressure_bar", "height_change_mm", "min_pressure_bar"):
            np.testing.assert_allclose(ref[m][case, road], direct[m][j], rtol=1e-9, atol=1e-9, err_msg=m)


def test_items_share_the_parameters_their_designs_share():
    """RoadProgram.designs: a leaf the designs differ in is taken per item; a shared one stays one value, and a
    shared leaf whose first axis equals the item count (3 groups, 3 items) gets the item axis explicitly, so
    simulate cannot read it as per trajectory."""
    import jax.numpy as jnp

    prog = MC.RoadProgram(10.0, 0.05, 0.01, 10.0, ("peak_pressure_bar",), varied=(True, False, False))
    params = {"a": jnp.array([1.0, 2.0]), "b": jnp.array([5.0, 5.0]), "c": jnp.array([[1.0, 2.0, 3.0]] * 2)}
    out = prog.designs(params, jnp.array([1, 0, 1]))
    np.testing.assert_array_equal(out["a"], [2.0, 1.0, 2.0])
    assert out["b"].shape == () and float(out["b"]) == 5.0
    np.testing.assert_array_equal(out["c"], [[1.0, 2.0, 3.0]] * 3)
