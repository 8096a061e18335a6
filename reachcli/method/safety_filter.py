"""Safety filters (paper Sec. IV-D): a nominal controller's control, corrected where a value function says so.

Three filters share one call, ``control(t, x, u_nominal) -> u`` on batches ``[B]``, ``[B, n]``, ``[B, m]``,
and record which rows they changed in ``last_intervened`` (bool ``[B]``); every output lies in the state's
control box (:meth:`System.control_box`). The value function is queried at the box-clipped state (as the
verified closed loop does, :func:`reachcli.method.rollout.policy_step`), the dynamics at the true one.

* ``none``: the nominal control (clamped to the box).
* ``switch`` (least restrictive): the learned safe control where ``V(x, t) < threshold``, else the nominal.
* ``blend`` (Borquez et al. 2024, CBF-QP style): the box control closest to the nominal that keeps
  ``grad V . f(x, u) >= -gamma (V - threshold)``; dV/dt is left out on purpose (a horizon-T value used over
  long episodes). Where no box control meets it, the box control that maximises ``grad V . f``; where grad V
  gives no direction at all (G^T grad V = 0) below the level, the learned safe control, as ``switch``.
* ``lookahead``: a short sampled search that reads V's level, not its slope. From each state, ``samples``
  controls held for ``steps`` steps of ``dt`` (the nominal, the learned safe control, and perturbations of each)
  are rolled out with the true dynamics and scored by the dynamic programming principle,
  ``J = min(min_{k <= h} l(x_k), V(x_h, t + h))`` (with an exact value, J of the best sequence is V(x, t)); the
  nominal is kept where its own ``J >= threshold``, else (``select="closest"``, the default) the first control of
  the candidate closest to the nominal among those that clear the level by ``hysteresis`` (the least restrictive
  correction, as ``blend``'s projection is), or of the best-scoring one where none does (``select="best"``: always
  the best-scoring one, which brakes a car more than it must). The hysteresis pushes a corrected state back inside
  the level rather than onto it: a horizon-T value read step after step is no invariant set, and a loop that rides
  the level loses a little of it each step (drone2d's exact value: one of 16 climbs through its ceiling at 0).
* :class:`MPCFilter` (``mpc``): ``switch`` with V replaced by the online sampling MPC's estimate (Alg. 1).

A game (a system with a disturbance) is filtered against the worst disturbance each filter can know of:
``blend``'s half-space against d* = ``optimal_disturbance(x, grad V)`` (so it holds for every d in the box),
the lookahead's candidates rolled out against the value's d*, the online MPC's sequences scored by the worst of
``mpc.disturbance_samples`` random opponents (as gen-mpc's labels are); ``switch``'s safe control is the value's
game policy (the best u against the worst d). The episodes' own opponent is the caller's
(:mod:`reachcli.run.stages.filter`).
"""

from __future__ import annotations

import math

import torch

from reachcli.config import MPCConfig
from reachcli.method.labels import mpc
from reachcli.method.rollout import clip_to_box, sample_disturbances, step
from reachcli.method.valuefn import value_and_gradient
from systems.base import ControlAffineSystem, System

KINDS = ("none", "switch", "blend", "lookahead")
SELECT = ("closest", "best")  # the lookahead's choice where the nominal fails its level


