"""The classic Dubins car avoiding a disc, written as a user would: outside the package, one small class.

    reach gen-mpc --system examples.dubins3d:Dubins3D --config examples/dubins3d.yaml --profile cpu
"""

from __future__ import annotations

import math

import torch

from systems.base import ControlAffineSystem


class Dubins3D(ControlAffineSystem):
    """dx = v cos(theta), dy = v sin(theta), dtheta = u with |u| <= turn_rate; l = ||(x, y)|| - radius; avoid."""

    name = "dubins3d"
    state_names = ("x", "y", "theta")
    control_names = ("u",)
    angle_dims = (2,)  # theta wraps into [-pi, pi)
    units = {"x": "m", "y": "m", "theta": "rad"}

    def __init__(self, speed: float = 1.0, turn_rate: float = 1.2, radius: float = 0.5, horizon: float = 1.0):
        self.speed, self.turn_rate, self.radius, self.horizon = speed, turn_rate, radius, horizon
        super().__init__()

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([[-1.0, 1.0], [-1.0, 1.0], [-math.pi, math.pi]], dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-self.turn_rate, self.turn_rate]], dtype=torch.float64)

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        theta = x[..., 2]
        return torch.stack([self.speed * torch.cos(theta), self.speed * torch.sin(theta), torch.zeros_like(theta)], -1)

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        zero = torch.zeros_like(x[..., 0])
        return torch.stack([zero, zero, zero + 1.0], -1).unsqueeze(-1)

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(x[..., :2], dim=-1) - self.radius


def obstacle_disc(system: Dubins3D, xdim: str, ydim: str) -> list[tuple[float, float, float]]:
    """The disc on an x-y plot: dubins3d.yaml's case.plot.obstacles."""
    return [(0.0, 0.0, system.radius)] if {xdim, ydim} == {"x", "y"} else []
