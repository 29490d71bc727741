# Two entry points that do all set-up on a fresh machine with only python3:
#   make demo   -- the main job on built-in defaults (emulator + simulated pilot + service)
#   make test   -- lint, type-check and the whole test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
BASE   := $(VENV)/.installed-base
TESTS  := $(VENV)/.installed-test

.PHONY: demo test lint bench clean

$(BASE): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $(BASE)

$(TESTS): $(BASE)
	$(BIN)/python -m pip install --quiet -e '.[test,ray]'
	touch $(TESTS)

demo: $(BASE)
	$(BIN)/haptic-cbf demo

lint: $(TESTS)
	$(BIN)/ruff check companion drivers sim hallway_maps tests benchmarks
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -q

bench: $(TESTS)
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	$(BIN)/python benchmarks/bench_filter.py
	$(BIN)/python benchmarks/bench_service.py
	$(BIN)/python benchmarks/bench_emulator.py
	$(BIN)/python benchmarks/bench_study.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
