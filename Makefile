# The README's two commands: `make jam` and `make test`. Both create .venv if missing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	@# the native pair kernel (needs g++): built now, or a clear word that the engine will run the pure-JAX law
	$(BIN)/python -m jamjax.engine.native || echo "make install: WARNING: the native pair kernel was not built (reason above); jamjax will run the pure-JAX law, slower on CPU" >&2
	touch $(STAMP)

.PHONY: install jam test lint bench
install: $(STAMP)

jam: $(STAMP)
	$(BIN)/jamjax jam --out out/default_jam.json

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)  # what CI and the pre-commit hooks run
	$(BIN)/ruff check jamjax tests scripts notebooks
	$(BIN)/ruff format --check jamjax tests scripts notebooks

bench: $(STAMP)  # quick presets; see README "Benchmarks" (resumable, results under out/)
	$(BIN)/python scripts/bench_spheres.py --preset quick
	$(BIN)/python scripts/bench_grains.py --preset quick
