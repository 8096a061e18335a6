"""Remark 2: more labels along each optimal trajectory, up to the step where l is smallest.

For a trajectory x_0..x_H (from t0, step dt) with l_k = l(x_k) and k* = argmin_k l_k, the state
x_i at t0 + i dt gets the label min_{k >= i} l_k for every i < k* (spec 2.4): there it equals the
trajectory's own cost, a true cost of a concrete control sequence. Steps at or after the minimum
are dropped (the controls after it were never optimised) and so is the final state.

reach_avoid: the path cost from x_i, C_i = min_{k >= i} max(l_k, max_{i <= j <= k} -g_j), by the backward
recursion C_i = max(-g_i, min(l_i, C_{i+1})), for every i before the step k* where the running cost
max(l_k, max_{j <= k} -g_j) is smallest (the tail's true cost, at most the whole path's).
"""

from __future__ import annotations

import numpy as np
import torch

from systems.base import System


def bootstrap_labels(
    system: System,
    traj_x: np.ndarray,
    traj_t0: np.ndarray,
    dt: float,
    keep_initial: bool = False,
    box_margin: float = 0.01,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels ``(t [N], x [N, n], v [N])`` from NaN-padded trajectories ``[M, H+1, n]``."""
    xs = torch.from_numpy(np.asarray(traj_x, dtype=np.float32))
    m, h1, n = xs.shape
    valid = ~torch.isnan(xs).any(-1)  # [M, H+1]
    lx = system.boundary(torch.nan_to_num(xs, nan=0.0))
    # the optimiser's direction does not matter here: labels are the suffix minimum of l
    lx = torch.where(valid, lx, torch.inf)
    if system.mode == "reach_avoid":
        suffix, kstar = _reach_avoid_suffix(system, xs, valid, lx)
    else:
        suffix = torch.flip(torch.cummin(torch.flip(lx, [1]), 1).values, [1])  # min_{k >= i} l_k
        kstar = lx.argmin(1)  # first index of the minimum
    idx = torch.arange(h1)
    keep = (idx[None, :] < kstar[:, None]) & valid  # i < k* <= last: never the final state
    if keep_initial:
        keep[:, 0] |= valid[:, 0]
    sb = system.state_bounds.to(torch.float32)
    inside = ((xs >= sb[:, 0] - box_margin) & (xs <= sb[:, 1] + box_margin)).all(-1)
    keep &= inside & torch.isfinite(suffix)
    rows, cols = torch.nonzero(keep, as_tuple=True)
    t = np.asarray(traj_t0, dtype=np.float64)[rows.numpy()] + cols.numpy().astype(np.float64) * dt
    return t.astype(np.float32), xs[rows, cols].numpy(), suffix[rows, cols].numpy().astype(np.float32)


def _reach_avoid_suffix(system: System, xs: torch.Tensor, valid: torch.Tensor,
                        lx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The tail path costs C_i ``[M, H+1]`` (inf past a trajectory's end) and k*, the first step where the running
    reach-avoid cost is smallest."""
    ng = torch.where(valid, -system.obstacle(torch.nan_to_num(xs, nan=0.0)), -torch.inf)
    suffix = torch.empty_like(lx)
    nxt = torch.full_like(lx[:, 0], torch.inf)
    for i in range(lx.shape[1] - 1, -1, -1):
        nxt = torch.where(valid[:, i], torch.maximum(ng[:, i], torch.minimum(lx[:, i], nxt)), nxt)
        suffix[:, i] = torch.where(valid[:, i], nxt, torch.inf)
    running = torch.maximum(lx, torch.cummax(ng, 1).values)
    return suffix, running.argmin(1)
