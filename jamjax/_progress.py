"""Progress bars on stderr, one way for every long run in jamjax: jams, studies, grain builds, CT reads.

On a terminal (or in a notebook) a bar is rich's live bar. Elsewhere, with stderr going to a log file
(a batch job, ``nohup``, a pipe), rich keeps its live display off and would draw the bar only once, when
the run ends; a jamjax bar then writes its current row as a plain line every :data:`LOG_EVERY_S`
seconds, so that a log shows how far a run of hours has come.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

__all__ = ["LOG_EVERY_S", "LOG_WIDTH", "progress_bar", "track"]

#: seconds between a bar's plain lines when stderr is not a terminal
LOG_EVERY_S = 60.0
#: the width of those lines (rich would cut a row to 80 columns where it finds no terminal)
LOG_WIDTH = 160

T = TypeVar("T")


class _Bar(Progress):
    """rich's :class:`~rich.progress.Progress`, writing its rows as plain lines every ``every`` seconds
    where its console shows no live display."""

    def __init__(self, *columns, every: float, **kw):
        super().__init__(*columns, **kw)
        self._every = float(every)
        self._last = time.monotonic()

    def update(self, task_id, **kw) -> None:
        super().update(task_id, **kw)
        self._log()

    def advance(self, task_id, advance: float = 1) -> None:
        super().advance(task_id, advance)
        self._log()

    def _log(self) -> None:
        console = self.console
        if self.disable or console.is_terminal or console.is_jupyter:
            return  # a live bar, or none
        now = time.monotonic()
        if now - self._last < self._every:
            return
        self._last = now
        tasks = [t for t in self.tasks if t.visible]
        if tasks:
            console.print(self.make_tasks_table(tasks))


def progress_bar(*columns, enabled: bool = True, every: float | None = None, **kw) -> Progress:
    """A rich ``Progress`` with ``columns`` on stderr (a no-op unless ``enabled``) that, where stderr is
    not a terminal, writes its rows every ``every`` seconds (default :data:`LOG_EVERY_S`). Further
    keywords go to ``Progress`` (``transient``, ``console``)."""
    if "console" not in kw:
        console = Console(stderr=True)
        if not (console.is_terminal or console.is_jupyter):
            console = Console(stderr=True, width=LOG_WIDTH)
        kw["console"] = console
    return _Bar(*columns, every=LOG_EVERY_S if every is None else every, disable=not enabled, **kw)


def track(sequence: Iterable[T], description: str, enabled: bool = True, total: int | None = None) -> Iterator[T]:
    """``sequence``'s items, with a bar of how many have been taken (rich's ``track``, on stderr, as
    :func:`progress_bar`)."""
    bar = progress_bar(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                       enabled=enabled)  # fmt: skip
    with bar:
        yield from bar.track(sequence, total=total, description=description)
