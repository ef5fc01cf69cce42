"""The paper study (diffsusp.paper): batched sweeps equal single runs, the files are what is plotted,
off and on share their roads, equal V0 x p0_abs designs are equal gas springs, the outputs are written all or
none and a killed run resumes from its chunks, bad options exit 2, --quick yields to an explicit duration.

One short study (3 s runs, 2 roads, 2 + 2 designs, RK4) is run once for the module; every run uses the
same compiled batch program."""

import dataclasses
import json
import math

import numpy as np
import pytest

import diffsusp
from diffsusp import cli
from diffsusp.studies.paper import plots as paper_plots, report as paper_report, study as paper
from diffsusp.setup import config as C
from diffsusp.setup import build
from diffsusp.cli import paper as paper_cli
from diffsusp.units import BAR

DURATION_S, IMPACT_S, WINDOW_S = 3.0, 2.0, 1.0
STUDY = paper.Study(volumes_L=(0.5, 1.0), precharges_bar=(30.0, 100.0), seeds=2, batch=4, corner="RL",
                    duration_s=DURATION_S, metrics_from_s=WINDOW_S, dpi=40)
# RK4: accurate for the 4 mm orifice and cheaper to compile; the default ROS34PW2 runs in `diffsusp paper`
SETTINGS = [f"impact.time_s={IMPACT_S}", "road.seed=7", "solver.method=rk4", "solver.dt_s=0.001"]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    cfg = C.load_config(None, SETTINGS)
    result = paper.run_study(cfg, STUDY, str(out), log=lambda s: None)
    return out, result, paper.read_csv(out / "sweeps.csv"), paper.read_csv(out / "traces.csv")


def _row(sweeps, **match):
    t = paper.select(sweeps, **match)
    assert len(t["design"]) == 1, match
    return {k: v[0] for k, v in t.items()}


def test_outputs_and_rows(study):
    out, result, sweeps, _ = study
    names = paper.TABLES + paper_plots.FIGURES
    assert [str(out / name) for name in names] == result.files and tuple(result.figures) == paper_plots.FIGURES
    for name in names:
        assert (out / name).stat().st_size > 0, name
    assert sorted(p.name for p in out.iterdir()) == sorted(names)  # work and staging folders are removed
    # 2 + 2 designs x 2 roads, off/on x (2 roads + flat), 2 equal-product designs (0.5, 1.0 L) x 2 roads
    assert len(sweeps["design"]) == 4 + 4 + 6 + 4
    assert set(sweeps["road_seed"][np.isfinite(sweeps["road_seed"])]) == {7.0, 8.0}
    assert not np.any(np.isfinite(sweeps["diverged_at_s"]))


def test_sweep_equals_individual_runs(study):
    """Rows of the batched study equal `config -> build -> simulate` runs of the same design and road."""
    _, _, sweeps, _ = study
    cases = [
        ("volume", "1 L at 30 bar", 8, ["accumulator.volume_L=1.0"]),
        ("precharge", "0.75 L at 100 bar", 7, ["accumulator.precharge_bar=100.0"]),
        ("offon", "off", 8, ["accumulator.connected=false"]),
    ]
    for stage, design, seed, sets in cases:
        cfg = C.load_config(None, SETTINGS + [f"road.seed={seed}", f"solver.duration_s={DURATION_S}",
                                              f"solver.metrics_from_s={WINDOW_S}"] + sets)
        run = build.run(cfg, warn=lambda m: None)
        params, opts, wheel = run.params, run.opts, run.wheel
        opts = dataclasses.replace(opts, metrics_from_s=WINDOW_S)
        res = diffsusp.simulate(params, wheel, opts)
        row = _row(sweeps, stage=stage, design=design, road_seed=float(seed))
        for key, stem, unit in paper_report._METRICS_PER_CORNER:
            for i, c in enumerate(diffsusp.params.CORNERS):
                np.testing.assert_allclose(row[f"{stem}_{c}_{unit}"], float(res.metrics[key][i]), rtol=1e-9,
                                           atol=1e-9, err_msg=f"{stage} {design} {key} {c}")
        np.testing.assert_allclose(row["height_change_mm"], float(res.metrics["height_change_mm"]), rtol=1e-9)


