"""A Dubins car that must reach a disc without touching another one (reach-avoid), written as a user would.

    reach ground-truth --config examples/dubins_reach_avoid.yaml --profile cpu
"""

from __future__ import annotations

import math

import torch

from systems.base import ControlAffineSystem


class DubinsReachAvoid(ControlAffineSystem):
    """dx = v cos(theta), dy = v sin(theta), dtheta = u with |u| <= turn_rate; target l = ||(x, y) - c|| - r
    (the disc of radius 0.25 at (0.6, 0)), obstacle g = ||(x, y)|| - r_obs (radius 0.2 at the origin); T = 1.5."""

    name = "dubins_reach_avoid"
    state_names = ("x", "y", "theta")
    control_names = ("u",)
    mode = "reach_avoid"
    angle_dims = (2,)
    units = {"x": "m", "y": "m", "theta": "rad"}

    def __init__(self, speed: float = 1.0, turn_rate: float = 1.2,
                 target: tuple[float, float, float] = (0.6, 0.0, 0.25), obstacle_radius: float = 0.2,
                 horizon: float = 1.5):
        self.speed, self.turn_rate, self.horizon = speed, turn_rate, horizon
        self.target, self.obstacle_radius = tuple(map(float, target)), float(obstacle_radius)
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
        cx, cy, r = self.target
        return torch.hypot(x[..., 0] - cx, x[..., 1] - cy) - r

    def obstacle(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(x[..., :2], dim=-1) - self.obstacle_radius


def obstacle_disc(system: DubinsReachAvoid, xdim: str, ydim: str) -> list[tuple[float, float, float]]:
    """The obstacle on an x-y plot: dubins_reach_avoid.yaml's case.plot.obstacles."""
    return [(0.0, 0.0, system.obstacle_radius)] if {xdim, ydim} == {"x", "y"} else []
