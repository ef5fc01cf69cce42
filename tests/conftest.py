"""Every test runs with diffsusp's process settings (float64, the XLA:CPU options), as the command line does,
and with one compilation cache for the whole run: a program compiled by one test (or test process) is loaded,
not compiled again, by the next that builds the same one. The folder is made for the run and removed after it;
a DIFFSUSP_COMPILATION_CACHE set by the caller is used as it is (and kept).

The fast suite (``make test``: ``-m 'not slow'``) compiles with LLVM's optimisation off
(:data:`FAST_SUITE_XLA_FLAG`): the programs are the same HLO, fused the same way, and compile in about 60 %
of the time, which is most of the suite's time; their numbers differ from the optimised build's by rounding
only (tests/test_runtime.py compares the two on one run of the command). ``make test-all`` compiles as users do. A level set
in ``XLA_FLAGS`` by the caller is kept."""

import os
import shutil
import tempfile

import diffsusp
from diffsusp import runtime

FAST_SUITE_XLA_FLAG = "--xla_backend_optimization_level=0"

diffsusp.configure()


def pytest_configure(config):
    # The first process (pytest-xdist's controller, or the only one) makes the folder; workers inherit it.
    if not os.environ.get(runtime.CACHE_ENV, "").strip():
        os.environ[runtime.CACHE_ENV] = tempfile.mkdtemp(prefix="diffsusp-test-cache-")
        config._diffsusp_cache = os.environ[runtime.CACHE_ENV]
    runtime.enable_compilation_cache()
    flags = os.environ.get("XLA_FLAGS", "")
    if "not slow" in (config.option.markexpr or "") and "xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FAST_SUITE_XLA_FLAG}".strip()  # before JAX starts its backends


def pytest_unconfigure(config):
    folder = getattr(config, "_diffsusp_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)
        del os.environ[runtime.CACHE_ENV]


# The files that take longest (pytest --durations, summed per file, a cold cache, on the 2-core host), run first:
# xdist's loadfile scheduling hands files out in collection order as workers free up (the Makefile turns off
# its own reordering by test count, `--no-loadscope-reorder`, which put the 75 quick tests of test_cli.py
# first and could leave a long file for the end), so a long file collected last leaves the other worker idle.
# The order changes no result.
LONGEST_FIRST = ("test_simulate.py", "test_operation.py", "test_route.py", "test_cli.py", "test_linear.py",
                 "test_linear_cli.py", "test_reference_numpy.py", "test_robustness.py", "test_multiaxle.py",
                 "test_road.py", "test_paper.py", "test_hydraulics.py", "test_montecarlo.py", "test_design.py",
                 "test_runtime.py", "test_architecture.py", "test_config.py", "test_eigen.py")


# With the slow tests (`make test-all`) tests/test_bench.py is the longest file by far (its quick benchmark alone
# about 7 minutes): first, so that the other worker takes the rest meanwhile instead of waiting at the end.
LONGEST_FIRST_ALL = ("test_bench.py",) + LONGEST_FIRST


def pytest_collection_modifyitems(session, config, items):
    with_slow = "not slow" not in (config.option.markexpr or "")
    rank = {name: i for i, name in enumerate(LONGEST_FIRST_ALL if with_slow else LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(os.path.basename(str(item.fspath)), len(rank)))  # stable: keeps the rest
