"""The typer application every command module registers on, and the output helpers they share.

stdout holds only a command's result (its text summary or, with ``--json``, its JSON); progress bars,
logs and warnings go to stderr, so ``jamjax jam --json > result.json`` writes valid JSON.
"""

from __future__ import annotations

import json
import math
import os
from typing import NoReturn

import typer

from jamjax._io import jsonable, write_atomic


def report_json(rep: dict, out: str | os.PathLike | None) -> str:
    """The report as indented JSON, also written atomically to ``out`` (parent folders created) when given."""
    text = json.dumps(jsonable(rep), indent=2)
    if out is not None:
        write_atomic(out, text + "\n")
    return text


def emit(rep: dict, out: str | os.PathLike | None, json_out: bool, text: str) -> None:
    """Write ``rep`` to ``out`` (if given) and print either its JSON or the human-readable ``text``."""
    s = report_json(rep, out)
    typer.echo(s if json_out else text)


def fail(exc: BaseException | str, code: int = 1) -> NoReturn:
    """A runtime failure: its message on stderr and exit ``code`` (1), not a traceback."""
    typer.echo(f"Error: {exc}", err=True)
    raise typer.Exit(code) from (exc if isinstance(exc, BaseException) else None)


def log(msg: str) -> None:
    """A progress or log line: on stderr, so that stdout keeps only the result."""
    typer.echo(msg, err=True)


def positive(value: float | None) -> float | None:
    """Option callback: a finite number > 0 (None passes), else a bad parameter (exit 2)."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise typer.BadParameter(f"must be a positive number, got {value}")
    return value


def nonnegative(value: float | None) -> float | None:
    """Option callback: a finite number >= 0 (None passes), else a bad parameter (exit 2)."""
    if value is not None and not (math.isfinite(value) and value >= 0):
        raise typer.BadParameter(f"must be a finite number >= 0, got {value}")
    return value


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"jamjax {version('jamjax')}")
        raise typer.Exit()


app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="jamjax: jam granular packings, measure grain morphology, calibrate friction.",
)


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """jamjax: jam granular packings, measure grain morphology, calibrate friction."""
