# The two set-up commands of the README: `make demo` (the main job) and `make test`.
# `make demo` installs only what the demo needs; `make test` and `make check` add the test extras.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.demo-installed: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e .
	touch $@

$(VENV)/.test-installed: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[test,unet,reconstruct]'
	touch $@ $(VENV)/.demo-installed

.PHONY: demo test check bench simulate
demo: $(VENV)/.demo-installed
	$(BIN)/fleet-bridge demo --out runs/demo

simulate: $(VENV)/.demo-installed
	$(BIN)/fleet-bridge simulate --preset ifac2022 --out runs/ifac2022
	$(BIN)/fleet-bridge report runs/ifac2022

test: $(VENV)/.test-installed
	$(BIN)/python -m pytest -q

check: $(VENV)/.test-installed
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: $(VENV)/.test-installed
	$(BIN)/python tests/bench/run.py
