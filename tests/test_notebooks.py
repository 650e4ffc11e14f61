"""The notebooks: committed without outputs, and each one executes top to bottom (CI runs them here).

Every ``notebooks/*.ipynb`` is picked up by name, so a new notebook is tested without editing this
file. Execution goes through ``scripts/run_notebooks.py``'s :func:`execute_notebook`: a fresh kernel per
notebook whose working directory and ``JAMJAX_NB_OUT`` are a temporary folder; ``JAMJAX_CACHE`` is one
temporary folder for the whole session, so the subparticle packing is built once (by the first notebook
that needs it).

The notebooks run in quick mode (``JAMJAX_NB_QUICK=1``, read by each notebook's first code cell into
``QUICK``): every cell and figure, the same code on smaller systems. ``JAMJAX_NB_QUICK=0 pytest
tests/test_notebooks.py`` runs them in full mode, as a user gets them. Run times: docs/reports/notebooks.md.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_runner():
    spec = importlib.util.spec_from_file_location("run_notebooks", ROOT / "scripts" / "run_notebooks.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


runner = _load_runner()
NOTEBOOKS = runner.notebook_paths()
QUICK = os.environ.get("JAMJAX_NB_QUICK", "1").strip() != "0"  # quick unless asked for full mode
_SKIP_DIRS = {".git", ".venv", "__pycache__", ".pytest_cache", ".ipynb_checkpoints"}


def _repo_files() -> dict[str, tuple[int, int]]:
    """(mtime_ns, size) of every file in the checkout, outside .git, .venv and Python caches."""
    out = {}
    for d, dirs, files in os.walk(ROOT):
        dirs[:] = [x for x in dirs if x not in _SKIP_DIRS]
        for f in files:
            p = Path(d, f)
            try:
                st = p.stat()
            except FileNotFoundError:
                continue
            out[str(p.relative_to(ROOT))] = (st.st_mtime_ns, st.st_size)
    return out


@pytest.fixture(scope="session")
def packing_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("jamjax_cache")


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 5, [p.name for p in NOTEBOOKS]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    stale = [
        i
        for i, c in enumerate(nb.cells)
        if c.cell_type == "code"
        and (c.get("outputs") or c.get("execution_count") is not None or "execution" in c.metadata)
    ]
    assert not stale, (
        f"{path.name}: code cells {stale} carry outputs or execution counts; commit it stripped "
        "(executed copies belong in out/notebooks/, see scripts/run_notebooks.py)"
    )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_reads_the_quick_flag_first(path):
    """The first code cell sets ``QUICK`` from ``JAMJAX_NB_QUICK``, so that the test can shrink every notebook."""
    nb = nbformat.read(path, as_version=4)
    first = next(c for c in nb.cells if c.cell_type == "code")
    assert "JAMJAX_NB_QUICK" in first.source and "QUICK = " in first.source, (
        f"{path.name}: its first code cell must read JAMJAX_NB_QUICK into QUICK (see notebooks/01_jam_spheres.ipynb)"
    )


def test_quick_mode_reaches_the_kernel(tmp_path):
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("import os; print(os.environ['JAMJAX_NB_QUICK'])")])
    src = tmp_path / "flag.ipynb"
    nbformat.write(nb, src)
    for quick, want in ((True, "1"), (False, "0")):
        run = runner.execute_notebook(src, tmp_path / f"out_{want}", timeout=60, quick=quick)
        assert run.status == "ok" and run.quick is quick, run.error
        out = nbformat.read(run.executed, as_version=4).cells[0].outputs
        assert [o.get("text", "").strip() for o in out] == [want]


def test_a_failing_cell_is_reported(tmp_path):
    nb = nbformat.v4.new_notebook(
        cells=[nbformat.v4.new_code_cell("x = 1"), nbformat.v4.new_code_cell("raise ValueError('boom in cell 2')")]
    )
    src = tmp_path / "bad.ipynb"
    nbformat.write(nb, src)
    run = runner.execute_notebook(src, tmp_path / "out", timeout=60)
    assert run.status == "failed"
    assert "boom in cell 2" in run.error and "ValueError" in run.error
    assert Path(run.executed).is_file()  # the executed copy keeps the traceback for inspection


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path, tmp_path, packing_cache):
    before = _repo_files()
    run = runner.execute_notebook(path, tmp_path, cache_dir=packing_cache, timeout=600, quick=QUICK)
    if run.status != "ok":
        pytest.fail(
            f"{path.name} failed after {run.wall_s} s (executed copy: {run.executed}):\n{run.error}", pytrace=False
        )
    assert run.figures >= 1, f"{path.name} shows no figure inline"
    after = _repo_files()
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    assert not changed, f"{path.name} wrote into the repository: {changed[:10]}"
