"""What the method gets of the machinery around it, in one small object the stage layer builds.

The method's modules (:mod:`reachcli.method.train`, :mod:`reachcli.method.cbf`, :mod:`reachcli.method.verify`,
the label makers of :mod:`reachcli.method.labels`) take tensors, config values and a :class:`RunContext`: how to
log and show progress, when to checkpoint and how to save, whether a signal asks to stop, and the data-parallel
rank, world, all-reduce and gather. They import nothing of :mod:`reachcli.run` (signals, progress, distributed,
files: tests/test_layout.py holds them to it); the stage layer binds those
(:func:`reachcli.run.stages.common.run_context`). The default context (:data:`ONE`) is one quiet process that
never stops early and saves nothing: what a test or a benchmark of the numbers needs.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field


class _Quiet:
    """A progress bar that shows nothing."""

    def update(self, completed: float, **stats) -> None:
        pass


@contextlib.contextmanager
def _no_bar(description: str, total: float):
    yield _Quiet()


def _same(tensors: Sequence) -> list:
    return list(tensors)


def _alone(obj) -> list:
    return [obj]


class Stop(BaseException):
    """A stop asked between steps (the stage layer's ``interrupt`` gives the exception it raises instead)."""

    def __init__(self, signum: int, kept: str | None = None) -> None:
        self.signum, self.kept = signum, kept
        super().__init__(signum)


def slices(n: int, pieces: int, rank: int, world: int) -> list[slice]:
    """Rank ``rank``'s ``pieces`` slices of a global batch of ``n`` over ``world`` ranks: the batch is cut into
    world x pieces near-equal parts in order (as ``torch.tensor_split``), and the rank holds parts
    rank x pieces .. (rank + 1) x pieces - 1."""
    total = world * pieces
    bounds = [n * i // total for i in range(total + 1)]
    return [slice(bounds[i], bounds[i + 1]) for i in range(rank * pieces, (rank + 1) * pieces)]


@dataclass
class RunContext:
    """The machinery a loop may use; every field has a do-nothing default.

    ``stop(held_elsewhere)`` is asked after every step: the signal to stop on (None: go on); ``held_elsewhere``
    is a signal number some rank held before the step's all-reduce (0: none). ``held()`` is this rank's held
    signal for that all-reduce (0: none). ``save(model, opt, sched, state, gen)`` writes the run's checkpoint, every
    ``checkpoint_every`` steps (0: never on a cadence), at the end and before a stop. ``guard()`` is held around
    the steps (a signal is then held until ``stop`` asks); ``interrupt(signum, kept)`` is the exception a stop
    raises. ``gather(obj)`` is every rank's ``obj`` in rank order, on every rank.
    """

    bar: Callable[[str, float], contextlib.AbstractContextManager] = _no_bar
    guard: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext
    stop: Callable[[int], int | None] = lambda held_elsewhere: None
    held: Callable[[], int] = lambda: 0
    interrupt: Callable[[int, str | None], BaseException] = Stop
    checkpoint_every: int = 0
    save: Callable | None = None
    is_main: bool = True
    rank: int = 0
    world: int = 1
    all_reduce: Callable[[Sequence], list] = field(default=_same)
    broadcast: Callable = lambda module: None  # rank 0's weights on every rank
    gather: Callable[[object], list] = field(default=_alone)

    def share(self, n: int, pieces: int = 1) -> list[slice]:
        """This rank's ``pieces`` slices of a global batch of ``n`` (:func:`slices`)."""
        return slices(n, pieces, self.rank, self.world)

    def mine(self, count: int) -> range:
        """This rank's contiguous share of ``count`` batches or chunks (all of them in one process)."""
        sl = self.share(count)[0]
        return range(sl.start, sl.stop)

    def due(self, step: int) -> bool:
        """Whether the cadence asks for a checkpoint after ``step`` steps."""
        return self.checkpoint_every > 0 and step % self.checkpoint_every == 0


ONE = RunContext()  # one quiet process: what the method runs under where no stage built a context
