# Everything a fresh machine needs: Python 3.11+ and make. `make demo`, `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench-solver bench-fleet venv clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# The paper's chain as separate processes over Zenoh, its recording checked, and its commands
# compared bit for bit with the single-process reference run.
demo: $(STAMP)
	$(VENV)/bin/fleet run launch/scenarios/paper-c-chain5.toml --run-dir runs/demo
	$(VENV)/bin/rerun rrd verify runs/demo/run.rrd
	$(VENV)/bin/fleet run launch/scenarios/paper-c-chain5.toml --in-process --quiet --summary runs/demo/reference.json > /dev/null
	$(VENV)/bin/fleet compare runs/demo/summary.json runs/demo/reference.json
	@echo "open the recording with: $(VENV)/bin/rerun runs/demo/run.rrd"

test: $(STAMP)
	$(PY) -m pytest -q

bench-solver: $(STAMP)
	$(PY) -m bench.bench_solver

bench-fleet: $(STAMP)
	$(PY) -m bench.bench_fleet

clean:
	rm -rf $(VENV) runs .pytest_cache
