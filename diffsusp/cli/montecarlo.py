"""``diffsusp montecarlo``: a Monte-Carlo road study, resumable, on every device (and host) there is."""

from __future__ import annotations

import argparse
import math
import os
import re
import sys

from ..errors import EXIT_DIVERGED, EXIT_INPUT, EXIT_OK, NO_VALUE, ConfigError
from ..io import batch as B
from . import EXIT_CODES, add_command, check_out, fail, loading, stage

_EPILOG = """\
keys (all optional; with units and ranges: docs/config.md):
{keys}

A design is a table of config overrides, e.g. in the config file:
  [[montecarlo.designs]]
  name = "accumulator off"
  "accumulator.connected" = false
  [[montecarlo.designs]]
  name = "0.75 L / 30 bar"
  "accumulator.volume_L" = 0.75

or on the command line:
  --set 'montecarlo.designs=[{{name="off", "accumulator.connected"=false}}, {{name="on"}}]'

Road r of every case uses the key fold_in(PRNGKey(montecarlo.seed), r): the same numbers whatever the chunk
size, the device count or the number of hosts. Each finished chunk is written to DIR/chunks/ atomically;
--resume continues a killed run (chunks are checked: a corrupt or foreign file stops the run, exit 2).

outputs (in --out DIR): roads.csv, roads.npz (per road, per corner), stats.json (mean, std, percentiles
5/50/95/99, exceedance probability with 95% Wilson interval and roads needed, per case), run.json,
hist_<metric>.png, exceedance.png, speed.png, speed_exceedance.png

several hosts: one process per host, the same command with --distributed and a shared DIR; --coordinator,
--num-processes and --process-id (or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID) say who is
who, and under SLURM they are found (see docs/montecarlo.md):
  diffsusp montecarlo --distributed --coordinator host0:1234 --num-processes 2 --process-id 0 --out /shared/mc

examples:
  diffsusp montecarlo --set montecarlo.n_roads=200 --set 'montecarlo.speeds_kmh=[5, 10, 15]' --out runs/mc
  diffsusp montecarlo --config study.toml --out runs/mc --resume

{exit_codes}"""


CONNECT_TIMEOUT_S = 60.0  # for every process to join the coordinator: processes are started together

# option, environment variable, metavar, what it is: the three settings of jax.distributed.initialize()
_PROCESS_OPTIONS = (
    ("--coordinator", "JAX_COORDINATOR_ADDRESS", "HOST:PORT", "address of process 0, where the processes meet"),
    ("--num-processes", "JAX_NUM_PROCESSES", "N", "number of processes, one per host"),
    ("--process-id", "JAX_PROCESS_ID", "I", "this process's id, 0 .. N-1 (process 0 writes the files)"),
)
_ADDRESS = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[^\s:\[\]]+):([0-9]{1,5})$")


def _epilog() -> str:
    from ..setup import schema
    from ..studies.montecarlo.section import SECTION

    return _EPILOG.format(keys=schema.help_text((SECTION,)), exit_codes=EXIT_CODES)


def register(sub):
    """Add ``diffsusp montecarlo [--config FILE] [--out DIR] [--resume] [--max-chunks N] [--set ...]
    [--distributed [--coordinator HOST:PORT] [--num-processes N] [--process-id I]]``."""
    p = add_command(
        sub, "montecarlo", help="Monte-Carlo road study: statistics over many random roads per design, class and speed",
        description="Run the configured vehicle over many random ISO 8608 roads for every design x road class x "
                    "speed of the [montecarlo] section, in chunks of vmapped simulations sharded over all devices, "
                    "and write per-road metrics, statistics and figures.",
        epilog=_epilog(), out=os.path.join("results", "montecarlo"),
        out_note="its chunks/ subfolder holds the finished chunks")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in DIR: reuse its checked chunk files, compute the rest")
    p.add_argument("--max-chunks", type=int, metavar="N", default=None,
                   help="compute at most N chunks in this session, then stop (continue later with --resume)")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (one process per host; see docs/montecarlo.md)")
    for option, env, metavar, what in _PROCESS_OPTIONS:
        p.add_argument(option, metavar=metavar, default=None,
                       help=f"with --distributed: {what}; default: ${env} where set, else what JAX's cluster "
                            "detection finds (e.g. SLURM's variables)")
    p.add_argument("--connect-timeout", metavar="S", type=_seconds, default=CONNECT_TIMEOUT_S,
                   help=f"with --distributed: seconds to wait for every process to join the coordinator before "
                        f"giving up in one line (default {CONNECT_TIMEOUT_S:g})")
    p.add_argument("--barrier-timeout", metavar="S", type=_seconds, default=B.BARRIER_TIMEOUT_S,
                   help=f"with --distributed: seconds to wait at a chunk for the other processes, which may still "
                        f"be computing theirs, before giving up in one line (default {B.BARRIER_TIMEOUT_S:g}; "
                        "finished chunks are kept for --resume)")
    p.set_defaults(func=run)