def test_plotted_arrays_are_the_csv_numbers(study):
    """Every line of the figures, found by its gid, holds exactly the numbers of the CSV files on disk."""
    _, result, sweeps, traces = study
    figs = result.figures
    lines = {}
    for fig in figs.values():
        for ax in fig.axes:
            for line in ax.get_lines():
                if line.get_gid():
                    lines.setdefault(line.get_gid(), []).append(line)
    c = STUDY.corner
    for stage, fig_name in (("volume", "fig11_volume_sweep.png"), ("precharge", "fig12_precharge_sweep.png")):
        for design in paper.in_order(list(paper.select(traces, stage=stage)["design"])):
            t = paper.select(traces, stage=stage, design=design, road="0")
            for line in lines[f"{stage}|{design}"]:
                np.testing.assert_array_equal(line.get_xdata(), t["t_s"])
                np.testing.assert_array_equal(line.get_ydata(), t[f"p_{c}_bar"])
        # summary: the median line over the roads, from sweeps.csv
        for key in (f"pressure_band_{c}_bar", f"impact_pressure_{c}_bar", "height_change_mm"):
            (line,) = lines[f"{stage}|median|{key}"]
            t = paper.select(sweeps, stage=stage)
            xkey = "volume_L" if stage == "volume" else "precharge_bar"
            xs = sorted(set(t[xkey].tolist()))
            np.testing.assert_array_equal(line.get_xdata(), xs)
            np.testing.assert_array_equal(line.get_ydata(), [np.median(t[key][t[xkey] == x]) for x in xs])
    for design, col in (("off", f"p_{c}_bar"), ("0.75 L at 30 bar", f"p_{c}_bar")):
        t = paper.select(traces, stage="offon", design=design, road="0")
        pressure, height = lines[f"offon|{design}"]  # fig16 then fig17
        np.testing.assert_array_equal(pressure.get_ydata(), t[col])
        np.testing.assert_array_equal(height.get_ydata(), t["height_mm"])
    # the degeneracy figure: mean band per design against V0
    (line,) = lines[f"degeneracy|mean|pressure_band_{c}_bar"]
    t = paper.select(sweeps, stage="degeneracy")
    vols = paper.in_order(t["volume_L"].tolist())
    np.testing.assert_array_equal(line.get_xdata(), vols)
    np.testing.assert_allclose(line.get_ydata(), [np.mean(t[f"pressure_band_{c}_bar"][t["volume_L"] == v])
                                                  for v in vols], rtol=1e-15)


def test_summary_is_computed_from_the_csv(study):
    out, _, sweeps, _ = study
    summary = json.loads((out / "summary.json").read_text())
    c = STUDY.corner
    for entry in summary["stages"]["volume"]:
        t = paper.select(sweeps, stage="volume", design=entry["design"])
        assert entry["pressure_band_bar"][c]["median"] == pytest.approx(np.median(t[f"pressure_band_{c}_bar"]),
                                                                        rel=1e-12)
        assert entry["roads"] == 2
    off = paper.select(sweeps, stage="offon", accumulator="off")
    on = paper.select(sweeps, stage="offon", accumulator="on")
    keep = off["road"] != "flat"
    reduction = off[f"impact_pressure_{c}_bar"][keep] - on[f"impact_pressure_{c}_bar"][keep]
    assert summary["ours"][f"impact_reduction_{c}_bar"]["max"] == pytest.approx(np.max(reduction), rel=1e-12)
    reported = summary["paper_reported"]
    assert reported == paper.PAPER_REPORTED
    assert summary["ours"]["static_pressure_bar"] == pytest.approx(reported["static_pressure_bar"], abs=0.05)
    step = summary["step"]  # how the step (and, where "auto", the method) was chosen, as simulate reports it
    assert step["dt_s"] == summary["study"]["dt_s"] and step.get("method", summary["study"]["method"]) == summary["study"]["method"]
    assert summary["ours"]["static_cylinder_force_kN"] == pytest.approx(reported["static_cylinder_force_kN"], abs=0.1)


