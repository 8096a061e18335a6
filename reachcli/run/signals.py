"""SIGINT and SIGTERM as an orderly stop: a training stage checkpoints first, every stage exits 128 + signal.

A batch scheduler sends SIGTERM some seconds before it kills a job; Ctrl-C sends SIGINT. The CLI installs
:func:`install`; the handler raises :class:`Interrupted` at once, except inside :func:`deferred` (a
training step and its checkpoint), where it is held until :func:`take` is called between steps, so the
stage can write its ``.partial`` checkpoint and stop where a rerun resumes. A second signal while one is
held interrupts at once.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator

_held: list[int] = []  # a signal received inside deferred(), not yet taken
_depth = [0]


class Interrupted(BaseException):
    """A stop asked by a signal; ``kept`` says what a rerun goes on from (None: nothing was written)."""

    def __init__(self, signum: int, kept: str | None = None) -> None:
        self.signum, self.kept = signum, kept
        super().__init__(signal.Signals(signum).name)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _handler(signum, frame) -> None:
    if _depth[0] > 0 and not _held:
        _held.append(signum)
        return
    raise Interrupted(signum)


def install() -> None:
    """Handle SIGINT (unless the shell set it to be ignored, as for a background job) and SIGTERM."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is not signal.SIG_IGN:
            signal.signal(sig, _handler)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold a first signal until :func:`take` (work that must finish whole, e.g. a step and its checkpoint)."""
    _depth[0] += 1
    try:
        yield
    finally:
        _depth[0] -= 1


@contextlib.contextmanager
def immediate() -> Iterator[None]:
    """Inside :func:`deferred`, let signals interrupt at once (long work between checkpoints, e.g. new labels)."""
    saved, _depth[0] = _depth[0], 0
    try:
        if _held:
            raise Interrupted(_held.pop())
        yield
    finally:
        _depth[0] = saved


def held() -> int | None:
    """The held signal, if one came (kept held: ranks of a data-parallel run agree before they stop)."""
    return _held[-1] if _held else None


def take() -> int | None:
    """The held signal, if one came (and forget it)."""
    return _held.pop() if _held else None
