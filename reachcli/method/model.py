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
from torch.autograd.function import once_differentiable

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


AUTO_ELEMENTS = 2**21  # activations per micro-batch tensor [points, width] that train.micro_batches = auto keeps
INFERENCE_ELEMENTS = 2**19  # per [states, width] tensor of a query without autograd (NetworkValueFunction's chunks)


def micro_batches(setting: int | str, n: int, width: int, device="cpu", world: int = 1) -> int:
    """This rank's micro-batches of a global batch of ``n`` points: ``setting`` itself, or for ``auto`` on a CPU
    as many as keep each micro-batch's ``[points, width]`` tensors under :data:`AUTO_ELEMENTS` (past a few MB
    the step's time per point grows by up to 2x: the caches, and fresh pages for every big tensor), split
    over the ``world`` ranks; one on a GPU."""
    if setting != "auto":
        return max(1, int(setting))
    if torch.device(device).type != "cpu" or n <= 0:
        return 1
    total = -(-n * width // AUTO_ELEMENTS)  # pieces of the global batch, the same whatever the ranks
    return max(1, -(-total // world))


# ---- the sine MLP's input gradient, written out ----------------------------------------------------
def _sine_params(net: nn.Sequential) -> list[torch.Tensor]:
    """[W_1, b_1, ..., W_L, b_L, W_out, b_out] of a :func:`sine_mlp`."""
    out = []
    for layer in net:
        lin = layer.linear if isinstance(layer, SineLayer) else layer
        out += [lin.weight, lin.bias]
    return out


def _omega(net: nn.Sequential) -> float:
    omegas = {layer.omega for layer in list(net)[:-1]}
    if len(omegas) != 1:
        raise ValueError(f"the sine layers have different omegas {sorted(omegas)}")
    return float(omegas.pop())


def _sine_value(net: nn.Sequential, f: torch.Tensor) -> torch.Tensor:
    """NN(f) ``[B]`` without autograd: omega (W h + b) as one addmm, the sine in place."""
    *ps, wo, bo = _sine_params(net)
    omega = _omega(net)
    h = f
    for w, b in zip(ps[0::2], ps[1::2], strict=True):
        h = torch.addmm(b, h, w.t(), beta=omega, alpha=omega).sin_()
    return torch.addmm(bo, h, wo.t()).squeeze(-1)


def _sine_input_grad(net: nn.Sequential, f: torch.Tensor, want_out: bool = True):
    """``(NN(f) [B] or None, dNN/df [B, n_in])`` without autograd, in as few passes as it takes.

    z_l = omega (W_l h + b_l) is one addmm, its cosine overwrites it after its sine is taken; the output
    weight is folded into the last layer's weight and the L factors omega into the small result, so the
    reverse pass is one in-place product and one matmul per layer (the last layer: the matmul alone).
    Without ``want_out`` the last sine and the output layer are skipped (the gradient needs neither).
    """
    *ps, wo, bo = _sine_params(net)
    ws, bs = ps[0::2], ps[1::2]
    omega = _omega(net)
    n = len(ws)
    h, cos = f, []
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        z = torch.addmm(b, h, w.t(), beta=omega, alpha=omega)
        if i < n - 1 or want_out:
            h = torch.sin(z)
        cos.append(z.cos_())
    out = torch.addmm(bo, h, wo.t()).squeeze(-1) if want_out else None
    r = cos[-1] @ (ws[-1] * wo.t())  # (w_out * cos z_L) W_L
    for i in range(n - 2, -1, -1):
        r = r.mul_(cos[i]) @ ws[i]
    return out, r.mul_(omega**n)


class _SineInputGrad(torch.autograd.Function):
    """``(NN(f), dNN/df)`` of a sine MLP, with the backward of both written out (training's PDE loss).

    Forward: z_l = omega (W_l h_{l-1} + b_l), h_l = sin z_l, C_l = omega cos z_l, out = w h_L + b; the
    reverse pass r_L = w, q_l = r_l C_l, r_{l-1} = q_l W_l gives g = r_0. Backward, for upstream
    (out_bar, g_bar): along the reverse pass q_bar_l = r_bar_{l-1} W_l^T, W_l gets q_l^T r_bar_{l-1},
    r_bar_l = q_bar_l C_l; then down the forward pass, with h_bar_L = out_bar w, the pre-activation's
    gradient a_l = h_bar_l C_l - omega^2 q_bar_l r_l h_l (C_l's derivative is -omega^2 h_l), W_l gets
    a_l^T h_{l-1}, b_l gets sum a_l, h_bar_{l-1} = a_l W_l. Autograd's version of the same recomputes
    every sine and cosine and keeps about twice the tensors. Once differentiable: the reference path
    (:meth:`ValueNetwork.value_and_grads_autograd`) is the one to take for higher derivatives.
    """

    @staticmethod
    def forward(ctx, f, omega, *params):
        *ps, wo, bo = params
        ws, bs = ps[0::2], ps[1::2]
        ctx.omega = omega
        hs, cs = [f], []
        h = f
        for w, b in zip(ws, bs, strict=True):
            z = torch.addmm(b, h, w.t(), beta=omega, alpha=omega)
            h = torch.sin(z)
            cs.append(z.cos_().mul_(omega))
            hs.append(h)
        out = torch.addmm(bo, h, wo.t()).squeeze(-1)
        n = len(ws)
        qs, rs = [None] * n, [None] * n  # q_l, r_l (r_L = w_out is not stored)
        r = wo
        for i in range(n - 1, -1, -1):
            q = cs[i] * r
            qs[i] = q
            r = q @ ws[i]
            if i > 0:
                rs[i - 1] = r
        ctx.hs, ctx.cs, ctx.qs, ctx.rs, ctx.ws, ctx.wo = hs, cs, qs, rs, ws, wo
        return out, r

    @staticmethod
    @once_differentiable
    def backward(ctx, out_bar, g_bar):
        hs, cs, qs, rs, ws, wo = ctx.hs, ctx.cs, ctx.qs, ctx.rs, ctx.ws, ctx.wo
        omega = ctx.omega
        n = len(ws)
        dws, dbs, prods = [None] * n, [None] * n, [None] * n
        r_bar = g_bar
        for i in range(n):  # up the reverse pass
            q_bar = r_bar @ ws[i].t()
            dws[i] = qs[i].t() @ r_bar
            prods[i] = q_bar * (rs[i] if i < n - 1 else wo)
            r_bar = q_bar.mul_(cs[i])
        dwo = r_bar.sum(0, keepdim=True) + out_bar.unsqueeze(0) @ hs[n]
        dbo = out_bar.sum().reshape(1)
        h_bar = out_bar.unsqueeze(-1) * wo
        f_bar = None
        for i in range(n - 1, -1, -1):  # down the forward pass
            a = torch.addcmul(h_bar.mul_(cs[i]), prods[i], hs[i + 1], value=-omega * omega)
            prods[i] = None
            dws[i].addmm_(a.t(), hs[i])
            dbs[i] = a.sum(0)
            if i > 0:
                h_bar = a @ ws[i]
            elif ctx.needs_input_grad[0]:
                f_bar = a @ ws[0]
        grads = [f_bar, None]
        for dw, db in zip(dws, dbs, strict=True):
            grads += [dw, db]
        return (*grads, dwo, dbo)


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
        """V_theta(t, x) = V(x, T) + (T - t) s NN: exactly the terminal value (l; reach_avoid: max(l, -g)) at T."""
        if torch.is_grad_enabled():
            out = self.net(self.features(t, x)).squeeze(-1)
        else:  # inference: the same sums, without a separate pass for omega and the bias
            out = _sine_value(self.net, self.features(t, x))
        return self.system.terminal_value(x) + (self.horizon - t) * self.cfg.output_scale * out

    def value_and_grads(self, t: torch.Tensor, x: torch.Tensor, create_graph: bool = True):
        """V, dV/dt and grad_x V, the network's input gradient written out as ordinary tensor operations.

        The reverse pass through the sine layers (times omega cos of each pre-activation, then the
        layer's weight) is computed with the forward pass, so the PDE loss's parameter gradient is one
        ordinary backward pass instead of autograd's double backward. With ``create_graph`` that backward
        is written out too (:class:`_SineInputGrad`: it reuses the forward's sines and cosines);
        ``create_graph=False`` runs without autograd and returns detached results (policies, verification).
        """
        f = self.features(t, x)
        if create_graph:
            with torch.enable_grad():
                out, g = _SineInputGrad.apply(f, _omega(self.net), *_sine_params(self.net))
        else:
            with torch.no_grad():
                out, g = _sine_input_grad(self.net, f.detach(), want_out=True)
        return self._assemble(t, x, out, g, create_graph)

    def input_gradient(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """grad_x V alone, without autograd (a policy's query: no value, so no last sine and output layer)."""
        with torch.no_grad():
            _, g = _sine_input_grad(self.net, self.features(t, x), want_out=False)
            return self._assemble(t, x, None, g, False)[2]

    def _assemble(self, t, x, out, g, create_graph: bool):
        """V, dV/dt and grad_x V from NN and its feature gradient g (V and dV/dt None without ``out``)."""
        scale = self.cfg.output_scale
        tau = self.horizon - t
        lx, grad_l = self._boundary_and_grad(x)
        with torch.set_grad_enabled(create_graph):
            v = dvdt = None
            if out is not None:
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
            v, dvdt, dvdx = (None if a is None else a.detach() for a in (v, dvdt, dvdx))
        return v, dvdt, dvdx

    def _boundary_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The terminal value (l(x); max(l, -g) for reach_avoid) and its gradient (autograd through the system's
        functions; constant in theta)."""
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            lx = self.system.terminal_value(xg)
            (grad,) = torch.autograd.grad(lx.sum(), xg)
        return lx.detach(), grad

    def value_and_grads_autograd(self, t: torch.Tensor, x: torch.Tensor, create_graph: bool = True):
        """The same by autograd's double backward (the reference's way; kept to check the fast path)."""
        with torch.enable_grad():
            t = t.detach().requires_grad_(True)
            x = x.detach().requires_grad_(True)
            v = self(t, x)  # grad enabled: the plain modules, twice differentiable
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
