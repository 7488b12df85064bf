# Two commands on a fresh machine: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

export JAX_PLATFORMS ?= cpu
# Persistent compilation cache: MJX compiles are the slow part of every CPU run.
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.jax_cache
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS ?= 1
export MUJOCO_GL ?= disable

.PHONY: run test test-fast lint install clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# The reproduce pipeline's smoke scale for Pick (demos -> 6 trainings -> evaluation + MP4s ->
# attention -> out/reproduce_smoke/RESULTS.md); stages whose outputs exist are skipped.
run: $(STAMP)
	$(BIN)/python -m experiments.run_default

# Two workers (pytest-xdist), one test file each at a time (or one group of files that share
# compiled programs, tests/conftest.py): the suite is compile-bound, and a file's module fixtures
# (a trained run, a demo file) are built once, on its worker. The 15 slowest tests are listed at
# the end (where the suite's time goes).
test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadgroup --durations=15

# The unit tier: every test not marked slow (pyproject.toml says which are); make test, which CI
# runs, is still the whole suite.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadgroup -m "not slow"

# ruff ([tool.ruff] in pyproject.toml); make test runs the same two checks (tests/test_package.py).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) .jax_cache out
