"""Tests of diffsusp.runtime's default CPU device count: the cores this process may use, 1 where JAX computes
on an accelerator or the user's XLA_FLAGS or JAX_NUM_CPU_DEVICES already sets the count."""

import contextlib
import os

import numpy as np
import pytest

from diffsusp import runtime


@pytest.fixture
def on_cpu(monkeypatch):
    """A process computing on the CPU with no device count of its own."""
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.delenv("JAX_NUM_CPU_DEVICES", raising=False)
    return monkeypatch


def test_one_device_per_core_of_the_affinity(on_cpu):
    on_cpu.setattr(os, "sched_getaffinity", lambda pid: {0, 2, 5}, raising=False)
    on_cpu.setattr(os, "cpu_count", lambda: 8)
    assert runtime.usable_cores() == 3
    assert runtime.default_cpu_devices() == 3


def test_every_core_without_an_affinity(on_cpu):
    on_cpu.delattr(os, "sched_getaffinity", raising=False)
    on_cpu.setattr(os, "cpu_count", lambda: 6)
    assert runtime.default_cpu_devices() == 6
    on_cpu.setattr(os, "cpu_count", lambda: None)  # the system cannot tell
    assert runtime.default_cpu_devices() == 1


@pytest.mark.parametrize("name, value", [
    ("XLA_FLAGS", "--xla_backend_extra_options=x --xla_force_host_platform_device_count=3"),
    ("JAX_NUM_CPU_DEVICES", "3"),
])
def test_the_users_count_wins(on_cpu, name, value):
    on_cpu.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    on_cpu.setenv(name, value)
    assert runtime.default_cpu_devices() == 1  # ask for none: the user's count stays


@pytest.mark.parametrize("platforms", ["cuda", "tpu,cpu", "gpu"])
def test_one_device_off_the_cpu(on_cpu, platforms):
    on_cpu.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    on_cpu.setenv("JAX_PLATFORMS", platforms)
    assert runtime.default_cpu_devices() == 1


def test_an_accelerator_plugin_means_one_device(on_cpu):
    on_cpu.delenv("JAX_PLATFORMS")
    on_cpu.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    on_cpu.setattr(runtime, "computes_on_cpu", lambda: False)
    assert runtime.default_cpu_devices() == 1
    on_cpu.setattr(runtime, "computes_on_cpu", lambda: True)
    assert runtime.default_cpu_devices() == 2


