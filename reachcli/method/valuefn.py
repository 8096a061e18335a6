"""Value functions behind one interface: ``value(t, x)``, ``gradient(t, x)``, ``safe_control(t, x)``.

``t [B]`` is the paper's clock, ``x [B, n]`` in the system's state order; results are ``[B]``,
``[B, n]`` and ``[B, m]``. A grid solution, the decomposition's exact value and a trained network all
implement :class:`ValueFunction`; verification, plots, refinement and the finetune read any of them.
Interpolation on a grid wraps the system's angles (periodic axes) and clamps the other axes at the edge.
"""

from __future__ import annotations

import math
import os
import sys

import torch

from reachcli.method.model import INFERENCE_ELEMENTS
from reachcli.method.rollout import closed_loop_step
from systems.base import System


def autograd_value_and_gradient(fn, x: torch.Tensor, create_graph: bool = False):
    """``fn(x)`` ``[B]`` and its gradient in x ``[B, n]`` by autograd, for any differentiable x -> V (a barrier,
    an interpolant at a fixed t); ``create_graph`` keeps both differentiable in the parameters (a loss)."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        v = fn(xg)
        (g,) = torch.autograd.grad(v.sum(), xg, create_graph=create_graph)
    return (v, g) if create_graph else (v.detach(), g.detach())


def network_value_and_gradient(model, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A value network's V and grad_x V from one pass of its written-out input gradient (no autograd graph)."""
    v, _, g = model.value_and_grads(t, x, create_graph=False)
    return v, g


