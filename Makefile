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

# `make test-min`: the dependency floors. .venv-min gets every dependency at the floor pyproject.toml
# declares (pinned in .ci/constraints-min.txt, with the reason for each) and runs quick tests that
# between them use every dependency; CI (.ci/run) runs it before `make test`.
VENV_MIN := .venv-min
MIN_STAMP := $(VENV_MIN)/.installed
TEST_MIN := tests/test_morphology.py tests/test_ct.py tests/test_ct_cli.py tests/test_psd.py tests/test_synthetic.py \
	tests/test_lab.py tests/test_stats.py tests/test_calibrate.py tests/test_units.py tests/test_grains.py \
	tests/test_lammps_export.py tests/test_study.py tests/test_progress_bars.py tests/test_notebooks.py \
	tests/test_engine.py::test_cli_jam_json tests/test_engine_io.py tests/test_executors.py
TEST_MIN_SKIP := not test_resolution_convergence and not test_kill_9_mid_run_then_resume

$(MIN_STAMP): pyproject.toml .ci/constraints-min.txt
	test -x $(VENV_MIN)/bin/python || $(PY) -m venv $(VENV_MIN)
	@# a '*' .gitignore inside keeps the whole folder out of git
	echo '*' > $(VENV_MIN)/.gitignore
	$(VENV_MIN)/bin/python -m pip install -q --upgrade pip
	$(VENV_MIN)/bin/python -m pip install -q -e '.[test]' -c .ci/constraints-min.txt
	touch $(MIN_STAMP)

.PHONY: install jam test test-min lint bench
install: $(STAMP)

jam: $(STAMP)
	$(BIN)/jamjax jam --out out/default_jam.json

# one pytest-xdist worker per core, a test module per worker (its module-scoped jams are made once)
test: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadfile

test-min: $(MIN_STAMP)  # the floors, a few minutes on 2 cores
	$(VENV_MIN)/bin/python -m pytest -m "not slow and not lammps" -k "$(TEST_MIN_SKIP)" $(TEST_MIN)

lint: $(STAMP)  # what CI and the pre-commit hooks run
	$(BIN)/ruff check jamjax tests scripts notebooks
	$(BIN)/ruff format --check jamjax tests scripts notebooks

bench: $(STAMP)  # quick presets; see README "Benchmarks" (resumable, results under out/)
	$(BIN)/python scripts/bench_spheres.py --preset quick
	$(BIN)/python scripts/bench_grains.py --preset quick