def test_importing_diffsusp_asks_for_no_devices():
    """The default is the command line's: a fresh ``import diffsusp`` leaves XLA_FLAGS as it was."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    code = "import os, diffsusp, diffsusp.cli; print(repr(os.environ.get('XLA_FLAGS')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0 and out.stdout.strip() == "None", out.stderr


def test_cache_folder_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv(runtime.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert runtime.cache_dir_from_env() == str(tmp_path / "diffsusp" / "jax")
    monkeypatch.setenv(runtime.CACHE_ENV, str(tmp_path / "elsewhere"))
    assert runtime.cache_dir_from_env() == str(tmp_path / "elsewhere")
    for off in ("0", "off", "OFF", " no "):
        monkeypatch.setenv(runtime.CACHE_ENV, off)
        assert runtime.cache_dir_from_env() is None


def _simulate(tmp_path, cache, *extra, other_level=False):
    """`python -m diffsusp simulate` of a short run in its own process, with the cache in ``cache``; at this
    process's optimisation level, or (``other_level``) at the other of the users' level and the fast suite's
    (tests/conftest.py)."""
    import subprocess
    import sys

    from conftest import FAST_SUITE_XLA_FLAG

    flags = os.environ.get("XLA_FLAGS", "").split()
    if other_level:
        fast = FAST_SUITE_XLA_FLAG in flags
        flags = [f for f in flags if not f.startswith("--xla_backend_optimization_level")]
        flags += [] if fast else [FAST_SUITE_XLA_FLAG]
    env = {**os.environ, runtime.CACHE_ENV: str(cache), "MPLBACKEND": "Agg", "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": " ".join(flags)}
    args = [sys.executable, "-m", "diffsusp", "simulate", "--out", str(tmp_path / "out"), "--cpu-devices", "1",
            "--set", "solver.duration_s=1", "--set", "solver.dt_s=0.002", "--set", "impact.time_s=0.5",
            "--set", "solver.metrics_from_s=0.25", *extra]
    proc = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    return sorted(p.name for p in cache.rglob("*") if p.is_file()) if cache.exists() else []


def test_a_second_run_compiles_nothing(tmp_path):
    """The command line keeps its programs in the cache folder; a second run with another accumulator
    volume (a number, not a structure) finds every program there and adds none."""
    cache = tmp_path / "cache"
    least = ("--set", "solver.method=rk4", "--set", "road.kind=flat")  # the fewest and smallest programs
    first = _simulate(tmp_path, cache, *least)
    assert len(first) >= 2, first  # the simulation and the statics, at least
    assert _simulate(tmp_path, cache, *least, "--set", "accumulator.volume_L=0.8") == first


@pytest.mark.slow  # a process at the other optimisation level; the fast sibling: test_a_second_run_compiles_nothing
def test_the_fast_suites_build_gives_the_users_numbers(tmp_path, capsys):
    """The fast suite compiles with LLVM's optimisation off (tests/conftest.py): the same run at the users'
    level and at the fast suite's, one in a process and one here, gives the same metrics to 1e-9 relative
    (the same HLO; LLVM may contract and reorder floating-point operations)."""
    import json

    from diffsusp import cli

    _simulate(tmp_path, tmp_path / "cache", other_level=True)
    theirs = json.loads((tmp_path / "out" / "summary.json").read_text())["metrics"]
    args = ["simulate", "--out", str(tmp_path / "here"), "--set", "solver.duration_s=1", "--set", "solver.dt_s=0.002",
            "--set", "impact.time_s=0.5", "--set", "solver.metrics_from_s=0.25"]
    assert cli.main(args) == 0, capsys.readouterr().err
    ours = json.loads((tmp_path / "here" / "summary.json").read_text())["metrics"]
    for key, value in ours.items():
        if not isinstance(value, dict):
            np.testing.assert_allclose(np.asarray(theirs[key], dtype=float), np.asarray(value, dtype=float),
                                       rtol=1e-9, atol=1e-12, err_msg=key)


def test_the_command_line_turns_the_cache_on_unless_told_not_to(monkeypatch, capsys):
    from diffsusp import cli

    calls = []
    monkeypatch.setattr(runtime, "enable_compilation_cache", lambda path=None, warn=None: calls.append(path))
    assert cli.main(["config"]) == 0
    assert calls == [None]  # the folder of cache_dir_from_env
    assert cli.main(["config", "--no-compile-cache"]) == 0
    assert calls == [None]


def test_a_cache_folder_that_cannot_be_written_is_said_once(tmp_path):
    """A cache folder that cannot be made or written (here: under a file) leaves the cache off, said in one
    line through ``warn``, rather than by JAX once for every program."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    said = []
    assert runtime.enable_compilation_cache(str(blocker / "cache"), warn=said.append) is None
    assert len(said) == 1 and "cannot be written" in said[0] and str(blocker / "cache") in said[0]


def test_jax_cache_warnings_come_once_a_run(capsys):
    """JAX's warning for each program the cache cannot read (a corrupt entry) or write: one line each kind,
    whatever the number of programs; other warnings pass as they are."""
    from diffsusp import cli

    cli._CACHE_TROUBLE.clear()
    for name in ("jit_a", "jit_b", "jit_c"):
        cli._one_line_warning(f"Error reading persistent compilation cache entry for '{name}': "
                              "RuntimeError: corrupt", UserWarning, "compiler.py", 1)
        cli._one_line_warning(f"Error writing persistent compilation cache entry for '{name}': "
                              "OSError: [Errno 28] No space left on device", UserWarning, "compiler.py", 1)
    cli._one_line_warning("something else", UserWarning, "x.py", 1)
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith("warning: ") for line in lines), lines
    assert "cannot be read" in lines[0] and "cannot be written" in lines[1] and lines[2] == "warning: something else"


