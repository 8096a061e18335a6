"""Small systems with known answers, for tests (and as an example of a user's own system module)."""

from __future__ import annotations

import torch

from systems.base import ControlAffineSystem


class DoubleIntegrator(ControlAffineSystem):
    """dx1 = x2, dx2 = u, |u| <= 1, l(x) = x1: a wall at x1 = 0 (avoid) or a target x1 <= 0 (reach).

    Avoid: full braking (u = +1) is optimal at every instant, so V(x, t) = min over s in [0, T - t]
    of x1 + x2 s + s^2 / 2. Reach: u = -1, V = min over s of x1 + x2 s - s^2 / 2.
    """

    name = "double_integrator"
    state_names = ("x1", "x2")
    control_names = ("u",)
    description = "double integrator with a wall (test system)"

    def __init__(self, mode: str = "avoid", horizon: float = 1.0) -> None:
        self.mode = mode
        self.horizon = float(horizon)
        super().__init__()

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([[-1.0, 2.0], [-2.0, 2.0]], dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-1.0, 1.0]], dtype=torch.float64)

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([x[..., 1], torch.zeros_like(x[..., 1])], -1)

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        zero, one = torch.zeros_like(x[..., 0]), torch.ones_like(x[..., 0])
        return torch.stack([zero, one], -1).unsqueeze(-1)

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., 0]

    def analytic_value(self, t: torch.Tensor, x: torch.Tensor, n: int = 4001) -> torch.Tensor:
        s = torch.linspace(0, 1, n, dtype=x.dtype)[None] * (self.horizon - t)[:, None]
        acc = 0.5 if self.mode == "avoid" else -0.5
        return (x[:, :1] + x[:, 1:2] * s + acc * s**2).min(1).values


class Pendulum(ControlAffineSystem):
    """A torque-limited pendulum (angle wraps): exercises angle_dims and a nonlinear f0."""

    name = "pendulum"
    state_names = ("theta", "omega")
    control_names = ("tau",)
    angle_dims = (0,)
    horizon = 1.0

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([[-3.14159, 3.14159], [-4.0, 4.0]], dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-2.0, 0.5]], dtype=torch.float64)

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([x[..., 1], -9.8 * torch.sin(x[..., 0])], -1)

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([torch.zeros_like(x[..., 0]), 1.0 + 0.5 * torch.cos(x[..., 0])], -1).unsqueeze(-1)

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        return 1.0 - x[..., 0].abs()


class FarWall(DoubleIntegrator):
    """The double integrator with its wall at x1 = -10: no state of the box can reach it within T (l > 0 on
    every trajectory from the box), so a braking policy verifies the whole box."""

    name = "far_wall"

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., 0] + 10.0


class Blowup(ControlAffineSystem):
    """dx = x^3 from x in [1, 2]: every trajectory escapes to infinity before T = 1 (at 1 / (2 x0^2)), while
    l = 1 stays finite and positive; only a check of the states themselves sees the failure."""

    name = "blowup"
    state_names = ("x",)
    control_names = ("u",)
    horizon = 1.0

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([[1.0, 2.0]], dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-1.0, 1.0]], dtype=torch.float64)

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        return x**3

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(x).unsqueeze(-1)

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ones_like(x[..., 0])


