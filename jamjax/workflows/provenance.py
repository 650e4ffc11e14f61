"""Where a number came from: machine, date, versions, commit and command, and resumable result files.

Benchmarks and studies in ``scripts/`` record :func:`machine_info` beside every measurement and keep
their results in a JSON document ``{"protocol": ..., "records": [...]}`` written atomically after each
case (:func:`save_results`), so an interrupted run loses at most the case it was running.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

from jamjax._io import write_json

__all__ = ["machine_info", "load_results", "save_results"]

ROOT = Path(__file__).resolve().parents[2]


def machine_info() -> dict:
    """Platform, CPU model, core count, load, date, jax version, git commit and the command line."""
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    try:
        commit = (
            subprocess.run(
                ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {
        "platform": platform.platform(),
        "cpu_model": cpu,
        "cores": os.cpu_count(),
        "load_avg_1min": load,
        "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "jax_version": jax.__version__,
        "jax_backend": jax.default_backend(),
        "engine_commit": commit,
        "nice": os.nice(0) if hasattr(os, "nice") else None,
        "command": " ".join([Path(sys.executable).name] + sys.argv),
    }


def load_results(path: Path, proto: dict, fresh: bool) -> dict:
    """The results document at ``path`` (a new one when missing or ``fresh``); refuses another protocol."""
    path = Path(path)
    if fresh or not path.exists():
        return {"protocol": proto, "records": []}
    doc = json.loads(path.read_text())
    if doc.get("protocol") != proto:
        raise SystemExit(
            f"{path} holds records of another protocol:\n  {doc.get('protocol')}\nvs now\n  {proto}\n"
            "use --fresh to overwrite or --out for another file"
        )
    return doc


def save_results(path: Path, doc: dict) -> None:
    """Write atomically: a kill mid-write never corrupts the file."""
    write_json(path, doc)
