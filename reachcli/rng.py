"""Random streams derived from (seed, keys): every stage, refinement and MPC batch draws its own, so a
rerun, a resumed run or one shard of many gives the same numbers whatever else ran before it."""

from __future__ import annotations

import numpy as np
import torch


def stream_seed(seed: int, *keys: int) -> int:
    """A 63-bit seed for the stream ``(seed, *keys)`` (a stage's own generator)."""
    state = np.random.SeedSequence([int(seed), *map(int, keys)]).generate_state(2, dtype=np.uint32)
    return int(state[0]) << 31 | int(state[1]) >> 1


def generator(device, seed: int) -> torch.Generator:
    """A torch generator on ``device`` seeded with ``seed``."""
    g = torch.Generator(device=device)
    g.manual_seed(seed)
    return g


def batch_generator(seed: int, batch: int, device) -> torch.Generator:
    """The generator of MPC (or policy-label) batch ``batch``: any shard reproduces its batches of the full
    run. (A 64-bit seed from the same SeedSequence: kept as it was, so label sets repeat bit for bit.)"""
    state = np.random.SeedSequence([int(seed), int(batch)]).generate_state(2, dtype=np.uint32)
    return generator(device, int(state[0]) << 32 | int(state[1]))
