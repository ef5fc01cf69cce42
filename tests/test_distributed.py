"""Tests of ``diffsusp montecarlo --distributed``: two processes on this machine, one CPU device each, meeting at
a coordinator on 127.0.0.1, against the same study run in one process with two CPU devices (each device
simulates one road per call in both).

- Both processes are killed (SIGKILL) once the first chunk file is written, then started again with
  --resume: the chunk files written before the kill are kept byte for byte and reused, and the two-process
  run ends with the stats.json and roads.npz of the one-process run, every chunk's arrays equal to those of
  the one-process run's chunk.
- Bad --coordinator, --num-processes and --process-id values (or environment variables), those options
  without --distributed, and --distributed with no setting outside a cluster are refused in one line with
  exit code 2 before anything runs.

Two two-process starts, not three: on the CPU only process 0 loads programs from the compilation cache (JAX
writes it from process 0 alone, and the other processes' programs get other keys), so every start of
process 1 compiles the model afresh, and an uninterrupted two-process run would add half the file's time.
The one-process run starts once the killed run is over and runs beside the resumed one.
"""

import io
import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from diffsusp import cli

STUDY = """\
[solver]
duration_s = 8.0
dt_s = 0.002
metrics_from_s = 0.5
method = "rk4"

[impact]
time_s = 1.0

[montecarlo]
n_roads = 32
chunk_size = 2
seed = 11
classes = ["B"]
speeds_kmh = [10.0]
metrics = ["peak_pressure_bar", "impact_pressure_bar", "height_change_mm"]
criteria = ["impact_pressure_bar > 10"]
figures = false
"""
N_CHUNKS = 16  # n_roads / chunk_size: one road per device per call; 15 calls of 8 s roads to kill in
TIMEOUT_S = 300  # a run that takes longer hangs (a coordinator that never sees its peer waits 300 s)
_DROPPED = ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES", "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def _env() -> dict:
    """The environment of every process: on the CPU, no device count, no cluster and no proxy of the caller's
    (JAX warns that a proxy variable can hang jax.distributed.initialize)."""
    env = {k: v for k, v in os.environ.items()
           if k not in _DROPPED and not k.startswith("SLURM_") and not k.lower().endswith("_proxy")}
    env.update(JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Run:
    """The processes of one ``diffsusp montecarlo`` start into ``root/out``, process i's output in
    ``root/<name>.<i>.stdout`` and ``.stderr``."""

    def __init__(self, root, name: str, out: str, n_processes: int, *extra: str):
        self.name, self.out = name, root / out
        base = [sys.executable, "-m", "diffsusp", "montecarlo", "--config", str(root / "study.toml"),
                "--out", str(self.out), *extra]
        if n_processes == 1:
            commands = [base + ["--cpu-devices", "2"]]
        else:
            where = f"127.0.0.1:{_free_port()}"
            commands = [base + ["--cpu-devices", "1", "--distributed", "--coordinator", where, "--num-processes",
                                str(n_processes), "--process-id", str(i)] for i in range(n_processes)]
        self.logs = [(root / f"{name}.{i}.stdout", root / f"{name}.{i}.stderr") for i in range(len(commands))]
        self.procs = []
        for command, (stdout, stderr) in zip(commands, self.logs):
            with open(stdout, "w") as o, open(stderr, "w") as e:
                self.procs.append(subprocess.Popen(command, cwd=root, env=_env(), stdout=o, stderr=e))
        self.t0 = time.perf_counter()

    def output(self) -> str:
        return "\n".join(f"--- process {i} (exit {p.returncode}) stderr:\n{err.read_text()[-3000:]}"
                         for i, (p, (_, err)) in enumerate(zip(self.procs, self.logs)))

    def kill(self):
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait()

    def wait(self, timeout: float = TIMEOUT_S) -> list:
        """The exit codes; every process killed and the test failed with their stderr past ``timeout``."""
        try:
            for p in self.procs:
                p.wait(timeout=max(1.0, timeout - (time.perf_counter() - self.t0)))
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"{self.name}: no end after {timeout:g} s\n{self.output()}")
        return [p.returncode for p in self.procs]

    def check(self):
        codes = self.wait()
        assert codes == [0] * len(self.procs), f"{self.name}: exit codes {codes}\n{self.output()}"
        return self.out


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    folder = tmp_path_factory.mktemp("distributed")
    (folder / "study.toml").write_text(STUDY)
    return folder


