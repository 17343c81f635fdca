# `make run` and `make test` each set everything up from a fresh clone (idempotent on re-run).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# The service's tests (the science core's are still at tests/ root, and `make test` runs them too).
SERVICE_TESTS := tests/app tests/worker tests/models

.PHONY: setup run lint imports typecheck unit check test clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# The CPU build of torch first: the project's range would otherwise fetch a CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# The embedded service: SQLite + filesystem broker + local artifacts under var/, API and worker together.
run: setup
	$(VENV)/bin/irc serve

# The shape of the code, enforced: lint (pyproject's [tool.ruff]), the import contracts between
# packages and layers ([tool.importlinter]), and the types of app/, worker/ and models/inference ([tool.mypy]).
lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

imports: setup
	$(VENV)/bin/lint-imports

typecheck: setup
	$(VENV)/bin/mypy

# The quick tests: in-process, SQLite at most (tests/conftest.py marks them `unit`), spread test by
# test over the two cores (none waits on a process of its own, so files need not stay together).
unit: setup
	$(PY) -m pytest -q -m unit -n 2 --dist load $(SERVICE_TESTS)

# What to run before a commit: under two minutes on 2 cores (1:40 with both busy with trainings).
check: lint imports typecheck unit

# Two processes, a test file each at a time (pytest-xdist): most tests run one torch thread or wait
# on a worker process, so the two cores halve the suite's wall time. The shape checks come first.
test: setup lint imports typecheck
	$(PY) -m pytest -n 2 --dist loadfile

clean:
	rm -rf $(VENV) *.egg-info .mypy_cache .ruff_cache .import_linter_cache  # var/ (your data) is left alone