# ---- known answers for the drone2d and a re-integration of stored controls (test helpers) ---------------
def drone2d_exact(z, vz, k, tau=1.2, g: float = 9.8, iters: int = 80) -> torch.Tensor:
    """The exact drone2d value V = max_u min_{s <= tau} l(x(s)), tau = T - t, everywhere in closed form (up to a
    bisection for one switch time).

    l = min(z, 3 - z), so V is min(lowest z, 3 - highest z) along the best path, and the best path is known:

    * K = 0 (free fall, the control has no effect): the concave ballistic path z + vz s - g s^2 / 2; its lowest
      point is an end of [0, tau], its highest the apex (clipped to [0, tau]).
    * vz <= 0, any K: full thrust up (acceleration K - g) is pointwise the highest path, so no control has a
      higher lowest point; it is followed until the velocity is zero (only if K > g, then hover, so the
      highest point stays z) or to tau. V = min(3 - z, that lowest point).
    * vz > 0 and K >= g: full thrust down (deceleration K + g) is pointwise the lowest path, so no control has
      a lower apex z + vz^2 / (2 (K + g)) (reached at vz / (K + g), clipped to tau); after it the drone hovers
      (K >= g), so the lowest point stays z. V = min(z, 3 - apex). No condition on where the apex is.
    * vz > 0 and 0 < K < g: every path is concave (the acceleration K u - g < 0), so its lowest point is z or
      z(tau). Braking for the ceiling lowers z(tau): the best path thrusts down until a switch time sigma, then
      up (:func:`drone2d_switch`); a later switch lowers the path pointwise, so 3 - apex rises and z(tau) falls
      with sigma, and the best sigma is where they cross (or an end of [0, tau]).
    """
    z, vz, k, tau = torch.broadcast_tensors(*(torch.as_tensor(a, dtype=torch.float64) for a in (z, vz, k, tau)))

    def path(acc, s):
        return z + vz * s + 0.5 * acc * s**2

    free = k == 0
    up = k - g
    s_low = torch.where(up > 0, torch.minimum(-vz / up.clamp_min(1e-12), tau), tau)
    s_top = torch.minimum(vz.clamp_min(0) / (k + g), tau)
    s_apex = torch.minimum(vz.clamp_min(0) / g, tau)
    zmin = torch.where(free, torch.minimum(z, path(-g, tau)), torch.where(vz <= 0, path(up, s_low), z))
    zmax = torch.where(free, path(-g, s_apex), torch.where(vz <= 0, z, path(-(k + g), s_top)))
    simple = torch.minimum(zmin, 3.0 - zmax)
    sigma = drone2d_switch(z, vz, k, tau, g, iters)  # iters: the bisection's (80: to float64's precision)
    low, top = _down_then_up(z, vz, k, tau, sigma, g)
    switched = torch.minimum(torch.minimum(z, low), 3.0 - top)
    return torch.where(free | (vz <= 0) | (k >= g), simple, switched)


def _down_then_up(z, vz, k, tau, sigma, g: float = 9.8) -> tuple[torch.Tensor, torch.Tensor]:
    """z(tau) and the highest z of the path that thrusts down (K + g) on [0, sigma] and up (K - g) after it."""
    a1, a2 = -(k + g), k - g
    z1, v1, r = z + vz * sigma + 0.5 * a1 * sigma**2, vz + a1 * sigma, tau - sigma
    z_end = z1 + v1 * r + 0.5 * a2 * r**2
    t1 = vz.clamp_min(0) / (k + g)  # the apex of the first phase, when it comes before the switch
    apex1 = z + vz * t1 + 0.5 * a1 * t1**2
    rc = torch.minimum(v1.clamp_min(0) / (-a2).clamp_min(1e-12), r)  # else the second phase's, clipped to tau
    apex2 = z1 + v1 * rc + 0.5 * a2 * rc**2
    top = torch.where(t1 <= sigma, apex1, torch.maximum(apex2, z1))
    return z_end, torch.maximum(top, z)


def drone2d_switch(z, vz, k, tau, g: float = 9.8, iters: int = 80) -> torch.Tensor:
    """The best switch time sigma in [0, tau] of down-then-up thrust for vz > 0, 0 < K < g, by bisection on
    (3 - apex) - z(tau), which rises with sigma: where it crosses zero, or the end of [0, tau] nearer to it."""
    z, vz, k, tau = torch.broadcast_tensors(*(torch.as_tensor(a, dtype=torch.float64) for a in (z, vz, k, tau)))

    def gap(s):
        low, top = _down_then_up(z, vz, k, tau, s, g)
        return (3.0 - top) - low

    lo, hi = torch.zeros_like(tau), tau.clone()
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        rising = gap(mid) < 0
        lo, hi = torch.where(rising, mid, lo), torch.where(rising, hi, mid)
    return torch.where(gap(torch.zeros_like(tau)) >= 0, 0.0, torch.where(gap(tau) <= 0, tau, 0.5 * (lo + hi)))


def replay_controls(system, x0, controls, dt: float, method: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-integrate stored controls ``[M, H, m]`` (NaN past each row's horizon) from ``x0 [M, n]`` with the system's
    dynamics, each control clamped at its state as the MPC does: the states ``[M, H+1, n]`` (NaN past the horizon)
    and their cost ``min_k l(x_k)`` over each row's own horizon."""
    from reachcli.method.rollout import step

    x = torch.as_tensor(x0)
    u_all = torch.as_tensor(controls).to(x.dtype)
    valid = ~torch.isnan(u_all).any(-1)
    xs, cost = [x], system.boundary(x)
    for h in range(u_all.shape[1]):
        ok = valid[:, h]
        x_new = step(system, x, system.clamp_control(x, torch.nan_to_num(u_all[:, h])), dt, method)
        cost = torch.where(ok, torch.minimum(cost, system.boundary(x_new)), cost)
        xs.append(torch.where(ok[:, None], x_new, torch.nan))
        x = torch.where(ok[:, None], x_new, x)
    return torch.stack(xs, 1), cost
