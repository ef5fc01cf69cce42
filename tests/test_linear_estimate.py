"""The linear estimate as a screening path: ``linear.estimate`` (simulate's metrics from the road spectrum),
``diffsusp paper --estimate linear`` and ``diffsusp optimize --estimate linear``."""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffsusp import cli
from diffsusp.setup import config as C
from diffsusp.setup import build
from diffsusp.core import linear as L
from diffsusp.core import model as M
from diffsusp.core import params as P
from diffsusp.shapes import Metrics
from diffsusp.units import BAR, LITRE


ESTIMATE = jax.jit(L.estimate, static_argnums=1)  # one compilation for every call of this file


@pytest.fixture(scope="module")
def vehicle():
    cfg = C.load_config(None, [])
    return cfg, build.to_params(cfg), build.to_options(cfg, dt_s=1e-3), build.road_spectrum(cfg)


def _estimate(overrides=()):
    cfg = C.load_config(None, list(overrides))
    return ESTIMATE(build.to_params(cfg), build.to_options(cfg, dt_s=1e-3), build.road_spectrum(cfg))


def test_estimate_has_the_metrics_of_simulate(vehicle):
    cfg, params, opts, spectrum = vehicle
    est = ESTIMATE(params, opts, spectrum)
    assert set(Metrics.__annotations__) | {"pressure_rms_bar"} == set(est)
    for k, v in est.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    n = opts.n_cylinders
    assert np.shape(est["pressure_band_bar"]) == (n,) and np.shape(est["height_change_mm"]) == ()
    # the static pressure is the model's; the band brackets the RMS by the peak factor of a 15 s window
    np.testing.assert_allclose(est["static_pressure_bar"], np.asarray(M.static_pressure(params, opts)) / BAR)
    ratio = np.asarray(est["pressure_band_bar"]) / np.asarray(est["pressure_rms_bar"])
    assert np.all((ratio > 2.5) & (ratio < 7.0)), ratio
    assert np.all(np.asarray(est["min_pressure_bar"]) < np.asarray(est["static_pressure_bar"]))
    assert np.all(np.asarray(est["peak_pressure_bar"]) > np.asarray(est["static_pressure_bar"]))


def test_estimate_vmaps_and_jits_like_simulate(vehicle):
    cfg, params, opts, spectrum = vehicle
    volumes = jnp.asarray([0.5, 1.0, 2.0]) * LITRE
    batched = jax.jit(jax.vmap(lambda v: L.estimate(P.replace(params, accumulator__volume_m3=v), opts,
                                                    spectrum)["pressure_band_bar"]))(volumes)
    for i, v in enumerate(volumes):
        one = ESTIMATE(P.replace(params, accumulator__volume_m3=v), opts, spectrum)["pressure_band_bar"]
        np.testing.assert_allclose(batched[i], one, rtol=1e-10)
    # a larger accumulator lowers the expected band (the time-domain sweep's trend, docs/validation.md)
    assert np.all(np.diff(np.asarray(batched[:, 0])) < 0)


def test_a_road_without_a_spectrum_is_refused():
    cfg = C.load_config(None, ['road.kind="flat"'])
    with pytest.raises(C.ConfigError, match="road.kind"):
        build.road_spectrum(cfg)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow  # 11 s: the estimate's own tests stay in the fast suite; `make test-all` runs it
def test_paper_estimate_linear(tmp_path, capsys):
    out = tmp_path / "paper"
    assert cli.main(["paper", "--estimate", "linear", "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["linear_sweeps.csv", "linear_summary.json", "linear_sweeps.png"]), names
    summary = json.loads((out / "linear_summary.json").read_text())
    assert summary["method"].startswith("linear estimate")
    rows = _rows(out / "linear_sweeps.csv")
    assert len(rows) == summary["run"]["designs"] == 6 + 7 + 2 + len(summary["stages"]["degeneracy"])
    # the row of the config's design is the estimate computed here
    base = [r for r in rows if r["stage"] == "offon" and r["accumulator"] == "on"][0]
    est = _estimate()
    np.testing.assert_allclose(float(base["pressure_band_bar_RL"]), float(est["pressure_band_bar"][2]), rtol=1e-9)
    off = [r for r in rows if r["stage"] == "offon" and r["accumulator"] == "off"][0]
    assert summary["band_off_on_bar"]["FL"] == pytest.approx([float(off["pressure_band_bar_FL"]),
                                                               float(base["pressure_band_bar_FL"])])
    assert "linear estimate" in capsys.readouterr().out


@pytest.mark.slow  # over 40 s on the 2-core CI machine; make test-all runs it
def test_optimize_estimate_linear(tmp_path):
    out = tmp_path / "opt"
    args = ["optimize", "--estimate", "linear", "--out", str(out), "--set", "design.map_points=0",
            "--set", 'design.start="config"', "--set", "design.iterations=8"]
    assert cli.main(args) == 0
    answer = json.loads((out / "answer.json").read_text())
    assert answer["estimate"].startswith("linear estimate")
    assert answer["roads"]["n"] == 1
    # the objective at the answer is the estimate's worst expected band there (no volume cost by default)
    design = answer["design"]
    est = _estimate([f"accumulator.volume_L={design['accumulator.volume_L']}",
                     f"accumulator.precharge_bar={design['accumulator.precharge_bar']}"])
    assert answer["objective"]["value"] == pytest.approx(float(np.max(est["pressure_band_bar"])), rel=1e-6)
    # it moved the design downhill from the start
    assert answer["objective"]["value"] < float(np.max(_estimate()["pressure_band_bar"]))
