"""Tests of diffsusp.config: schema, defaults = the default vehicle, overrides, validation, build."""

import math
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffsusp.setup import config as C
from diffsusp.setup import build
from diffsusp.core import params as P
from diffsusp.core import road as R
from diffsusp.errors import ConfigError


def _write(tmp_path, text, name="c.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _leaves(params):
    return jax.tree_util.tree_leaves_with_path(params)


def test_defaults_resolve_to_the_default_vehicle():
    cfg = C.load_config(overrides=["solver.dt_s=0.001"])  # the reference step: Options' default
    assert cfg == C.with_values(C.defaults(), {"solver.dt_s": 1e-3})
    run = build.run(cfg)
    params, opts, wheel = run.params, run.opts, run.wheel
    ref = dict((jax.tree_util.keystr(k), v) for k, v in _leaves(P.default_params()))
    got = dict((jax.tree_util.keystr(k), v) for k, v in _leaves(params))
    assert got.keys() == ref.keys()
    for name, value in ref.items():
        assert got[name].dtype == value.dtype and got[name].shape == value.shape, name
        np.testing.assert_allclose(got[name], value, rtol=1e-12, err_msg=name)  # inf equals inf
    default = P.Options()
    assert (opts.groups, opts.duration_s, opts.dt_s, opts.method, opts.save_every) == (
        default.groups, default.duration_s, default.dt_s, default.method, default.save_every)
    assert wheel.h.shape[0] == 2 and float(wheel.speed) == pytest.approx(10 / 3.6)


def test_schema_defaults_in_engineering_units():
    d = C.defaults()
    assert d["cylinder"]["bore_mm"] == 151.2 and d["cylinder"]["dead_volume_L"] == 1.0
    assert d["linkage"]["a_deg"] == 75.0 and d["linkage"]["j_deg"] == 60.5
    assert d["accumulator"]["volume_L"] == 0.75 and d["accumulator"]["precharge_bar"] == 30.0
    assert d["accumulator"]["connected"] is True and d["hydraulics"]["groups"] == "3-point"
    assert C.groups_of(d) == [[1, 2], [3], [4]] and d["vehicle"]["axle_x_m"] == [2.5, -2.5]
    assert d["road"] == {"kind": "iso8608", "class": "B", "speed_kmh": 10.0, "seed": 0, "n_min_per_m": 0.011,
                         "n_max_per_m": 2.83, "profile_csv": ""}
    assert d["impact"] == {"force_N": 1e4, "longitudinal_m": 0.0, "lateral_m": 0.0, "time_s": 10.0,
                           "duration_s": 0.1}
    assert d["solver"] == {"duration_s": 20.0, "dt_s": "auto", "tolerance_bar": 0.05, "metrics_from_s": 5.0,
                           "method": "auto", "sensitivity": "exact"}
    assert len({k.name for k in C.SCHEMA}) == len(C.SCHEMA)


def test_toml_output_round_trips(tmp_path):
    text = C.to_toml()
    assert tomllib.loads(text) == C.defaults()
    assert C.load_config(_write(tmp_path, text)) == C.defaults()
    changed = C.load_config(overrides=["accumulator.volume_L=1.5", "hydraulics.groups=4-point"])
    assert C.load_config(_write(tmp_path, C.to_toml(changed), "d.toml")) == changed


def test_schema_markdown_lists_every_key():
    """One table a section, one row a key, in schema order."""
    md = C.schema_markdown()
    tables = md.split("\n## ")[1:]
    assert [t.split("`")[1] for t in tables] == [f"[{s}]" for s in C.SECTIONS]
    for section, table in zip(C.CORE, tables):
        rows = [line for line in table.splitlines() if line.startswith("| `")]
        assert [r.split("`")[1] for r in rows] == [k.key for k in section.keys]


def test_overrides_and_precedence(tmp_path):
    path = _write(tmp_path, '[accumulator]\nvolume_L = 2.0\nprecharge_bar = 40\n[road]\nclass = "D"\n')
    cfg = C.load_config(path, ["accumulator.volume_L=1.0", "solver.method=rk4"])
    assert cfg["accumulator"]["volume_L"] == 1.0  # --set wins over the file
    assert cfg["accumulator"]["precharge_bar"] == 40.0 and isinstance(cfg["accumulator"]["precharge_bar"], float)
    assert cfg["road"]["class"] == "D" and cfg["solver"]["method"] == "rk4"
    for text in ('road.class="C"', "road.class=C", "road.class = c"):
        assert C.load_config(overrides=[text])["road"]["class"] == "C"
    assert C.load_config(overrides=["accumulator.connected=false"])["accumulator"]["connected"] is False
    assert C.load_config(overrides=["hydraulics.groups=[[1],[2],[3,4]]"])["hydraulics"]["groups"] == [[1], [2], [3, 4]]
    assert C.groups_of(C.load_config(overrides=['hydraulics.groups="4-point"'])) == [[1], [2], [3], [4]]
    params = build.to_params(C.load_config(overrides=["accumulator.volume_L=1.0", "cylinder.bore_mm=160"]))
    assert float(params.accumulator.volume_m3) == pytest.approx(1e-3, rel=1e-15)
    assert float(params.cylinder.bore_m) == pytest.approx(0.16, rel=1e-15)
    opts = build.to_options(C.load_config(overrides=["hydraulics.groups=4-point", "solver.dt_s=0.002"]))
    assert opts.groups == P.FOUR_POINT and opts.n_steps == 10000 and opts.save_every == 5


def test_dt_tolerance():
    assert C.load_config(overrides=["solver.duration_s=0.3", "solver.dt_s=0.1", "solver.metrics_from_s=0"])["solver"]["dt_s"] == 0.1
    with pytest.raises(ConfigError, match=r"^solver\.dt_s = 0\.0015"):
        C.load_config(overrides=["solver.dt_s=0.0015", "solver.duration_s=1.0001", "solver.metrics_from_s=0"])


def test_profile_path_resolves_against_the_config_folder(tmp_path, monkeypatch):
    sub = tmp_path / "sub"
    sub.mkdir()
    path = _write(sub, '[road]\nkind = "profile"\nprofile_csv = "p.csv"\n')
    monkeypatch.chdir(tmp_path)
    assert C.load_config(path)["road"]["profile_csv"] == str(sub / "p.csv")
    assert C.load_config(path, ["road.profile_csv=q.csv"])["road"]["profile_csv"] == str(tmp_path / "q.csv")


def test_profile_and_flat_roads_build(tmp_path):
    csv = tmp_path / "p.csv"
    csv.write_text("s_m,left_mm,right_mm\n0,0,0\n10,5,-5\n20,0,0\n")
    cfg = C.load_config(overrides=["road.kind=profile", f'road.profile_csv="{csv}"', "solver.duration_s=2",
                                     "solver.metrics_from_s=0"])
    warnings = []
    wheel = build.wheel_input(cfg, warnings.append)
    assert isinstance(wheel, R.WheelInput) and wheel.interp == "linear" and not warnings
    y, _ = R.evaluate(wheel, 10.0 / (10 / 3.6), jnp.asarray([0.0, 0.0, 5.0, 5.0]))
    assert float(y[0]) == pytest.approx(5e-3) and float(y[1]) == pytest.approx(-5e-3)
    long = C.load_config(overrides=["road.kind=profile", f'road.profile_csv="{csv}"', "solver.duration_s=60"])
    build.wheel_input(long, warnings.append)
    assert len(warnings) == 1 and "road.profile_csv" in warnings[0]
    flat = build.wheel_input(C.load_config(overrides=["road.kind=flat"]))
    assert float(np.abs(np.asarray(flat.h)).max()) == 0.0


def test_iso_road_follows_the_seed():
    cfg = C.load_config(overrides=["solver.duration_s=2", "solver.metrics_from_s=0"])
    a, b = build.wheel_input(cfg), build.wheel_input(cfg)
    c = build.wheel_input(C.load_config(overrides=["solver.duration_s=2", "solver.metrics_from_s=0", "road.seed=1"]))
    assert np.array_equal(np.asarray(a.h), np.asarray(b.h)) and not np.array_equal(np.asarray(a.h), np.asarray(c.h))


def test_precharge_warning(capsys):
    build.run(C.load_config(overrides=["accumulator.precharge_bar=250", "solver.dt_s=0.001"]))
    err = capsys.readouterr().err.strip().splitlines()
    assert all(line.startswith("warning: ") for line in err)  # the empty accumulator's stop also warns on dt
    mine = [line for line in err if "precharge_bar" in line]
    assert len(mine) == 1 and mine[0].startswith("warning: accumulator.precharge_bar = 250")
    assert "213.0 bar" in mine[0] and "empty" in mine[0]
    build.run(C.load_config(overrides=["accumulator.precharge_bar=200", "solver.dt_s=0.001"]))
    assert capsys.readouterr().err == ""  # below the static pressure: no warning


def test_step_limit_refused_and_warned():
    """One rule refuses a step, given or chosen: its stability (rk4's |lambda| dt <= 2.78, rosenbrock's
    amplification of the linearised model, between 10 and 12.5 ms on the default vehicle); a given rosenbrock
    step that damps an oscillatory mode (|lambda| dt > 1) runs with a warning, so the step "auto" chose and
    reported (2.5 ms, beyond that rule's 2.37 ms) is accepted when given back."""
    warnings = []
    with pytest.raises(ConfigError, match=r"^solver\.dt_s = 0\.05: \|lambda\| dt <= 2\.78 for method rk4"):
        build.run(C.load_config(overrides=["solver.method=rk4", "solver.dt_s=0.05"]), warnings.append)
    with pytest.raises(ConfigError, match=r"^solver\.dt_s = 0\.02: a step that does not amplify .* rosenbrock"):
        build.run(C.load_config(overrides=["solver.dt_s=0.02"]), warnings.append)
    assert not warnings
    build.run(C.load_config(overrides=["solver.dt_s=0.002"]), warnings.append)  # |lambda| dt = 0.84 of 1
    assert len(warnings) == 1 and warnings[0].startswith("solver.dt_s = 0.002") and "factor 2" in warnings[0]
    run = build.run(C.load_config(overrides=["solver.dt_s=0.001"]), warnings.append)
    params, opts = run.params, run.opts
    assert len(warnings) == 1 and 0 < build.step_check(params, opts) < 0.5
    # A chosen step: no warning, within the stability limit (not the resolution rule's 2.37 ms)
    run = build.run(C.load_config(), warnings.append)
    params, opts = run.params, run.opts
    assert len(warnings) == 1 and opts.dt_s > 2.37e-3 and build.step_check(params, opts, chosen=True) == 0.0
    # ... and the same step given back: accepted, with the resolution warning only
    build.run(C.load_config(overrides=[f"solver.dt_s={opts.dt_s!r}"]), warnings.append)
    assert len(warnings) == 2 and "damps that mode instead of following it" in warnings[1], warnings


def test_auto_step_is_chosen_for_the_tolerance_and_reads_back():
    """dt_s = "auto": the step is the chooser's, within the tolerance by its pilot, larger for a looser
    tolerance; the resolved config keeps "auto" (it reads back to the same run); a number still wins."""
    cfg = C.load_config()
    choice = build.step_choice(cfg)
    assert cfg["solver"]["dt_s"] == "auto" and build.step_of(cfg) == choice.dt_s
    assert 1e-3 < choice.dt_s <= 0.02 and choice.error_bar <= 0.5 * choice.tolerance_bar
    assert abs(20.0 / choice.dt_s - round(20.0 / choice.dt_s)) < 1e-6 and abs(0.1 / choice.dt_s - round(0.1 / choice.dt_s)) < 1e-6
    assert C.load_config(overrides=["solver.dt_s=0.002"])["solver"]["dt_s"] == 0.002
    assert build.step_choice(C.load_config(overrides=["solver.dt_s=0.002"])) is None
    loose = build.step_choice(C.load_config(overrides=["solver.tolerance_bar=0.5"]))
    assert loose.dt_s > choice.dt_s and loose.error_bar <= 0.25
    # solver.method = "auto" (the default): the method is chosen with the step, the cheapest per simulated
    # second (budget.STEP_SECONDS over the step) of the candidates that met the tolerance; a candidate left
    # untried could not have been cheaper even at its largest step.
    for c in (choice, loose):
        assert c.method in build.AUTO_METHODS and build.method_of(C.load_config(
            overrides=[f"solver.tolerance_bar={c.tolerance_bar}"])) == c.method
        rows = {m: (h, e, cost, note) for m, h, e, cost, note in c.methods}
        assert set(rows) == set(build.AUTO_METHODS) and c.method in c.why
        assert rows[c.method][0] == c.dt_s and rows[c.method][2] == pytest.approx(build.cost_of(c))
        for m, (h, e, cost, note) in rows.items():
            if h is not None and e <= c.tolerance_bar:
                assert cost >= build.cost_of(c) * (1 - 1e-12), (m, c.why)
            elif h is None:
                assert note.startswith("not tried") and cost >= build.cost_of(c), (m, c.why)
    # The default vehicle's rk4, capped by its throttles' stiffness at the rosenbrock pilot's peak flows
    # (build.method_cap), could not be cheaper even at its largest step: its pilot is not run.
    rk4 = {m: (h, note) for m, h, e, cost, note in choice.methods}["rk4"]
    assert rk4[0] is None and rk4[1].startswith("not tried") and min(choice.peak_flow_L_per_min) > 1.0
    assert C.load_config()["solver"]["method"] == "auto"
    assert build.to_options(C.load_config(overrides=["solver.dt_s=0.002"])).method == build.PROVISIONAL_METHOD
    assert build.to_options(C.load_config(overrides=["solver.method=rk4", "solver.dt_s=0.001"])).method == "rk4"  # given
    assert "dt_s = \"auto\"" in C.to_toml(cfg) or 'dt_s = "auto"' in C.to_toml(cfg)


def test_the_chosen_step_is_kept_on_disk_and_read_back(tmp_path, monkeypatch):
    """The pilot's answer is kept in the cache folder: a second choice for the same config reads it without
    running the pilot and says so; another config, or an unreadable file, runs the pilot again."""
    from diffsusp import runtime

    from diffsusp.core import stepsize

    monkeypatch.setattr(runtime, "step_cache_dir", lambda: str(tmp_path))
    monkeypatch.setattr(build, "_CHOICES", {})
    # The pilot itself is tested elsewhere: here it answers at once (a diverged trial included).
    first = stepsize.StepChoice(2.5e-3, 0.022, 0.05, 5e-4, 3e-4, ((2.5e-3, 0.022), (5e-3, math.inf)), 4, "rosenbrock",
                                "rosenbrock at 2.5 ms: ...", (("rosenbrock", 2.5e-3, 0.022, 2e-3, "meets the tolerance"),
                                                              ("rk4", None, None, 2.6e-3, "not tried: ...")))
    ran = []
    monkeypatch.setattr(build, "_auto_method", lambda *a, **k: ran.append(1) or first)
    cfg = C.load_config(overrides=["road.kind=flat"])
    assert build.step_choice(cfg) == first and len(ran) == 1
    kept = list(tmp_path.glob("*.json"))
    assert len(kept) == 1
    monkeypatch.setattr(build, "_CHOICES", {})
    lines = []
    assert build.step_choice(cfg, log=lines.append) == first and len(ran) == 1
    assert len(lines) == 1 and "chosen by an earlier run" in lines[0]
    build.step_choice(C.with_values(cfg, {"accumulator.volume_L": 1.0}))  # another config: another file
    assert len(ran) == 2 and len(list(tmp_path.glob("*.json"))) == 2
    kept[0].write_text("{not json")
    monkeypatch.setattr(build, "_CHOICES", {})
    assert build.step_choice(cfg) == first and len(ran) == 3  # unreadable: the pilot runs and rewrites it
    assert stepsize.StepChoice.read(str(kept[0])) == first
    # A Monte-Carlo study asks for float32's difference too (montecarlo.arithmetic = "auto"): a choice kept without
    # it gains it, without the pilot again, and keeps it on disk for the next.
    checked = []
    monkeypatch.setattr(build, "float32_difference", lambda variants, choice, log=None: checked.append(1) or 6e-4)
    with_it = build.step_choice(cfg, float32=True)
    assert with_it == first._replace(float32_difference_bar=6e-4) and len(ran) == 3 and len(checked) == 1
    assert with_it.summary()["float32_difference_bar"] == 6e-4 and "float32_difference_bar" not in first.summary()
    monkeypatch.setattr(build, "_CHOICES", {})
    assert build.step_choice(cfg, float32=True) == with_it and len(ran) == 3 and len(checked) == 1
    assert stepsize.StepChoice.read(str(kept[0])) == with_it


@pytest.mark.parametrize(
    "text, key",
    [
        ("[vehicle]\nsprung_mass_kg = -1\n", "vehicle.sprung_mass_kg"),
        ("[vehicle]\nsprung_mass_kg = 0\n", "vehicle.sprung_mass_kg"),
        ("[vehicle]\ntyre_damping_Ns_per_m = -1.0\n", "vehicle.tyre_damping_Ns_per_m"),
        ("[linkage]\nL_BD_m = 0.0\n", "linkage.L_BD_m"),
        ("[linkage]\na_deg = 190\n", "linkage.a_deg"),
        ("[linkage]\nj_deg = -30\n", "linkage.j_deg"),
        ("[linkage]\nb_deg = 75\n", "linkage.a_deg"),
        ("[oil]\nviscosity_Pa_s = 0\n", "oil.viscosity_Pa_s"),
        ('[solver]\ndt_s = "fast"\n', "solver.dt_s"),
        ("[solver]\ndt_s = -0.001\n", "solver.dt_s"),
        ("[solver]\ndt_s = true\n", "solver.dt_s"),
        ("[solver]\ntolerance_bar = 0\n", "solver.tolerance_bar"),
        ("[solver]\ntolerance_bar = nan\n", "solver.tolerance_bar"),
        ("[accumulator]\nwall_temperature_K = -5\n", "accumulator.wall_temperature_K"),
        ("[accumulator]\nthermal_time_constant_s = 0\n", "accumulator.thermal_time_constant_s"),
        ("[accumulator]\nprecharge_bar = -3\n", "accumulator.precharge_bar"),
        ("[accumulator]\nconnected = 1\n", "accumulator.connected"),
        ("[accumulator]\ndischarge_coefficient = 0\n", "accumulator.discharge_coefficient"),
        ("[hydraulics]\ngroups = [[1, 2], [], [3, 4]]\n", "hydraulics.groups"),
        ('[hydraulics]\ngroups = "2-point"\n', "hydraulics.groups"),
        ("[hydraulics]\ngroups = [[1, 2], [3, true], [4]]\n", "hydraulics.groups"),
        ("[road]\nseed = -1\n", "road.seed"),
        ("[road]\nn_max_per_m = 20.0\n", "road.n_max_per_m"),
        ("[road]\nspeed_kmh = 0\n", "road.speed_kmh"),
        ("[impact]\ntime_s = -1\n", "impact.time_s"),
        ("[solver]\ndt_s = 30\n", "solver.dt_s"),
        ("[solver]\nmethod = 'euler'\n", "solver.method"),
        ("vehicle = 3\n", "vehicle"),
        ("[vehicle.extra]\nx = 1\n", "vehicle.extra"),
    ],
)
def test_load_config_errors_name_the_key(tmp_path, text, key):
    with pytest.raises(ConfigError) as e:
        C.load_config(_write(tmp_path, text))
    msg = str(e.value)
    assert e.value.key == key and msg.startswith(key + " = ") and "\n" not in msg


def test_missing_and_bad_files(tmp_path):
    with pytest.raises(ConfigError, match=r"^--config = .*nope\.toml.*readable TOML file"):
        C.load_config(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match=r"^--config = .*valid TOML"):
        C.load_config(_write(tmp_path, "[vehicle\n"))
    with pytest.raises(ConfigError, match=r"^--config = .*readable TOML file"):
        C.load_config(tmp_path)  # a folder


def test_docs_config_md_is_the_schema():
    """docs/config.md is what ``diffsusp config --markdown`` prints: every section's keys, in sync with the schema
    (regenerate it with ``diffsusp config --markdown > docs/config.md``)."""
    from pathlib import Path

    from diffsusp.cli.config import all_sections

    doc = Path(__file__).resolve().parents[1] / "docs" / "config.md"
    expected = C.schema_markdown(all_sections())
    assert doc.read_text(encoding="utf-8") == expected
    for section in ("vehicle", "solver", "design", "montecarlo", "calibrate"):
        assert f"## `[{section}]`" in expected


def test_auto_method_takes_the_cheapest_that_meets_the_tolerance(monkeypatch):
    """solver.method = "auto" on pilots whose answers are known: the cheapest per simulated second of the
    methods that meet the tolerance; a method that cannot be cheaper at its largest step is not run; one
    without a step is passed over; where none meets the tolerance, the most accurate; the excluded left out."""
    from diffsusp.core import stepsize
    from diffsusp.setup import budget

    def choice(method, dt, error):
        return stepsize.StepChoice(dt, error, 0.05, 1e-3, 1e-5, ((dt, error),), 8, method)

    def pick(answers, caps, exclude=()):
        ran = []

        def smallest(variants, method, log, cap, margin, outputs=False):
            ran.append(method)
            assert cap == caps[method] and margin == (build.WARN_FACTOR if method == "rk4" else 1.0)
            if isinstance(answers[method], Exception):
                raise answers[method]
            return answers[method]

        monkeypatch.setattr(build, "_smallest_step", smallest)
        monkeypatch.setattr(build, "method_cap", lambda variants, method, flows=(): caps[method])
        return build._auto_method([C.defaults()], None, exclude), ran

    ros = choice("rosenbrock", 2.5e-3, 0.022)
    caps = {"rosenbrock": stepsize.MAX_DT_S, "rk4": 1.5e-3}
    best, ran = pick({"rosenbrock": ros}, caps)  # rk4 at 1.5 ms costs more than rosenbrock at 2.5 ms: not run
    assert best.method == "rosenbrock" and ran == ["rosenbrock"]
    assert budget.STEP_SECONDS["rk4"] / 1.5e-3 > budget.STEP_SECONDS["rosenbrock"] / 2.5e-3
    assert best.methods[1][0] == "rk4" and best.methods[1][4].startswith("not tried") and "rk4" in best.why
    caps = {"rosenbrock": stepsize.MAX_DT_S, "rk4": 6e-3}
    best, ran = pick({"rosenbrock": ros, "rk4": choice("rk4", 3.03e-3, 5e-4)}, caps)
    assert best.method == "rk4" and ran == ["rosenbrock", "rk4"] and best.why.startswith("rk4 at 3.03 ms")
    best, _ = pick({"rosenbrock": ros, "rk4": choice("rk4", 3.03e-3, 0.08)}, caps)  # cheaper, but misses
    assert best.method == "rosenbrock"
    best, _ = pick({"rosenbrock": choice("rosenbrock", 1e-4, 0.2), "rk4": choice("rk4", 1e-4, 0.1)}, caps)
    assert best.method == "rk4" and "no method met" in best.why  # neither meets: the more accurate
    refused = ConfigError("solver.dt_s", "auto", "a step given as a number")
    best, _ = pick({"rosenbrock": refused, "rk4": choice("rk4", 1e-3, 1e-4)}, caps)
    assert best.method == "rk4" and best.methods[0][4].startswith("no step")
    best, ran = pick({"rk4": choice("rk4", 1e-3, 1e-4)}, caps, exclude=("rosenbrock",))
    assert best.method == "rk4" and ran == ["rk4"]
    with pytest.raises(ConfigError):
        pick({"rosenbrock": refused, "rk4": refused}, caps)


# 5 s of float32 compiles; the float64 refusals: test_step_limit_refused_and_warned; `make test-all` runs it
@pytest.mark.slow
def test_the_rosenbrock_step_check_holds_in_float32():
    """A library run in float32 (diffsusp not configured): the step check's margin on the spectral radius is
    float32's rounding, not float64's, so the conserved oil volume's eigenvalue 1 (1 + 1e-7 in float32) does not
    refuse the default step; a step that does amplify is still refused."""
    import jax

    with jax.enable_x64(False):
        run = build.run(C.load_config(overrides=["solver.dt_s=0.0025", "solver.method=rosenbrock"]), lambda w: None)
        assert run.opts.dt_s == 0.0025
        with pytest.raises(ConfigError, match="does not amplify"):
            build.run(C.load_config(overrides=["solver.dt_s=0.02"]), lambda w: None)
