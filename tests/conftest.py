"""Every test runs with diffsusp's process settings (float64, the XLA:CPU options), as the command line does,
and with one compilation cache for the whole run: a program compiled by one test (or test process) is loaded,
not compiled again, by the next that builds the same one. The folder is made for the run and removed after it;
a DIFFSUSP_COMPILATION_CACHE set by the caller is used as it is (and kept)."""

import os
import shutil
import tempfile

import diffsusp
from diffsusp import runtime

diffsusp.configure()


def pytest_configure(config):
    # The first process (pytest-xdist's controller, or the only one) makes the folder; workers inherit it.
    if not os.environ.get(runtime.CACHE_ENV, "").strip():
        os.environ[runtime.CACHE_ENV] = tempfile.mkdtemp(prefix="diffsusp-test-cache-")
        config._diffsusp_cache = os.environ[runtime.CACHE_ENV]
    runtime.enable_compilation_cache()


def pytest_unconfigure(config):
    folder = getattr(config, "_diffsusp_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)
        del os.environ[runtime.CACHE_ENV]
