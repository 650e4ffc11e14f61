#!/usr/bin/env python
"""Run a resumable jamjax study and plot it: the same as ``jamjax study`` (same options).

    nice -n 10 .venv/bin/python scripts/run_study.py --preset quick
    nice -n 10 .venv/bin/python scripts/run_study.py --preset paper --types regular_rough,regular_smooth
    .venv/bin/python scripts/run_study.py --preset quick --plot-only            # redraw the figures

Kill it at any time (Ctrl-C or kill -9) and rerun the same command: finished cases are kept
(``<out>/cases.jsonl`` and ``<out>/results.csv`` are rewritten atomically after each case).
See docs/studies.md.
"""

import sys

from jamjax.cli import app

if __name__ == "__main__":
    app(["study", *sys.argv[1:]], prog_name="run_study.py")
