"""Integration of a system and closed-loop rollouts of a learned safe policy.

One step (:func:`step`) serves the MPC, the finetune's policy labels, verification and the plots,
and one policy step (:func:`policy_step`: the value function queried at the box-clipped state, the
dynamics on the true one) serves every closed loop, so a plotted trajectory is the one verify counted.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from systems.base import System

INTEGRATORS = ("euler", "rk4")


def step(system: System, x: torch.Tensor, u: torch.Tensor, dt: float, method: str = "euler") -> torch.Tensor:
    """One integration step with the control held, made canonical (angles wrapped, quaternions renormalised).

    ``euler`` is the paper's and the reference's; ``rk4`` (as in the reference's later branch) removes
    Euler's O(dt) bias, e.g. the 0.12 m by which Euler at dt = 0.02 shortens a 1.2 s free fall.
    """
    if method == "euler":
        return system.wrap_state(x + dt * system.dynamics(x, u))
    if method != "rk4":
        raise ValueError(f"unknown integrator {method!r} (expected one of {INTEGRATORS})")
    k1 = system.dynamics(x, u)  # x + a k as one add with alpha: half the passes over the states
    k2 = system.dynamics(torch.add(x, k1, alpha=0.5 * dt), u)
    k3 = system.dynamics(torch.add(x, k2, alpha=0.5 * dt), u)
    k4 = system.dynamics(torch.add(x, k3, alpha=dt), u)
    return system.wrap_state(torch.add(x, torch.add(k1 + k4, k2 + k3, alpha=2.0), alpha=dt / 6))


def clip_to_box(system: System, x: torch.Tensor) -> torch.Tensor:
    """States clipped to the training box (where a learned value function is queried)."""
    sb = system.state_bounds.to(x)
    return torch.maximum(torch.minimum(x, sb[:, 1]), sb[:, 0])


def steps_to_end(horizon: float, t0: float, dt: float) -> int:
    """The number of steps of ``dt`` from ``t0`` to ``horizon``; refused when dt does not divide the span."""
    k = (horizon - t0) / dt
    if abs(k - round(k)) > 1e-6 * max(1.0, k):
        raise ValueError(f"dt = {dt:g} does not divide the span [{t0:g}, {horizon:g}]")
    return int(round(k))


def closed_loop_step(system: System, control: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], t: torch.Tensor,
                     x: torch.Tensor, dt: float, method: str = "euler") -> torch.Tensor:
    """One step of a feedback ``control(t, x)`` queried at the box-clipped state, clamped to the state's control
    caps, with the true dynamics (the eager and the compiled policy step alike)."""
    u = system.clamp_control(x, control(t, clip_to_box(system, x)).to(x.dtype))
    return step(system, x, u, dt, method)


def policy_step(system: System, vf, t: float, x: torch.Tensor, dt: float, method: str = "euler") -> torch.Tensor:
    """One step of the learned safe policy: the value function at the box-clipped state, the true dynamics."""
    tt = torch.full((x.shape[0],), t, dtype=x.dtype, device=x.device)
    return closed_loop_step(system, vf.safe_control, tt, x, dt, method)


def policy_rollout(system: System, vf, x0: torch.Tensor, t0: float, dt: float, method: str = "euler",
                   keep_path: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``(cost, path)``: min_k l(x_k) along the safe policy from ``t0`` to T, and the states ``[K + 1, B, n]``
    with ``keep_path``. A rollout whose state or l ever becomes non-finite gets the cost NaN (a violation)."""
    x = x0
    cost = system.boundary(x)
    finite = torch.isfinite(x).all(-1) & torch.isfinite(cost)
    path = [x] if keep_path else None
    n_steps = steps_to_end(float(system.horizon), t0, dt)
    stepper = getattr(vf, "policy_stepper", None)  # a network's compiled step, for big float32 rollouts
    fast = stepper(dt, method, x0.shape[0] * n_steps) if stepper is not None and x0.dtype == torch.float32 else None
    for k in range(n_steps):
        x = fast(t0 + k * dt, x) if fast is not None else policy_step(system, vf, t0 + k * dt, x, dt, method)
        lx = system.boundary(x)
        finite &= torch.isfinite(x).all(-1) & torch.isfinite(lx)
        cost = torch.minimum(cost, lx)
        if keep_path:
            path.append(x)
    cost = torch.where(finite, cost, torch.full_like(cost, math.nan))
    return cost, (torch.stack(path) if keep_path else None)


def rollout_costs(system: System, vf, x0: torch.Tensor, dt: float, chunk: int = 100_000,
                  method: str = "euler") -> torch.Tensor:
    """Costs of the safe policy from t = 0 over [0, T] for every state of ``x0``, ``chunk`` states at a time."""
    out = [policy_rollout(system, vf, x0[i:i + chunk], 0.0, dt, method)[0] for i in range(0, x0.shape[0], chunk)]
    return torch.cat(out) if out else torch.zeros(0, device=x0.device)


def rollout_trajectory(
    system: System,
    x0: torch.Tensor,
    controls: torch.Tensor,
    steps: torch.Tensor,
    dt: float,
    policy: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    t0: torch.Tensor | None = None,
    switch: torch.Tensor | None = None,
    method: str = "euler",
) -> tuple[torch.Tensor, torch.Tensor]:
    """States ``[B, H+1, n]`` and executed controls ``[B, H, m]`` of control sequences ``[B, H, m]``, NaN past
    each state's own horizon ``steps``. With ``policy(t, x)``, steps ``h >= switch`` use the policy instead."""
    b, h_max, _ = controls.shape
    xs = [x0]
    us = []
    x = x0
    for h in range(h_max):
        u = controls[:, h, :]
        if policy is not None and bool((switch <= h).any()):  # no policy query before any state switches
            t = t0 + h * dt
            u = torch.where((switch <= h).unsqueeze(-1), policy(t, clip_to_box(system, x)), u)
        u = system.clamp_control(x, u)
        x = step(system, x, u, dt, method)
        us.append(u)
        xs.append(x)
    traj_x, traj_u = torch.stack(xs, 1), torch.stack(us, 1)
    idx = torch.arange(h_max + 1, device=x0.device)
    traj_x = torch.where((idx[None, :] <= steps[:, None]).unsqueeze(-1), traj_x, math.nan)
    traj_u = torch.where((idx[None, :h_max] < steps[:, None]).unsqueeze(-1), traj_u, math.nan)
    return traj_x, traj_u