def test_off_on_use_the_same_road(study):
    """Accumulator off and on see the same road profile at every corner sample, different per seed."""
    _, _, sweeps, traces = study
    off = paper.select(traces, stage="offon", design="off", road="0")
    on = paper.select(traces, stage="offon", design="0.75 L at 30 bar", road="0")
    for col in ("road_left_mm", "road_right_mm", "t_s"):
        np.testing.assert_array_equal(off[col], on[col])
    assert np.max(np.abs(off["road_left_mm"])) > 1.0  # a real road, not zeros (class B: mm)
    assert not np.allclose(off["road_left_mm"], off["road_right_mm"])
    flat = paper.select(traces, stage="offon", design="off", road="flat")
    assert np.all(flat["road_left_mm"] == 0)
    s_off = paper.select(sweeps, stage="offon", accumulator="off")
    s_on = paper.select(sweeps, stage="offon", accumulator="on")
    np.testing.assert_array_equal(s_off["road_seed"], s_on["road_seed"])
    np.testing.assert_array_equal(s_off["road"], s_on["road"])
    # different roads give different answers (not one road repeated)
    assert len(set(s_off[f"pressure_band_{STUDY.corner}_bar"].tolist())) == 3


def test_flat_road_impact_within_the_step_response_bound(study):
    """The impact alone (flat road): a linear suspension answers a rectangular pulse of force F with at
    most twice the static pressure rise (F/4 per corner, times L2/L1 / A): the paper's 12 bar is out of reach."""
    _, _, sweeps, _ = study
    a, j = math.radians(75.0), math.radians(60.5)  # the default linkage (docs/model.md section 8)
    ac = math.sqrt(0.7**2 + 0.3**2 - 2 * 0.7 * 0.3 * math.cos(a))
    L1, L2 = 0.7 * 0.3 * math.sin(a) / ac, 0.7 * math.cos(a - j)
    static_rise = 1.0e4 / 4 * (L2 / L1) / (math.pi / 4 * 0.1512**2) / BAR  # 3.19 bar
    for design in ("off", "0.75 L at 30 bar"):
        row = _row(sweeps, stage="offon", design=design, road="flat")
        for c in diffsusp.params.CORNERS:
            assert 0.5 * static_rise < row[f"impact_pressure_{c}_bar"] < 2.0 * static_rise


def test_equal_gas_springs_give_equal_bands(study):
    """Equal V0 x p0_abs with isothermal charging: the same gas volume and stiffness at the working point
    (V_g = V0 p0_abs / p_abs), so while no stop is reached the runs agree (docs/model.md section 4)."""
    _, _, sweeps, _ = study
    assert paper.degenerate_precharge_bar(0.75, 0.75, 30.0) == pytest.approx(30.0)
    t = paper.select(sweeps, stage="degeneracy")
    for seed in (7.0, 8.0):
        a = _row(t, volume_L=0.5, road_seed=seed)
        b = _row(t, volume_L=1.0, road_seed=seed)
        assert a["precharge_bar"] != b["precharge_bar"]
        for c in diffsusp.params.CORNERS:
            assert a[f"pressure_band_{c}_bar"] == pytest.approx(b[f"pressure_band_{c}_bar"], rel=1e-6)


def _stage_inputs():
    cfg = C.load_config(None, SETTINGS)
    params, opts = diffsusp.default_params(), diffsusp.Options(duration_s=DURATION_S)
    wheels, _ = paper.road_batch(cfg, 1)
    return params, opts, wheels, paper.Stage("volume", "v", (paper.Design(1.0, 30.0),))


def test_resume_from_saved_chunks(tmp_path):
    """A chunk saved by an interrupted run is loaded, not rerun (the loaded arrays are the saved ones)."""
    params, opts, wheels, stage = _stage_inputs()
    saved = {"m:pressure_band_bar": np.full((1, 4), 42.0), "t:height_mm": np.zeros((1, 3)),
             "diverged_step": np.full(1, -1)}
    paper.stage_store(stage, params, wheels, 1, opts, 4, str(tmp_path)).write(0, 1, saved)
    notes = []
    jobs, metrics, traces, diverged = paper.run_stage(stage, params, wheels, 1, opts, 4, str(tmp_path), notes.append)
    assert jobs == [(0, 0)] and metrics["pressure_band_bar"][0, 0] == 42.0 and "loaded" in notes[0]
    assert traces["height_mm"].shape == (1, 3) and diverged.tolist() == [-1]


