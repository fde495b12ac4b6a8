# Two entry points, each of which sets everything up on a fresh machine first:
#   make demo   - run the whole pipeline on the built-in demo survey
#   make test   - run the test suite (what CI runs)
#   make test-fast - the quick loop: no Prefect server, Dask cluster or slow end-to-end tests
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export DO_NOT_TRACK := 1
export OMP_WAIT_POLICY := PASSIVE

.PHONY: demo test test-fast install

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $@

# Prefect keeps its run history here unless PREFECT_HOME is already set.
PREFECT_HOME ?= $(CURDIR)/var/prefect

demo: install
	mkdir -p "$(PREFECT_HOME)"
	PREFECT_HOME="$(PREFECT_HOME)" $(BIN)/plas run catalog.yaml

test: install
	$(BIN)/python -m pytest

test-fast: install
	$(BIN)/python -m pytest -q -m "not slow and not server"
