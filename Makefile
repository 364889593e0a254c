# Two commands from a fresh clone: `make run` and `make test` (see README.md).
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# This machine keeps a CPU build of torch in /opt/wheels; elsewhere pip uses the index as usual.
FIND_LINKS := $(if $(wildcard /opt/wheels),--find-links /opt/wheels,)

.PHONY: run test test-all check lint setup browser bench trials clean images deploy-tools test-deploy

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

# The deployment's images from Debian's packages and the Python index alone (deploy/build-images.sh);
# TORCH=cu128 makes the CUDA image of the GPU overlay.
images:
	deploy/build-images.sh

# Docker engine, Compose v2 and debootstrap from Debian's packages (root; deploy/install-docker.sh).
deploy-tools:
	deploy/install-docker.sh

# Build the images, bring the stack up with compose, run a trial through the gateway, then the
# three-host form (tests/deploy/); slow, so never part of `make test`.
test-deploy: setup deploy-tools images
	$(BIN)/python -m pytest -m deploy tests/deploy -v -s --durations=0

bench: setup
	$(BIN)/python -m bench.run

trials: setup
	$(BIN)/eyesurg trials

clean:
	rm -rf $(VENV) .pytest_cache
