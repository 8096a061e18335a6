"""DeepReach's Air3D: an evader avoiding a pursuer, in the evader's frame; the pursuer's turn is the disturbance."""

from __future__ import annotations

import math

import torch

from systems.base import ControlAffineSystem


class Air3D(ControlAffineSystem):
    """The pursuer relative to the evader (x, y) and its relative heading psi, both at speed v:
    dx = -v + v cos(psi) + u y, dy = v sin(psi) - u x, dpsi = d - u, |u| <= omega_max (the evader's turn,
    maximises), |d| <= omega_max (the pursuer's turn, minimises); l = ||(x, y)|| - radius; avoid, T = 1."""

    name = "air3d"
    state_names = ("x", "y", "psi")
    control_names = ("u",)
    disturbance_names = ("d",)
    angle_dims = (2,)
    description = "two-player collision avoidance: an evader turning away from a pursuer (DeepReach's Air3D)"
    units = {"x": "m", "y": "m", "psi": "rad"}

    def __init__(self, speed: float = 0.75, omega_max: float = 3.0, radius: float = 0.25, horizon: float = 1.0):
        if not (speed > 0 and omega_max > 0 and radius > 0):
            raise ValueError(f"air3d: speed, omega_max and radius must be > 0 (got {speed}, {omega_max}, {radius})")
        self.speed, self.omega_max, self.radius = float(speed), float(omega_max), float(radius)
        self.horizon = float(horizon)
        super().__init__()

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([[-1.0, 1.0], [-1.0, 1.0], [-math.pi, math.pi]], dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-self.omega_max, self.omega_max]], dtype=torch.float64)

    @property
    def disturbance_bounds(self) -> torch.Tensor:
        return torch.tensor([[-self.omega_max, self.omega_max]], dtype=torch.float64)

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        psi = x[..., 2]
        return torch.stack([self.speed * torch.cos(psi) - self.speed, self.speed * torch.sin(psi),
                            torch.zeros_like(psi)], -1)

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([x[..., 1], -x[..., 0], torch.full_like(x[..., 0], -1.0)], -1).unsqueeze(-1)

    def disturbance_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        zero = torch.zeros_like(x[..., 0])
        return torch.stack([zero, zero, zero + 1.0], -1).unsqueeze(-1)

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(x[..., :2], dim=-1) - self.radius


# ---- how pipelines/air3d.yaml's case: section draws and drives it ---------------------------------------------
def capture_disc(system: Air3D, xdim: str, ydim: str) -> list[tuple[float, float, float]]:
    """case.plot.obstacles: the capture disc on an x-y slice."""
    return [(0.0, 0.0, system.radius)] if {xdim, ydim} == {"x", "y"} else []


def straight_ahead(system: Air3D):
    """case.filter.nominal: the evader flying straight ahead (u = 0), the safety filter's test controller, which a
    pursuer that turns after it (the episodes' opponent) catches from much of the safe set."""
    return lambda t, x: torch.zeros((x.shape[0], 1), dtype=x.dtype, device=x.device)