def bounded_value(system, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """A reach-avoid value lies in [-g(x), max(l(x), -g(x))] (the obstacle's term holds from t on; tau = t ends
    the game at once), with or without a disturbance: a network's value clipped to that interval, which holds the
    true value, so the clip never moves V away from it. Other modes: V as it is. The gradient (the policy) stays
    the network's. The value function and the exported program both read V through this."""
    if system.mode != "reach_avoid":
        return v
    low = -system.obstacle(x).to(v.dtype)
    return torch.minimum(torch.maximum(v, low), torch.maximum(system.boundary(x).to(v.dtype), low))


def value_and_gradient(vf, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """V ``[B]`` and grad_x V ``[B, n]`` of any value function (one that has only ``value`` and ``gradient``
    too); a network gives both from one pass."""
    if hasattr(vf, "value_and_gradient"):
        return vf.value_and_gradient(t, x)
    return vf.value(t, x), vf.gradient(t, x)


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
        _, g = autograd_value_and_gradient(lambda xg: self.value(t, xg), x.to(torch.float64))
        return g.to(x.dtype)

    def value_and_gradient(self, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """V ``[B]`` and grad_x V ``[B, n]`` together (a network gives both from one pass)."""
        return self.value(t, x), self.gradient(t, x)

    def safe_control(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Eq. 6: the control that optimises <grad V, f(x, u)> (max for avoid, min for reach)."""
        x = torch.as_tensor(x, device=self.device)
        p = self.gradient(t, x)
        return self.system.optimal_control(x.to(p.dtype), p)

    def disturbance(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """A game's worst disturbance against this value: d* = ``optimal_disturbance(x, grad V)`` (min over d of
        <grad V, f> for avoid, max for reach), ``[B, k]``: the opponent MADR rolls out against."""
        x = torch.as_tensor(x, device=self.device)
        p = self.gradient(t, x)
        return self.system.optimal_disturbance(x.to(p.dtype), p)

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
    """A trained V_theta: values, gradients (the network's written-out input gradient), in chunks of states.

    Queries run without autograd in chunks of ``chunk`` states (default: ``INFERENCE_ELEMENTS / width``, 4,096
    states for 128 wide, so that each layer's activations stay in the caches: a verify policy step on 75,683
    states was 1.3-1.5x slower in chunks of 16K-65K states).
    ``safe_control`` takes the control chunk by chunk from the gradient alone (no value, no last sine).
    """

    def __init__(self, model, chunk: int | None = None, attrs: dict | None = None) -> None:
        self.model = model
        self.system = model.system
        self.chunk = chunk or max(256, INFERENCE_ELEMENTS // model.cfg.width)
        self.device = model.x_mid.device
        self.attrs = attrs or {}

    def _chunks(self, fn, t: torch.Tensor, x: torch.Tensor):
        t, x = self._check(t, x, self.system.state_dim)
        t, x = t.to(torch.float32), x.to(torch.float32)
        outs = [fn(t[i:i + self.chunk], x[i:i + self.chunk]) for i in range(0, x.shape[0], self.chunk)]
        if not outs:
            return fn(t, x)
        if isinstance(outs[0], tuple):
            return tuple(torch.cat(parts) for parts in zip(*outs, strict=True))
        return torch.cat(outs)

    def _bounded(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return bounded_value(self.system, x, v)

    def value(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self._chunks(lambda a, b: self._bounded(b, self.model(a, b)), t, x)

    def gradient(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self._chunks(self.model.input_gradient, t, x)

    def value_and_gradient(self, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        def both(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            v, g = network_value_and_gradient(self.model, a, b)
            return self._bounded(b, v), g
        return self._chunks(both, t, x)

    def _control(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Eq. 6 of one chunk from the gradient alone."""
        return self.system.optimal_control(x, self.model.input_gradient(t, x))

    def safe_control(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Eq. 6 from the network's gradient, chunk by chunk (the base class's result, in fewer passes)."""
        return self._chunks(self._control, t, x)

    def disturbance(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The worst disturbance against the network (the base class's d*), chunk by chunk from the gradient."""
        return self._chunks(lambda a, b: self.system.optimal_disturbance(b, self.model.input_gradient(a, b)), t, x)

    def policy_stepper(self, dt: float, method: str, work: int):
        """``step(t, x)``: one step of the safe policy (as :func:`reachcli.method.rollout.policy_step`) as a
        ``torch.compile``-d program per chunk, for a rollout of ``work`` = states x steps at least
        :data:`COMPILE_WORK` on a CPU; None otherwise (or with ``REACH_NO_COMPILE=1``), the eager step then.

        The compiled chunk fuses the policy's and the dynamics' elementwise passes (1.7x faster per chunk, one
        thread); compiling costs 10-40 s, once per process and rollout setting. The last chunk is padded to the
        full chunk so that one shape is compiled. Where compiling fails the step says so once and stays eager.
        """
        if work < COMPILE_WORK or self.device.type != "cpu" or os.environ.get("REACH_NO_COMPILE") == "1":
            return None
        key = (float(dt), method)
        cache = self.__dict__.setdefault("_steppers", {})
        if key not in cache:
            def chunk_step(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
                return closed_loop_step(self.system, self._control, t, x, dt, method)

            cache[key] = _Compiled(torch.compile(chunk_step, dynamic=False), chunk_step, self.chunk)
        return cache[key]


COMPILE_WORK = 2_000_000  # states x steps of a rollout from which its policy step is compiled (verify: 7.6M a round)


class _Compiled:
    """A compiled chunk function with its eager twin, applied chunk by chunk (the last one padded)."""

    def __init__(self, compiled, eager, chunk: int) -> None:
        self.compiled, self.eager, self.chunk, self.failed = compiled, eager, chunk, False

    def _one(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        if not self.failed:
            try:
                return self.compiled(t, x)
            except Exception as e:  # noqa: BLE001 - any compiler failure: the eager step gives the same numbers
                self.failed = True
                print(f"reach: torch.compile of the policy step failed ({type(e).__name__}); running it eagerly",
                      file=sys.stderr)
        return self.eager(t, x)

    def __call__(self, t: float, x: torch.Tensor) -> torch.Tensor:
        x = x.to(torch.float32)
        outs = []
        for i in range(0, x.shape[0], self.chunk):
            xi = x[i:i + self.chunk]
            n = xi.shape[0]
            if n < self.chunk:  # pad with copies of its first state: one compiled shape
                xi = torch.cat([xi, xi[:1].expand(self.chunk - n, -1)])
            outs.append(self._one(torch.full((xi.shape[0],), t, dtype=x.dtype, device=x.device), xi)[:n])
        return torch.cat(outs) if outs else x
