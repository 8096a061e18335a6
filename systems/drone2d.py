"""The paper's parameterized vertical drone (Sec. IV-A): state (z, v_z, K), avoid ground and ceiling."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from systems.base import ControlAffineSystem


class Drone2D(ControlAffineSystem):
    """dz = v_z, dv_z = K u - g, dK = 0, u in [-u_max, u_max]; l(x) = 1.5 - |z - 1.5|, T = 1.2 s."""

    name = "drone2d"
    state_names = ("z", "vz", "K")
    control_names = ("u",)
    mode = "avoid"
    description = "parameterized vertical drone avoiding the ground (z=0) and the ceiling (z=3)"
    units = {"z": "m", "vz": "m/s"}

    def __init__(self, k_max: float = 12.0, gravity: float = 9.8, u_max: float = 1.0, horizon: float = 1.2,
                 z_range: tuple[float, float] = (-0.5, 3.5), vz_range: tuple[float, float] = (-4.0, 4.0),
                 nominal: str = "reference") -> None:
        if nominal not in ("reference", "hover"):
            raise ValueError(f"drone2d: nominal must be 'reference' or 'hover', got {nominal!r}")
        if not (k_max > 0 and gravity >= 0 and u_max > 0):
            raise ValueError(f"drone2d: k_max and u_max must be > 0 and gravity >= 0 (got {k_max}, {u_max}, {gravity})")
        self.k_max, self.gravity, self.u_max, self.horizon = float(k_max), float(gravity), float(u_max), float(horizon)
        self.z_range, self.vz_range = tuple(map(float, z_range)), tuple(map(float, vz_range))
        self.nominal = nominal
        super().__init__()

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([self.z_range, self.vz_range, (0.0, self.k_max)], dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-self.u_max, self.u_max]], dtype=torch.float64)

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        vz = x[..., 1]
        zero = torch.zeros_like(vz)
        return torch.stack([vz, zero - self.gravity, zero], -1)

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        zero = torch.zeros_like(x[..., 2])
        return torch.stack([zero, x[..., 2], zero], -1).unsqueeze(-1)

    def dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Closed form: the MPC's hot loop (100K states: 0.33 ms against 3.4 ms as f0 + G u, one thread)."""
        vz, k = x[..., 1], x[..., 2]
        return torch.stack([vz, k * u[..., 0] - self.gravity, torch.zeros_like(vz)], -1)

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        return 1.5 - (x[..., 0] - 1.5).abs()

    def mpc_nominal_control(self, x: torch.Tensor) -> torch.Tensor:
        """The reference's hover thrust at K = k_max for every state, or hover at the state's own K."""
        if self.nominal == "reference":
            return torch.full((*x.shape[:-1], 1), self.gravity / self.k_max, dtype=x.dtype, device=x.device)
        return (self.gravity / x[..., 2:3].clamp_min(1e-6)).clamp(-self.u_max, self.u_max)

    def mpc_noise_std(self) -> list[float]:
        return [math.sqrt(2.0)]

    # ---- the MPC's fused rollout (Euler, l = min(z, 3 - z)) -----------------------------------------
    def mpc_fused_applies(self) -> bool:
        return True

    def mpc_fused_costs(self, x0: torch.Tensor, u: torch.Tensor, steps: torch.Tensor, k_min: int,
                       dt: float, perturb_step: Callable[[int], None]) -> torch.Tensor:
        """Costs ``[B, N]`` of ``u [H, m, B, N]`` (filled step by step by ``perturb_step``): Euler, min(z, 3 - z)."""
        h_max, _, b, n = u.shape
        z = x0[:, 0:1].expand(b, n).contiguous()
        vz = x0[:, 1:2].expand(b, n).contiguous()
        ak = dt * x0[:, 2:3]  # [B, 1]
        gdt = dt * self.gravity
        zmin, zmax = z.clone(), z.clone()
        lo_t, hi_t = torch.empty_like(z), torch.empty_like(z)
        for h in range(h_max):
            perturb_step(h)
            z.add_(vz, alpha=dt)
            vz.addcmul_(ak, u[h, 0]).sub_(gdt)
            if h < k_min:
                torch.minimum(zmin, z, out=zmin)
                torch.maximum(zmax, z, out=zmax)
            else:
                on = (steps > h).unsqueeze(1)
                torch.minimum(zmin, z, out=lo_t)
                torch.maximum(zmax, z, out=hi_t)
                zmin = torch.where(on, lo_t, zmin)
                zmax = torch.where(on, hi_t, zmax)
        return torch.minimum(zmin, 3.0 - zmax)


# ---- how pipelines/drone2d.yaml's case: section drives it ------------------------------------------------------
def full_thrust(system: Drone2D):
    """case.filter.nominal: full thrust up, the safety filter's test controller (it climbs into the ceiling, or,
    with K < g, decelerates too slowly to hover and falls to the ground)."""
    return lambda t, x: torch.full((x.shape[0], 1), system.u_max, dtype=x.dtype, device=x.device)
