# Quick start: `make demo` (the main job) and `make test`. Both set themselves up first.
.PHONY: setup test demo render lint

VENV := .venv
PY := $(VENV)/bin/python

setup:
	@bash tools/setup.sh

# One worker per core (pytest-xdist), each test file whole on one worker so that its module
# fixtures (analysed templates, fitted bodies) are built once: 11 min -> 7 min on 2 cores.
test: setup
	$(PY) -m pytest -q -n auto --dist loadfile

demo: setup
	$(VENV)/bin/crowd demo

render: setup
	$(VENV)/bin/crowd render

lint: setup
	$(PY) -m pip install -q ruff
	$(VENV)/bin/ruff check crowd tests tools benchmarks
