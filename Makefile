# Quick start: `make demo` (main job) and `make test` (test suite). Each creates .venv.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench mutate clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[dev]"
	touch $(STAMP)

# builds and validates out/library/default.h5 if missing, serves it, runs the three controllers
demo: $(STAMP)
	$(BIN)/hopper-demo --library out/library/default.h5 --out out/demo

# two pytest-xdist workers: the suite's time on 2 cores drops from about 280 s to 190 s
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/ruff format --check trajlib jobs bench tests server client

bench: $(STAMP)
	$(BIN)/python bench/bench_solver.py

# mutation testing, one module (or glob) at a time: make mutate MODULE=trajlib.model
# (not in CI: see docs/testing.md for the run times and the scores)
MODULE ?= trajlib.planning.quintic
mutate: $(STAMP)
	$(BIN)/mutmut run "$(MODULE)*"
	$(BIN)/mutmut results

clean:
	rm -rf $(VENV) out mutants