def test_a_different_plan_does_not_reuse_chunks(tmp_path):
    """Another design, road, option or chunk size gives the stage another store: the chunks of the first plan
    are not among its done chunks."""
    params, opts, wheels, stage = _stage_inputs()
    first = paper.stage_store(stage, params, wheels, 1, opts, 4, str(tmp_path))
    first.write(0, 1, {"diverged_step": np.full(1, -1)})
    assert list(paper.stage_store(stage, params, wheels, 1, opts, 4, str(tmp_path)).done()) == [(0, 1)]
    others = [
        paper.stage_store(dataclasses.replace(stage, designs=(paper.Design(2.0, 30.0),)), params, wheels, 1, opts,
                          4, str(tmp_path)),
        paper.stage_store(stage, params, wheels, 1, dataclasses.replace(opts, duration_s=2.0), 4, str(tmp_path)),
        paper.stage_store(stage, diffsusp.replace(params, accumulator__orifice_m=3e-3), wheels, 1, opts, 4,
                          str(tmp_path)),
        paper.stage_store(stage, params, dataclasses.replace(wheels, h=wheels.h * 2), 1, opts, 4, str(tmp_path)),
        paper.stage_store(stage, params, wheels, 1, opts, 8, str(tmp_path)),
    ]
    assert len({first.folder} | {o.folder for o in others}) == 1 + len(others)
    assert all(o.done() == {} for o in others)


def test_outputs_all_or_none_and_a_killed_run_resumes(study, tmp_path, monkeypatch):
    """A run that fails while writing leaves no output file but keeps its chunks; the next run loads every
    chunk instead of running it and writes the same sweeps.csv."""
    cfg = C.load_config(None, SETTINGS)

    def fail(*args):
        raise RuntimeError("stop")

    with monkeypatch.context() as m:
        m.setattr(paper_plots, "draw", fail)
        with pytest.raises(RuntimeError):
            paper.run_study(cfg, STUDY, str(tmp_path), log=lambda s: None)
    assert [p.name for p in tmp_path.iterdir()] == [paper.WORK]
    notes = []
    paper.run_study(cfg, STUDY, str(tmp_path), log=notes.append)
    chunk_notes = [n for n in notes if "chunk" in n]
    assert chunk_notes and all("loaded from an earlier run" in n for n in chunk_notes)
    assert (tmp_path / "sweeps.csv").read_text() == (study[0] / "sweeps.csv").read_text()
    assert not (tmp_path / paper.WORK).exists()


@pytest.mark.parametrize("argv, key", [
    (["paper", "--seeds", "0"], "--seeds"),
    (["paper", "--batch", "0"], "--batch"),
    (["paper", "--cylinder", "XX"], "--cylinder"),
    (["paper", "--set", "accumulator.volume_L=-1"], "accumulator.volume_L"),
])
def test_bad_options_exit_2(argv, key, capsys, tmp_path):
    assert cli.main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0]
    assert not (tmp_path / "o").exists()


def test_help_lists_the_stages(capsys):
    assert cli.main(["paper", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--quick" in text and "degeneracy" in text and "sweeps.csv" in text


@pytest.mark.parametrize("sets, impact_s, expected", [
    ([], 10.0, 12.0),
    ([], 11.5, 13.5),
    (["solver.duration_s=20"], 10.0, None),
    (["road.class=C", " solver.duration_s = 8.0"], 10.0, None),
])
def test_quick_yields_to_an_explicit_duration(sets, impact_s, expected):
    """--quick shortens the runs to 12 s (past the impact) unless --set solver.duration_s is given, which wins."""
    cfg = C.load_config(None, sets + [f"impact.time_s={impact_s}"])
    assert paper_cli.quick_duration_s(cfg, sets) == expected