def _body(x, y, scale):
    """A function with a tuple output, a dict in it, and a static argument."""
    return {"sum": (x * scale).sum() + y.sum(), "x": x * scale}, y ** 2


def test_a_kept_program_is_loaded_by_a_later_process_without_a_trace(monkeypatch, tmp_path):
    """:func:`runtime.kept_jit`: the first call exports the program and writes it; a fresh wrapper of the same
    function (as a later process holds) reads it back, exports nothing and gives the same numbers; another
    static value or argument shape is another program; a damaged file is exported and written again."""
    import jax
    import jax.numpy as jnp

    monkeypatch.setattr(runtime, "program_cache_dir", lambda: str(tmp_path))
    exports = []
    export = jax.export.export
    monkeypatch.setattr(jax.export, "export", lambda f: exports.append(1) or export(f))
    x, y = np.linspace(0.0, 1.0, 5), np.arange(3.0)
    expected = _body(x, y, 2.0)  # the function itself, in NumPy
    first = runtime.kept_jit(_body, static_argnames=("scale",))(x, y, scale=2.0)
    assert len(exports) == 1 and len(list(tmp_path.iterdir())) == 1
    later = runtime.kept_jit(_body, static_argnames=("scale",))
    for out in (first, later(x, y, scale=2.0), later(x, y, 2.0)):
        np.testing.assert_allclose(out[0]["x"], expected[0]["x"], rtol=1e-12)
        np.testing.assert_allclose(out[0]["sum"], expected[0]["sum"], rtol=1e-12)
        np.testing.assert_allclose(out[1], expected[1], rtol=1e-12)
    assert len(exports) == 1  # read back, not exported again
    later(x, y, scale=3.0)
    later(x[:4], y, scale=2.0)
    assert len(exports) == 3 and len(list(tmp_path.iterdir())) == 3
    for f in tmp_path.iterdir():
        f.write_bytes(b"damaged")
    again = runtime.kept_jit(_body, static_argnames=("scale",))
    np.testing.assert_allclose(again(x, y, scale=2.0)[1], expected[1], rtol=1e-12)
    assert len(exports) == 4 and sum(f.read_bytes() != b"damaged" for f in tmp_path.iterdir()) == 1
    # Inside a trace it is the jitted function: transformations see through it.
    grad = jax.grad(lambda v: again(v, y, scale=2.0)[0]["sum"])(jnp.asarray(x))
    np.testing.assert_allclose(grad, np.full(5, 2.0), rtol=1e-12)
    batched = jax.vmap(lambda v: again(v, y, scale=2.0)[0]["sum"])(jnp.stack([x, 2 * x]))
    np.testing.assert_allclose(batched, [expected[0]["sum"], 2 * x.sum() * 2.0 + y.sum()], rtol=1e-12)
    assert len(exports) == 4


def test_a_weakly_typed_float_runs_the_strongly_typed_program(monkeypatch, tmp_path):
    """``jnp.asarray(0.5)`` and a Python float are weakly typed: in float64 they run the program of a float64
    array (one export, the same numbers), not a second one compiled alike; beside a float32 argument, where a
    weak type changes the result's dtype, they keep their own."""
    import jax
    import jax.numpy as jnp

    monkeypatch.setattr(runtime, "program_cache_dir", lambda: str(tmp_path))
    exports = []
    export = jax.export.export
    monkeypatch.setattr(jax.export, "export", lambda f: exports.append(1) or export(f))
    f = runtime.kept_jit(lambda x, y: x * y)
    y = np.arange(3.0)
    outs = [f(np.float64(0.5), y), f(jnp.asarray(0.5), y), f(0.5, y)]
    assert len(exports) == 1 and len(list(tmp_path.iterdir())) == 1
    for out in outs:
        assert out.dtype == np.float64
        np.testing.assert_allclose(out, 0.5 * y, rtol=1e-15)
    narrow = f(jnp.asarray(0.5), np.arange(3.0, dtype=np.float32))
    assert narrow.dtype == np.float32 and len(exports) == 2  # the weak scalar yields to float32, as jit does


