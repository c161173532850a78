# The two commands of the README: `make demo` and `make test` (lint, then the suite). Each sets itself up first.
PY := .venv/bin/python
HOST ?= 127.0.0.1
PORT ?= 8080
DEMO ?= demo_workspace

.PHONY: demo test lint setup setup-browser bench clean

setup:
	./scripts/setup.sh

setup-browser:
	./scripts/setup.sh --browser

demo: setup
	$(PY) -m cpd_viewer demo --workspace $(DEMO) --host $(HOST) --port $(PORT)

test: setup-browser lint
	$(PY) -m pytest -q

# ruff (lint + format) and mypy, configured in pyproject.toml; `make test` runs them first.
lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

bench: setup
	$(PY) bench/bench_pipeline.py
	$(PY) bench/bench_viewer.py
	$(PY) bench/bench_train.py

clean:
	rm -rf .venv .pytest_cache .mypy_cache .ruff_cache
