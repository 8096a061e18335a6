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
