"""``diffsusp config``: the resolved configuration as TOML, or every section's keys as Markdown."""

from __future__ import annotations

import argparse
import sys

from ..errors import EXIT_OK
from . import EXIT_CODES, common


def register(sub):
    p = sub.add_parser("config", help="print the resolved configuration as TOML (units in comments)",
                       description="Print the fully resolved configuration (the default vehicle, or "
                       "--config/--set applied to it) as TOML with units, to start a config file from: "
                       "diffsusp config > my.toml", epilog=EXIT_CODES,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--markdown", action="store_true",
                   help="print every section's keys (the core and the studies') as Markdown tables "
                        "(docs/config.md) instead")
    p.set_defaults(func=run)


def all_sections() -> tuple:
    """The study sections, in command order, after importing their modules (which declare them)."""
    from ..setup import schema
    from ..studies.calibration import section as _calibrate  # noqa: F401  (each declares its section)
    from ..studies.design import section as _design  # noqa: F401
    from ..studies.montecarlo import section as _montecarlo  # noqa: F401
    from . import COMMANDS

    # In command order, whatever order their modules were imported in.
    found = [s for s in schema.REGISTRY.values() if s.command is not None]
    return tuple(sorted(found, key=lambda s: COMMANDS.index(s.command)))


def run(args) -> int:
    from ..setup import config

    cfg = config.load_config(args.config, args.set)  # a bad --set is an error here too
    if args.markdown:
        sys.stdout.write(config.schema_markdown(all_sections()))
        return EXIT_OK
    sys.stdout.write(config.to_toml(cfg))
    return EXIT_OK
