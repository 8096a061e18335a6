"""The neural control barrier function baseline (Dawson et al. 2022, the learning approach of ``neural_clbf``).

A barrier h(x), positive on the safe set and negative on the failure set, is learned with the hinge losses
of ``neural_clbf`` (safe, unsafe and the decrease condition max_u dh/dt + alpha h >= 0), its own controller
is the u that attains that max, and :class:`CBFValueFunction` puts it behind the project's value-function
interface, so verification rolls the CBF's controller out from inside {h > 0} as it does a learned V.
Sign convention: h > 0 is safe (``neural_clbf`` learns V = -h < 0 on the safe set); avoid problems only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict

import torch
from torch import nn

from reachcli.config import ModelConfig
from reachcli.method.context import ONE, RunContext
from reachcli.method.model import input_layout, sine_mlp, state_features
from reachcli.method.train import Step, TrainState, loop
from reachcli.method.valuefn import ValueFunction, autograd_value_and_gradient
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

    def config_dict(self) -> dict:
        return asdict(self.cfg)


def _require_avoid(system: System) -> None:
    if system.mode != "avoid" or not isinstance(system, ControlAffineSystem):
        raise ValueError(f"a CBF needs a control-affine avoid problem; {system.name} is {system.mode!r}")


def decrease_margin(h_model: Callable, system: System, x: torch.Tensor, alpha: float = ALPHA,
                    create_graph: bool = False) -> torch.Tensor:
    """max over the control box of grad h . f(x, u) + alpha h(x), ``[B]``: the avoid Hamiltonian at p = grad h."""
    _require_avoid(system)
    h, g = autograd_value_and_gradient(h_model, x, create_graph)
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


def make_optimizer(model: nn.Module, lr: float = LR) -> torch.optim.Optimizer:
    return torch.optim.Adam(model.parameters(), lr=lr)


def train_cbf(
    system: System, model: nn.Module, x_safe: torch.Tensor, steps: int, lr: float = LR, batch: int = 1024,
    generator: torch.Generator | None = None, device="cpu", alpha: float = ALPHA, log: Callable | None = None,
    log_every: int = 100, opt: torch.optim.Optimizer | None = None, state: TrainState | None = None,
    ctx: RunContext = ONE, **loss_kw,
) -> nn.Module:
    """Fit h by Adam through :func:`reachcli.method.train.loop`: each step ``batch`` safe states drawn from ``x_safe``
    (e.g. states with an MPC label above 0), ``batch`` fresh failure states and ``batch`` fresh box states for the
    decrease condition.

    ``loss_kw`` passes eps and weights to :func:`cbf_loss`; ``log(step, total, parts)`` every ``log_every``
    steps, and the context's bar shows the same numbers. ``opt`` (default: a fresh Adam at ``lr``) and ``state``
    (default: step 0 of phase ``neural_cbf``) are a resumed run's, restored by the caller with the generator, so
    an interrupted run ends where an uninterrupted one does, bit for bit; ``ctx`` saves and stops it.
    """
    _require_avoid(system)
    if x_safe.shape[0] == 0:
        raise ValueError("train_cbf needs at least one safe state")
    x_safe = x_safe.to(device=device, dtype=torch.float32)
    opt = opt if opt is not None else make_optimizer(model, lr)
    state = state if state is not None else TrainState(phase="neural_cbf")
    gen_device = generator.device if generator is not None else "cpu"

    def step(st: TrainState) -> Step:
        k = st.step
        idx = torch.randint(x_safe.shape[0], (batch,), generator=generator, device=gen_device).to(device)
        x_unsafe = sample_unsafe(system, batch, generator, device)
        x_dec = system.sample_states(batch, generator, device=device)
        total, parts = cbf_loss(model, system, x_safe[idx], x_unsafe, x_dec, alpha=alpha, **loss_kw)
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        st.step += 1
        if not (k % log_every == 0 or k == steps - 1):
            return Step()
        loss, vals = float(total.detach()), {name: float(v.detach()) for name, v in parts.items()}
        if log is not None:
            log(k, loss, vals)
        return Step(report=lambda rate: {"loss": f"{loss:.4g}", "safe": f"{vals['safe']:.3g}",
                                         "unsafe": f"{vals['unsafe']:.3g}", "decrease": f"{vals['decrease']:.3g}",
                                         "steps_s": f"{rate:.1f}"})

    loop(step, state, steps, ctx, "neural_cbf", model, opt, None, generator)
    return model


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
        return self._chunks(lambda b: autograd_value_and_gradient(self.model, b)[1], x)

    def value_and_gradient(self, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _, x = self._check(t, x, self.system.state_dim)
        return autograd_value_and_gradient(self.model, x.to(torch.float32))
