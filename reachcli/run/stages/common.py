"""What every stage does first: build and check the system, pick the device."""

from __future__ import annotations

import signal
from collections.abc import Callable

import torch

from reachcli.config import Config, check_for_system
from reachcli.errors import ReachError
from reachcli.method.context import RunContext
from reachcli.run import distributed, progress, signals
from systems import get_system
from systems.base import System


def build_system(config: Config) -> System:
    """The config's system, with the config's system-dependent checks (time steps, state names) passed."""
    try:
        system = get_system(config.system, config.system_params)
    except ValueError as e:
        raise ReachError(str(e)) from None
    check_for_system(config, system)
    return system


def resolve_device(name: str) -> torch.device:
    """``cpu`` or ``cuda[:i]``; asking for CUDA where there is none is a clear error."""
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ReachError(f"device {name!r}: CUDA is not available on this machine")
    return torch.device(name)


def run_context(checkpoint_every: int = 0, save: Callable | None = None, kept: Callable[[str], str] | None = None,
                name: str = "") -> RunContext:
    """The machinery the method gets: rank 0's bar, SIGINT/SIGTERM held around the steps and
    taken between them (under torchrun every rank stops after the step in which some rank held one), the
    process group's rank, world, all-reduce and gather, and the stage's ``save`` every ``checkpoint_every`` steps.
    ``kept(where)`` says what a rerun resumes from after a stop ``where`` ("at pretrain step 7 of 20")."""
    main, active = distributed.is_main(), distributed.active()

    def stop(held_elsewhere: int) -> int | None:
        if active:
            return (signals.take() or int(signal.SIGTERM)) if held_elsewhere else None
        return signals.take()

    def interrupt(signum: int, where: str) -> BaseException:
        return signals.Interrupted(signum, kept(where) if kept is not None else f"{name} stopped {where}")

    return RunContext(bar=lambda description, total: progress.bar(description, total, show=main),
                      guard=signals.deferred, stop=stop, held=lambda: signals.held() or 0, interrupt=interrupt,
                      checkpoint_every=checkpoint_every, save=save, is_main=main, rank=distributed.rank(),
                      world=distributed.world(), all_reduce=distributed.all_reduce_sum,
                      broadcast=distributed.broadcast_parameters, gather=distributed.gather_objects)
