"""Value functions behind one interface: ``value(t, x)``, ``gradient(t, x)``, ``safe_control(t, x)``.

``t [B]`` is the paper's clock, ``x [B, n]`` in the system's state order; results are ``[B]``,
``[B, n]`` and ``[B, m]``. A grid solution, the decomposition's exact value and a trained network all
implement :class:`ValueFunction`; verification, plots, refinement and the finetune read any of them.
Interpolation on a grid wraps the system's angles (periodic axes) and clamps the other axes at the edge.
"""

from __future__ import annotations

import math

import torch

from systems.base import System


class ValueFunction:
    """The interface; ``safe_control`` (Eq. 6) follows from ``gradient`` the same way for every kind."""

    system: System
    device: torch.device
    attrs: dict

    def value(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """V(x, t), ``[B]``."""
        raise NotImplementedError

    def gradient(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """grad_x V by autograd through :meth:`value` (for interpolants: piecewise constant within a cell)."""
        x = torch.as_tensor(x, device=self.device)
        with torch.enable_grad():
            xg = x.detach().to(torch.float64).requires_grad_(True)
            (g,) = torch.autograd.grad(self.value(t, xg).sum(), xg)
        return g.to(x.dtype)

    def value_and_gradient(self, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """V ``[B]`` and grad_x V ``[B, n]`` together (a network gives both from one pass)."""
        return self.value(t, x), self.gradient(t, x)

    def safe_control(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Eq. 6: the control that optimises <grad V, f(x, u)> (max for avoid, min for reach)."""
        x = torch.as_tensor(x, device=self.device)
        p = self.gradient(t, x)
        return self.system.optimal_control(x.to(p.dtype), p)

    def _check(self, t: torch.Tensor, x: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        t = torch.as_tensor(t, device=self.device).reshape(-1)
        x = torch.as_tensor(x, device=self.device)
        if x.ndim != 2 or x.shape[1] != n or t.shape[0] != x.shape[0]:
            raise ValueError(f"value(t, x) needs t [B] and x [B, {n}]; got {tuple(t.shape)}, {tuple(x.shape)}")
        return t, x


def locate(coord: torch.Tensor, axis: torch.Tensor, periodic: bool = False):
    """``(i0, i1, w)``: the grid cell of each coordinate and the weight of its upper corner ``i1``.

    A periodic axis (an angle on [-pi, pi) without its duplicate end point) wraps from the last point
    to the first; any other axis clamps coordinates outside it to its edge.
    """
    n = axis.shape[0]
    if n == 1:
        zero = torch.zeros_like(coord, dtype=torch.long)
        return zero, zero, torch.zeros_like(coord)
    step = axis[1] - axis[0]
    if periodic:
        f = torch.remainder(coord - axis[0], 2 * math.pi) / step
        i0 = f.floor().long().clamp(0, n - 1)
        return i0, (i0 + 1) % n, f - i0
    f = ((coord - axis[0]) / step).clamp(0, n - 1)
    i0 = f.floor().long().clamp(max=n - 2)
    return i0, i0 + 1, f - i0


class GridValueFunction(ValueFunction):
    """A ground-truth grid solution, interpolated multilinearly in space and linearly in time."""

    def __init__(self, system: System, axes, times, values, attrs: dict | None = None,
                 device="cpu", dtype=torch.float32) -> None:
        self.system = system
        self.attrs = attrs or {}
        self.device = torch.device(device)
        order = sorted(range(len(times)), key=lambda i: float(times[i]))  # ascending time
        self.times = torch.as_tensor([float(times[i]) for i in order], dtype=torch.float64, device=self.device)
        vals = torch.as_tensor(values, dtype=dtype)[order].to(self.device)
        self.axes = [torch.as_tensor(a, dtype=torch.float64, device=self.device) for a in axes]
        self.periodic = [i in system.angle_dims for i in range(len(self.axes))]
        self.shape = tuple(vals.shape[1:])
        self.flat = vals.reshape(-1)
        strides = [1]
        for k in reversed(self.shape):
            strides.insert(0, strides[0] * k)
        self.strides = strides  # strides[0] is the time stride

    def value(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        t, x = self._check(t, x, len(self.axes))
        xd = x.to(torch.float64)
        ts = self.times
        if len(ts) > 1:
            tf = t.to(torch.float64).clamp(ts[0], ts[-1])
            k = (torch.searchsorted(ts, tf, right=True) - 1).clamp(0, len(ts) - 2)
            wt = (tf - ts[k]) / (ts[k + 1] - ts[k])
        else:
            k = torch.zeros(x.shape[0], dtype=torch.long, device=self.device)
            wt = torch.zeros(x.shape[0], dtype=torch.float64, device=self.device)
        cells = [locate(xd[:, i], a, p) for i, (a, p) in enumerate(zip(self.axes, self.periodic, strict=True))]
        out = torch.zeros(x.shape[0], dtype=torch.float64, device=self.device)
        for corner in range(2 ** (len(self.axes) + 1)):
            bit_t = corner & 1
            flat = (k + bit_t) * self.strides[0]
            w = wt if bit_t else 1 - wt
            for i, (i0, i1, wi) in enumerate(cells):
                bit = (corner >> (i + 1)) & 1
                if self.shape[i] == 1 and bit:
                    w = w * 0
                    continue
                flat = flat + (i1 if bit else i0) * self.strides[i + 1]
                w = w * (wi if bit else 1 - wi)
            out = out + w * self.flat[flat].to(torch.float64)
        return out.to(x.dtype if x.is_floating_point() else torch.float32)


class NetworkValueFunction(ValueFunction):
    """A trained V_theta: values, gradients (the network's written-out input gradient), in chunks of states."""

    def __init__(self, model, chunk: int = 65536, attrs: dict | None = None) -> None:
        self.model = model
        self.system = model.system
        self.chunk = chunk
        self.device = model.x_mid.device
        self.attrs = attrs or {}

    def _chunks(self, fn, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        t, x = self._check(t, x, self.system.state_dim)
        t, x = t.to(torch.float32), x.to(torch.float32)
        outs = [fn(t[i:i + self.chunk], x[i:i + self.chunk]) for i in range(0, x.shape[0], self.chunk)]
        return torch.cat(outs) if outs else fn(t, x)

    def value(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self._chunks(lambda a, b: self.model(a, b), t, x)

    def gradient(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self._chunks(lambda a, b: self.model.value_and_grads(a, b, create_graph=False)[2].detach(), t, x)

    def value_and_gradient(self, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t, x = self._check(t, x, self.system.state_dim)
        v, _, g = self.model.value_and_grads(t.to(torch.float32), x.to(torch.float32), create_graph=False)
        return v.detach(), g.detach()
