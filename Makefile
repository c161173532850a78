# The two commands of the README: `make demo` and `make test`. Each sets itself up first.
PY := .venv/bin/python
HOST ?= 127.0.0.1
PORT ?= 8080
DEMO ?= demo_workspace

.PHONY: demo test setup setup-browser bench clean

setup:
	./scripts/setup.sh

setup-browser:
	./scripts/setup.sh --browser

demo: setup
	$(PY) -m cpd_viewer demo --workspace $(DEMO) --host $(HOST) --port $(PORT)

test: setup-browser
	$(PY) -m pytest -q

bench: setup
	$(PY) bench/bench_pipeline.py
	$(PY) bench/bench_viewer.py
	$(PY) bench/bench_train.py

clean:
	rm -rf .venv .pytest_cache