def _seconds(text: str) -> float:
    """A timeout in seconds: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"a number of seconds > 0, not {text!r}")
    return value


def _dest(option: str) -> str:
    return option.lstrip("-").replace("-", "_")


def process_settings(args, environ=None) -> dict:
    """The arguments of ``jax.distributed.initialize()``: ``coordinator_address`` (str), ``num_processes`` and
    ``process_id`` (int), each from its option, else its environment variable, else None (JAX's cluster
    detection fills it: SLURM, Open MPI, Cloud TPU). ConfigError, naming the option or the variable, for a
    malformed value, an id not below the count, or an option given without --distributed."""
    environ = os.environ if environ is None else environ
    if not args.distributed:
        for option, *_ in _PROCESS_OPTIONS:
            if getattr(args, _dest(option)) is not None:
                raise ConfigError(option, getattr(args, _dest(option)), "an option of --distributed: add "
                                  "--distributed, or leave it out for a run in this process alone")
        return {}
    given = {}  # dest -> (the option or variable it came from, its text)
    for option, env, _, _ in _PROCESS_OPTIONS:
        text = getattr(args, _dest(option))
        if text is None and environ.get(env, "").strip():
            given[_dest(option)] = (env, environ[env])
        elif text is not None:
            given[_dest(option)] = (option, text)
    out = {"coordinator_address": None, "num_processes": None, "process_id": None}
    if "coordinator" in given:
        key, text = given["coordinator"]
        m = _ADDRESS.match(text.strip())
        if not m or not 1 <= int(m.group(2)) <= 65535:
            raise ConfigError(key, text, "HOST:PORT, the address of process 0 and a free port in 1..65535 on it "
                                         "(e.g. host0:1234)")
        out["coordinator_address"] = text.strip()
    for dest, low in (("num_processes", 1), ("process_id", 0)):
        if dest in given:
            key, text = given[dest]
            if not re.fullmatch(r"[0-9]+", text.strip()) or int(text) < low:
                raise ConfigError(key, text, f"an integer >= {low}")
            out[dest] = int(text)
    n, i = out["num_processes"], out["process_id"]
    if n is not None and i is not None and i >= n:
        raise ConfigError(given["process_id"][0], i, f"a process id in 0..{n - 1} ({given['num_processes'][0]} "
                                                     f"= {n} processes)")
    return out


def initialize(settings: dict, timeout_s: float = CONNECT_TIMEOUT_S):
    """``jax.distributed.initialize(**settings)``, before JAX starts its backends (the first computation); a
    setting that neither the options, the environment nor a cluster supplies is refused in one line, and so is
    a coordinator that does not gather every process within ``timeout_s`` (``--connect-timeout``). JAX's own
    deadline ends the process with a C++ check failure that Python cannot catch, so a timer of ours, shorter
    than JAX's, says it in one line and exits with code 2 (nothing has been written yet)."""
    import threading

    import jax

    where = settings.get("coordinator_address") or "the coordinator"
    message = (f"--connect-timeout = {timeout_s:g}: enough time for every process to join {where}: they had not "
               f"within it; check the address and the port, and that all {settings.get('num_processes') or 'the'} "
               "processes are started")

    def give_up():
        fail(message, EXIT_INPUT)
        sys.stderr.flush()
        os._exit(EXIT_INPUT)

    timer = threading.Timer(timeout_s, give_up)
    timer.daemon = True
    timer.start()
    try:
        jax.distributed.initialize(**settings, initialization_timeout=math.ceil(timeout_s) + 30)
    except ValueError as e:  # JAX's "coordinator_address should be defined." and its kin
        raise ConfigError("--distributed", NO_VALUE, f"{' '.join(str(e).split())} Pass --coordinator HOST:PORT, "
                          "--num-processes N and --process-id I (or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
                          "JAX_PROCESS_ID), or start the processes under a cluster launcher such as SLURM's "
                          "srun") from None
    except Exception as e:  # a runtime error JAX raises rather than aborting on
        raise ConfigError("--connect-timeout", timeout_s, f"{message.split(': ', 1)[1]} ({_first_line(e)})") from None
    finally:
        timer.cancel()


def _first_line(e: Exception) -> str:
    text = " ".join(str(e).split())
    return (text[:160] + "...") if len(text) > 160 else text or type(e).__name__


def run(args) -> int:
    if args.max_chunks is not None and args.max_chunks < 1:
        raise ConfigError("--max-chunks", args.max_chunks, "an integer >= 1")
    settings = process_settings(args)
    check_out(args.out)
    loading(args, "[1/2]")
    if args.distributed:
        n, i = settings.get("num_processes"), settings.get("process_id")
        stage(f"      joining {settings.get('coordinator_address') or 'the cluster'}"
              + (f" as process {i} of {n}" if n is not None and i is not None else "")
              + f" (waits up to {args.connect_timeout:g} s: --connect-timeout)")
        initialize(settings, args.connect_timeout)
        B.set_barrier_timeout(args.barrier_timeout)
    from ..core.simulate import SimulationError
    from ..studies.montecarlo import study as montecarlo

    study = montecarlo.load(args.config, args.set, log=stage, yes=args.yes)  # refuses a long run before the pilot
    mc = study.mc
    stage(f"      {study.n_cases} case(s): {len(mc['designs'])} design(s) x classes {' '.join(mc['classes'])} x "
          f"speeds {' '.join(f'{v:g}' for v in mc['speeds_kmh'])} km/h; {study.n_roads} roads per case")
    stage("[2/2] simulating (the first chunk includes compilation) ...")
    try:
        montecarlo.run(study, args.out, resume=args.resume, max_chunks=args.max_chunks, log=stage)
    except SimulationError as e:
        return fail(str(e), EXIT_DIVERGED)
    except B.HostsTimeout as e:
        raise ConfigError("--barrier-timeout", args.barrier_timeout, f"enough time for the other processes: {e}; "
                          "the finished chunks are kept, continue with --resume") from None
    return EXIT_OK
