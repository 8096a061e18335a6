"""The neural control barrier function baseline (Dawson et al. 2022, the learning approach of ``neural_clbf``).

A barrier h(x), positive on the safe set and negative on the failure set, is learned with the hinge losses
of ``neural_clbf`` (safe, unsafe and the decrease condition max_u dh/dt + alpha h >= 0), its own controller
is the u that attains that max, and :class:`CBFValueFunction` puts it behind the project's value-function
interface, so verification rolls the CBF's controller out from inside {h > 0} as it does a learned V.
Sign convention: h > 0 is safe (``neural_clbf`` learns V = -h < 0 on the safe set); avoid problems only.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from torch import nn

from reachcli import signals
from reachcli.config import ModelConfig
from reachcli.model import input_layout, sine_mlp, state_features
from reachcli.progress import bar
from reachcli.valuefn import ValueFunction
from systems.base import ControlAffineSystem, System

# neural_clbf's NeuralCBFController: boundary eps 1e-2, safe and unsafe terms weighted 1e2, the decrease
# term (its QP relaxation, which for an unbounded relaxation penalty is the hinge below with no margin)
# weighted 1, cbf_lambda 1, Adam at 1e-3.
ALPHA, EPS_SAFE, EPS_UNSAFE, EPS_DEC = 1.0, 1e-2, 1e-2, 0.0
W_SAFE, W_UNSAFE, W_DEC, LR = 100.0, 100.0, 1.0, 1e-3


class BarrierNetwork(nn.Module):
    """h(x) = s NN(x_hat): the value network's sine MLP and input normalisation, with no time and no l(x).

    A barrier is time-independent and has no boundary condition to keep, so V's (T - t) factor and l(x)
    term would only tie h to a horizon and to l's scale. The shape (width, layers, omega, output scale s,
    dropped inputs) is a :class:`ModelConfig`, so a CBF and a value network of the same config compare.
    """

    def __init__(self, system: System, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or ModelConfig()
        self.system, self.cfg = system, cfg
        self.angles, self.plain = input_layout(self, system, cfg)
        self.net = sine_mlp(len(self.plain) + 2 * len(self.angles), cfg)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """[normalised plain states, sin and cos of the angles] (ValueNetwork.features without the time)."""
        return torch.cat(state_features(self, x), -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """h(x), ``[B]``."""
        return self.cfg.output_scale * self.net(self.features(x)).squeeze(-1)


def _require_avoid(system: System) -> None:
    if system.mode != "avoid" or not isinstance(system, ControlAffineSystem):
        raise ValueError(f"a CBF needs a control-affine avoid problem; {system.name} is {system.mode!r}")


def value_and_gradient(h_model: Callable, x: torch.Tensor, create_graph: bool = False):
    """h ``[B]`` and grad_x h ``[B, n]`` by autograd; ``create_graph`` keeps both differentiable in theta."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        h = h_model(xg)
        (g,) = torch.autograd.grad(h.sum(), xg, create_graph=create_graph)
    return (h, g) if create_graph else (h.detach(), g.detach())


def decrease_margin(h_model: Callable, system: System, x: torch.Tensor, alpha: float = ALPHA,
                    create_graph: bool = False) -> torch.Tensor:
    """max over the control box of grad h . f(x, u) + alpha h(x), ``[B]``: the avoid Hamiltonian at p = grad h."""
    _require_avoid(system)
    h, g = value_and_gradient(h_model, x, create_graph)
    return system.hamiltonian(x, g) + alpha * h


def _mean(v: torch.Tensor) -> torch.Tensor:
    """The mean, 0 for no samples (a term without samples adds nothing, as neural_clbf skips NaN terms)."""
    return v.sum() / max(v.numel(), 1)


