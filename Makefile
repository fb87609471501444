# crowdpilot: every target creates/updates the virtual environment it needs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
export PYTHONHASHSEED := 0
export MPLBACKEND := Agg

.PHONY: demo test lint type check bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# torch is pinned here (a local CPU build); any other version would pull a multi-GB CUDA build.
TORCH := torch==2.13.0

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $@ $(VENV)/.installed

## demo: the main job (crowd simulation of the mall scenario: GIF + summary in out/demo)
demo: $(VENV)/.installed
	$(BIN)/crowdpilot simulate mall --model continuum --steps 600 --seed 0 --density --out out/demo
	@echo "wrote out/demo/simulation.gif, out/demo/summary.json, out/demo/trajectories.npz"

## test: lint, type check and the whole test suite
test: $(VENV)/.installed-test lint type
	$(BIN)/python -m pytest -q -n 2

lint: $(VENV)/.installed-test
	$(BIN)/ruff check src tests benchmarks scripts
	$(BIN)/ruff format --check src tests benchmarks scripts

type: $(VENV)/.installed-test
	$(BIN)/mypy

check: test

## bench: speed benchmarks (JSON on stdout)
bench: $(VENV)/.installed
	$(BIN)/python benchmarks/bench_crowd.py
	$(BIN)/python benchmarks/bench_envs.py
	$(BIN)/python benchmarks/bench_irl.py
	$(BIN)/python benchmarks/bench_shield.py
	$(BIN)/python benchmarks/bench_planner.py
	$(BIN)/python benchmarks/bench_gremlin_fit.py

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
