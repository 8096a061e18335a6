"""Data parallelism under ``torchrun``: the process group, each rank's share of a batch, the reductions.

Every rank draws the same global batch from the one training stream (so the batch, the RNG state and
the checkpoint do not depend on the number of ranks K) and works on its slice of it; gradients are
summed over ranks with one all-reduce per step. Single-process runs (no ``WORLD_SIZE`` in the
environment, or 1) never touch ``torch.distributed``: every helper here is then the identity.
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Sequence

import torch

from reachcli.errors import ReachError
from reachcli.method.context import slices

TIMEOUT = datetime.timedelta(hours=2)  # a refinement or relabelling on one rank can take this long


def world() -> int:
    """K: the number of ranks (1 outside torchrun)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_world_size()
    return max(1, int(os.environ.get("WORLD_SIZE", "1") or 1))


def rank() -> int:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank()
    return int(os.environ.get("RANK", "0") or 0)


def is_main() -> bool:
    """Rank 0 writes checkpoints, metrics, label sets and the log."""
    return rank() == 0


def active() -> bool:
    return world() > 1


def setup(device: torch.device) -> torch.device:
    """Join the torchrun process group (NCCL on CUDA, Gloo on the CPU) and return this rank's device."""
    if int(os.environ.get("WORLD_SIZE", "1") or 1) <= 1:
        return device
    if not torch.distributed.is_available():
        raise ReachError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0") or 0)
        if local >= torch.cuda.device_count():
            raise ReachError(f"LOCAL_RANK {local}: only {torch.cuda.device_count()} CUDA devices on this node")
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not torch.distributed.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        kwargs = {"device_id": device} if device.type == "cuda" else {}
        torch.distributed.init_process_group(backend=backend, timeout=TIMEOUT, **kwargs)
    return device


def refuse(stage: str) -> None:
    """Stages that run in one process say so under torchrun instead of doing the work K times."""
    if int(os.environ.get("WORLD_SIZE", "1") or 1) > 1:
        raise ReachError(f"reach {stage} runs in one process; under torchrun only pretrain, curriculum, finetune "
                         "and verify share their work (gen-mpc shards with --shard i/n)")


def share(n: int, pieces: int = 1) -> list[slice]:
    """This rank's ``pieces`` slices of a global batch of ``n``: the batch is cut into K x pieces near-equal
    parts in order (as ``torch.tensor_split``), and rank r holds parts r x pieces .. (r + 1) x pieces - 1.
    K = 1 with pieces = k and K = k with pieces = 1 cut the batch the same way."""
    return slices(n, pieces, rank(), world())


def on_main(work) -> None:
    """``work()`` on rank 0 only (a write); every rank goes on once it is done."""
    if is_main():
        work()
    barrier()


def all_reduce_sum(tensors: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """The sums over ranks of ``tensors`` (one flat all-reduce per dtype); the tensors themselves outside
    torchrun."""
    if not active():
        return list(tensors)
    out: list[torch.Tensor | None] = [None] * len(tensors)
    for dtype in dict.fromkeys(t.dtype for t in tensors):
        idx = [i for i, t in enumerate(tensors) if t.dtype == dtype]
        flat = torch.cat([tensors[i].reshape(-1) for i in idx])
        torch.distributed.all_reduce(flat)
        at = 0
        for i in idx:
            out[i] = flat[at:at + tensors[i].numel()].view_as(tensors[i])
            at += tensors[i].numel()
    return out  # type: ignore[return-value]


def broadcast_parameters(module: torch.nn.Module) -> None:
    """Rank 0's weights on every rank (they start equal from the one seed; this makes sure of it)."""
    if active():
        for p in module.state_dict().values():
            torch.distributed.broadcast(p, 0)


def gather_objects(obj) -> list:
    """Every rank's ``obj``, in rank order, on every rank (label pieces: a few MB)."""
    if not active():
        return [obj]
    out: list = [None] * world()
    torch.distributed.all_gather_object(out, obj)
    return out


def barrier() -> None:
    if active():
        torch.distributed.barrier()

