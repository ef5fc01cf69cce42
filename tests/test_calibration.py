"""Calibration (diffsusp.calibration): recovering known parameters from a noisy trace the model produced,
the bounded parametrisation, bad traces / [calibrate] settings as one-line errors naming the key, and the
outputs (progress after every iteration, the final files all or none)."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import diffsusp
from diffsusp.studies.calibration import study as calibration
from diffsusp import cli
from diffsusp.setup import config as C
from diffsusp.setup import build
from diffsusp.errors import ConfigError

GOOD = "t_s,pressure_bar\n" + "".join(f"{0.01 * k:.2f},{213 + np.sin(k):.4f}\n" for k in range(20))
BAD_TRACES = {
    "empty": "",
    "header": "time,p\n" + "\n".join(f"{k},1" for k in range(20)),
    "extra column": "t_s,pressure_bar,foo\n" + "\n".join(f"{k},1,2" for k in range(20)),
    "text": GOOD + "0.50,abc\n",
    "nan": GOOD + "0.50,nan\n",
    "ragged": GOOD + "0.50\n",
    "decreasing": GOOD + "0.10,213\n",
    "negative time": "t_s,pressure_bar\n" + "".join(f"{k - 1},213\n" for k in range(20)),
    "too few": "t_s,pressure_bar\n0,213\n0.1,213\n",
    "vacuum": GOOD + "0.50,-2.0\n",
}


@pytest.mark.parametrize("name", sorted(BAD_TRACES))
def test_malformed_trace_names_calibrate_trace(name, tmp_path):
    path = tmp_path / f"{name.replace(' ', '_')}.csv"
    path.write_text(BAD_TRACES[name])
    with pytest.raises(ConfigError) as e:
        calibration.read_trace(path)
    assert e.value.key == "calibrate.trace" and "\n" not in str(e.value)


def test_missing_trace_file_and_good_trace(tmp_path):
    with pytest.raises(ConfigError, match="calibrate.trace"):
        calibration.read_trace(tmp_path / "nope.csv")
    (tmp_path / "good.csv").write_text(GOOD)
    t = calibration.read_trace(tmp_path / "good.csv")
    assert t["height_mm"] is None and len(t["t_s"]) == 20 and t["pressure_bar"][1] == pytest.approx(213 + np.sin(1),
                                                                                                    abs=1e-4)


def test_bounded_parametrisation_round_trip():
    cfg = C.load_config(None, [])
    keys = ["vehicle.tyre_stiffness_N_per_m", "accumulator.orifice_mm", calibration.ROUGHNESS_KEY]
    free = calibration.free_parameters(keys, cfg)
    start = [f.start for f in free]
    assert start == [3.0e6, 4.0, 1.0]
    np.testing.assert_allclose(np.asarray(calibration.to_theta(free, calibration.to_u(free, start))), start, rtol=1e-12)
    for u in (-50.0, 50.0):  # never outside the bounds, whatever the optimiser does
        theta = np.asarray(calibration.to_theta(free, jnp.full(3, u)))
        assert all(f.lo <= v <= f.hi for f, v in zip(free, theta))
    params, wheel = calibration.apply(free, jnp.array([4.0e6, 5.0, 4.0]), diffsusp.default_params(),
                            diffsusp.road.corner_history(np.ones((4, 3)), 0.1))
    assert float(params.vehicle.tyre_stiffness_N_per_m) == 4.0e6
    assert float(params.accumulator.orifice_m) == pytest.approx(5.0e-3)
    assert float(wheel.h[0, 0]) == pytest.approx(2.0)  # variance x 4: amplitude x 2


@pytest.mark.parametrize("keys, bounds, key", [
    ([], None, "calibrate.free"),
    (["vehicle.tyre_stiffnes_N_per_m"], None, "calibrate.free"),
    (["road.class"], None, "calibrate.free"),
    (["accumulator.orifice_mm"], {"accumulator.orifice_mm": (5.0, 8.0)}, "accumulator.orifice_mm"),
    (["accumulator.orifice_mm"], {"accumulator.orifice_mm": (8.0, 5.0)}, "calibrate.bounds.accumulator.orifice_mm"),
    (["accumulator.orifice_mm"], {"oil.bulk_modulus_Pa": (1e8, 1e9)}, "calibrate.bounds"),
])
def test_bad_free_parameters(keys, bounds, key):
    with pytest.raises(ConfigError) as e:
        calibration.free_parameters(keys, C.load_config(None, []), bounds)
    assert e.value.key == key


@pytest.mark.parametrize("section, key", [
    ('[calibrate]\nstep = 3\n', "calibrate.step"),
    ('[calibrate]\nfree = "oil.bulk_modulus_Pa"\n', "calibrate.free"),
    ('[calibrate]\ncorner = "XX"\n', "calibrate.corner"),
    ('[calibrate]\nsteps = -1\n', "calibrate.steps"),
    ('[calibrate]\nlearning_rate = 0\n', "calibrate.learning_rate"),
    ('[calibrate]\nmethod = "sgd"\n', "calibrate.method"),
    ('[calibrate.bounds]\n"oil.bulk_modulus_Pa" = [1]\n', "calibrate.bounds.oil.bulk_modulus_Pa"),
    ('[calibrate]\nsteps = 3\n[accumulator]\nvolume_L = -1\n', "accumulator.volume_L"),
])
def test_bad_calibrate_section(section, key, tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(section)
    with pytest.raises(ConfigError) as e:
        C.load_config(str(path), sections=(calibration.SECTION,))
    assert e.value.key == key and "\n" not in str(e.value)


def test_config_file_section(tmp_path):
    """[calibrate] is read by the one loader with the core sections (relative paths against the file's
    folder); --set calibrate.key=value reaches the section, other --set win over the file."""
    (tmp_path / "sub").mkdir()
    path = tmp_path / "sub" / "c.toml"
    path.write_text('[calibrate]\ntrace_csv = "field.csv"\nfree = ["oil.bulk_modulus_Pa"]\n'
                    '[accumulator]\nvolume_L = 1.5\n[road]\nclass = "C"\n')
    cfg = C.load_config(str(path), ["calibrate.steps=7", "road.class=D", "calibrate.corner=rl"],
                        sections=(calibration.SECTION,))
    section = cfg["calibrate"]
    assert section["trace_csv"] == str(tmp_path / "sub" / "field.csv")
    assert section["free"] == ["oil.bulk_modulus_Pa"] and section["steps"] == 7 and section["corner"] == "RL"
    assert section["method"] == "lbfgs" and section["bounds"] == {}
    assert cfg["accumulator"]["volume_L"] == 1.5 and cfg["road"]["class"] == "D"


def _report(t, fitted):
    """A report as calibrate_trace returns it, for the output writers."""
    p = 213 + np.sin(t)
    res = {"pressure_rms_bar": 0.5, "diverged_at_s": None}
    return {"parameters": [{"key": "oil.bulk_modulus_Pa", "start": 1.2e9, "fitted": fitted, "lower_bound": 3e8,
                            "upper_bound": 1.8e9, "at_bound": False}],
            "loss_start": 1.0, "loss_fitted": 0.1, "residuals_start": res, "residuals_fitted": res, "corner": "FL",
            "history": [{"iteration": 0, "loss": 1.0}, {"iteration": 1, "loss": float("inf")}],
            "series": {"t_s": t, "measured_pressure_bar": p, "start_pressure_bar": p + 1, "fitted_pressure_bar": p}}


def test_outputs_progress_then_all_or_none(tmp_path):
    """calibration.json with "running" after each iteration (inf as null); a failing final write leaves it as
    it was and no other file; a good one writes the three files, the series exactly."""
    t, out, cfg = np.linspace(0.0, 1.1, 12), tmp_path / "o", C.load_config(None, [])
    history = _report(t, 1e9)["history"]
    calibration.write_progress(str(out), history, ["oil.bulk_modulus_Pa"], "field.csv", cfg)
    doc = json.loads((out / "calibration.json").read_text())
    assert doc["status"] == "running" and doc["history"][1]["loss"] is None and doc["config"] == cfg
    with pytest.raises(TypeError):  # the figure fails after the JSON and the CSV are staged
        calibration.write_outputs(str(out), _report(t, None), "field.csv", cfg)
    assert sorted(p.name for p in out.iterdir()) == ["calibration.json"]
    assert json.loads((out / "calibration.json").read_text())["status"] == "running"
    report = _report(t, 1e9)
    paths = calibration.write_outputs(str(out), report, "field.csv", cfg)
    assert paths == [str(out / name) for name in calibration.OUTPUTS]
    assert sorted(p.name for p in out.iterdir()) == sorted(calibration.OUTPUTS)
    doc = json.loads((out / "calibration.json").read_text())
    assert doc["status"] == "done" and "series" not in doc and doc["trace_csv"] == "field.csv"
    lines = (out / "fit_trace.csv").read_text().splitlines()
    assert lines[0] == "t_s,measured_pressure_bar,start_pressure_bar,fitted_pressure_bar"
    assert lines[3] == ",".join(repr(float(report["series"][k][2])) for k in lines[0].split(","))


def test_cli_without_trace_exits_2(tmp_path, capsys):
    assert cli.main(["calibrate", "--free", "oil.bulk_modulus_Pa", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "calibrate.trace" in err[0]
    (tmp_path / "bad.csv").write_text(BAD_TRACES["decreasing"])
    assert cli.main(["calibrate", "--trace", str(tmp_path / "bad.csv"), "--free", "oil.bulk_modulus_Pa",
                     "--out", str(tmp_path / "o")]) == 2
    assert "calibrate.trace" in capsys.readouterr().err
    (tmp_path / "long.csv").write_text("t_s,pressure_bar\n" + "".join(f"{k},213\n" for k in range(30)))
    assert cli.main(["calibrate", "--trace", str(tmp_path / "long.csv"), "--free", "oil.bulk_modulus_Pa",
                     "--out", str(tmp_path / "o")]) == 2  # 29 s of trace, a 20 s run
    assert "solver.duration_s" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# A 4 s run on a class C road (the lead-in fades the road in over its first 1.8 s), impact at 3 s. RK4: the
# 4 mm orifice is not stiff and its bounds stay >= 3 mm, where RK4 is stable.
SCENARIO = '[road]\nclass = "C"\nseed = 3\n[solver]\nduration_s = 4.0\nmetrics_from_s = 1.0\nmethod = "rk4"\n[impact]\ntime_s = 3.0\n'
TRUE = {"vehicle.tyre_stiffness_N_per_m": 4.0e6, "accumulator.orifice_mm": 5.0}  # start: 3.0e6, 4 mm
NOISE_BAR, NOISE_MM = 0.1, 0.02


@pytest.mark.slow  # over 40 s on the 2-core CI machine; `make test-all` runs it
def test_recovers_known_parameters_from_a_noisy_model_trace(tmp_path, capsys):
    """The model at known tyre stiffness and orifice makes a trace; noise is added; `diffsusp calibrate`
    started from the default vehicle finds both within 2 % (the orifice, 50 times less visible in the trace
    than the tyre, is known to about 1 % at this noise), and the misfit ends at the noise level."""
    cfg = C.load_config(None, [f"{k}={v}" for k, v in TRUE.items()] + [
        "road.class=C", "road.seed=3", "solver.duration_s=4.0", "solver.metrics_from_s=1.0", "solver.method=rk4",
        "impact.time_s=3.0"])
    run = build.run(cfg, warn=lambda m: None)
    params, opts, wheel = run.params, run.opts, run.wheel
    truth = diffsusp.simulate(params, wheel, opts)  # saved every 10 ms
    t = np.asarray(truth.trace["t_s"])
    rng = np.random.default_rng(0)
    p = np.asarray(truth.trace["pressure_bar"])[:, 2] + rng.normal(0, NOISE_BAR, t.size)  # cylinder RL
    z = np.asarray(truth.trace["height_mm"]) + 12.0 + rng.normal(0, NOISE_MM, t.size)  # sensor offset 12 mm
    trace = tmp_path / "field.csv"
    trace.write_text("t_s,pressure_bar,height_mm\n" + "".join(f"{a:.3f},{b:.4f},{c:.4f}\n" for a, b, c in zip(t, p, z)))
    config = tmp_path / "truck.toml"
    config.write_text(SCENARIO + '[calibrate]\nfree = ["vehicle.tyre_stiffness_N_per_m", "accumulator.orifice_mm"]\n'
                      'corner = "RL"\nsteps = 30\n'
                      '[calibrate.bounds]\n"accumulator.orifice_mm" = [3.0, 8.0]\n')
    out = tmp_path / "fit"
    assert cli.main(["calibrate", "--config", str(config), "--trace", str(trace), "--out", str(out)]) == 0
    doc = json.loads((out / "calibration.json").read_text())
    fitted = {p["key"]: p for p in doc["parameters"]}
    for key, value in TRUE.items():
        assert fitted[key]["fitted"] == pytest.approx(value, rel=0.02), key
        assert not fitted[key]["at_bound"]
    assert doc["residuals_start"]["pressure_rms_bar"] > 5 * NOISE_BAR  # the start is visibly wrong
    assert doc["residuals_fitted"]["pressure_rms_bar"] < 1.3 * NOISE_BAR  # the fit reaches the noise
    assert doc["residuals_fitted"]["height_rms_mm"] < 2.0 * NOISE_MM
    assert doc["loss_fitted"] < 0.05 * doc["loss_start"]
    series = np.loadtxt(out / "fit_trace.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(series[:, 1], p, atol=1e-4)  # measured column = the trace read
    assert (out / "calibration.png").stat().st_size > 0
