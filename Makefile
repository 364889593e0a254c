# Two commands from a fresh clone: `make run` and `make test` (see README.md).
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# This machine keeps a CPU build of torch in /opt/wheels; elsewhere pip uses the index as usual.
FIND_LINKS := $(if $(wildcard /opt/wheels),--find-links /opt/wheels,)

.PHONY: run test test-all check lint setup browser bench trials clean

$(STAMP): requirements.txt pyproject.toml
	test -d $(VENV) || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(FIND_LINKS) -r requirements.txt
	$(BIN)/pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

setup: $(STAMP)

# Debian's Chromium for the browser tests (Playwright drives it; no browser download).
browser:
	@if [ ! -x /usr/bin/chromium ]; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq chromium chromium-driver >/dev/null; \
	  else sudo apt-get update -qq && sudo apt-get install -y -qq chromium chromium-driver >/dev/null; fi; fi

run: setup
	$(BIN)/eyesurg up

# The suite (15 slowest tests printed), then lint, format, type and layer checks.
test: setup browser
	$(BIN)/python -m pytest -m "not slow" --durations=15
	$(MAKE) check

check: setup
	$(BIN)/ruff check shared services eyesurg bench tests tools
	$(BIN)/ruff format --check shared services eyesurg bench tests tools
	$(BIN)/mypy
	$(BIN)/lint-imports

test-all: setup browser
	$(BIN)/python -m pytest

bench: setup
	$(BIN)/python -m bench.run

trials: setup
	$(BIN)/eyesurg trials

clean:
	rm -rf $(VENV) .pytest_cache