def test_no_program_is_kept_without_a_cache_folder(monkeypatch, tmp_path):
    monkeypatch.setattr(runtime, "program_cache_dir", lambda: None)
    f = runtime.kept_jit(_body, static_argnames=("scale",))
    np.testing.assert_allclose(f(np.ones(2), np.ones(2), scale=1.5)[1], np.ones(2), rtol=1e-12)
    assert not list(tmp_path.iterdir())


def test_a_quick_program_is_asked_with_the_arguments_by_name_and_gives_the_same_numbers(monkeypatch, tmp_path):
    """``kept_jit(quick=...)`` asks with the call's arguments by name; its program (LLVM's optimisation off,
    the same HLO) gives the optimised one's numbers to rounding, kept on disk or not."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)  # the fast suite's own level would make every program quick
    asked = []
    x, y = np.linspace(0.0, 1.0, 5), np.arange(3.0)
    expected = _body(x, y, 2.0)
    for folder in (str(tmp_path), None):
        monkeypatch.setattr(runtime, "program_cache_dir", lambda: folder)
        f = runtime.kept_jit(_body, static_argnames=("scale",), quick=lambda a: asked.append(sorted(a)) or True)
        out = f(x, y, scale=2.0)
        np.testing.assert_allclose(out[0]["sum"], expected[0]["sum"], rtol=1e-12)
        np.testing.assert_allclose(out[1], expected[1], rtol=1e-12)
    assert asked == [["scale", "x", "y"]] * 2


def test_a_quick_program_inside_a_trace_is_traced_into_it(monkeypatch):
    """A quick kept function called inside ``jax.jit`` (or vmap, grad) is part of that program, compiled as
    it is: no options of its own (JAX refuses them on a nested jit)."""
    import jax

    monkeypatch.delenv("XLA_FLAGS", raising=False)
    for folder in ("unused", None):
        monkeypatch.setattr(runtime, "program_cache_dir", lambda: folder)
        f = runtime.kept_jit(_body, static_argnames=("scale",), quick=True)
        out = jax.jit(lambda x, y: f(x, y, scale=2.0)[0]["sum"])(np.ones(3), np.ones(2))
        np.testing.assert_allclose(out, 8.0, rtol=1e-12)


def test_a_program_compiled_ahead_on_a_thread_is_the_one_a_later_call_runs(monkeypatch, tmp_path):
    """``precompile`` on a thread exports and compiles the program; the call that follows (waiting for it)
    exports nothing more and gives the function's numbers; another static value is another program."""
    import threading

    import jax

    monkeypatch.setattr(runtime, "program_cache_dir", lambda: str(tmp_path))
    exports = []
    export = jax.export.export
    monkeypatch.setattr(jax.export, "export", lambda f: exports.append(1) or export(f))
    f = runtime.kept_jit(_body, static_argnames=("scale",))
    x, y = np.linspace(0.0, 1.0, 5), np.arange(3.0)
    ahead = threading.Thread(target=f.precompile, args=(x, y), kwargs={"scale": 2.0})
    ahead.start()
    ahead.join()
    assert len(exports) == 1 and len(list(tmp_path.iterdir())) == 1
    np.testing.assert_allclose(f(x, y, scale=2.0)[0]["sum"], _body(x, y, 2.0)[0]["sum"], rtol=1e-12)
    assert len(exports) == 1
    f.precompile(x, y, scale=2.0)  # already made: nothing
    f(x, y, scale=3.0)
    assert len(exports) == 2


