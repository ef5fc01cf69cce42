"""Every number of the config has a physical bound (refused beyond it, one line naming the key) and a plausible
range (a warning beyond it), and a measured trace is checked like a config value (diffsusp.schema;
docs/config.md)."""

import math

import numpy as np
import pytest

from diffsusp.studies.calibration import study as calibration
from diffsusp.setup import config as C
from diffsusp.studies.design import study as D
from diffsusp.setup import schema as S
from diffsusp.cli.config import all_sections
from diffsusp.errors import ConfigError

SECTIONS = all_sections()
STUDIES = tuple(s for s in SECTIONS if s.name in ("design", "montecarlo", "calibrate"))
NUMBERS = [k for s in (*C.CORE, *SECTIONS) for k in s.keys if k.bound]
# Keys whose value is a list of numbers: a value is written as that list.
LISTS = {"vehicle.axle_x_m": lambda x: [x, x - 5.0] if x > 0 else [x + 5.0, x],
         "montecarlo.speeds_kmh": lambda x: [x]}
BOXES = {k.name for k in NUMBERS if k.kind == "bounds"}


def _text(k, x):
    """``section.key=value`` for a number x of key k (a list where the key holds one)."""
    if k.name in LISTS:
        value = LISTS[k.name](x)
    elif k.name in BOXES:
        value = [x / 2, x] if x > 0 else [x, 1.0]
    else:
        value = int(x) if k.kind == "int" else x
    return f"{k.name}={S.toml_value(value)}"


def _load(*overrides, k=None):
    """The config of the overrides, with the study sections (only the key's own for a study key)."""
    own = [s for s in STUDIES if k is not None and s.name == k.section]
    return C.load_config(None, overrides, sections=own if k is not None else STUDIES)


def _with_others(k, x) -> list:
    """The overrides that set key k to x and the keys its rules tie it to (a window within the run, a step that
    divides it, a band's n_min below its n_max, a design's start within its box)."""
    extra = {"solver.metrics_from_s": [f"solver.duration_s={x + 1:g}"],
             "solver.dt_s": [f"solver.duration_s={40 * x:g}", f"solver.metrics_from_s={x:g}"],
             "road.n_min_per_m": [f"road.n_max_per_m={C.LIMITS['road.n_max_per_m'][0][1]:g}"],
             "operation.compensator_bar": [f"operation.pump_margin_bar={x + 10:g}"],
             # a linkage that keeps a static position: cos(a - j) > 0 and sin(a - b) > 0
             "linkage.a_deg": [f"linkage.j_deg={x - 20:g}"],
             "linkage.b_deg": [f"linkage.a_deg={x + 20:g}", f"linkage.j_deg={x:g}"]}.get(k.name, [])
    free = [f for f in D.FREE.values() if k.name == f"design.{f.bounds_key}"]
    extra += [f"{f.name}={0.75 * x:g}" for f in free]
    return [_text(k, x), *extra]


def test_every_number_has_a_bound_and_a_plausible_range_that_holds_its_default():
    declared = [k for s in (*C.CORE, *SECTIONS) for k in s.keys if k.kind in ("float", "int", "bounds")]
    assert declared and all(k.bound and k.plausible for k in declared), [k.name for k in declared if not k.bound]
    assert C.implausible(_load()) == []  # the default vehicle and studies are plausible


@pytest.mark.parametrize("k", [k for k in NUMBERS if k.bound[1] is not None], ids=lambda k: k.name)
def test_beyond_the_upper_bound_is_refused_in_one_line(k):
    hi = k.bound[1]
    beyond = hi + 1 if k.kind == "int" else hi * 10 if hi > 0 else hi + 1.0
    with pytest.raises(ConfigError) as e:
        _load(_text(k, beyond), k=k)
    assert e.value.key == k.name, str(e.value)
    assert "\n" not in str(e.value)  # the key's own rule or its physical bound, in one line


@pytest.mark.parametrize("k", [k for k in NUMBERS if k.plausible[1] is not None
                               and (k.bound[1] is None or k.plausible[1] < k.bound[1])], ids=lambda k: k.name)
def test_beyond_the_plausible_range_warns_and_runs(k):
    """A value between the plausible range and the bound loads (with the keys its rules tie it to set to fit)
    and is named in a warning."""
    hi, bound = k.plausible[1], k.bound[1]
    x = (hi + bound) / 2 if bound is not None else hi * 2 if hi > 0 else hi + 1.0
    cfg = _load(*_with_others(k, x), k=k)
    warnings = C.implausible(cfg)
    others = len(_with_others(k, x)) - 1  # a design's start in its implausible box warns too
    assert any(w.startswith(f"{k.name} = ") for w in warnings) and len(warnings) <= 1 + others, warnings


@pytest.mark.parametrize("override, key", [
    ("hydraulics.link_length_m=1e6", "hydraulics.link_length_m"),  # a 1 000 km link
    ("accumulator.precharge_bar=[30, 30, 1e300]", "accumulator.precharge_bar"),
    ("accumulator.volume_L=[0.75, 2000.0, 0.75]", "accumulator.volume_L"),
    ("design.precharge_bounds_bar=[5, 5000]", "design.precharge_bounds_bar"),
    ("calibrate.bounds={\"accumulator.orifice_mm\" = [1, 1e4]}", "calibrate.bounds.accumulator.orifice_mm"),
    ("vehicle.axle_x_m=[1e4, 0]", "vehicle.axle_x_m"),
])
def test_the_issues_examples_are_refused(override, key):
    with pytest.raises(ConfigError) as e:
        _load(override)
    assert e.value.key == key and "physical bound" in str(e.value), str(e.value)


def test_a_montecarlo_design_is_bound_as_the_config_is():
    from diffsusp.studies.montecarlo import study as M

    with pytest.raises(ConfigError) as e:
        M.load(overrides=['montecarlo.designs=[{name = "x", "accumulator.volume_L" = 2000}]'])
    assert e.value.key == "montecarlo.designs[0].accumulator.volume_L", str(e.value)
    assert "physical bound <= 1000 L" in str(e.value), str(e.value)


def _trace(tmp_path, pressure_bar):
    t = np.linspace(0.0, 1.0, 20)
    path = tmp_path / "trace.csv"
    path.write_text("t_s,pressure_bar\n" + "".join(f"{a:g},{pressure_bar:g}\n" for a in t))
    return path


def test_a_measured_trace_is_bound_like_a_config_value(tmp_path):
    """A trace of 1e300 bar 'converged' with loss 0: it is refused at once, naming the column and the line; a
    trace of 600 bar (an accumulator of 690 bar could see it) is read, with a warning."""
    with pytest.raises(ConfigError) as e:
        calibration.read_trace(_trace(tmp_path, 1e300))
    assert e.value.key == calibration.TRACE_KEY and "pressure_bar within the physical bound" in str(e.value)
    trace = calibration.read_trace(_trace(tmp_path, 600.0))
    warnings = calibration.trace_warnings(trace)
    assert len(warnings) == 1 and "pressure_bar spans [600, 600]" in warnings[0], warnings
    assert calibration.trace_warnings(calibration.read_trace(_trace(tmp_path, 180.0))) == []


def test_bounds_and_ranges_are_in_docs_config_md():
    md = C.schema_markdown(SECTIONS)
    assert "| physical bound | plausible |" in md
    k = C.key("hydraulics.link_length_m")
    assert f"| {S.interval(k.bound)} | {S.interval(k.plausible)} |" in md
    assert math.isclose(k.bound[1], 200.0)