@pytest.fixture(scope="module")
def killed(root):
    """The two-process run, both processes killed once its first chunk file is written: (run, {name: bytes} of
    the chunk files it left)."""
    run = Run(root, "killed", "two", 2)
    chunks = run.out / "chunks"
    while not (chunks.is_dir() and any(chunks.glob("*.npz"))):
        if any(p.poll() is not None for p in run.procs):
            run.kill()
            pytest.fail(f"a process ended before the first chunk\n{run.output()}")
        if time.perf_counter() - run.t0 > TIMEOUT_S:
            run.kill()
            pytest.fail(f"no chunk after {TIMEOUT_S} s\n{run.output()}")
        time.sleep(0.005)
    for p in run.procs:
        os.kill(p.pid, signal.SIGKILL)
    run.wait()
    return run, _chunks(run.out)


@pytest.fixture(scope="module")
def reference(root):
    """The one-process run (two CPU devices); ``.check()`` waits for it. The resumed run asks for it once the
    killed run is over, so that it runs beside the resumed one, whose process 0 mostly waits for process 1
    to compile."""
    run = Run(root, "one", "one", 1)
    yield run
    run.kill()


@pytest.fixture(scope="module")
def unset(root):
    """A process started with --distributed and no setting, outside any cluster (beside the resumed run)."""
    run = Run(root, "unset", "never", 1, "--distributed")
    yield run
    run.kill()


@pytest.fixture(scope="module")
def resumed(root, killed, reference, unset):
    """The killed run continued with --resume, finished."""
    run = Run(root, "resumed", "two", 2, "--resume")
    run.check()
    return run


def _stats(out) -> dict:
    return json.loads((out / "stats.json").read_text())


def _chunks(out) -> dict:
    return {p.name: p.read_bytes() for p in sorted((out / "chunks").glob("*.npz"))}


def _arrays(data: bytes) -> dict:
    with np.load(io.BytesIO(data)) as z:
        return {k: z[k] for k in z.files}  # the header too: item range and hashes


@pytest.mark.slow  # two processes, 40 s: resuming a killed study is in the fast suite through test_paper and test_design; `make test-all` runs it
def test_kill_of_both_processes_loses_no_chunk(killed, resumed):
    run, before = killed
    out = resumed.out
    codes = [p.returncode for p in run.procs]
    assert codes == [-signal.SIGKILL] * 2, f"the run ended before the kill: exit codes {codes}\n{run.output()}"
    assert 1 <= len(before) < N_CHUNKS, sorted(before)
    after = _chunks(out)
    assert len(after) == N_CHUNKS
    assert {name: after[name] for name in before} == before  # kept byte for byte, not computed again
    info = json.loads((out / "run.json").read_text())
    assert (info["chunks_reused"], info["chunks_computed"]) == (len(before), N_CHUNKS - len(before)), info
    assert not [p.name for p in (out / "chunks").iterdir() if p.name.startswith(".")]  # no temporary file


@pytest.mark.slow  # the same two-process run as the test above; `make test-all` runs it
def test_two_processes_give_the_results_of_one(reference, resumed):
    one, two = reference.check(), resumed.out
    info = json.loads((two / "run.json").read_text())
    assert (info["process_count"], info["device_count"]) == (2, 2), info
    assert json.loads((one / "run.json").read_text())["process_count"] == 1
    stats = _stats(one)
    assert [c["n_roads"] - c["n_diverged"] for c in stats["cases"]] == [32]  # every road gave numbers
    assert _stats(two) == stats
    with np.load(two / "roads.npz") as a, np.load(one / "roads.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for name in a.files:
            assert np.array_equal(a[name], b[name]), name
    ours, theirs = _chunks(two), _chunks(one)
    assert sorted(ours) == sorted(theirs)
    for name in ours:  # the chunks of the killed session and of the resumed one
        a, b = _arrays(ours[name]), _arrays(theirs[name])
        assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a), name
    logs = [stdout.read_text() for stdout, _ in resumed.logs]
    assert "writing" in logs[0] and "writing" not in logs[1]  # process 0 alone writes the outputs


BAD = {
    "count not an integer": (["--num-processes", "two"], "--num-processes", "an integer >= 1"),
    "count zero": (["--num-processes", "0"], "--num-processes", "an integer >= 1"),
    "id negative": (["--process-id", "-1"], "--process-id", "an integer >= 0"),
    "id not below the count": (["--num-processes", "2", "--process-id", "2"], "--process-id", "0..1"),
    "address without port": (["--coordinator", "host0"], "--coordinator", "HOST:PORT"),
    "port out of range": (["--coordinator", "host0:70000"], "--coordinator", "HOST:PORT"),
}