def cbf_loss(
    h_model: Callable, system: System, x_safe: torch.Tensor, x_unsafe: torch.Tensor, x_dec: torch.Tensor,
    alpha: float = ALPHA, eps_safe: float = EPS_SAFE, eps_unsafe: float = EPS_UNSAFE, eps_dec: float = EPS_DEC,
    w_safe: float = W_SAFE, w_unsafe: float = W_UNSAFE, w_dec: float = W_DEC,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``(total, parts)``: the weighted sum of the three hinge terms and each unweighted mean.

    safe: relu(eps_safe - h) on states known safe; unsafe: relu(eps_unsafe + h) on failure states (l <= 0);
    decrease: relu(eps_dec - (max_u grad h . f + alpha h)) on ``x_dec``. ``h_model`` is any x -> h ``[B]``.
    """
    _require_avoid(system)
    safe = _mean(torch.relu(eps_safe - h_model(x_safe)))
    unsafe = _mean(torch.relu(eps_unsafe + h_model(x_unsafe)))
    dec = _mean(torch.relu(eps_dec - decrease_margin(h_model, system, x_dec, alpha, create_graph=True)))
    parts = {"safe": safe, "unsafe": unsafe, "decrease": dec}
    return w_safe * safe + w_unsafe * unsafe + w_dec * dec, parts


def sample_unsafe(system: System, n: int, generator: torch.Generator, device, max_draws: int = 100) -> torch.Tensor:
    """Up to n states of the training box with l(x) <= 0, by rejection (fewer when the box has almost none)."""
    got, count = [], 0
    for _ in range(max_draws):
        x = system.sample_states(n, generator, device=device)
        keep = x[system.boundary(x) <= 0]
        got.append(keep)
        count += keep.shape[0]
        if count >= n:
            break
    return torch.cat(got)[:n]


def train_cbf(
    system: System, model: nn.Module, x_safe: torch.Tensor, steps: int, lr: float = LR, batch: int = 1024,
    generator: torch.Generator | None = None, device="cpu", alpha: float = ALPHA, log: Callable | None = None,
    log_every: int = 100, resume: dict | None = None, save: Callable[[dict], None] | None = None,
    save_every: int = 0, progress: bool = False, **loss_kw,
) -> nn.Module:
    """Fit h by Adam: each step ``batch`` safe states drawn from ``x_safe`` (e.g. states with an MPC label
    above 0), ``batch`` fresh failure states and ``batch`` fresh box states for the decrease condition.

    ``loss_kw`` passes eps and weights to :func:`cbf_loss`; ``log(step, total, parts)`` every ``log_every``
    steps, and ``progress`` shows a bar (plain lines in a batch log) with the same numbers. ``save(state)`` gets
    :func:`training_state` every ``save_every`` steps and when SIGINT or SIGTERM stops the loop (which then
    raises :class:`signals.Interrupted`); ``resume`` (such a state) goes on from its step with its optimizer and
    generator, so an interrupted run ends where an uninterrupted one does, bit for bit.
    """
    _require_avoid(system)
    if x_safe.shape[0] == 0:
        raise ValueError("train_cbf needs at least one safe state")
    x_safe = x_safe.to(device=device, dtype=torch.float32)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    first, base_seconds = 0, 0.0
    if resume is not None:
        model.load_state_dict(resume["model"])
        opt.load_state_dict(resume["optimizer"])
        if generator is not None:
            generator.set_state(resume["generator"])
        first, base_seconds = int(resume["step"]), float(resume.get("seconds", 0.0))
    gen_device = generator.device if generator is not None else "cpu"
    start = time.perf_counter()

    def state(step: int) -> dict:
        return training_state(model, opt, generator, step, base_seconds + time.perf_counter() - start)

    with bar("neural_cbf", steps, show=progress) as pb, signals.deferred():
        for k in range(first, steps):
            idx = torch.randint(x_safe.shape[0], (batch,), generator=generator, device=gen_device).to(device)
            x_unsafe = sample_unsafe(system, batch, generator, device)
            x_dec = system.sample_states(batch, generator, device=device)
            total, parts = cbf_loss(model, system, x_safe[idx], x_unsafe, x_dec, alpha=alpha, **loss_kw)
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            if (log is not None or progress) and (k % log_every == 0 or k == steps - 1):
                loss, vals = float(total.detach()), {name: float(v.detach()) for name, v in parts.items()}
                if log is not None:
                    log(k, loss, vals)
                if progress:
                    rate = (k + 1 - first) / max(time.perf_counter() - start, 1e-9)
                    pb.update(k + 1, loss=f"{loss:.4g}", safe=f"{vals['safe']:.3g}",
                              unsafe=f"{vals['unsafe']:.3g}", decrease=f"{vals['decrease']:.3g}",
                              steps_s=f"{rate:.1f}")
            sig = signals.take()
            if save is not None and (sig or (save_every and (k + 1) % save_every == 0 and k + 1 < steps)):
                save(state(k + 1))
            if sig:
                kept = "; the same command resumes from its checkpoint" if save is not None else ""
                raise signals.Interrupted(sig, f"neural_cbf stopped at step {k + 1} of {steps}{kept}")
    return model


def training_state(model: nn.Module, opt: torch.optim.Optimizer, generator: torch.Generator | None, step: int,
                   seconds: float) -> dict:
    """What :func:`train_cbf` resumes from: tensors and plain data only (loads with ``weights_only=True``)."""
    return {"step": step, "seconds": seconds, "model": model.state_dict(), "optimizer": opt.state_dict(),
            "generator": generator.get_state() if generator is not None else None}


class CBFValueFunction(ValueFunction):
    """A barrier as a value function: V(t, x) = h(x) at every t, and the safe control (inherited, Eq. 6 at
    p = grad h) is the CBF's own controller, argmax over the box of grad h . f(x, u)."""

    def __init__(self, model: nn.Module, chunk: int = 65536, attrs: dict | None = None) -> None:
        _require_avoid(model.system)
        self.model = model
        self.system = model.system
        self.chunk = chunk
        self.device = model.x_mid.device
        self.attrs = attrs or {}

    def _chunks(self, fn, x: torch.Tensor) -> torch.Tensor:
        x = x.to(torch.float32)
        outs = [fn(x[i:i + self.chunk]) for i in range(0, x.shape[0], self.chunk)]
        return torch.cat(outs) if outs else fn(x)

    def value(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        _, x = self._check(t, x, self.system.state_dim)
        with torch.no_grad():
            return self._chunks(self.model, x)

    def gradient(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        _, x = self._check(t, x, self.system.state_dim)
        return self._chunks(lambda b: value_and_gradient(self.model, b)[1], x)

    def value_and_gradient(self, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _, x = self._check(t, x, self.system.state_dim)
        return value_and_gradient(self.model, x.to(torch.float32))
