"""Rich progress bars that show the numbers a researcher watches (labels/s, time, losses)."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console(stderr=True)


def enabled() -> bool:
    """Bars only on a terminal (and never when REACH_NO_PROGRESS is set): logs stay clean."""
    return sys.stderr.isatty() and not os.environ.get("REACH_NO_PROGRESS")


class _Bar:
    def __init__(self, progress: Progress | None, task) -> None:
        self.progress, self.task = progress, task

    def update(self, completed: float, **stats) -> None:
        if self.progress is not None:
            text = "  ".join(f"{k} {v}" for k, v in stats.items())
            self.progress.update(self.task, completed=completed, stats=text)


@contextlib.contextmanager
def bar(description: str, total: float) -> Iterator[_Bar]:
    """A progress bar with a free-text stats column; a silent stand-in when not on a terminal."""
    if not enabled():
        yield _Bar(None, None)
        return
    columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[stats]}")]
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task(description, total=total, stats="")
        yield _Bar(progress, task)
