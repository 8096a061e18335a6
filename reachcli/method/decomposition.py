"""Exact ground truth by decomposition, for systems that split into independently controlled pairs.

When the state is (x0, x1, ..., xk), x0 evolves on its own and each x_i has its own input and only
sees x0, min over u of sum_i l_i(x(tau)) (or of max_i) splits into 2-D problems for a fixed tau.
Hence V(x, t) = min over tau in [0, T - t] of combine_i W(tau, x0, x_i), where W(tau, .) is the 2-D
value of the pair target at exactly time-to-go tau: the grid solver without the min with l. W is
solved once on a 2-D grid at every stored tau; the minimum over tau uses W's linear interpolation
in tau, whose minimum on [0, s] lies at a stored tau or at s itself.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from reachcli.config import GroundTruthConfig
from reachcli.errors import ReachError
from reachcli.method import groundtruth as gt
from reachcli.method.valuefn import ValueFunction, locate
from systems.base import System


def solve_pairs(system: System, cfg: GroundTruthConfig, device, dtype, on_step=None, fast: bool = True):
    """W on the pair grid at every stored time: ``(axes, times, W, stats, decomposition)`` (``fast``: see
    :func:`reachcli.method.groundtruth.solve`)."""
    dec = system.decomposition()
    if dec is None:
        raise ReachError(f"ground-truth: {system.name} has no decomposition (use ground_truth.method: grid)")
    sub = dec["subsystem"]
    if abs(float(sub.horizon) - float(system.horizon)) > 1e-12:
        raise ReachError(f"ground-truth: {system.name}'s pair subsystem has another horizon")
    grid = gt.make_grid(sub, cfg, device, dtype)
    times, values, stats = gt.solve(sub, grid, cfg, on_step, obstacle=False, fast=fast)
    axes = [a.cpu().numpy().astype(np.float64) for a in grid.axes]
    return axes, times, values, stats, dec


class DecomposedValueFunction(ValueFunction):
    """V(x, t) = min over tau <= T - t of combine_i W(tau, x_a, x_b) from a pair grid ``W [K, n0, n1]``."""

    def __init__(self, system: System, axes, times, values, attrs: dict | None = None, device="cpu",
                 chunk: int = 8192, dtype=torch.float32) -> None:
        dec = system.decomposition()
        if dec is None:
            raise ReachError(f"{system.name} has no decomposition; this ground-truth file does not fit it")
        self.system, self.attrs, self.chunk = system, attrs or {}, chunk
        self.device = torch.device(device)
        self.pairs = torch.as_tensor(dec["pairs"], dtype=torch.long, device=self.device)  # [P, 2]
        self.combine = dec["combine"]
        if self.combine not in ("sum", "max"):
            raise ReachError(f"decomposition combine must be sum or max, got {self.combine!r}")
        tau = float(system.horizon) - np.asarray(times, dtype=np.float64)  # time-to-go of each slice
        order = np.argsort(tau)
        self.tau = torch.as_tensor(tau[order], dtype=torch.float64, device=self.device)
        if len(self.tau) < 2 or float(self.tau[0]) > 1e-9:
            raise ReachError("a decomposition ground truth needs W at time-to-go 0 and later slices")
        w = torch.as_tensor(np.asarray(values)[order], dtype=dtype, device=self.device)
        self.shape = tuple(w.shape[1:])
        # cells x times: one contiguous gather per grid corner fetches W at every tau
        self.w = w.reshape(len(self.tau), -1).T.contiguous()  # [n0 * n1, K]
        self.axes = [torch.as_tensor(a, dtype=torch.float64, device=self.device) for a in axes]
        self.periodic = [i in dec["subsystem"].angle_dims for i in range(2)]

    def _sums(self, x: torch.Tensor) -> torch.Tensor:
        """combine_i W(tau_k, x_a, x_b) at every stored tau: ``[B, K]``.

        A sum is one sparse-dense product (each state's row holds the 4 bilinear weights of each
        pair), about 20x faster than gathering ``[B, P, K]``; a max, or a gradient, gathers.
        """
        a = x[:, self.pairs[:, 0]]  # [B, P]
        b = x[:, self.pairs[:, 1]]
        i0, i1, wi = locate(a, self.axes[0], self.periodic[0])
        j0, j1, wj = locate(b, self.axes[1], self.periodic[1])
        n1 = self.shape[1]
        dt = self.w.dtype
        wi, wj = wi.to(dt), wj.to(dt)
        corners = (i0 * n1 + j0, i0 * n1 + j1, i1 * n1 + j0, i1 * n1 + j1)
        wts = ((1 - wi) * (1 - wj), (1 - wi) * wj, wi * (1 - wj), wi * wj)
        if self.combine == "sum" and not x.requires_grad:
            nb, npair = a.shape
            cols = torch.stack(corners, -1).reshape(-1)
            vals = torch.stack(wts, -1).reshape(-1)
            crow = torch.arange(0, nb * 4 * npair + 1, 4 * npair, device=x.device)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
                mat = torch.sparse_csr_tensor(crow, cols, vals, size=(nb, self.w.shape[0]), check_invariants=False)
                return mat @ self.w
        v = None
        for idx, wt in zip(corners, wts, strict=True):
            term = torch.index_select(self.w, 0, idx.reshape(-1)).reshape(*idx.shape, -1) * wt.unsqueeze(-1)
            v = term if v is None else v + term  # [B, P, K]
        return v.sum(1) if self.combine == "sum" else v.amax(1)

    def _value(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        s = (float(self.system.horizon) - t).clamp(0, float(self.tau[-1]))  # time-to-go
        sums = self._sums(x).to(torch.float64)  # [B, K]
        allowed = self.tau[None] <= s[:, None] + 1e-12
        best = torch.where(allowed, sums, torch.full_like(sums, torch.inf)).amin(1)
        # the end point tau = s, between two stored slices (linear in tau)
        k = (torch.searchsorted(self.tau, s, right=True) - 1).clamp(0, len(self.tau) - 2)
        w = ((s - self.tau[k]) / (self.tau[k + 1] - self.tau[k])).clamp(0, 1)
        rows = torch.arange(x.shape[0], device=x.device)
        end = (1 - w) * sums[rows, k] + w * sums[rows, k + 1]
        return torch.minimum(best, end)

    def value(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        t, x = self._check(t, x, self.system.state_dim)
        t = t.to(torch.float64)
        xd = x.to(torch.float64)
        outs = [self._value(t[i:i + self.chunk], xd[i:i + self.chunk]) for i in range(0, x.shape[0], self.chunk)]
        out = torch.cat(outs) if outs else torch.zeros(0, dtype=torch.float64, device=self.device)
        return out.to(x.dtype if x.is_floating_point() else torch.float32)
