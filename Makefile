# `make run` and `make test` each set everything up from a fresh clone (idempotent on re-run).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup run test clean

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

# Two processes, a test file each at a time (pytest-xdist): most tests run one torch thread or wait
# on a worker process, so the two cores halve the suite's wall time.
test: setup
	$(PY) -m pytest -n 2 --dist loadfile

clean:
	rm -rf $(VENV) *.egg-info  # var/ (your data) is left alone
