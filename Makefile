# diffsusp: `make run` installs and runs the main job; `make test` installs and runs the fast tests.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= results
# The fast suite runs on this many worker processes (pytest-xdist), a test file per worker at a time, in the
# order tests/conftest.py gives (longest first).
TEST_WORKERS ?= 2

.PHONY: run test test-all venv clean

# The venv's own pip (Python 3.11's is 22.3 or later) installs the project as it is: no upgrade of pip first.
$(BIN)/python:
	$(PY) -m venv $(VENV)

# pip compiles the installed packages' bytecode one file at a time (about 16 s of a fresh install); compileall
# does it on every core, but for the packages' own tests and the tools no diffsusp process imports (pip,
# setuptools, pygments, fontTools: a third of the source). A file it skips or cannot compile is compiled on
# import, as without it.
NOT_IMPORTED := '/site-packages/(pip|setuptools|pkg_resources|_distutils_hack|pygments|fontTools)/|/tests/'
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --no-compile -e '.[test]'
	$(BIN)/python -m compileall -q -j 0 -x $(NOT_IMPORTED) $(VENV)/lib > /dev/null || true
	touch $@

venv: $(VENV)/.installed

run: venv
	MPLBACKEND=Agg $(BIN)/diffsusp simulate --out $(OUT)/simulate
	MPLBACKEND=Agg $(BIN)/diffsusp paper --out $(OUT)/paper

test: venv
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=15

test-all: venv
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -m '' -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
