"""``diffsusp montecarlo``: a Monte-Carlo road study, resumable, on every device (and host) there is."""

from __future__ import annotations

import os

from ..errors import EXIT_DIVERGED, EXIT_OK, ConfigError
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

several hosts: one process per host, same command with --distributed and a shared DIR (see docs/montecarlo.md)

examples:
  diffsusp montecarlo --set montecarlo.n_roads=200 --set 'montecarlo.speeds_kmh=[5, 10, 15]' --out runs/mc
  diffsusp montecarlo --config study.toml --out runs/mc --resume

{exit_codes}"""


def _epilog() -> str:
    from .. import schema
    from ..montecarlo import SECTION

    return _EPILOG.format(keys=schema.help_text((SECTION,)), exit_codes=EXIT_CODES)


def register(sub):
    """Add ``diffsusp montecarlo [--config FILE] [--out DIR] [--resume] [--max-chunks N] [--set ...]``."""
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
    p.set_defaults(func=run)


def run(args) -> int:
    if args.max_chunks is not None and args.max_chunks < 1:
        raise ConfigError("--max-chunks", args.max_chunks, "an integer >= 1")
    check_out(args.out)
    loading(args, "[1/2]")
    if args.distributed:
        import jax

        jax.distributed.initialize()
    from .. import montecarlo
    from ..simulate import SimulationError

    study = montecarlo.load(args.config, args.set, log=stage, yes=args.yes)  # refuses a long run before the pilot
    mc = study.mc
    stage(f"      {study.n_cases} case(s): {len(mc['designs'])} design(s) x classes {' '.join(mc['classes'])} x "
          f"speeds {' '.join(f'{v:g}' for v in mc['speeds_kmh'])} km/h; {study.n_roads} roads per case")
    stage("[2/2] simulating (the first chunk includes compilation) ...")
    try:
        montecarlo.run(study, args.out, resume=args.resume, max_chunks=args.max_chunks, log=stage)
    except SimulationError as e:
        return fail(str(e), EXIT_DIVERGED)
    return EXIT_OK
