#!/usr/bin/env python
"""Execute the notebooks top to bottom (nbclient) and report how long each took.

    nice -n 10 .venv/bin/python scripts/run_notebooks.py                 # all of notebooks/*.ipynb
    .venv/bin/python scripts/run_notebooks.py 03_morphology 04_calibrate_mu
    .venv/bin/python scripts/run_notebooks.py --quick                     # the tests' quick mode

The committed notebooks carry no outputs; the executed copies (with figures) go to
``out/notebooks/<name>.ipynb`` and a summary (wall and CPU time, figures, machine_info) to
``out/notebooks/run.json``, rewritten after each notebook (``--resume`` skips those already ok).
Each kernel runs in the output folder with ``JAMJAX_NB_OUT=<out>/files`` and
``JAMJAX_CACHE=<out>/files/cache`` (shared by all notebooks, so the subparticle packing is built
once): the notebooks write nothing outside ``--out``. Exit status 1 if any notebook fails (the
failing cell's error is printed). ``tests/test_notebooks.py`` runs every notebook through
:func:`execute_notebook`, in quick mode.

Quick mode (``--quick``): the kernel gets ``JAMJAX_NB_QUICK=1``, which each notebook's first code cell
reads into a ``QUICK`` flag. The same cells then run on smaller systems (fewer particles and grains, a
looser, faster protocol, a smaller subparticle packing and CT stack), so that every cell and figure runs
in a fraction of the time; the numbers are not meant to be read. Without ``--quick`` the kernel gets
``JAMJAX_NB_QUICK=0``: full mode, what a user running a notebook gets.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import nbformat
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError, CellTimeoutError, DeadKernelError

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
INLINE_BACKEND = "module://matplotlib_inline.backend_inline"


def notebook_paths(names=None) -> list[Path]:
    """``notebooks/*.ipynb`` in name order, or those named (with or without ``.ipynb``).

    Raises ``ValueError`` for a name that is not in ``notebooks/``.
    """
    paths = sorted(NOTEBOOKS.glob("*.ipynb"))
    if not names:
        return paths
    want = {n.removesuffix(".ipynb") for n in names}
    unknown = want - {p.stem for p in paths}
    if unknown:
        raise ValueError(f"no notebook(s) {sorted(unknown)} in {NOTEBOOKS}")
    return [p for p in paths if p.stem in want]


@dataclass
class NotebookRun:
    """Outcome of :func:`execute_notebook`: ``status`` is "ok" or "failed" (then ``error`` holds the
    failing cell's source and traceback); ``cpu_s`` is the kernel's user + system CPU time (less
    sensitive than ``wall_s`` to other load on the machine); ``figures`` counts the PNG outputs;
    ``executed`` is the executed copy; ``quick`` says whether it ran in quick mode."""

    notebook: str
    status: str
    wall_s: float
    cpu_s: float
    figures: int
    executed: str
    quick: bool = False
    error: str | None = None


def count_figures(nb) -> int:
    """Number of ``image/png`` outputs of a notebook's code cells."""
    return sum(
        1 for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if "image/png" in o.get("data", {})
    )


def execute_notebook(
    path: str | Path,
    out_dir: str | Path,
    *,
    files_dir: str | Path | None = None,
    cache_dir: str | Path | None = None,
    timeout: int = 900,
    quick: bool = False,
) -> NotebookRun:
    """Execute one notebook in a fresh ``python3`` kernel and write the executed copy to ``out_dir``.

    The kernel's working directory is ``out_dir``; its environment is this process's plus
    ``JAMJAX_NB_OUT=files_dir`` (default ``out_dir/files``, where the notebooks write), ``JAMJAX_CACHE=
    cache_dir`` (default ``files_dir/cache``; pass one folder to several calls to build the subparticle
    packings once), ``JAMJAX_NB_QUICK=1`` if ``quick`` else ``0`` (the notebooks' quick mode, see the module
    docstring) and the inline matplotlib backend. ``timeout`` is per cell (seconds).
    """
    path, out = Path(path), Path(out_dir)
    files = Path(files_dir) if files_dir is not None else out / "files"
    cache = Path(cache_dir) if cache_dir is not None else files / "cache"
    for d in (out, files, cache):
        d.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, JAMJAX_NB_OUT=str(files), JAMJAX_CACHE=str(cache), JAMJAX_NB_QUICK="1" if quick else "0")
    env.setdefault("MPLBACKEND", INLINE_BACKEND)
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(out)}})
    t0, ru0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    status, error = "ok", None
    try:
        client.execute(env=env)
    except (CellExecutionError, CellTimeoutError, DeadKernelError) as exc:
        status, error = "failed", f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the kernel is a child, reaped at shutdown
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    executed = out / path.name
    nbformat.write(nb, executed)
    return NotebookRun(
        notebook=path.name,
        status=status,
        wall_s=round(wall, 1),
        cpu_s=round(cpu, 1),
        figures=count_figures(nb),
        executed=str(executed),
        quick=quick,
        error=error,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="notebook names (default: all in notebooks/)")
    ap.add_argument("--out", default=str(ROOT / "out" / "notebooks"), help="folder for executed copies")
    ap.add_argument("--timeout", type=int, default=900, help="seconds per cell")
    ap.add_argument("--resume", action="store_true", help="skip notebooks that run.json records as ok")
    ap.add_argument("--quick", action="store_true", help="JAMJAX_NB_QUICK=1: smaller systems, as in the tests")
    args = ap.parse_args(argv)
    try:
        paths = notebook_paths(args.names)
    except ValueError as exc:
        ap.error(str(exc))
    sys.path.insert(0, str(ROOT))
    from jamjax.workflows.provenance import load_results, machine_info, save_results

    out = Path(args.out)
    files = Path(os.environ.get("JAMJAX_NB_OUT", out / "files"))
    cache = Path(os.environ.get("JAMJAX_CACHE", files / "cache"))
    summary_path = out / "run.json"
    config = {"script": "run_notebooks", "timeout_s": args.timeout, "quick": args.quick}
    if args.resume and summary_path.exists() and json.loads(summary_path.read_text()).get("protocol") != config:
        ap.error(f"--resume: {summary_path} was written with another --timeout or --quick; rerun without --resume")
    doc = load_results(summary_path, config, fresh=not args.resume)
    done = {r["notebook"] for r in doc["records"] if r["status"] == "ok"}
    doc["records"] = [r for r in doc["records"] if r["notebook"] in done]
    failed = 0
    for p in paths:
        if p.name in done:
            print(f"{p.name:32s} ok (in run.json, skipped)", flush=True)
            continue
        run = execute_notebook(p, out, files_dir=files, cache_dir=cache, timeout=args.timeout, quick=args.quick)
        if run.status != "ok":
            failed += 1
            print(f"{p.name}: FAILED\n{run.error}", file=sys.stderr)
        rec = {k: v for k, v in asdict(run).items() if k != "error"}
        rec["machine"] = machine_info()  # date and load at the end of this notebook
        doc["records"].append(rec)
        save_results(summary_path, doc)
        print(
            f"{p.name:32s} {run.status:6s} {run.wall_s:7.1f} s wall {run.cpu_s:7.1f} s CPU  {run.figures} figure(s)"
            + ("  (quick)" if run.quick else ""),
            flush=True,
        )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
