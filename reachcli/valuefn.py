"""Value functions behind one interface: ``value(t, x)``, ``gradient(t, x)``, ``safe_control(t, x)``.

``t [B]`` is the paper's clock, ``x [B, n]`` in the system's state order; results are ``[B]``,
``[B, n]`` and ``[B, m]``. Verification, plots, refinement and other tools read any value
function through :func:`load_value_function`.
"""

from __future__ import annotations

from pathlib import Path

import torch

from reachcli.artifacts import read_attrs, read_groundtruth
from reachcli.errors import ReachError
from systems import get_system
from systems.base import System


class GridValueFunction:
    """A ground-truth grid solution, interpolated multilinearly in space and linearly in time.

    States outside the grid are clamped to its edge (the grid's domain should cover the box).
    """

    def __init__(self, system: System, axes, times, values, attrs: dict | None = None,
                 device="cpu", dtype=torch.float32) -> None:
        self.system = system
        self.attrs = attrs or {}
        self.device = torch.device(device)
        order = sorted(range(len(times)), key=lambda i: float(times[i]))  # ascending time
        self.times = torch.as_tensor([float(times[i]) for i in order], dtype=torch.float64, device=self.device)
        vals = torch.as_tensor(values, dtype=dtype)[order].to(self.device)
        self.axes = [torch.as_tensor(a, dtype=torch.float64, device=self.device) for a in axes]
        self.shape = tuple(vals.shape[1:])
        self.flat = vals.reshape(-1)
        strides = [1]
        for k in reversed(self.shape):
            strides.insert(0, strides[0] * k)
        self.strides = strides  # strides[0] is the time stride

    @staticmethod
    def _locate(coord: torch.Tensor, axis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = axis.shape[0]
        if n == 1:
            return torch.zeros_like(coord, dtype=torch.long), torch.zeros_like(coord)
        f = ((coord - axis[0]) / (axis[1] - axis[0])).clamp(0, n - 1)
        i0 = f.floor().long().clamp(max=n - 2)
        return i0, f - i0

    def value(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        t = torch.as_tensor(t, device=self.device).reshape(-1)
        x = torch.as_tensor(x, device=self.device)
        if x.ndim != 2 or x.shape[1] != len(self.axes) or t.shape[0] != x.shape[0]:
            raise ValueError(f"value(t, x) needs t [B] and x [B, {len(self.axes)}]; got {tuple(t.shape)}, "
                             f"{tuple(x.shape)}")
        xd = x.to(torch.float64)
        ts = self.times
        if len(ts) > 1:
            tf = t.to(torch.float64).clamp(ts[0], ts[-1])
            k = (torch.searchsorted(ts, tf, right=True) - 1).clamp(0, len(ts) - 2)
            wt = (tf - ts[k]) / (ts[k + 1] - ts[k])
        else:
            k = torch.zeros(x.shape[0], dtype=torch.long, device=self.device)
            wt = torch.zeros(x.shape[0], dtype=torch.float64, device=self.device)
        idx = [self._locate(xd[:, i], a) for i, a in enumerate(self.axes)]
        out = torch.zeros(x.shape[0], dtype=torch.float64, device=self.device)
        d = len(self.axes)
        for corner in range(2 ** (d + 1)):
            flat = torch.zeros_like(k)
            w = torch.ones_like(wt)
            bit_t = corner & 1
            flat = flat + (k + bit_t) * self.strides[0]
            w = w * (wt if bit_t else 1 - wt)
            for i, (i0, wi) in enumerate(idx):
                bit = (corner >> (i + 1)) & 1
                if self.shape[i] == 1 and bit:
                    w = w * 0
                    continue
                flat = flat + (i0 + bit) * self.strides[i + 1]
                w = w * (wi if bit else 1 - wi)
            out = out + w * self.flat[flat].to(torch.float64)
        return out.to(x.dtype if x.is_floating_point() else torch.float32)

    def gradient(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Spatial gradient of the interpolant (piecewise constant within a cell)."""
        with torch.enable_grad():
            xg = torch.as_tensor(x, device=self.device).detach().to(torch.float64).requires_grad_(True)
            (g,) = torch.autograd.grad(self.value(t, xg).sum(), xg)
        return g.to(x.dtype)

    def safe_control(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Eq. 6: the control that optimises <grad V, f(x, u)>."""
        return self.system.optimal_control(x, self.gradient(t, x))


class NetworkValueFunction:
    """A trained V_theta: values, gradients (autograd) and the safe policy, in chunks of states."""

    def __init__(self, model, chunk: int = 65536) -> None:
        self.model = model
        self.system = model.system
        self.chunk = chunk
        self.device = model.x_mid.device

    def _chunks(self, fn, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        t = torch.as_tensor(t, device=self.device, dtype=torch.float32).reshape(-1)
        x = torch.as_tensor(x, device=self.device, dtype=torch.float32)
        if x.ndim != 2 or x.shape[1] != self.system.state_dim or t.shape[0] != x.shape[0]:
            raise ValueError(f"needs t [B] and x [B, {self.system.state_dim}]; got {tuple(t.shape)}, {tuple(x.shape)}")
        outs = [fn(t[i:i + self.chunk], x[i:i + self.chunk]) for i in range(0, x.shape[0], self.chunk)]
        return torch.cat(outs) if outs else fn(t, x)

    def value(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self._chunks(lambda a, b: self.model(a, b), t, x)

    def gradient(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self._chunks(lambda a, b: self.model.value_and_grads(a, b, create_graph=False)[2].detach(), t, x)

    def safe_control(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Eq. 6: the control that optimises <grad V_theta, f(x, u)>."""
        return self.system.optimal_control(torch.as_tensor(x, device=self.device, dtype=torch.float32),
                                           self.gradient(t, x))


def load_value_function(path: str | Path, device="cpu"):
    """Open any value-function artifact: a ground-truth file (grid or decomposition) or a checkpoint (.pt)."""
    path = Path(path)
    if path.suffix == ".pt" or path.name.endswith(".pt.partial"):
        from reachcli.train import build_model, load_checkpoint

        ck = load_checkpoint(path)
        system = get_system(ck["system"], ck.get("system_params") or {})
        model = build_model(system, ck["model_config"], device)
        model.load_state_dict(ck["model"])
        model.eval()
        vf = NetworkValueFunction(model)
        vf.attrs = {k: v for k, v in ck.items() if k not in ("model", "optimizer", "scheduler", "rng")}
        return vf
    attrs = read_attrs(path)
    kind = attrs.get("kind")
    if kind != "groundtruth":
        raise ReachError(f"{path}: not a value function (kind={kind!r}; expected a ground-truth file)")
    axes, times, values, attrs = read_groundtruth(path)
    system = get_system(attrs["system"], attrs.get("system_params") or {})
    if attrs.get("method") == "decomposition":
        from reachcli.decomposition import DecomposedValueFunction

        return DecomposedValueFunction(system, axes, times, values, attrs, device=device)
    return GridValueFunction(system, axes, times, values, attrs, device=device)