def half_space(system: System, x: torch.Tensor, p: torch.Tensor, level: torch.Tensor,
               u_ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(a [B, m], b [B])`` with ``p . f(x, u, d*) >= level  <=>  a . u >= b``.

    Exact for a control-affine system (a = G^T p, b = level - p . f0); any other system is linearised in u
    at ``u_ref`` (then the half-space is exact at ``u_ref`` itself, so the nominal's check is). In a game d* is
    the disturbance against the control, ``optimal_disturbance(x, p)`` (the box's point that minimises p . f for
    avoid): a u in the half-space then keeps ``p . f >= level`` against every disturbance in its box.
    """
    d = system.optimal_disturbance(x, p) if system.disturbance_dim else None
    if isinstance(system, ControlAffineSystem):
        drift = system.open_loop_dynamics(x)
        if d is not None:
            drift = drift + system.disturbance_effect(x, d)
        return system.control_gains(x, p), level - (p * drift).sum(-1)
    with torch.enable_grad():
        u = u_ref.detach().requires_grad_(True)
        h = (p * (system.dynamics(x, u) if d is None else system.dynamics(x, u, d))).sum(-1)
        (a,) = torch.autograd.grad(h.sum(), u)
    return a, level - h.detach() + (a * u_ref).sum(-1)


def project(u_nom: torch.Tensor, a: torch.Tensor, b: torch.Tensor, lo: torch.Tensor,
            hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(u, feasible)``: argmin ||u - u_nom||^2 over the box [lo, hi] with a . u >= b, batched, exact.

    The minimiser is ``u(lam) = clip(u_nom + lam a, lo, hi)`` for the smallest lam >= 0 with a . u(lam) >= b;
    a . u(lam) is nondecreasing and piecewise linear in lam with breakpoints where a coordinate meets its
    bound, so lam is found on the sorted breakpoints and interpolated on its segment. Where no box control
    meets the half-space (``feasible`` False), u is the box maximiser of a . u closest to u_nom (coordinates
    with a_j = 0 keep the clipped nominal).
    """
    zero = a == 0
    step = torch.where(zero, torch.ones_like(a), a)
    bp = torch.cat([(lo - u_nom) / step, (hi - u_nom) / step], -1)
    bp = torch.where(torch.cat([zero, zero], -1), torch.zeros_like(bp), bp).clamp_min(0)
    lam = torch.cat([torch.zeros_like(bp[:, :1]), bp], -1).sort(-1).values  # [B, 2m + 1]
    u_at = torch.clamp(u_nom.unsqueeze(1) + lam.unsqueeze(-1) * a.unsqueeze(1), lo.unsqueeze(1), hi.unsqueeze(1))
    g = (a.unsqueeze(1) * u_at).sum(-1)  # a . u(lam) at each breakpoint, nondecreasing
    ok = g >= b.unsqueeze(1)
    feasible = ok[:, -1]
    k = ok.to(torch.int8).argmax(-1, keepdim=True).clamp_min(1)  # the first breakpoint that meets it
    lam0, lam1 = lam.gather(1, k - 1).squeeze(1), lam.gather(1, k).squeeze(1)
    g0, g1 = g.gather(1, k - 1).squeeze(1), g.gather(1, k).squeeze(1)
    frac = torch.where(g1 > g0, (b - g0) / torch.where(g1 > g0, g1 - g0, torch.ones_like(g1)), torch.ones_like(g1))
    lam_star = lam0 + frac.clamp(0, 1) * (lam1 - lam0)
    u = torch.clamp(u_nom + lam_star.unsqueeze(-1) * a, lo, hi)
    u = torch.where(ok[:, :1], u_at[:, 0], torch.where(feasible.unsqueeze(-1), u, u_at[:, -1]))
    return u, feasible


class SafetyFilter:
    """``control(t, x, u_nominal) -> u`` of kind ``none``, ``switch`` or ``blend`` (module docstring).

    After each call, ``last_intervened`` (bool ``[B]``) marks the rows whose output differs from the nominal
    clamped to the box (clamping alone is no intervention), and ``last_value`` holds V(x, t) (NaN for
    ``none``). Rows where the clamped nominal already meets blend's constraint are returned bit for bit.
    ``threshold`` is the level the filter protects, for ``switch`` and ``blend`` alike (0: the learned set).
    """

    def __init__(self, value_function, system: System, gamma: float = 1.0, kind: str = "blend",
                 threshold: float = 0.0, *, steps: int = 10, samples: int = 32, dt: float = 0.01,
                 noise: float = 0.3, method: str = "rk4", generator: torch.Generator | None = None,
                 policy: bool = True, lattice: bool = True, select: str = "closest",
                 hysteresis: float = 0.02) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown safety filter {kind!r} (expected one of {KINDS})")
        if system.mode != "avoid":
            raise ValueError(f"system {system.name}: a safety filter needs an avoid problem, not {system.mode!r}")
        if not (math.isfinite(gamma) and gamma >= 0) or not math.isfinite(threshold):
            raise ValueError(f"the filter needs gamma >= 0 and a finite threshold, got {gamma}, {threshold}")
        if not (math.isfinite(hysteresis) and hysteresis >= 0):
            raise ValueError(f"the lookahead's hysteresis must be finite and >= 0, got {hysteresis}")
        if select not in SELECT:
            raise ValueError(f"unknown lookahead selection {select!r} (expected one of {SELECT})")
        if not (steps >= 1 and samples >= 2 and dt > 0 and noise >= 0):
            raise ValueError(f"the lookahead needs steps >= 1, samples >= 2, dt > 0 and noise >= 0, got {steps}, "
                             f"{samples}, {dt}, {noise}")
        self.vf, self.system, self.kind = value_function, system, kind
        self.gamma, self.threshold = float(gamma), float(threshold)
        self.steps, self.samples, self.dt, self.noise, self.method = int(steps), int(samples), float(dt), noise, method
        self.generator = generator
        self.policy = bool(policy)  # the safe control's row follows the value's policy (else it is held too)
        self.lattice = bool(lattice)  # the box's {low, centre, high}^m among the candidates
        self.select = select  # which candidate replaces a nominal that fails: closest clearing the level, or best
        self.hysteresis = float(hysteresis)  # how far above the level a replacement must score (closest)
        self.last_intervened: torch.Tensor | None = None
        self.last_value: torch.Tensor | None = None

    def control(self, t: torch.Tensor, x: torch.Tensor, u_nominal: torch.Tensor) -> torch.Tensor:
        """The filtered control ``[B, m]`` at times ``t [B]`` (the value's clock) and states ``x [B, n]``."""
        s = self.system
        u0 = s.clamp_control(x, u_nominal.to(x.dtype))
        if self.kind == "none":
            self.last_intervened = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
            self.last_value = torch.full((x.shape[0],), math.nan, dtype=x.dtype, device=x.device)
            return u0
        xc = clip_to_box(s, x)
        if self.kind == "lookahead":
            return self._lookahead(t, x, xc, u0)
        if self.kind == "switch":
            v = self.vf.value(t, xc).to(x.dtype)
            low = v < self.threshold
            u = u0.clone()
            if bool(low.any()):
                u[low] = s.clamp_control(x[low], self.vf.safe_control(t[low], xc[low]).to(x.dtype))
            self.last_intervened, self.last_value = low, v
            return u
        v, p = value_and_gradient(self.vf, t, xc)
        xd, p, ud = x.to(torch.float64), p.to(torch.float64), u0.to(torch.float64)
        level = -self.gamma * (v.to(torch.float64) - self.threshold)
        a, b = half_space(s, xd, p, level, ud)
        meets = (a * ud).sum(-1) >= b
        self.last_value = v.to(x.dtype)
        if bool(meets.all()):
            self.last_intervened = ~meets
            return u0
        lo, hi = s.control_box(xd)
        u, _ = project(u_nominal.to(torch.float64), a, b, lo, hi)
        u = torch.where(meets.unsqueeze(-1), u0, s.clamp_control(x, u.to(x.dtype)))
        # where grad V gives no direction (a = 0) below the level, no control moves grad V . f: the safe control,
        # as switch does
        flat = ~meets & (a == 0).all(-1) & (v < self.threshold)
        if bool(flat.any()):
            u[flat] = s.clamp_control(x[flat], self.vf.safe_control(t[flat], xc[flat]).to(x.dtype))
        self.last_intervened = (u != u0).any(-1)  # only where the control changed
        return u


    def candidates(self, t: torch.Tensor, x: torch.Tensor, xc: torch.Tensor, u0: torch.Tensor) -> torch.Tensor:
        """``[K, B, m]`` first controls: the nominal, the learned safe control, the box's lattice {low, centre,
        high}^m (with ``lattice`` and room for its 3^m points: the extreme manoeuvres, e.g. full braking while
        steering hard), then perturbations of the nominal and the safe control in turn (Gaussian, ``noise`` x the
        box's half-width), clamped to the state's box. :meth:`scores` holds each for the lookahead, except the safe
        control's row, which follows the value's policy step by step (with an exact value it then scores V(x, t)
        itself, by the dynamic programming principle)."""
        s, k = self.system, self.samples
        u_safe = s.clamp_control(x, self.vf.safe_control(t, xc).to(x.dtype))
        if k == 2:
            return torch.stack([u0, u_safe])
        if self.generator is None or self.generator.device != x.device:
            self.generator = torch.Generator(device=x.device).manual_seed(0)
        lo, hi = s.control_box(x)
        fixed = [u0[None], u_safe[None]]
        m = u0.shape[-1]
        if self.lattice and k - 2 >= 3**m:
            w = torch.cartesian_prod(*[torch.tensor([0.0, 0.5, 1.0], dtype=x.dtype, device=x.device)] * m)
            fixed.append(lo + w.reshape(3**m, 1, m) * (hi - lo))  # [3^m, B, m]
        rest = k - sum(f.shape[0] for f in fixed)
        if rest > 0:
            centre = torch.stack([u0, u_safe]).repeat((rest + 1) // 2, 1, 1)[:rest]
            eps = torch.randn(centre.shape, generator=self.generator, dtype=x.dtype, device=x.device)
            moved = centre + eps * (self.noise * 0.5 * (hi - lo)).to(x.dtype)
            fixed.append(torch.maximum(torch.minimum(moved, hi), lo))
        return torch.cat(fixed)

    def scores(self, t: torch.Tensor, x: torch.Tensor, cand: torch.Tensor) -> torch.Tensor:
        """``[K, B]``: J = min(min_{k <= h} l(x_k), V(x_h, t + h)) of each candidate (-inf where not finite); in a
        game each rolled out against the value's d*."""
        s = self.system
        k, b, m = cand.shape
        xs = x.unsqueeze(0).expand(k, b, x.shape[-1]).reshape(k * b, -1)
        us = cand.reshape(k * b, m).clone() if self.policy else cand.reshape(k * b, m)
        cost = s.boundary(xs)
        game = s.disturbance_dim > 0
        for i in range(self.steps):
            tp = (t.to(xs.dtype) + i * self.dt).clamp(max=float(s.horizon))
            if i > 0 and self.policy:  # row 1 follows the value's policy (re-evaluated each step), not held
                us[b:2 * b] = self.vf.safe_control(tp, clip_to_box(s, xs[b:2 * b])).to(us.dtype)
            d = self.vf.disturbance(tp.repeat(k), clip_to_box(s, xs)).to(xs.dtype) if game else None
            xs = step(s, xs, s.clamp_control(xs, us), self.dt, self.method, d)
            cost = torch.minimum(cost, s.boundary(xs))
        tt = (t.to(xs.dtype) + self.steps * self.dt).clamp(max=float(s.horizon)).repeat(k)  # V(x_h, t + h): the DPP
        j = torch.minimum(cost, self.vf.value(tt, clip_to_box(s, xs)).to(cost.dtype))
        j = torch.where(torch.isfinite(j) & torch.isfinite(xs).all(-1), j, -math.inf)
        return j.reshape(k, b)

    def _lookahead(self, t: torch.Tensor, x: torch.Tensor, xc: torch.Tensor, u0: torch.Tensor) -> torch.Tensor:
        cand = self.candidates(t, x, xc, u0)
        j = self.scores(t, x, cand)
        keep = j[0] >= self.threshold
        pick = j.argmax(0)
        if self.select == "closest":  # the nearest to the nominal in half-widths of the box, among those that clear
            lo, hi = self.system.control_box(x)
            clear = j >= self.threshold + self.hysteresis
            dist = (((cand - u0) / (0.5 * (hi - lo)).clamp_min(1e-12)) ** 2).sum(-1)
            pick = torch.where(clear.any(0), torch.where(clear, dist, math.inf).argmin(0), pick)
        best = cand[pick, torch.arange(x.shape[0], device=x.device)]
        u = torch.where(keep.unsqueeze(-1), u0, best)
        self.last_value = j[0].to(x.dtype)  # the nominal's score
        self.last_intervened = (u != u0).any(-1)
        return u


class MPCFilter:
    """The sampling MPC (Alg. 1) used online as a least-restrictive filter: ``switch`` with V estimated by MPC.

    At each call it optimises ``iterations`` rounds of ``cfg.samples`` sequences over the horizon T
    (``ceil(T / cfg.dt)`` steps) from the current states; its best cost ``J = min_k l(x_k)`` under-approximates
    V(x, 0). Where ``J < threshold`` the first control of the best sequence is applied, else the nominal.
    (Not ``J`` against the cost of the nominal control held over T: a closed-loop nominal such as pure pursuit,
    held constant for T, steers into a wall almost everywhere, so that test would intervene almost always.)
    With ``rows`` (the states' indices in a fixed episode batch) the search starts from the previous call's
    best sequence, advanced by the ``step_dt`` seconds between calls (default: one MPC step, ``cfg.dt``);
    without, from :func:`reachcli.method.labels.mpc.nominal_controls`.
    """

    kind = "mpc"

    def __init__(self, system: System, cfg: MPCConfig, generator: torch.Generator, iterations: int | None = None,
                 threshold: float = 0.0, step_dt: float | None = None) -> None:
        if system.mode != "avoid":
            raise ValueError(f"system {system.name}: a safety filter needs an avoid problem, not {system.mode!r}")
        self.system, self.cfg, self.generator = system, cfg, generator
        self.iterations = int(iterations if iterations is not None else cfg.iterations)
        self.threshold = float(threshold)
        self.steps = max(1, int(math.ceil(float(system.horizon) / cfg.dt - 1e-6)))
        self.advance = float(step_dt) / cfg.dt if step_dt is not None else 1.0  # MPC steps per call
        self.plan: torch.Tensor | None = None
        self.carry = 0.0
        self.last_intervened: torch.Tensor | None = None
        self.last_value: torch.Tensor | None = None

    def reset(self, batch: int | None = None) -> None:
        """Forget the warm start (a new set of episodes)."""
        self.plan, self.carry = None, 0.0

    def control(self, t: torch.Tensor, x: torch.Tensor, u_nominal: torch.Tensor,
                rows: torch.Tensor | None = None) -> torch.Tensor:
        s, h = self.system, self.steps
        if rows is not None and self.plan is not None:
            self.carry += self.advance
            shift = min(int(self.carry + 1e-9), h - 1)
            self.carry -= int(self.carry + 1e-9)
            prev = self.plan[rows]
            prev = torch.cat([prev[:, shift:], prev[:, -1:].expand(-1, shift, -1)], 1)
            nominal = s.clamp_control(x, prev.transpose(0, 1)).transpose(0, 1)
        else:
            nominal = mpc.nominal_controls(s, self.cfg, x, h)
        steps = torch.full((x.shape[0],), h, dtype=torch.long, device=x.device)
        opponents = None
        if s.disturbance_dim:  # a game: each sequence scored by the worst of K random opponents, as gen-mpc's
            opponents = sample_disturbances(s, (x.shape[0], self.cfg.disturbance_samples), h, self.generator,
                                            x.device, x.dtype)
        best_u, cost = mpc.optimize(s, x, steps, nominal.contiguous(), self.cfg, self.iterations, self.generator,
                                    opponents=opponents)
        if rows is not None:
            if self.plan is None:
                self.plan = torch.zeros((int(rows.max()) + 1, h, s.control_dim), dtype=x.dtype, device=x.device)
            elif int(rows.max()) >= self.plan.shape[0]:
                pad = self.plan.new_zeros((int(rows.max()) + 1 - self.plan.shape[0], h, s.control_dim))
                self.plan = torch.cat([self.plan, pad])
            self.plan[rows] = best_u
        low = cost < self.threshold
        self.last_intervened, self.last_value = low, cost
        return torch.where(low.unsqueeze(-1), s.clamp_control(x, best_u[:, 0]), s.clamp_control(x, u_nominal))
