"""``diffsusp modes`` in process (diffsusp.cli.main): the files of one run on the default vehicle, their content
against the linear analysis computed here, a bad override (exit 2, nothing written) and a road with no spectrum."""

import csv
import json
import math

import jax
import numpy as np
import pytest

from diffsusp import cli
from diffsusp.setup import config as C
from diffsusp.setup import build
from diffsusp.core import linear as L
from diffsusp.core.params import cylinder_labels

FILES = {"modes.json", "frequency_response.csv", "frequency_response.png", "modes.png", "road_spectrum.json",
         "summary.json"}
MODE_KEYS = ("name", "frequency_hz", "damping_ratio", "eigenvalue_real_per_s", "eigenvalue_imag_per_s", "shares")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One ``diffsusp modes`` on the default vehicle, shared by the tests: (exit code, output folder)."""
    out = tmp_path_factory.mktemp("modes") / "tmp"
    return cli.main(["modes", "--out", str(out)]), out


def _json(path):
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _csv(path):
    with open(path, encoding="utf-8", newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=float)


def test_modes_writes_every_file(run):
    rc, out = run
    assert rc == 0
    assert {p.name for p in out.iterdir()} == FILES
    summary = _json(out / "summary.json")
    assert set(summary["files"]) == FILES
    assert "equivalent linear resistance" in summary["responses"]["state_space"]


def test_modes_json_lists_named_modes(run):
    """Every set of modes is there, every mode named with its frequency and damping; none below 0.01 Hz; and
    the orifices' resistance on the road damps the accumulator-line modes more than their zero tangent."""
    doc = _json(run[1] / "modes.json")
    sets = ("accumulator_connected", "accumulator_isolated", "accumulator_connected_on_road")
    assert set(sets) <= set(doc) and set(doc["neutral"]) == set(sets)
    for key in sets:
        assert doc[key], key
        for mode in doc[key]:
            assert all(k in mode for k in MODE_KEYS), mode
            assert isinstance(mode["name"], str) and mode["name"]
            assert mode["frequency_hz"] >= 0.01 and math.isfinite(mode["damping_ratio"])
            lam = complex(mode["eigenvalue_real_per_s"], mode["eigenvalue_imag_per_s"])
            assert abs(lam) / (2 * math.pi) == pytest.approx(mode["frequency_hz"], rel=1e-9)
    names = {m["name"] for m in doc["accumulator_isolated"]}
    assert {"heave", "roll", "pitch"} <= names

    def line_damping(key):
        return max(m["damping_ratio"] for m in doc[key] if m["name"].startswith("accumulator line"))

    assert line_damping("accumulator_connected_on_road") > 2 * line_damping("accumulator_connected")


def test_frequency_response_csv(run):
    """400 log-spaced frequencies from 0.1 to 100 Hz; a pressure per mm of track is smaller at 0.1 Hz than at
    the heave mode (on the road, from modes.json), and phases are degrees."""
    out = run[1]
    header, data = _csv(out / "frequency_response.csv")
    f = data[:, 0]
    assert header[0] == "f_hz" and len(f) == 400
    np.testing.assert_allclose(f, np.geomspace(0.1, 100.0, 400), rtol=1e-7)
    for c in cylinder_labels(2):
        assert f"p_{c}_left_bar_per_mm" in header and f"p_{c}_force_bar_per_kN" in header
    phases = [i for i, name in enumerate(header) if name.endswith("_phase_deg")]
    assert len(phases) == (len(header) - 1) // 2 and np.all(np.abs(data[:, phases]) <= 180.0 + 1e-9)
    heave = next(m for m in _json(out / "modes.json")["accumulator_connected_on_road"] if m["name"] == "heave")
    near = int(np.argmin(np.abs(np.log(f / heave["frequency_hz"]))))
    p = data[:, header.index("p_FL_left_bar_per_mm")]
    assert p[0] < p[near]


def test_road_spectrum_matches_the_estimate(run):
    """road_spectrum.json's estimate is linear.estimate on the config's spectrum, computed here; the road's own
    band (no impact) is within it, and the RMS is positive."""
    doc = _json(run[1] / "road_spectrum.json")
    cfg = C.load_config(None, [])
    params, opts = build.to_params(cfg), build.to_options(cfg, dt_s=1e-3)
    # compiled without XLA's backend optimisation, as the command compiles its programs: a third of the time
    estimate = jax.jit(L.estimate, static_argnums=1, compiler_options={"xla_backend_optimization_level": 0})
    est = estimate(params, opts, build.road_spectrum(cfg))
    band = np.asarray(est["pressure_band_bar"])
    np.testing.assert_allclose(doc["estimate"]["pressure_band_bar"], band, rtol=1e-9)
    assert doc["method"].startswith("linear estimate")
    assert np.all(np.asarray(doc["pressure_band_bar"]) <= band * (1 + 1e-12))
    assert np.all(np.asarray(doc["pressure_rms_bar"]) > 0)


def test_bad_override_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "bad"
    rc = cli.main(["modes", "--set", "accumulator.volume_L=-1", "--out", str(out)])
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert rc == 2 and len(errors) == 1 and "accumulator.volume_L" in errors[0], err
    assert not out.exists()


