# Two entry points on a fresh machine: `make serve` and `make test`. Each creates .venv when missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: serve test chromium haproxy model model-biomechzoo experiment bench loadtest clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# Serving install: no torch. The stamp files make re-runs instant while tracking pyproject changes.
$(VENV)/.serve-installed: pyproject.toml setup.py | $(BIN)/python
	$(BIN)/pip install --quiet -e .
	touch $@

# Everything the tests need: training (torch==2.13.0, CPU build from local disk) and dev tools.
$(VENV)/.dev-installed: pyproject.toml setup.py | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@ $(VENV)/.serve-installed

serve: $(VENV)/.serve-installed
	$(BIN)/kneecast serve --host $(HOST) --port $(PORT)

test: $(VENV)/.dev-installed chromium haproxy
	$(BIN)/python -m pytest

# Headless Chromium for tests/test_ui.py (Debian package; needs root). Without it that test skips, saying why.
chromium:
	@command -v chromium >/dev/null || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null \
		&& DEBIAN_FRONTEND=noninteractive apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } \
		|| echo "chromium not installed (needs root and apt-get): tests/test_ui.py's browser test will skip"

# HAProxy for the multi-replica run (`kneecast loadtest --replicas`, tests/test_replicas.py; Debian package, needs root).
haproxy:
	@command -v haproxy >/dev/null || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null \
		&& DEBIAN_FRONTEND=noninteractive apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq haproxy; } \
		|| echo "haproxy not installed (needs root and apt-get): tests/test_replicas.py will skip"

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

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
