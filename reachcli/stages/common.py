"""What every stage does first: build and check the system, pick the device."""

from __future__ import annotations

import torch

from reachcli.config import Config, check_for_system
from reachcli.errors import ReachError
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
