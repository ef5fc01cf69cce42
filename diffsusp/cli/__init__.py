"""The command line: ``diffsusp COMMAND``, a module a command (argparse, progress and printing only).

Each command module has ``register(subparsers)``, which adds its parser (:func:`add_command` for the shared
options) and sets ``func`` (args -> exit code; raises ConfigError for bad input). :func:`main` parses, applies the process
settings (:func:`diffsusp.configure`: float64, the XLA:CPU options, a CPU device per core unless
``--cpu-devices``) before JAX starts, runs the command and
turns errors into one ``error: ...`` line and an exit code: 0 ok, 2 bad input (config, override, road profile,
output folder; nothing written), 3 a simulation diverged. Everything is loaded and validated before the output
folder is created, and each run writes its files all or none (:class:`diffsusp.io.files.Outputs`).
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys
import warnings

from ..errors import EXIT_INPUT, EXIT_OK, ConfigError
from ..setup.budget import LONG_RUN_S

LONG_RUN_H = LONG_RUN_S / 3600

COMMANDS = ("simulate", "config", "paper", "optimize", "montecarlo", "calibrate", "modes")

DESCRIPTION = """\
diffsusp: differentiable simulator of the hydraulic suspension of heavy transport vehicles
(rigid platform on four balance-arm suspensions, hydraulic cylinders in linked groups, diaphragm gas
accumulators behind lines and orifices, ISO 8608 road).

Units: config keys and outputs are in engineering units named in each key (bar, L, mm, km/h, deg, s);
the model works in SI. Pressures are gauge. Corners: 1 FL, 2 FR, 3 RL, 4 RR.
The config keys of every section: docs/config.md, or `diffsusp config`."""

EXIT_CODES = f"""\
exit codes:
  0  ok
  2  bad input: unknown/mistyped/out-of-range config key, bad --set, unreadable config or road profile,
     time step beyond the stability limit, a design unstable at rest, a request too large for this
     machine's memory or (without --yes) estimated over {LONG_RUN_H:g} h (one line "error: section.key = value: what
     is allowed"); nothing is written
  3  the simulation diverged (one line "error: ..." saying when, which state, the cause: the linkage's
     geometric limit, a pressure limit or the time step, and what to change), or a Monte-Carlo study
     in which no road gave a result"""


class Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (exit 2), like every other input error."""

    def error(self, message):
        self.exit(EXIT_INPUT, f"error: {message} (see '{self.prog} --help')\n")


def device_count(text: str) -> int:
    """``--cpu-devices``: an integer >= 1."""
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"an integer >= 1, not {text!r}")
    return n


def common(p):
    """The options every command shares: --config, --set, --cpu-devices and --no-compile-cache."""
    p.add_argument("--config", "-c", metavar="FILE",
                   help="TOML config file (engineering units; every key optional). Default: the default "
                        "vehicle (ISO 8608 class B at 10 km/h, 20 s, 1e4 N impact at 10 s)")
    p.add_argument("--set", "-s", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   help='override one key, as a TOML value (a bare word is a string): '
                        '--set accumulator.volume_L=1.0 --set road.class=C. Repeatable; wins over --config')
    p.add_argument("--cpu-devices", metavar="N", type=device_count, default=None,
                   help="CPU devices a batch is sharded over (default: one per core, on the CPU only; 1 turns it "
                        "off; a count in XLA_FLAGS wins over the default; always 1 for the linear analysis, modes "
                        "and --estimate linear|both, whose LAPACK calls stall on several)")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="compile every program afresh instead of loading it from the compilation cache (default: "
                        "on, in $XDG_CACHE_HOME/diffsusp/jax or ~/.cache/diffsusp/jax; the environment variable "
                        "DIFFSUSP_COMPILATION_CACHE names another folder, or turns it off with 0)")


def add_command(sub, name: str, help: str, description: str, epilog: str, out: str,
                out_note: str = "files of the same names are replaced") -> argparse.ArgumentParser:
    """A command that reads a config and writes into a folder: --config, --set and --out (default ``out``)."""
    p = sub.add_parser(name, help=help, description=description, epilog=epilog,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--out", "-o", metavar="DIR", default=out,
                   help=f"output folder, checked before anything runs (default: {out}); {out_note}")
    p.add_argument("--yes", "-y", action="store_true",
                   help=f"run a request estimated to compute longer than {LONG_RUN_H:g} h (refused without it; one "
                        "that cannot fit in memory is refused always)")
    return p


def within_budget(args, cfg: dict, values=None, **size):
    """Refuse, before anything is compiled, a request that cannot fit in memory or (without --yes) would
    compute longer than ``budget.LONG_RUN_S``; ``size``: the arguments of :func:`diffsusp.setup.budget.size`,
    ``values``: those of command-line options it may name."""
    from ..setup import budget

    budget.check(cfg, budget.size(cfg, **size), yes=args.yes, values=values)


def loading(args, step: str = "[1/3]"):
    """The first progress line of a command: which config and how many overrides."""
    extra = f" + {len(args.set)} override(s)" if args.set else ""
    stage(f"{step} loading {args.config or 'defaults'}{extra}")


