# Quick start: `make demo` (the main job) and `make test`. Both set themselves up first.
.PHONY: setup test demo render lint

VENV := .venv
PY := $(VENV)/bin/python

setup:
	@bash tools/setup.sh

test: setup
	$(PY) -m pytest -q

demo: setup
	$(VENV)/bin/crowd demo

render: setup
	$(VENV)/bin/crowd render

lint: setup
	$(PY) -m pip install -q ruff
	$(VENV)/bin/ruff check crowd tests tools benchmarks