@pytest.fixture
def no_cluster(monkeypatch):
    """No JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES nor JAX_PROCESS_ID of the caller."""
    for name in _DROPPED[2:]:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_process_settings_are_one_line_and_exit_2(case, tmp_path, capsys, no_cluster):
    options, key, allowed = BAD[case]
    out = tmp_path / "never"
    assert cli.main(["montecarlo", "--out", str(out), "--distributed", *options]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {key} = ") and allowed in err[0], err
    assert not out.exists()


def test_bad_environment_variable_is_named(tmp_path, capsys, no_cluster):
    no_cluster.setenv("JAX_NUM_PROCESSES", "2")
    no_cluster.setenv("JAX_PROCESS_ID", "5")
    assert cli.main(["montecarlo", "--out", str(tmp_path / "never"), "--distributed"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: JAX_PROCESS_ID = 5: a process id in 0..1 (JAX_NUM_PROCESSES = 2") and "\n" not in err


@pytest.mark.parametrize("option, value", [("--coordinator", "127.0.0.1:1234"), ("--num-processes", "2"),
                                           ("--process-id", "0")])
def test_process_settings_need_distributed(option, value, tmp_path, capsys, no_cluster):
    assert cli.main(["montecarlo", "--out", str(tmp_path / "never"), option, value]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {option} = ") and "--distributed" in err and "\n" not in err


def test_distributed_without_settings_is_refused(unset):
    assert unset.wait() == [2], unset.output()
    err = unset.logs[0][1].read_text().strip()
    assert err.startswith("error: --distributed: ") and "--coordinator HOST:PORT" in err and "\n" not in err, err
    assert not unset.out.exists()


@pytest.mark.parametrize("option", ["--connect-timeout", "--barrier-timeout"])
@pytest.mark.parametrize("value", ["0", "-5", "nan", "inf", "soon"])
def test_bad_timeouts_are_one_line_and_exit_2(option, value, tmp_path, capsys, no_cluster):
    out = tmp_path / "never"
    assert cli.main(["montecarlo", "--out", str(out), "--distributed", option, value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and option in err[0] and "seconds > 0" in err[0], err
    assert not out.exists()


def test_a_coordinator_that_never_answers_is_given_up_in_one_line(tmp_path):
    """Process 1 of 2 whose coordinator's port accepts connections and never speaks (no process 0 behind it):
    after --connect-timeout, one line naming the option and the address, exit 2, no output folder."""
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        where = f"127.0.0.1:{silent.getsockname()[1]}"
        (tmp_path / "study.toml").write_text(STUDY)
        run = Run(tmp_path, "silent", "out", 1, "--distributed", "--coordinator", where, "--num-processes", "2",
                  "--process-id", "1", "--connect-timeout", "3")
        codes = run.wait(timeout=90)
    err = [line for line in run.logs[0][1].read_text().splitlines() if line.strip()]
    assert codes == [2], run.output()
    assert len(err) == 1 and err[0].startswith("error: --connect-timeout = 3") and where in err[0], err
    assert "joining" in run.logs[0][0].read_text()
    assert not (tmp_path / "out").exists()


def test_a_barrier_the_other_hosts_miss_is_one_line(tmp_path, capsys, monkeypatch):
    """A process whose peers do not reach a chunk's collective within --barrier-timeout: the barrier raises
    ``batch.HostsTimeout`` (the coordination client's own deadline, here faked), and the command says so in
    one line naming the option, exit 2."""
    from jax._src import distributed

    from diffsusp.io import batch

    class Client:
        def wait_at_barrier(self, name, timeout_ms):
            raise RuntimeError(f"DEADLINE_EXCEEDED: barrier {name} timed out after {timeout_ms} ms")

    monkeypatch.setattr(batch.jax, "process_count", lambda: 2)
    monkeypatch.setattr(distributed.global_state, "client", Client(), raising=False)
    batch.set_barrier_timeout(2.5)
    try:
        with pytest.raises(batch.HostsTimeout, match="within 2.5 s"):
            batch.wait_for_hosts("the end of a chunk")
    finally:
        batch.set_barrier_timeout(batch.BARRIER_TIMEOUT_S)
    monkeypatch.undo()

    from diffsusp.studies.montecarlo import study as montecarlo

    def stalls(*args, **kwargs):
        raise batch.HostsTimeout("not every process reached the end of a chunk within 7 s")

    monkeypatch.setattr(montecarlo, "run", stalls)
    rc = cli.main(["montecarlo", "--out", str(tmp_path / "mc"), "--barrier-timeout", "7", *MC_TINY])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: --barrier-timeout = 7") and "--resume" in err[0]


MC_TINY = ["--set", "montecarlo.n_roads=2", "--set", "montecarlo.chunk_size=2", "--set", "solver.duration_s=1",
           "--set", "solver.metrics_from_s=0.5", "--set", "impact.time_s=0.5", "--set", "solver.dt_s=0.002",
           "--set", "solver.method=rk4", "--set", "montecarlo.figures=false"]
