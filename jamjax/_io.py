"""Files that a kill never leaves half-written, and values made safe for JSON.

Every result, library, packing, study file and cache entry jamjax writes goes through
:func:`atomic_open`: a uniquely named temp file in the destination folder (so two concurrent writers
never share one), flushed and fsynced, then ``os.replace``d over the destination (atomic on POSIX).
A reader therefore sees the old file or the new one, never a mixture.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["atomic_open", "write_atomic", "write_json", "jsonable", "read_jsonl", "TEMP_GLOB"]

#: Names of the temp files :func:`atomic_open` creates (``.<name>.<random>.tmp``); a kill leaves one behind.
TEMP_GLOB = ".*.tmp"


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **open_kw: Any) -> Iterator[IO]:
    """Open a temp file beside ``path`` for writing; on a clean exit it replaces ``path``.

    ``mode`` is ``"w"`` or ``"wb"``; ``open_kw`` go to :func:`os.fdopen` (e.g. ``newline=""``). The
    parent folder is created. On an exception the temp file is removed and ``path`` is untouched.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes whole files: mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; results are meant to be shared
        with os.fdopen(fd, mode, **open_kw) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_atomic(path: str | os.PathLike, data: str | bytes) -> Path:
    """Write ``data`` (text or bytes) to ``path`` through :func:`atomic_open`; returns the path."""
    with atomic_open(path, "wb" if isinstance(data, bytes) else "w") as fh:
        fh.write(data)
    return Path(path)


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 1) -> Path:
    """``obj`` made :func:`jsonable` and written as JSON (with a final newline) through :func:`atomic_open`."""
    return write_atomic(path, json.dumps(jsonable(obj), indent=indent) + "\n")


def jsonable(x: Any) -> Any:
    """A copy of ``x`` that :func:`json.dumps` accepts and that reads back the same everywhere.

    Mappings get string keys, tuples and arrays become lists, numpy scalars become Python ones and a
    non-finite float becomes ``None`` (JSON has no NaN; ``json.dumps`` would write an invalid token).
    """
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    return x


def read_jsonl(path: Path, keys: tuple[str, ...], missing: str) -> Iterator[dict]:
    """The records of a JSON-lines file, one dict per non-blank line; raises ValueError naming the line
    when a line is not valid JSON, or with ``missing`` when it lacks one of ``keys``."""
    for i, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{i}: not valid JSON ({exc})") from exc
        if not isinstance(rec, dict) or not set(keys) <= rec.keys():
            raise ValueError(f"{path}:{i}: {missing}")
        yield rec
