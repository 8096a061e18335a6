"""Losses of Alg. 2: data (Eq. 9), HJB-VI residual (Eq. 10), false-positive-weighted data (Eq. 13).

All losses are **means** over their points (the reference sums them), so a loss's scale, and
lambda's gradient-norm rule below, do not depend on how many points a step draws.
"""

from __future__ import annotations

import torch

from systems.base import System


def data_loss(v: torch.Tensor, target: torch.Tensor, kind: str = "l1") -> torch.Tensor:
    """Eq. 9: mean |V_theta - V_hat| (``l1``, the reference's default) or its square (``l2``)."""
    err = v - target
    return err.abs().mean() if kind == "l1" else (err**2).mean()


def pde_residual(system: System, x: torch.Tensor, v: torch.Tensor, dvdt: torch.Tensor,
                 dvdx: torch.Tensor) -> torch.Tensor:
    """Eq. 10 in the paper's clock: min(dV/dt + H(x, grad V), l(x) - V), for avoid and reach alike; H is the
    game Hamiltonian where the system has a disturbance (``system.hamiltonian`` optimises both players).

    reach_avoid takes DeepReach's ``brat_hjivi`` form (Fisac et al. 2015) with both sets enforced:
    max(min(dV/dt + H, l - V), -g - V), zero where V is the reach-avoid value (V <= l where the target
    ends the game, V >= -g everywhere, equality with -g on the obstacle).
    """
    res = torch.minimum(dvdt + system.hamiltonian(x, dvdx), system.boundary(x) - v)
    if system.mode != "reach_avoid":
        return res
    return torch.maximum(res, -system.obstacle(x) - v)


def pde_loss(residual: torch.Tensor) -> torch.Tensor:
    """Mean |residual|."""
    return residual.abs().mean()


def finetune_loss(system: System, v: torch.Tensor, target: torch.Tensor, lambda_fp: float = 100.0,
                  kind: str = "l1") -> torch.Tensor:
    """Eq. 13 as the reference runs it: |V - V_hat| everywhere plus lambda_FP |V - V_hat| |V| on false positives."""
    err = (v - target).abs() if kind == "l1" else (v - target) ** 2
    fp = system.false_positive(v, target)
    return (err + lambda_fp * torch.where(fp, err * v.abs(), torch.zeros_like(err))).mean()


def grad_mean_abs(loss: torch.Tensor, params: list[torch.Tensor]) -> torch.Tensor:
    """mean |d loss / d theta| over all parameters (one extra backward pass)."""
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    flat = [g.abs().reshape(-1) for g in grads if g is not None]
    return torch.cat(flat).mean() if flat else torch.zeros((), device=loss.device)


def update_lambda(lam: float, g_pde: float, g_data: float, importance: float = 1.0, cap: float = 1e5,
                  ema: float = 0.9) -> float:
    """Alg. 2 line 10 (spec 3): lambda <- min(0.9 lambda + 0.1 kappa |grad L_PDE| / |grad L_data|, cap)."""
    return min(ema * lam + (1 - ema) * importance * g_pde / (g_data + 1e-16), cap)
