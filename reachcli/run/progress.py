"""Progress that shows the numbers a researcher watches (labels/s, time, losses): a rich bar on a terminal,
a plain line every few seconds in a batch log (``REACH_LOG_EVERY`` seconds, default 10)."""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Column

console = Console(stderr=True)


def quiet() -> bool:
    """REACH_NO_PROGRESS silences bars and log lines alike (the tests)."""
    return bool(os.environ.get("REACH_NO_PROGRESS"))


def enabled() -> bool:
    """Bars only on a terminal; elsewhere (a batch job's log) plain lines."""
    return sys.stderr.isatty() and not quiet()


def log_every() -> float:
    try:
        return max(0.0, float(os.environ.get("REACH_LOG_EVERY", "10")))
    except ValueError:
        return 10.0


def note(message: str) -> None:
    """One line on stderr, above a live bar when there is one (rank 0's only, under torchrun)."""
    if os.environ.get("RANK", "0") not in ("", "0"):
        return
    if enabled():
        console.print(message, highlight=False, markup=False)
    else:
        print(message, file=sys.stderr, flush=True)


def _stats(stats: dict) -> str:
    return "  ".join(f"{k}={v}" for k, v in stats.items())  # '=' keeps each pair whole when the line wraps


class _Bar:
    def __init__(self, description: str, total: float, progress: Progress | None, task) -> None:
        self.description, self.total = description, total
        self.progress, self.task = progress, task
        self.start = self.last = time.monotonic()

    def update(self, completed: float, **stats) -> None:
        if self.progress is not None:
            self.progress.update(self.task, completed=completed, stats=_stats(stats))
            return
        now = time.monotonic()
        if quiet() or now - self.last < log_every():
            return
        self.last = now
        pct = 100.0 * completed / self.total if self.total else 100.0
        print(f"{self.description}: {completed:g}/{self.total:g} ({pct:.0f}%), {now - self.start:.0f} s  "
              f"{_stats(stats)}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def bar(description: str, total: float, show: bool = True) -> Iterator[_Bar]:
    """A progress bar with a stats column that wraps below it on a narrow terminal; lines in a log (no live bar
    where ``show`` is false: the ranks other than 0 of a data-parallel run, which do not update it)."""
    if not show or not enabled():
        yield _Bar(description, total, None, None)
        return
    columns = [TextColumn("[bold]{task.description}", table_column=Column(no_wrap=True)), BarColumn(bar_width=12),
               MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn(),
               TextColumn("{task.fields[stats]}", table_column=Column(ratio=1, overflow="fold"))]
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task(description, total=total, stats="")
        yield _Bar(description, total, progress, task)