def test_a_short_single_run_is_built_quickly_only_where_it_runs_once():
    """``diffsusp simulate`` runs its one simulation inside ``one_off_runs``: a short single trajectory is
    then a quick build; a library's calls (outside), a batch or a long run keep the optimised build."""
    import jax

    import diffsusp
    from diffsusp.core import road as R
    from diffsusp.core import simulate as S

    wheel = R.iso8608_road(jax.random.PRNGKey(0), "B", length_m=60.0, speed_mps=10 / 3.6)
    batch = jax.tree.map(lambda a: a[None], wheel)
    short = diffsusp.Options(duration_s=20.0)
    long = diffsusp.Options(duration_s=(S.QUICK_STEPS + 1) * 1e-3, dt_s=1e-3)
    assert not S._short_single({"wheel": wheel, "opts": short})
    with runtime.one_off_runs():
        assert S._short_single({"wheel": wheel, "opts": short})
        assert not S._short_single({"wheel": batch, "opts": short})
        assert short.n_steps <= S.QUICK_STEPS < long.n_steps
        assert not S._short_single({"wheel": wheel, "opts": long})
    assert not S._short_single({"wheel": wheel, "opts": short})


@contextlib.contextmanager
def _compiles(*functions):
    """The programs of ``functions`` (their names) XLA compiles inside the block, from JAX's compile events; the
    operations run one by one around them (a conversion compiled once a process) are not counted."""
    import jax

    names = []

    def listener(name, secs, **kw):
        if name.endswith("backend_compile_duration") and kw.get("fun_name") in [f"jit({f})" for f in functions]:
            names.append(kw.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield names
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def test_host_arrays_and_another_programs_outputs_run_one_compiled_program(monkeypatch, tmp_path):
    """A program compiles for how its arguments are placed: host arrays (uncommitted) and a kept program's
    outputs (committed to their device) would each compile it once. The kept program commits its arguments to
    one device first, so the two calls compile it once (the step's pilot passes host roads, the command's run
    the road generator's outputs) and give the same numbers."""
    import jax

    monkeypatch.setattr(runtime, "program_cache_dir", lambda: str(tmp_path))
    f = runtime.kept_jit(_body, static_argnames=("scale",))
    x, y = np.linspace(0.0, 1.0, 5), np.arange(3.0)
    first = f(x, y, scale=2.0)  # host arrays
    placed = jax.device_put(x, jax.devices()[0]), jax.device_put(y, jax.devices()[0])
    assert all(a.committed for a in placed)
    with _compiles("call", "_body") as compiles:  # the kept program's caller, or the function's own jit
        second = f(*placed, scale=2.0)
    assert compiles == []
    np.testing.assert_array_equal(second[1], first[1])  # one compiled program computes both


def test_without_a_cache_folder_a_default_left_out_and_a_weak_float_run_one_program(monkeypatch):
    """With no program kept (``--no-compile-cache``, a library run) the call goes to jit with its arguments
    bound, defaults applied, and weakly typed float64s made strong: ``f(x, y)`` and ``f(x, y, 2.0)``, a Python
    float and a float64 array, compile one program (jit alone traces each form anew)."""
    import jax
    import jax.numpy as jnp

    monkeypatch.setattr(runtime, "program_cache_dir", lambda: None)
    def scaled(x, y, scale=2.0):
        return x * scale + y

    f = runtime.kept_jit(scaled)
    x, y = np.linspace(0.0, 1.0, 5), np.arange(5.0)
    first = f(x, y)
    with _compiles("scaled") as compiles:
        outs = [f(x, y, 2.0), f(x, y, scale=jnp.asarray(2.0)), f(x, y, np.float64(2.0))]
    assert compiles == []
    for out in outs:
        np.testing.assert_array_equal(out, first)  # one compiled program computes them all
