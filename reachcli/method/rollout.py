"""Integration of a system and closed-loop rollouts of a learned safe policy.

One step (:func:`step`) serves the MPC, the finetune's policy labels, verification and the plots,
and one policy step (:func:`policy_step`: the value function queried at the box-clipped state, the
dynamics on the true one) serves every closed loop, so a plotted trajectory is the one verify counted.

A game's closed loop also takes an opponent, ``disturbance(k, x) -> d`` at step k: none (one-player systems,
and a game played against d = 0), the learned value's d* (:func:`learned_disturbance`) or a given sequence
(:func:`sequence_disturbance`, e.g. of :func:`sample_disturbances`). Without one every function runs exactly
the operations it ran before games existed. A rollout's cost is :meth:`System.path_cost` (min_k l for avoid
and reach, kept in that arithmetic; the running reach-avoid cost for reach_avoid: :class:`PathCost`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from systems.base import System

INTEGRATORS = ("euler", "rk4")


Disturbance = Callable[[int, torch.Tensor], torch.Tensor]  # (step k, state [..., n]) -> d [..., k]


def step(system: System, x: torch.Tensor, u: torch.Tensor, dt: float, method: str = "euler",
         d: torch.Tensor | None = None) -> torch.Tensor:
    """One integration step with the control (and the disturbance ``d``, if any) held, made canonical (angles
    wrapped, quaternions renormalised).

    ``euler`` is the paper's and the reference's; ``rk4`` (as in the reference's later branch) removes
    Euler's O(dt) bias, e.g. the 0.12 m by which Euler at dt = 0.02 shortens a 1.2 s free fall.
    """
    def f(xx: torch.Tensor) -> torch.Tensor:
        return system.dynamics(xx, u) if d is None else system.dynamics(xx, u, d)
    if method == "euler":
        return system.wrap_state(x + dt * f(x))
    if method != "rk4":
        raise ValueError(f"unknown integrator {method!r} (expected one of {INTEGRATORS})")
    k1 = f(x)  # x + a k as one add with alpha: half the passes over the states
    k2 = f(torch.add(x, k1, alpha=0.5 * dt))
    k3 = f(torch.add(x, k2, alpha=0.5 * dt))
    k4 = f(torch.add(x, k3, alpha=dt))
    return system.wrap_state(torch.add(x, torch.add(k1 + k4, k2 + k3, alpha=2.0), alpha=dt / 6))


def clip_to_box(system: System, x: torch.Tensor) -> torch.Tensor:
    """States clipped to the training box (where a learned value function is queried)."""
    sb = system.state_bounds.to(x)
    return torch.maximum(torch.minimum(x, sb[:, 1]), sb[:, 0])


class PathCost:
    """A path's cost accumulated step by step, as :meth:`System.path_cost` computes it at once: min_k l(x_k) for
    avoid and reach (the same ``torch.minimum`` chain as before reach-avoid existed), and for reach_avoid
    min_k max(l(x_k), G_k) with G_k = max_{j <= k} -g(x_j) the running obstacle term."""

    def __init__(self, system: System, x: torch.Tensor) -> None:
        self.system = system
        self.lx = system.boundary(x)  # the last l (finiteness checks read it)
        if system.mode == "reach_avoid":
            self.g = -system.obstacle(x)
            self.cost = torch.maximum(self.lx, self.g)
        else:
            self.g = None
            self.cost = self.lx

    def add(self, x: torch.Tensor, where: torch.Tensor | None = None) -> torch.Tensor:
        """Count state x (only where ``where`` is true, if given); the new cost."""
        lx = self.lx = self.system.boundary(x)
        if self.g is None:
            new = torch.minimum(self.cost, lx)
            self.cost = new if where is None else torch.where(where, new, self.cost)
            return self.cost
        g = torch.maximum(self.g, -self.system.obstacle(x))
        new = torch.minimum(self.cost, torch.maximum(lx, g))
        if where is None:
            self.g, self.cost = g, new
        else:
            self.g, self.cost = torch.where(where, g, self.g), torch.where(where, new, self.cost)
        return self.cost

    def end(self, terminal: torch.Tensor) -> torch.Tensor:
        """The cost with a terminal value V(x_end) counted as the rest of the path (reach_avoid: max(V, G))."""
        tail = terminal if self.g is None else torch.maximum(terminal, self.g)
        return torch.minimum(self.cost, tail)


def learned_disturbance(system: System, vf, t0, dt: float) -> Disturbance:
    """The learned value's opponent: d*(t, x) = ``optimal_disturbance(x, grad V)`` at the box-clipped state and
    t = t0 + k dt (``t0`` a number, or a tensor broadcastable to the states' batch shape): d* = argmin_d
    <grad V, f> for avoid, argmax for reach and reach_avoid."""
    def d(k: int, x: torch.Tensor) -> torch.Tensor:
        t = (torch.as_tensor(t0, dtype=x.dtype, device=x.device) + k * dt).expand(x.shape[:-1]).reshape(-1)
        flat = clip_to_box(system, x.reshape(-1, x.shape[-1]))
        return vf.disturbance(t, flat).to(x.dtype).reshape(*x.shape[:-1], system.disturbance_dim)
    return d


def sequence_disturbance(system: System, seq: torch.Tensor) -> Disturbance:
    """A given (open-loop) opponent: ``seq [K, ..., k]`` time-major, step k plays ``seq[k]`` clipped to the
    disturbance box at the state (a no-op for a static box)."""
    def d(k: int, x: torch.Tensor) -> torch.Tensor:
        lo, hi = system.disturbance_box(x)
        return torch.maximum(torch.minimum(seq[k].to(x.dtype).expand(lo.shape), hi), lo)
    return d


def sample_disturbances(system: System, shape: tuple[int, ...], n_steps: int, g: torch.Generator, device=None,
                        dtype=torch.float32, blocks: int = 4) -> torch.Tensor:
    """Random opponents ``[n_steps, *shape, k]``: each sequence plays a random corner of the disturbance box
    (every component at its low or high end, the extreme points where a game's worst disturbance lies), a fresh
    corner on each of ``blocks`` equal blocks of the horizon (so it can switch sides a few times)."""
    db = system.disturbance_bounds.to(device=device, dtype=dtype)
    nb = max(1, min(blocks, n_steps))
    corners = torch.rand((nb, *shape, system.disturbance_dim), generator=g, device=device, dtype=dtype) < 0.5
    d = torch.where(corners, db[:, 1], db[:, 0])
    block = (torch.arange(n_steps, device=device) * nb) // max(n_steps, 1)
    return d[block]


def steps_to_end(horizon: float, t0: float, dt: float) -> int:
    """The number of steps of ``dt`` from ``t0`` to ``horizon``; refused when dt does not divide the span."""
    k = (horizon - t0) / dt
    if abs(k - round(k)) > 1e-6 * max(1.0, k):
        raise ValueError(f"dt = {dt:g} does not divide the span [{t0:g}, {horizon:g}]")
    return int(round(k))


def closed_loop_step(system: System, control: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], t: torch.Tensor,
                     x: torch.Tensor, dt: float, method: str = "euler", d: torch.Tensor | None = None) -> torch.Tensor:
    """One step of a feedback ``control(t, x)`` queried at the box-clipped state, clamped to the state's control
    caps, with the true dynamics (the eager and the compiled policy step alike) and the disturbance ``d``."""
    u = system.clamp_control(x, control(t, clip_to_box(system, x)).to(x.dtype))
    return step(system, x, u, dt, method, d)


def policy_step(system: System, vf, t: float, x: torch.Tensor, dt: float, method: str = "euler",
                d: torch.Tensor | None = None) -> torch.Tensor:
    """One step of the learned safe policy: the value function at the box-clipped state, the true dynamics."""
    tt = torch.full((x.shape[0],), t, dtype=x.dtype, device=x.device)
    return closed_loop_step(system, vf.safe_control, tt, x, dt, method, d)


def policy_rollout(system: System, vf, x0: torch.Tensor, t0: float, dt: float, method: str = "euler",
                   keep_path: bool = False, disturbance: Disturbance | None = None,
                   ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``(cost, path)``: the path cost (:meth:`System.path_cost`) along the safe policy from ``t0`` to T against
    the opponent ``disturbance`` (none by default), and the states ``[K + 1, B, n]`` with ``keep_path``. A rollout
    whose state or l ever becomes non-finite gets the cost NaN (a violation)."""
    x = x0
    acc = PathCost(system, x)
    finite = torch.isfinite(x).all(-1) & torch.isfinite(acc.cost)
    path = [x] if keep_path else None
    n_steps = steps_to_end(float(system.horizon), t0, dt)
    stepper = getattr(vf, "policy_stepper", None)  # a network's compiled step, for big float32 rollouts
    fast = (stepper(dt, method, x0.shape[0] * n_steps) if stepper is not None and x0.dtype == torch.float32
            and disturbance is None else None)
    for k in range(n_steps):
        if fast is not None:
            x = fast(t0 + k * dt, x)
        else:
            d = disturbance(k, x) if disturbance is not None else None
            x = policy_step(system, vf, t0 + k * dt, x, dt, method, d)
        acc.add(x)
        finite &= torch.isfinite(x).all(-1) & torch.isfinite(acc.lx)
        if keep_path:
            path.append(x)
    cost = torch.where(finite, acc.cost, torch.full_like(acc.cost, math.nan))
    return cost, (torch.stack(path) if keep_path else None)


def rollout_costs(system: System, vf, x0: torch.Tensor, dt: float, chunk: int = 100_000,
                  method: str = "euler", opponent=None) -> torch.Tensor:
    """Costs of the safe policy from t = 0 over [0, T] for every state of ``x0``, ``chunk`` states at a time;
    ``opponent(x0_chunk, offset)`` gives each chunk's disturbance (None: none)."""
    out = [policy_rollout(system, vf, x0[i:i + chunk], 0.0, dt, method,
                          disturbance=None if opponent is None else opponent(x0[i:i + chunk], i))[0]
           for i in range(0, x0.shape[0], chunk)]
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
    disturbance: Disturbance | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """States ``[B, H+1, n]`` and executed controls ``[B, H, m]`` of control sequences ``[B, H, m]``, NaN past
    each state's own horizon ``steps``. With ``policy(t, x)``, steps ``h >= switch`` use the policy instead;
    ``disturbance(h, x)`` is the opponent (none by default)."""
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
        x = step(system, x, u, dt, method, None if disturbance is None else disturbance(h, x))
        us.append(u)
        xs.append(x)
    traj_x, traj_u = torch.stack(xs, 1), torch.stack(us, 1)
    idx = torch.arange(h_max + 1, device=x0.device)
    traj_x = torch.where((idx[None, :] <= steps[:, None]).unsqueeze(-1), traj_x, math.nan)
    traj_u = torch.where((idx[None, :h_max] < steps[:, None]).unsqueeze(-1), traj_u, math.nan)
    return traj_x, traj_u
