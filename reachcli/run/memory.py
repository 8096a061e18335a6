"""Memory a stage will need against what the device has, said before allocating rather than after."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import torch

from reachcli.errors import ReachError


def _cgroup_room() -> int | None:
    """What the container's memory limit still allows (cgroup v2), if there is a limit."""
    base = Path("/sys/fs/cgroup")
    with contextlib.suppress(OSError, ValueError):
        limit = (base / "memory.max").read_text().strip()
        if limit != "max":
            return int(limit) - int((base / "memory.current").read_text().strip())
    return None


def available(device: torch.device) -> int | None:
    """Free bytes on ``device`` (CUDA: the driver's count; CPU: MemAvailable and the cgroup's room), or None."""
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    free = None
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                free = int(line.split()[1]) * 1024
    if free is None:
        with contextlib.suppress(ValueError, OSError, AttributeError):
            free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    room = _cgroup_room()
    if room is not None:
        free = room if free is None else min(free, room)
    return free


def gib(n: float) -> str:
    return f"{n / 2**30:,.1f} GiB"


def check(need: int, device: torch.device, what: str, hint: str) -> None:
    """Refuse in one line when ``need`` bytes (a lower bound of what ``what`` allocates) exceed the device's free
    memory; ``hint`` names the config keys that lower it."""
    free = available(device)
    if free is not None and need > free:
        raise ReachError(f"{what} needs at least {gib(need)} on {device}, which has {gib(free)} free; {hint}")


def is_out_of_memory(e: BaseException) -> bool:
    """Torch's CPU and CUDA allocation failures (caught by the CLI as a backstop of :func:`check`)."""
    text = str(e)
    return isinstance(e, MemoryError) or type(e).__name__ == "OutOfMemoryError" or (
        isinstance(e, RuntimeError) and ("can't allocate memory" in text or "out of memory" in text))


def out_of_memory_message(e: BaseException) -> str | None:
    """The one line a user gets for an allocation failure (None for any other error)."""
    if not is_out_of_memory(e):
        return None
    why = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
    return f"out of memory ({why}); lower the config's batch, chunk or sample counts"