def prefetch(*modules: str) -> None:
    """Import ``modules`` (the figures' matplotlib, half a second) on a thread while the command computes: the
    simulation's programs run outside Python's lock. A module that fails to import fails again, and says
    so, where the command imports it."""
    import threading

    def load():
        for name in modules:
            try:
                importlib.import_module(name)
            except Exception:  # noqa: BLE001 - reported by the command's own import
                return

    threading.Thread(target=load, name="prefetch", daemon=True).start()


def parser() -> argparse.ArgumentParser:
    from .. import __version__

    top = Parser(prog="diffsusp", description=DESCRIPTION, epilog=EXIT_CODES,
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    top.add_argument("--version", action="version", version=f"diffsusp {__version__}")
    sub = top.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return top


def main(argv=None) -> int:
    """Entry point of ``diffsusp``; returns the exit code (0 ok, 2 bad input, 3 diverged)."""
    p = parser()
    try:
        args = p.parse_args(argv)
    except SystemExit as e:  # --help, --version, usage errors
        return int(e.code or 0) if not isinstance(e.code, str) else EXIT_INPUT
    if args.command is None:
        p.print_help()
        return EXIT_OK
    from ..runtime import configure, default_cpu_devices, enable_compilation_cache

    # Parsed before configure: XLA reads its device count only when JAX starts.
    configure(cpu_devices=default_cpu_devices() if args.cpu_devices is None else args.cpu_devices)
    if not getattr(args, "no_compile_cache", True):
        enable_compilation_cache(warn=lambda text: print(f"warning: {text}", file=sys.stderr))
    _CACHE_TROUBLE.clear()
    shown, warnings.showwarning = warnings.showwarning, _one_line_warning
    try:
        return args.func(args)
    except ConfigError as e:
        return fail(str(e), EXIT_INPUT)
    except OSError as e:
        where = f" {e.filename}" if e.filename else ""
        return fail(f"cannot access{where}: {e.strerror or e}", EXIT_INPUT)
    except MemoryError:  # the budget's estimate is an upper bound for what it counts; this is the rest
        return fail("out of memory: the request does not fit in this machine's memory; shorten "
                    "solver.duration_s, raise solver.dt_s or use fewer roads", EXIT_INPUT)
    except KeyboardInterrupt:
        return fail("interrupted (finished chunks are kept: continue with --resume where the command has it)", 130)
    except Exception as e:
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        return fail("out of memory in the compiled program: shorten solver.duration_s, raise solver.dt_s or use "
                    "fewer roads per chunk", EXIT_INPUT)
    finally:
        warnings.showwarning = shown


def entry() -> None:
    """The ``diffsusp`` command (and ``python -m diffsusp``): :func:`main`, then exit with its code. A command
    that has finished (every file written and closed, no thread of its own left) runs the exit handlers and
    leaves without the interpreter's teardown of JAX's and XLA's objects: about 0.4 s of a 4 s call that
    changes nothing on disk (docs/performance.md). Anywhere that is not so, Python exits as usual."""
    import atexit
    import threading

    code = main()
    own = [t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon]
    if own or not hasattr(atexit, "_run_exitfuncs"):
        sys.exit(code)
    atexit._run_exitfuncs()  # JAX's (a distributed run's shutdown among them), logging's flush
    try:  # after the handlers, which may print too
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed or broken pipe: Python's own exit reports it
        sys.exit(code)
    os._exit(code)


_CACHE_TROUBLE = set()  # "reading" / "writing": JAX's per-program cache warnings already said once


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    """Python warnings (matplotlib's, JAX's) as one ``warning: ...`` line, like diffsusp's own; JAX's warning
    for each program the compilation cache cannot read or write (a corrupt entry, a full disk) once a run."""
    text = " ".join(str(message).split())
    trouble = re.match(r"Error (reading|writing) persistent compilation cache entry for '[^']*': (.*)", text)
    if trouble:
        if trouble.group(1) in _CACHE_TROUBLE:
            return
        _CACHE_TROUBLE.add(trouble.group(1))
        text = (f"the compilation cache cannot be {'read' if trouble.group(1) == 'reading' else 'written'} "
                f"({trouble.group(2)[:200]}); the programs concerned are compiled afresh (said once; "
                "--no-compile-cache turns the cache off)")
    print(f"warning: {text}", file=sys.stderr)


def fail(message: str, code: int) -> int:
    """Print one ``error: ...`` line on stderr and return the exit code."""
    print("error: " + " ".join(str(message).split()), file=sys.stderr)
    return code


def stage(text: str):
    """A progress line on stdout, flushed."""
    print(text, flush=True)


def check_out(out: str, names=()):
    """Refuse an --out that cannot become a folder, or whose output ``names`` are held by folders, before
    anything runs; the test writes a probe folder where the output folder would go and removes it."""
    import tempfile

    from ..io.files import blocked

    if not out.strip():
        raise ConfigError("--out", out, "a folder name (an empty string names no folder)")
    path = os.path.abspath(out)
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError("--out", out, "a folder (this path is an existing file)")
    parent = path
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ConfigError("--out", out, f"a folder that can be created ({parent} is a file)")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".diffsusp-probe-", dir=parent))
    except OSError as e:
        raise ConfigError("--out", out, f"a folder that can be created or written ({parent}: "
                                        f"{e.strerror or type(e).__name__})") from None
    blocked(path, names)
