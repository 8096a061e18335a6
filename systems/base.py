"""The System base: a dynamical system as data plus a few batched torch functions.

Every method works on tensors of shape ``[..., n]`` (states), ``[..., m]`` (controls), ``[..., k]``
(disturbances, optional) and ``[..., n]`` (costates), on any device and dtype. Time is the paper's clock:
t in [0, T] with V(x, T) = l(x). For ``avoid`` problems the controller maximises the value (l > 0 is safe)
and a disturbance minimises it; for ``reach`` problems the controller minimises it (l <= 0 is the target)
and a disturbance maximises it. ``reach_avoid`` is a reach problem with an obstacle g (g <= 0 is the
obstacle): V(x, t) = min_u max_d min_{tau in [t, T]} max(l(x(tau)), max_{s in [t, tau]} -g(x(s))), and
{V < 0} is the set of states that reach the target within T without touching the obstacle (DeepReach's
convention); every set flip of ``reach`` applies to it unchanged (see :meth:`System.path_cost`). The
avoid/reach flips of set membership, violations and false positives live here and nowhere else.
"""

from __future__ import annotations

import inspect
import math
from typing import ClassVar

import torch

MODES = ("avoid", "reach", "reach_avoid")


def _plain(value):
    """A constructor argument as plain data (tuples as lists), for provenance and JSON."""
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


