"""The N-D publisher-subscriber system (paper Sec. IV-E; spec 5.4, the reference code's ``LessLinearND``).

State (x0, x1, ..., x_{N-1}): x0 is the uncontrolled publisher, each subscriber x_i has its own
input u_i. With the reference's constants (the defaults)

    dx0 = a x0 + mu sin(alpha x0) x0^2,   dx_i = c x0 + a x_i + b u_i - gamma x0^2 x_i - beta x0 x_i^2,

a = -0.5, c = -1, b = 0.4, gamma = 20, mu = alpha = beta = 0, |u_i| <= 0.5, and the reach target
l(x) = sum_i (x0^2 + x_i^2 - r^2) / 2 with r = 0.25. The paper's printed form (its alpha = 20 on the
publisher, |u| <= 1, a target for every i) is ``mu=20, alpha=1, gamma=0, u_max=1, r=sqrt(0.5),
target='max'``. Each pair (x0, x_i) is a 2-D system of its own (:class:`PubSubPair`), which gives the
exact ground truth by decomposition (:meth:`PubSub.decomposition`).
"""

from __future__ import annotations

import math

import torch

from systems.base import ControlAffineSystem

TARGETS = ("sum", "max")


class _PubSubParams:
    """Constants shared by the N-D system and its 2-D pairs."""

    def _set_params(self, self_damping, coupling, input_gain, gamma, beta, mu, alpha, u_max, r, horizon,
                    x_range) -> None:
        self.self_damping, self.coupling, self.input_gain = float(self_damping), float(coupling), float(input_gain)
        self.gamma, self.beta, self.mu, self.alpha = float(gamma), float(beta), float(mu), float(alpha)
        self.u_max, self.r, self.horizon, self.x_range = float(u_max), float(r), float(horizon), float(x_range)
        bad = [k for k in ("u_max", "r", "x_range") if not getattr(self, k) > 0]
        if bad:
            raise ValueError(f"pubsub: {', '.join(bad)} must be > 0")

    def _publisher_rate(self, x0: torch.Tensor) -> torch.Tensor:
        rate = self.self_damping * x0
        if self.mu != 0.0:
            rate = rate + self.mu * torch.sin(self.alpha * x0) * x0**2
        return rate

    def _subscriber_drift(self, x0: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        """The input-free part of dx_i, for x0 ``[...]`` broadcast against x_i ``[..., k]``."""
        x0 = x0.unsqueeze(-1)
        drift = self.coupling * x0 + self.self_damping * xi - self.gamma * x0**2 * xi
        if self.beta != 0.0:
            drift = drift - self.beta * x0 * xi**2
        return drift

    def _pair_target(self, x0: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        return 0.5 * (x0.unsqueeze(-1) ** 2 + xi**2 - self.r**2)


class PubSub(_PubSubParams, ControlAffineSystem):
    """N-D publisher-subscriber reach problem: V <= 0 where every subscriber can be driven into the target."""

    name = "pubsub"
    mode = "reach"
    description = "N-D publisher-subscriber system (reach), exact ground truth by decomposition"

    def __init__(
        self,
        n: int = 40,
        self_damping: float = -0.5,
        coupling: float = -1.0,
        input_gain: float = 0.4,
        gamma: float = 20.0,
        beta: float = 0.0,
        mu: float = 0.0,
        alpha: float = 0.0,
        u_max: float = 0.5,
        r: float = 0.25,
        target: str = "sum",
        horizon: float = 1.0,
        x_range: float = 1.0,
    ) -> None:
        if int(n) < 2:
            raise ValueError(f"pubsub: n must be at least 2 (a publisher and a subscriber), got {n}")
        if target not in TARGETS:
            raise ValueError(f"pubsub: target must be one of {TARGETS}, got {target!r}")
        self.n, self.target = int(n), target
        self._set_params(self_damping, coupling, input_gain, gamma, beta, mu, alpha, u_max, r, horizon, x_range)
        self.state_names = tuple(f"x{i}" for i in range(self.n))
        self.control_names = tuple(f"u{i}" for i in range(1, self.n))
        super().__init__()

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([[-self.x_range, self.x_range]] * self.n, dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-self.u_max, self.u_max]] * (self.n - 1), dtype=torch.float64)

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        x0 = x[..., 0]
        return torch.cat([self._publisher_rate(x0).unsqueeze(-1), self._subscriber_drift(x0, x[..., 1:])], -1)

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """[..., N, N-1]: b on the subscribers' rows (for checks only; the closed forms below never form it)."""
        g = torch.zeros((*x.shape[:-1], self.n, self.n - 1), dtype=x.dtype, device=x.device)
        idx = torch.arange(self.n - 1, device=x.device)
        g[..., idx + 1, idx] = self.input_gain
        return g

    def control_gains(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """G^T p = b p_i without forming G (8K states at N = 40: 0.07 ms against 76 ms from G, one thread)."""
        return self.input_gain * p[..., 1:]

    def dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Closed form: the MPC's hot loop (100K states at N = 40: 55 ms against 1,100 ms as f0 + G u, one thread)."""
        f = self.open_loop_dynamics(x)
        return torch.cat([f[..., :1], f[..., 1:] + self.input_gain * u], -1)

    def max_abs_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        """|f0| + |b| u_max on the subscribers (8K states at N = 40: 0.6 ms against 119 ms from G, one thread)."""
        f = self.open_loop_dynamics(x).abs()
        return torch.cat([f[..., :1], f[..., 1:] + self.u_max * abs(self.input_gain)], -1)

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        pairs = self._pair_target(x[..., 0], x[..., 1:])
        return pairs.sum(-1) if self.target == "sum" else pairs.amax(-1)

    def decomposition(self) -> dict:
        """The 2-D pairs (x0, x_i) and how their exact-time values combine: V = min_tau combine_i W_i(tau)."""
        params = self.params()
        pair = PubSubPair(**{k: params[k] for k in PubSubPair().params()})
        return {"subsystem": pair, "pairs": [(0, i) for i in range(1, self.n)], "combine": self.target}

    def mpc_noise_std(self) -> list[float]:
        """The reference's eps_var = 0.5 used as a variance (a std above u_max: heavy clipping)."""
        return [math.sqrt(0.5)] * (self.n - 1)


class PubSubPair(_PubSubParams, ControlAffineSystem):
    """One publisher-subscriber pair (x0, x_i) with the pair target (x0^2 + x_i^2 - r^2) / 2."""

    name = "pubsub_pair"
    state_names = ("x0", "xi")
    control_names = ("ui",)
    mode = "reach"
    description = "one (publisher, subscriber) pair of pubsub: the 2-D subproblem of its decomposition"

    def __init__(self, self_damping: float = -0.5, coupling: float = -1.0, input_gain: float = 0.4,
                 gamma: float = 20.0, beta: float = 0.0, mu: float = 0.0, alpha: float = 0.0, u_max: float = 0.5,
                 r: float = 0.25, horizon: float = 1.0, x_range: float = 1.0) -> None:
        self._set_params(self_damping, coupling, input_gain, gamma, beta, mu, alpha, u_max, r, horizon, x_range)
        super().__init__()

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([[-self.x_range, self.x_range]] * 2, dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-self.u_max, self.u_max]], dtype=torch.float64)

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        x0 = x[..., 0]
        return torch.stack([self._publisher_rate(x0), self._subscriber_drift(x0, x[..., 1:])[..., 0]], -1)

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        zero = torch.zeros_like(x[..., 0])
        return torch.stack([zero, zero + self.input_gain], -1).unsqueeze(-1)

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        return self._pair_target(x[..., 0], x[..., 1:])[..., 0]
