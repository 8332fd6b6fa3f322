# Two entry points on a fresh machine: `make serve` and `make test`. Each creates .venv when missing.
PYTHON ?= python3
VENV := .venv
OSL_VENV := .venv-osl
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: serve test test-fast osl-example system-packages model model-biomechzoo experiment bench loadtest lock clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# Serving install: no torch. The stamp files make re-runs instant while tracking pyproject changes.
$(VENV)/.serve-installed: pyproject.toml setup.py | $(BIN)/python
	$(BIN)/pip install --quiet -e .
	touch $@

# Everything the tests need: training and dev tools. torch first, alone, from PyTorch's CPU wheel index:
# PyPI's Linux torch is the multi-GB CUDA build, and the CPU build (2.13.0+cpu) satisfies the pin, so the
# second step takes torch's dependencies from PyPI and leaves torch be. Where that index cannot be reached,
# pip warns and takes a CPU wheel from its configured local sources, if any.
TORCH := $(shell sed -n 's/^ *"\(torch==[^"]*\)".*/\1/p' pyproject.toml)
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
$(VENV)/.dev-installed: pyproject.toml setup.py | $(BIN)/python
	$(BIN)/pip install --quiet --no-deps --extra-index-url $(TORCH_INDEX) '$(TORCH)'
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@ $(VENV)/.serve-installed

serve: $(VENV)/.serve-installed
	$(BIN)/kneecast serve --host $(HOST) --port $(PORT)

test: $(VENV)/.dev-installed $(OSL_VENV)/.installed system-packages
	$(BIN)/python -m pytest

# The unit tier: pure functions and in-process code, no server, no subprocess (under a minute).
test-fast: $(VENV)/.dev-installed
	$(BIN)/python -m pytest tests/unit

# The Open Source Leg example's environment: the serving package and opensourceleg, whose numpy < 2 pin the
# training tools cannot share (tests/system/test_osl_example.py runs the example from it).
$(OSL_VENV)/.installed: pyproject.toml setup.py
	$(PYTHON) -m venv $(OSL_VENV)
	$(OSL_VENV)/bin/pip install --quiet --upgrade pip
	$(OSL_VENV)/bin/pip install --quiet -e '.[osl]'
	touch $@

# The example controller on the SDK's offline actuator, against a server started here for the run.
osl-example: $(OSL_VENV)/.installed $(VENV)/.serve-installed
	$(BIN)/kneecast serve --port 8765 & server=$$!; trap "kill $$server" EXIT; \
	for i in $$(seq 60); do curl -sf localhost:8765/v2/health/ready >/dev/null && break; sleep 0.5; done; \
	$(OSL_VENV)/bin/python -m kneecast.clients.examples.osl_feedforward synthetic --url ws://127.0.0.1:8765/v1/stream --offline --seconds 20 --json reports/osl-example.json

# Debian packages two test files need: chromium (tests/service/test_ui.py's browser check) and haproxy
# (tests/system/test_replicas.py). Installed as root with one apt-get update; without root or apt-get,
# `make test` stops here and says what to do. NO_SYSTEM_PACKAGES=1 runs the tests without them (those
# two skip, saying why).
SYSTEM_PACKAGES := chromium haproxy
system-packages:
	@missing=""; for p in $(SYSTEM_PACKAGES); do command -v $$p >/dev/null || missing="$$missing $$p"; done; \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ -n "$(NO_SYSTEM_PACKAGES)" ]; then echo "NO_SYSTEM_PACKAGES set: not installing$$missing; the tests that need them skip"; exit 0; fi; \
	if [ "$$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then \
		echo "make test needs the Debian packages$$missing: run 'sudo apt-get install$$missing'," >&2; \
		echo "or 'make test NO_SYSTEM_PACKAGES=1' to skip the tests that need them." >&2; exit 1; fi; \
	echo "installing Debian packages$$missing (apt-get update, then apt-get install)"; \
	DEBIAN_FRONTEND=noninteractive apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y $$missing

# Rebuild the bundled default model bit-for-bit (see docs/models.md, "The bundled model").
model: $(VENV)/.dev-installed
	$(BIN)/kneecast model --out models/focalgatednet/1

# The bundled real-data model from the public recordings: fetched and sha256-checked into data/, then
# trained and exported by its recipe (docs/report/accuracy/bundle_biomechzoo.py; ~10 min on 2 cores).
model-biomechzoo: $(VENV)/.dev-installed
	$(BIN)/kneecast data fetch biomechzoo data/biomechzoo
	$(BIN)/python docs/report/accuracy/bundle_biomechzoo.py --data data/biomechzoo

experiment: $(VENV)/.dev-installed
	$(BIN)/kneecast experiment --out reports/synthetic

bench: $(VENV)/.dev-installed
	$(BIN)/kneecast bench --runs 1000 --out reports/bench

loadtest: $(VENV)/.dev-installed
	$(BIN)/kneecast loadtest --sessions 8 --duration 30 --out reports/loadtest

# The serving image's dependency lock (the Dockerfile installs it): the serving install's dependencies
# from pyproject.toml, pinned with their hashes, for Linux and Python 3.11 (the image's).
lock: $(VENV)/.dev-installed
	$(BIN)/pip install --quiet pip-tools
	$(BIN)/pip-compile --quiet --strip-extras --generate-hashes --no-emit-index-url --no-emit-find-links \
		--output-file deploy/requirements.lock pyproject.toml

clean:
	rm -rf $(VENV) $(OSL_VENV) build *.egg-info .pytest_cache
