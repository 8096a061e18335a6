"""The value network: a sine MLP (SIREN init) with the exact boundary condition V(x, T) = l(x).

V_theta(t, x) = l(x) + (T - t) * s * NN(T - t, x_hat), the paper's clock t. The network sees the
time-to-go in seconds (as the reference code) and the state normalised to [-1, 1] by the system's
box, with each angle replaced by its sine and cosine. ``s`` is the output scale (the reference's
value_var / 0.02).
"""

from __future__ import annotations

import math
from dataclasses import asdict

import torch
from torch import nn

from reachcli.config import ModelConfig
from reachcli.errors import ReachError
from systems.base import System


class SineLayer(nn.Module):
    """sin(omega * (W x + b)) with SIREN initialisation (first layer U(-1/fan_in, 1/fan_in))."""

    def __init__(self, fan_in: int, fan_out: int, omega: float, first: bool) -> None:
        super().__init__()
        self.omega = omega
        self.linear = nn.Linear(fan_in, fan_out)
        bound = 1.0 / fan_in if first else math.sqrt(6.0 / fan_in) / omega
        with torch.no_grad():
            self.linear.weight.uniform_(-bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sin(self.omega * self.linear(x))


def input_layout(module: nn.Module, system: System, cfg: ModelConfig) -> tuple[list[int], list[int]]:
    """Register the box's midpoint and half-width on ``module`` (the input scaling); the angle and plain state
    indices the network sees (``cfg.drop_inputs`` left out)."""
    sb = system.state_bounds
    module.register_buffer("x_mid", ((sb[:, 0] + sb[:, 1]) / 2).float(), persistent=True)
    module.register_buffer("x_half", ((sb[:, 1] - sb[:, 0]) / 2).float(), persistent=True)
    unknown = [name for name in cfg.drop_inputs if name not in system.state_names]
    if unknown:
        raise ValueError(f"model.drop_inputs: {unknown} are not states of {system.name} {list(system.state_names)}")
    seen = [i for i in range(system.state_dim) if system.state_names[i] not in cfg.drop_inputs]
    angles = [i for i in system.angle_dims if i in seen]
    return angles, [i for i in seen if i not in angles]


def state_features(module: nn.Module, x: torch.Tensor) -> list[torch.Tensor]:
    """[plain states normalised to [-1, 1] by the box, sin and cos of the angles] of ``x``."""
    parts = []
    if module.plain:
        parts.append((x[..., module.plain] - module.x_mid[module.plain]) / module.x_half[module.plain])
    if module.angles:
        a = x[..., module.angles]
        parts += [torch.sin(a), torch.cos(a)]
    return parts


def sine_mlp(n_in: int, cfg: ModelConfig) -> nn.Sequential:
    """in -> width sine layer, ``hidden_layers`` width -> width sine layers, a linear output (SIREN init)."""
    layers: list[nn.Module] = [SineLayer(n_in, cfg.width, cfg.omega, first=True)]
    layers += [SineLayer(cfg.width, cfg.width, cfg.omega, first=False) for _ in range(cfg.hidden_layers)]
    last = nn.Linear(cfg.width, 1)
    with torch.no_grad():
        bound = math.sqrt(6.0 / cfg.width) / cfg.omega
        last.weight.uniform_(-bound, bound)
    return nn.Sequential(*layers, last)


class ValueNetwork(nn.Module):
    """V_theta(t, x) for a system, with inputs normalised from its box."""

    def __init__(self, system: System, cfg: ModelConfig) -> None:
        super().__init__()
        self.system = system
        self.cfg = cfg
        self.angles, self.plain = input_layout(self, system, cfg)
        self.net = sine_mlp(1 + len(self.plain) + 2 * len(self.angles), cfg)
        self.horizon = float(system.horizon)

    def features(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """[time-to-go, normalised plain states, sin and cos of the angles]."""
        return torch.cat([(self.horizon - t).unsqueeze(-1), *state_features(self, x)], -1)

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """V_theta(t, x) = l(x) + (T - t) s NN: exactly l at t = T."""
        out = self.net(self.features(t, x)).squeeze(-1)
        return self.system.boundary(x) + (self.horizon - t) * self.cfg.output_scale * out

    def value_and_grads(self, t: torch.Tensor, x: torch.Tensor, create_graph: bool = True):
        """V, dV/dt and grad_x V, the network's input gradient written out as ordinary tensor operations.

        The reverse pass through the sine layers (times omega cos of each pre-activation, then the
        layer's weight) is part of the graph, so the PDE loss's parameter gradient is one ordinary
        backward pass instead of autograd's double backward: about twice as fast on a CPU.
        ``create_graph=False`` detaches the results (policies, verification).
        """
        with torch.set_grad_enabled(create_graph):
            f = self.features(t, x)
            h = f
            cos_terms = []
            layers = list(self.net)
            for layer in layers[:-1]:
                z = layer.omega * layer.linear(h)
                cos_terms.append(layer.omega * torch.cos(z))
                h = torch.sin(z)
            out = layers[-1](h).squeeze(-1)
            g = layers[-1].weight  # [1, H] -> d out / d h_L
            for layer, c in zip(reversed(layers[:-1]), reversed(cos_terms), strict=True):
                g = (g * c) @ layer.linear.weight  # [B, fan_in]
            g = g.expand(f.shape[0], -1) if g.shape[0] == 1 else g
        scale = self.cfg.output_scale
        tau = self.horizon - t
        lx, grad_l = self._boundary_and_grad(x)
        v = lx + tau * scale * out
        dvdt = -scale * out - tau * scale * g[:, 0]
        dfx = torch.zeros_like(x)
        col = 1
        if self.plain:
            dfx[:, self.plain] = g[:, col:col + len(self.plain)] / self.x_half[self.plain]
            col += len(self.plain)
        if self.angles:
            a = x[:, self.angles]
            k = len(self.angles)
            dfx[:, self.angles] = g[:, col:col + k] * torch.cos(a) - g[:, col + k:col + 2 * k] * torch.sin(a)
        dvdx = grad_l + (tau * scale).unsqueeze(-1) * dfx
        if not create_graph:
            v, dvdt, dvdx = v.detach(), dvdt.detach(), dvdx.detach()
        return v, dvdt, dvdx

    def _boundary_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """l(x) and its gradient (autograd through the system's l; constant in theta)."""
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            lx = self.system.boundary(xg)
            (grad,) = torch.autograd.grad(lx.sum(), xg)
        return lx.detach(), grad

    def value_and_grads_autograd(self, t: torch.Tensor, x: torch.Tensor, create_graph: bool = True):
        """The same by autograd's double backward (the reference's way; kept to check the fast path)."""
        with torch.enable_grad():
            t = t.detach().requires_grad_(True)
            x = x.detach().requires_grad_(True)
            v = self(t, x)
            dt, dx = torch.autograd.grad(v.sum(), (t, x), create_graph=create_graph)
        return v, dt, dx

    def config_dict(self) -> dict:
        return asdict(self.cfg)


def build_model(system: System, model_cfg: ModelConfig | dict, device) -> ValueNetwork:
    """The network of a config (or of a checkpoint's ``model_config``) on ``device``."""
    cfg = model_cfg if isinstance(model_cfg, ModelConfig) else ModelConfig(**model_cfg)
    try:
        return ValueNetwork(system, cfg).to(device)
    except ValueError as e:
        raise ReachError(str(e)) from None
