"""The paper's study (Figs. 11, 12, 16, 17): volume and precharge sweeps, accumulator off and on.

A thin front end of ``diffsusp paper`` (the study is ``diffsusp/paper.py``, its figures
``diffsusp/paper_plots.py``, its options ``diffsusp/cli/paper.py``): the same options, the same outputs
(``sweeps.csv``, ``traces.csv``, ``summary.json`` and the figures under ``--out``, default results/paper/), the
same exit codes. ``docs/validation.md`` compares its numbers with the paper's.

    python studies/paper_figures.py [--out DIR] [--seeds N] [--quick] [--config FILE] [--set KEY=VALUE ...]
    python studies/paper_figures.py --help
"""

import sys

from diffsusp import cli


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    return cli.main(["paper", *argv])


if __name__ == "__main__":
    sys.exit(main())