def test_flat_road_writes_modes_without_road_spectrum(run, tmp_path):
    """A road with no spectrum still gives the modes and responses (at the orifices' zero tangent)."""
    out = tmp_path / "flat"
    assert cli.main(["modes", "--set", 'road.kind="flat"', "--out", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert names == FILES - {"road_spectrum.json"}
    doc = _json(out / "modes.json")
    assert doc["accumulator_connected"] and "accumulator_connected_on_road" not in doc
    # the zero-tangent modes do not depend on the road
    assert doc["accumulator_connected"] == _json(run[1] / "modes.json")["accumulator_connected"]


_ON_DEVICES = """
import json, sys
from diffsusp import runtime
runtime.configure(cpu_devices=int(sys.argv[1]))
import jax
from diffsusp.setup import config as C
from diffsusp.setup import build
from diffsusp.studies.design import study as D
cfg = C.load_config(None, ["solver.duration_s=2", "solver.metrics_from_s=0.5", "impact.time_s=1"],
                    sections=(D.SECTION,))
problem = D.make_problem(cfg, estimate="linear")
z, report = D.choose_start(problem)  # the scan's designs, sharded over the devices: where it stalled
print(json.dumps({"devices": jax.device_count(), "scan": report["objective"]}))
"""


def _on_devices(counts):
    """The script above in one process per device count, all at once; their JSON results by count."""
    import os
    import subprocess
    import sys

    from diffsusp import runtime

    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("JAX_NUM_CPU_DEVICES", None)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if runtime._DEVICE_FLAG not in f)
    procs = {n: subprocess.Popen([sys.executable, "-c", _ON_DEVICES, str(n)], env=env, text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE) for n in counts}
    results = {}
    try:
        for n, proc in procs.items():
            out, err = proc.communicate(timeout=240)  # a stall waits for ever; this runs in 15-40 s
            assert proc.returncode == 0, err[-2000:]
            results[n] = json.loads(out.strip().splitlines()[-1])
    finally:
        for proc in procs.values():
            proc.kill()
    return results


@pytest.mark.parametrize("counts", [
    (4,),  # more devices than the CI machine's two cores: the pool split most
    pytest.param((1, 2, 4), marks=pytest.mark.slow),  # 3 processes at once; the fast sibling: (4,)
])
def test_the_linear_estimate_ends_on_several_cpu_devices(counts):
    """The linear estimate's scan (a batch of designs sharded over the devices) stalled for ever on two CPU
    devices: jaxlib 0.10's batched LAPACK calls waited on XLA:CPU's pool (docs/model.md, "Linear analysis").
    Now it ends within a limit a stall would exceed, with the same numbers on every device count: each design
    is the same unbatched computation whatever the sharding, so only XLA's fusion of another batch shape can
    change the last digits (1e-9). The whole command, scan and optimiser, on the default devices: the slow
    test below."""
    results = _on_devices(counts)
    first = results[counts[0]]  # with one count, only its own end and numbers are checked
    assert len(first["scan"]) > 4 and np.all(np.isfinite(first["scan"]))
    for n, r in results.items():
        assert r["devices"] == n
        for key in set(r) - {"devices"}:
            np.testing.assert_allclose(r[key], first[key], rtol=1e-9, atol=0)


@pytest.mark.slow  # a process of 30-60 s; `make test-all` runs it
def test_optimize_on_the_linear_estimate_ends_on_a_machine_of_several_cores(tmp_path):
    """The command that stalled for ever on the default two CPU devices: it ends, exit 0, within a limit a stall
    would exceed (its fast sibling: test_the_linear_estimate_ends_on_several_cpu_devices)."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "MPLBACKEND": "Agg", "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, "-m", "diffsusp", "optimize", "--estimate", "linear", "--out", "o",
                           "--set", "solver.duration_s=2", "--set", "solver.metrics_from_s=0.5",
                           "--set", "impact.time_s=1", "--set", "design.map_points=0"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_modes_analyses_a_design_unstable_at_rest(run, tmp_path, capsys):
    """The one command that does not refuse a design unstable at rest (its --help says so): exit 0, every file,
    one warning naming the growing mode beside the plausibility warning of the soft tyre, and the growing
    mode listed with a negative damping ratio."""
    out = tmp_path / "o"
    assert cli.main(["modes", "--out", str(out), "--set", "vehicle.tyre_stiffness_N_per_m=1e4"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith("warning: vehicle.tyre_stiffness_N_per_m = "), err
    assert err[1].startswith("warning: the linearised model is unstable at rest (") and "refuses" in err[1], err
    assert {p.name for p in out.iterdir()} == FILES
    modes = _json(out / "modes.json")["accumulator_connected"]
    assert min(m["damping_ratio"] for m in modes) < 0
    assert "not refused" in cli.parser()._subparsers._group_actions[0].choices["modes"].epilog


def test_modes_checks_a_profile_it_does_not_analyse(tmp_path, capsys):
    """road.kind = "profile" with a file that does not exist: refused in one line naming road.profile_csv, as
    simulate refuses it, although the linear analysis uses no measured profile (it says so when the file is
    good)."""
    from diffsusp import cli

    args = ["modes", "--out", str(tmp_path / "o"), "--set", "road.kind=profile",
            "--set", f"road.profile_csv={tmp_path / 'missing.csv'}"]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: road.profile_csv = "), err
    assert not (tmp_path / "o").exists()
