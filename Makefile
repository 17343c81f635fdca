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

test: setup
	$(PY) -m pytest

clean:
	rm -rf $(VENV) *.egg-info  # var/ (your data) is left alone
