"""The System base: a dynamical system as data plus a few batched torch functions.

Every method works on tensors of shape ``[..., n]`` (states), ``[..., m]`` (controls) and
``[..., n]`` (costates), on any device and dtype. Time is the paper's clock: t in [0, T] with
V(x, T) = l(x). For ``avoid`` problems the controller maximises the value (l > 0 is safe); for
``reach`` problems it minimises it (l <= 0 is the target).
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch

MODES = ("avoid", "reach")


class System:
    """Base class of every system: names, boxes, horizon and batched dynamics."""

    name: ClassVar[str] = "system"
    state_names: tuple[str, ...] = ()
    control_names: tuple[str, ...] = ()
    mode: str = "avoid"
    horizon: float = 1.0
    angle_dims: tuple[int, ...] = ()
    description: str = ""
    state_dependent_controls: bool = False  # True when control_box depends on x (then clamp every step)

    def __init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"system {self.name}: mode must be one of {MODES}, got {self.mode!r}")
        n, m = len(self.state_names), len(self.control_names)
        sb, cb = self.state_bounds, self.control_bounds
        if tuple(sb.shape) != (n, 2) or tuple(cb.shape) != (m, 2):
            raise ValueError(f"system {self.name}: state_bounds must be [{n}, 2], control_bounds [{m}, 2]")
        vb = self.verify_bounds
        if tuple(vb.shape) != (n, 2) or bool((vb[:, 0] < sb[:, 0]).any() or (vb[:, 1] > sb[:, 1]).any()):
            raise ValueError(f"system {self.name}: verify_bounds must be [{n}, 2] and inside state_bounds")

    # ---- data -----------------------------------------------------------------------------
    @property
    def state_bounds(self) -> torch.Tensor:
        """Training box, ``[n, 2]`` (low, high) in float64: MPC and PDE states, the network's input scaling."""
        raise NotImplementedError

    @property
    def verify_bounds(self) -> torch.Tensor:
        """Box of interest for verification, volumes and plots (the reference's state_verification_range).

        The training box by default; a system may train on a wider box, so that the closed loop, which
        can leave the box of interest, is queried where the network was trained.
        """
        return self.state_bounds

    @property
    def control_bounds(self) -> torch.Tensor:
        """Control box, ``[m, 2]`` (low, high) in float64."""
        raise NotImplementedError

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def control_dim(self) -> int:
        return len(self.control_names)

    @property
    def sign(self) -> float:
        """+1 when the controller maximises the value (avoid), -1 when it minimises it (reach)."""
        return 1.0 if self.mode == "avoid" else -1.0

    def params(self) -> dict:
        """Constructor parameters, recorded in every artifact's provenance."""
        return {}

    # ---- batched functions ----------------------------------------------------------------
    def dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """dx/dt = f(x, u)."""
        raise NotImplementedError

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        """l(x): negative means failure (avoid) or inside the target (reach)."""
        raise NotImplementedError

    def hamiltonian(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """max (avoid) or min (reach) over u of <p, f(x, u)>, in closed form."""
        raise NotImplementedError

    def optimal_control(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The u that attains :meth:`hamiltonian` (Eq. 6 of the paper)."""
        raise NotImplementedError

    def max_abs_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        """An upper bound of max over u of |f_i(x, u)| per dimension (Lax-Friedrichs dissipation)."""
        raise NotImplementedError

    def control_box(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """State-dependent control limits ``(low, high)``, each ``[..., m]``; the static box by default."""
        cb = self.control_bounds.to(x)
        shape = (*x.shape[:-1], self.control_dim)
        return cb[:, 0].expand(shape), cb[:, 1].expand(shape)

    def clamp_control(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Clip a control to :meth:`control_box` at state x."""
        lo, hi = self.control_box(x)
        return torch.maximum(torch.minimum(u, hi), lo)

    def wrap_state(self, x: torch.Tensor) -> torch.Tensor:
        """The equivalent canonical state: angles into [-pi, pi); subclasses renormalise quaternions."""
        if not self.angle_dims:
            return x
        x = x.clone()
        idx = list(self.angle_dims)
        x[..., idx] = torch.remainder(x[..., idx] + math.pi, 2 * math.pi) - math.pi
        return x

    def sample_states(
        self, n: int, generator: torch.Generator | None = None, *, device=None, dtype=torch.float32,
        verify: bool = False,
    ) -> torch.Tensor:
        """n states uniform in the training box, or in the box of interest with ``verify``, made canonical."""
        sb = (self.verify_bounds if verify else self.state_bounds).to(device=device, dtype=dtype)
        r = torch.rand((n, self.state_dim), generator=generator, device=device, dtype=dtype)
        return self.wrap_state(sb[:, 0] + r * (sb[:, 1] - sb[:, 0]))

    # ---- MPC defaults ---------------------------------------------------------------------
    def mpc_nominal_control(self, x: torch.Tensor) -> torch.Tensor:
        """The nominal control that starts the MPC search, ``[..., m]`` (zero by default)."""
        return torch.zeros((*x.shape[:-1], self.control_dim), dtype=x.dtype, device=x.device)

    def mpc_noise_std(self) -> list[float]:
        """Default per-dimension std of the MPC control perturbations (half the box width)."""
        cb = self.control_bounds
        return [float(v) for v in 0.5 * (cb[:, 1] - cb[:, 0])]

    def describe(self) -> dict:
        """Plain-data summary, stored as provenance."""
        return {
            "name": self.name,
            "mode": self.mode,
            "horizon": float(self.horizon),
            "state_names": list(self.state_names),
            "control_names": list(self.control_names),
            "state_bounds": self.state_bounds.tolist(),
            "verify_bounds": self.verify_bounds.tolist(),
            "control_bounds": self.control_bounds.tolist(),
            "angle_dims": list(self.angle_dims),
            "params": self.params(),
        }


class ControlAffineSystem(System):
    """f(x, u) = f0(x) + G(x) u with a box on u: the Hamiltonian and the optimal control are closed form.

    As in ``hj_reachability``: the optimum of <p, G u> over a box is attained at an extreme point,
    per control dimension, on the side given by the sign of (G^T p)_j and the problem's direction.
    """

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        """f0(x), ``[..., n]``."""
        raise NotImplementedError

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """G(x), ``[..., n, m]``."""
        raise NotImplementedError

    def dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.open_loop_dynamics(x) + (self.control_jacobian(x) @ u.unsqueeze(-1)).squeeze(-1)

    def optimal_control(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        gp = (self.control_jacobian(x).transpose(-1, -2) @ p.unsqueeze(-1)).squeeze(-1)  # [..., m]
        lo, hi = self.control_box(x)
        return torch.where(self.sign * gp >= 0, hi, lo)

    def hamiltonian(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        return (p * self.dynamics(x, self.optimal_control(x, p))).sum(-1)

    def max_abs_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = self.control_box(x)
        umax = torch.maximum(lo.abs(), hi.abs()).unsqueeze(-2)  # [..., 1, m]
        return self.open_loop_dynamics(x).abs() + (self.control_jacobian(x).abs() * umax).sum(-1)
