#!/usr/bin/env python
"""Execute the notebooks top to bottom (nbclient) and report how long each took.

    nice -n 10 .venv/bin/python scripts/run_notebooks.py                 # all of notebooks/*.ipynb
    .venv/bin/python scripts/run_notebooks.py 03_morphology 04_calibrate_mu

The committed notebooks carry no outputs; the executed copies (with figures) go to
``out/notebooks/<name>.ipynb`` and a summary to ``out/notebooks/run.json``. Exit status 1 if any
notebook fails (the failing cell's error is printed).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="notebook names (default: all in notebooks/)")
    ap.add_argument("--out", default=str(ROOT / "out" / "notebooks"), help="folder for executed copies")
    ap.add_argument("--timeout", type=int, default=900, help="seconds per cell")
    args = ap.parse_args(argv)
    paths = sorted((ROOT / "notebooks").glob("*.ipynb"))
    if args.names:
        want = {n.removesuffix(".ipynb") for n in args.names}
        unknown = want - {p.stem for p in paths}
        if unknown:
            ap.error(f"no notebook(s) {sorted(unknown)} in notebooks/")
        paths = [p for p in paths if p.stem in want]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("JAMJAX_NB_OUT", str(out / "files"))
    os.environ.setdefault("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    report, failed = [], 0
    for p in paths:
        nb = nbformat.read(p, as_version=4)
        client = NotebookClient(nb, timeout=args.timeout, kernel_name="python3",
                                resources={"metadata": {"path": str(p.parent)}})
        t0 = time.perf_counter()
        status = "ok"
        try:
            client.execute()
        except CellExecutionError as exc:
            status, failed = "failed", failed + 1
            print(f"{p.name}: FAILED\n{exc}", file=sys.stderr)
        wall = time.perf_counter() - t0
        nbformat.write(nb, out / p.name)
        n_img = sum(1 for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                    if "image/png" in o.get("data", {}))
        report.append({"notebook": p.name, "status": status, "wall_s": round(wall, 1), "figures": n_img})
        print(f"{p.name:32s} {status:6s} {wall:7.1f} s  {n_img} figure(s)", flush=True)
    (out / "run.json").write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "machine": platform.platform(),
                                              "cpus": os.cpu_count(), "notebooks": report}, indent=2) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
