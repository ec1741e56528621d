# Two entry points (see README): `make serve` runs the service, `make test` runs the test suite.
# Each creates or refreshes the virtualenv in .venv from pyproject.toml, with every extra (dev, train, load, batch);
# serving alone needs none of them (`pip install .`).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: serve demo test lint docs bench venv clean container-test loadtest fuzz soak ui-test

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev,train,load,batch]'
	touch $(STAMP)

venv: $(STAMP)

serve: $(STAMP)
	$(BIN)/planner serve --host 127.0.0.1 --port 8000

demo: $(STAMP)
	$(BIN)/planner demo

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python scripts/structure.py

# Schemathesis against the service in-process, as in `make test` but with more examples per operation.
FUZZ_EXAMPLES ?= 200
fuzz: $(STAMP)
	PLANNER_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) $(BIN)/python -m pytest tests/service/test_fuzz.py -rxX

# Soak with faults on loopback: mixed load, worker kills, one restart; writes bench/results/soak.json.
SOAK_S ?= 120
soak: $(STAMP)
	$(BIN)/python bench/soak.py --duration $(SOAK_S)

# Benchmark tables in docs/ are generated from bench/results/*.json.
docs: $(STAMP)
	if [ -f bench/tables.py ]; then $(BIN)/python bench/tables.py; else echo "docs: bench/tables.py not found"; fi

bench: $(STAMP)
	$(BIN)/python bench/solver.py

# Container round (podman): build the image, run it, wait for /readyz, smoke checks, non-root, size.
container-test: $(STAMP)
	bash docker/container-test.sh

# Locust load test against a running service (loopback only), e.g. the container on 127.0.0.1:8001.
URL ?= http://127.0.0.1:8001
USERS ?= 20
DURATION ?= 2m
OUT ?= bench/results/loadtest
loadtest: $(STAMP)
	bash loadtest/run.sh $(URL) $(USERS) $(DURATION) $(OUT)

clean:
	rm -rf $(VENV) *.egg-info

# The viewer in a real headless browser: needs Debian's chromium (apt-get install -y chromium); the tests skip
# without /usr/bin/chromium, and Playwright's click-through skips without the playwright package.
ui-test: $(STAMP)
	$(BIN)/python -m pytest tests/service/test_ui.py tests/service/test_ui_browser.py
