# Everything a fresh machine needs: Python 3.11+ and make. `make demo`, `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench-solver venv clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/fleet run launch/scenarios/paper-c-chain5.toml --in-process --summary runs/demo-summary.json

test: $(STAMP)
	$(PY) -m pytest -q

bench-solver: $(STAMP)
	$(PY) -m bench.bench_solver

clean:
	rm -rf $(VENV) runs .pytest_cache