class System:
    """Base class of every system: names, boxes, horizon and batched dynamics. What a case drives and draws beside
    them (a nominal controller, filter start states, a plot's map and circles) are functions of the system's module
    that its YAML's ``case:`` section names (reachcli/run/case.py)."""

    name: ClassVar[str] = "system"
    state_names: tuple[str, ...] = ()
    control_names: tuple[str, ...] = ()
    disturbance_names: tuple[str, ...] = ()  # none by default: a one-player problem
    mode: str = "avoid"
    horizon: float = 1.0
    angle_dims: tuple[int, ...] = ()  # periodic states, wrapped into [-pi, pi)
    description: str = ""
    state_dependent_controls: bool = False  # True when control_box depends on x (then clamp every step)
    units: ClassVar[dict[str, str]] = {}  # state name -> unit, for plot axes

    def __init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"system {self.name}: mode must be one of {MODES}, got {self.mode!r}")
        if not float(self.horizon) > 0:
            raise ValueError(f"system {self.name}: the horizon must be > 0, got {self.horizon}")
        n, m = len(self.state_names), len(self.control_names)
        sb, cb = self.state_bounds, self.control_bounds
        if tuple(sb.shape) != (n, 2) or tuple(cb.shape) != (m, 2):
            raise ValueError(f"system {self.name}: state_bounds must be [{n}, 2], control_bounds [{m}, 2]")
        if bool((sb[:, 1] <= sb[:, 0]).any()) or bool((cb[:, 1] < cb[:, 0]).any()):
            raise ValueError(f"system {self.name}: every box needs low < high")
        k = len(self.disturbance_names)
        db = self.disturbance_bounds
        if tuple(db.shape) != (k, 2) or bool((db[:, 1] < db[:, 0]).any()):
            raise ValueError(f"system {self.name}: disturbance_bounds must be [{k}, 2] with low <= high")
        vb = self.verify_bounds
        if tuple(vb.shape) != (n, 2) or bool((vb[:, 0] < sb[:, 0]).any() or (vb[:, 1] > sb[:, 1]).any()):
            raise ValueError(f"system {self.name}: verify_bounds must be [{n}, 2] and inside state_bounds")
        if self.mode == "reach_avoid" and type(self).obstacle is System.obstacle:
            raise ValueError(f"system {self.name}: a reach_avoid problem needs obstacle(x) (g, negative inside)")
        for i in self.angle_dims:
            if abs(float(sb[i, 0]) + math.pi) > 1e-3 or abs(float(sb[i, 1]) - math.pi) > 1e-3:
                raise ValueError(f"system {self.name}: the angle {self.state_names[i]!r} needs the range [-pi, pi]")
        self.params()  # every constructor parameter must be readable back (provenance, reloading)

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
    def disturbance_bounds(self) -> torch.Tensor:
        """Disturbance box, ``[k, 2]`` (low, high) in float64; ``[0, 2]`` (no disturbance) by default."""
        return torch.zeros((0, 2), dtype=torch.float64)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def control_dim(self) -> int:
        return len(self.control_names)

    @property
    def disturbance_dim(self) -> int:
        return len(self.disturbance_names)

    @property
    def sign(self) -> float:
        """+1 when the controller maximises the value (avoid), -1 when it minimises it (reach, reach_avoid);
        a disturbance does the opposite."""
        return 1.0 if self.mode == "avoid" else -1.0

    def params(self) -> dict:
        """Constructor parameters, read back from the attributes of the same names (provenance, reloading)."""
        out = {}
        for key, p in inspect.signature(type(self).__init__).parameters.items():
            if key == "self" or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                continue
            if not hasattr(self, key):
                raise ValueError(f"system {self.name}: constructor parameter {key!r} is not kept as self.{key}")
            out[key] = _plain(getattr(self, key))
        return out

    # ---- avoid / reach: which side of a level is the good one -----------------------------
    # reach_avoid takes every flip of reach: its good set is {V < 0} too, and a rollout's cost is
    # :meth:`path_cost`, which is <= 0 exactly when the path reached the target and never touched the obstacle
    @property
    def good_set(self) -> str:
        """What {V > 0} (avoid) or {V < 0} (reach, reach_avoid) is called: ``safe``, ``reachable`` or
        ``reach-avoid``."""
        return {"avoid": "safe", "reach": "reachable"}.get(self.mode, "reach-avoid")

    def depth(self, v: torch.Tensor) -> torch.Tensor:
        """V oriented so that larger is deeper inside the good set, for avoid and reach alike."""
        return v if self.mode == "avoid" else -v

    def in_set(self, v: torch.Tensor, level: float = 0.0) -> torch.Tensor:
        """The super-level set V > level (avoid) or the sub-level set V < level (reach); NaN is outside."""
        return v > level if self.mode == "avoid" else v < level

    def is_violation(self, cost: torch.Tensor) -> torch.Tensor:
        """A rollout's cost (:meth:`path_cost`) failed: avoid, it touched l <= 0; reach, it never reached l <= 0;
        reach_avoid, it never reached l <= 0 before touching g < 0.

        A non-finite cost (a NaN or diverging rollout) is a violation in both modes.
        """
        bad = ~(cost > 0) if self.mode == "avoid" else ~(cost <= 0)
        return bad | ~torch.isfinite(cost)

    def false_positive(self, v: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        """The network calls a point good (V >= 0 avoid, V <= 0 reach) that its label calls bad."""
        if self.mode == "avoid":
            return (label < 0) & (v >= 0)
        return (label > 0) & (v <= 0)

    def path_cost(self, path: torch.Tensor) -> torch.Tensor:
        """The cost of states ``[K + 1, ..., n]`` along a path (the sampled value of following it): min_k l(x_k)
        for avoid and reach; for reach_avoid min_k max(l(x_k), max_{j <= k} -g(x_j)), <= 0 exactly when the
        path reached the target at some step without touching the obstacle at that step or before."""
        lx = self.boundary(path)
        if self.mode != "reach_avoid":
            return lx.min(0).values
        return torch.maximum(lx, torch.cummax(-self.obstacle(path), 0).values).min(0).values

    def terminal_value(self, x: torch.Tensor) -> torch.Tensor:
        """V(x, T): l(x) for avoid and reach (the same tensor :meth:`boundary` returns), max(l, -g) for
        reach_avoid (a state inside the obstacle has failed even on the target)."""
        if self.mode != "reach_avoid":
            return self.boundary(x)
        return torch.maximum(self.boundary(x), -self.obstacle(x))

    # ---- batched functions ----------------------------------------------------------------
    def dynamics(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor | None = None) -> torch.Tensor:
        """dx/dt = f(x, u, d) (d: the disturbance, where the system has one; None is d = 0)."""
        raise NotImplementedError

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        """l(x): negative means failure (avoid) or inside the target (reach, reach_avoid)."""
        raise NotImplementedError

    def obstacle(self, x: torch.Tensor) -> torch.Tensor:
        """g(x) of a reach_avoid problem: negative inside the obstacle."""
        raise NotImplementedError(f"system {self.name}: a {self.mode} problem has no obstacle g(x)")

    def hamiltonian(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """max (avoid) or min (reach) over u, then min (avoid) or max (reach) over d, of <p, f(x, u, d)>, in
        closed form."""
        raise NotImplementedError

    def optimal_control(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The u that attains :meth:`hamiltonian` (Eq. 6 of the paper)."""
        raise NotImplementedError

    def optimal_disturbance(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The d that attains :meth:`hamiltonian` against the control, ``[..., k]``."""
        raise NotImplementedError

    def max_abs_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        """An upper bound of max over u (and d) of |f_i(x, u, d)| per dimension (Lax-Friedrichs dissipation)."""
        raise NotImplementedError

    def control_box(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """State-dependent control limits ``(low, high)``, each ``[..., m]``; the static box by default."""
        cb = self.control_bounds.to(x)
        shape = (*x.shape[:-1], self.control_dim)
        return cb[:, 0].expand(shape), cb[:, 1].expand(shape)

    def disturbance_box(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """State-dependent disturbance limits ``(low, high)``, each ``[..., k]``; the static box by default."""
        db = self.disturbance_bounds.to(x)
        shape = (*x.shape[:-1], self.disturbance_dim)
        return db[:, 0].expand(shape), db[:, 1].expand(shape)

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

    # ---- optional hooks (defaults: none) ----------------------------------------------------
    def decomposition(self) -> dict | None:
        """``{subsystem, pairs, combine}`` when V splits into 2-D pair problems (exact ground truth), else None."""
        return None

    def unit(self, state: str) -> str:
        """The unit of a state for plot axes ('' when unitless or unknown)."""
        return self.units.get(state, "")

    # ---- MPC defaults ---------------------------------------------------------------------
    def mpc_nominal_control(self, x: torch.Tensor) -> torch.Tensor:
        """The nominal control that starts the MPC search, ``[..., m]`` (zero by default)."""
        return torch.zeros((*x.shape[:-1], self.control_dim), dtype=x.dtype, device=x.device)

    def mpc_noise_std(self) -> list[float]:
        """Default per-dimension std of the MPC control perturbations (half the box width)."""
        cb = self.control_bounds
        return [float(v) for v in 0.5 * (cb[:, 1] - cb[:, 0])]

    def mpc_fused_applies(self) -> bool:
        """Whether :meth:`mpc_fused_costs` computes this instance's costs (a system may define it for one of
        its failure functions only)."""
        return False

    def mpc_fused_costs(self, x0: torch.Tensor, u: torch.Tensor, steps: torch.Tensor, k_min: int, dt: float,
                        perturb_step) -> torch.Tensor:
        """Optional, for speed: the MPC's Euler costs ``[B, N]`` of samples ``u [H, m, B, N]`` from ``x0 [B, n]``
        (horizons ``steps [B]``, all at least ``k_min``), calling ``perturb_step(h)`` to fill ``u[h]`` just
        before step h. The same numbers as the generic rollout (the MPC checks a few at its first iteration and
        falls back with a warning); each state component can be its own contiguous ``[B, N]`` tensor."""
        raise NotImplementedError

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
        } | ({"disturbance_names": list(self.disturbance_names),
              "disturbance_bounds": self.disturbance_bounds.tolist()} if self.disturbance_dim else {})


class ControlAffineSystem(System):
    """f(x, u, d) = f0(x) + G(x) u + G_d(x) d with boxes on u and d: the Hamiltonian, the optimal control and the
    optimal disturbance are closed form.

    As in ``hj_reachability``'s ``ControlAndDisturbanceAffineDynamics``: the optimum of <p, G u> over a box is
    attained at an extreme point, per control dimension, on the side given by the sign of (G^T p)_j and the
    problem's direction; the disturbance takes the other direction (avoid: u maximises, d minimises; reach and
    reach_avoid: the reverse). The game is separable, so max_u min_d = min_d max_u. A system gives ``f0`` and
    ``G`` (and ``G_d`` with ``disturbance_bounds`` where it has a disturbance); where G is sparse it may also
    give ``G u`` and ``G^T p`` in closed form (:meth:`control_effect`, :meth:`control_gains`), and everything
    else follows. Without a disturbance every method computes exactly what it did before disturbances existed.
    """

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        """f0(x), ``[..., n]``."""
        raise NotImplementedError

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """G(x), ``[..., n, m]``."""
        raise NotImplementedError

    def disturbance_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """G_d(x), ``[..., n, k]``; a system with a disturbance gives it (``[..., n, 0]`` without one)."""
        if self.disturbance_dim:
            raise NotImplementedError(f"system {self.name}: a disturbance needs disturbance_jacobian(x)")
        return x.new_zeros((*x.shape, 0))

    def control_effect(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """G(x) u, ``[..., n]``."""
        return (self.control_jacobian(x) * u.unsqueeze(-2)).sum(-1)

    def control_gains(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """G(x)^T p, ``[..., m]``: the rate at which each control moves <p, f>."""
        return (self.control_jacobian(x) * p.unsqueeze(-1)).sum(-2)

    def disturbance_effect(self, x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """G_d(x) d, ``[..., n]``."""
        return (self.disturbance_jacobian(x) * d.unsqueeze(-2)).sum(-1)

    def disturbance_gains(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """G_d(x)^T p, ``[..., k]``: the rate at which each disturbance moves <p, f>."""
        return (self.disturbance_jacobian(x) * p.unsqueeze(-1)).sum(-2)

    def dynamics(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor | None = None) -> torch.Tensor:
        f = self.open_loop_dynamics(x) + self.control_effect(x, u)
        return f + self.disturbance_effect(x, d) if d is not None and self.disturbance_dim else f

    def optimal_control(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        lo, hi = self.control_box(x)
        return torch.where(self.sign * self.control_gains(x, p) >= 0, hi, lo)

    def optimal_disturbance(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """d* = argmin (avoid) or argmax (reach) over the box of <p, G_d d>: the extreme point against the control."""
        lo, hi = self.disturbance_box(x)
        return torch.where(-self.sign * self.disturbance_gains(x, p) >= 0, hi, lo)

    def hamiltonian(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """<p, f0(x)> + <G^T p, u*> + <G_d^T p, d*>: the optimum over the boxes' extreme points."""
        gains = self.control_gains(x, p)
        lo, hi = self.control_box(x)
        u = torch.where(self.sign * gains >= 0, hi, lo)
        h = (p * self.open_loop_dynamics(x)).sum(-1) + (gains * u).sum(-1)
        if not self.disturbance_dim:
            return h
        dgains = self.disturbance_gains(x, p)
        dlo, dhi = self.disturbance_box(x)
        return h + (dgains * torch.where(-self.sign * dgains >= 0, dhi, dlo)).sum(-1)

    def max_abs_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = self.control_box(x)
        umax = torch.maximum(lo.abs(), hi.abs()).unsqueeze(-2)  # [..., 1, m]
        bound = self.open_loop_dynamics(x).abs() + (self.control_jacobian(x).abs() * umax).sum(-1)
        if not self.disturbance_dim:
            return bound
        dlo, dhi = self.disturbance_box(x)
        dmax = torch.maximum(dlo.abs(), dhi.abs()).unsqueeze(-2)  # [..., 1, k]
        return bound + (self.disturbance_jacobian(x).abs() * dmax).sum(-1)
