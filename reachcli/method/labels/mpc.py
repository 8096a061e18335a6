"""Alg. 1 of the paper: sampling-based MPC labels of the safety value, batched over states and samples.

For a batch of initial states ``x0 [B, n]`` with per-state horizons of ``k`` Euler steps (ending at
T), R iterations each sample N control sequences around the nominal (sample 0 *is* the nominal,
Remark 1, so the value never falls), roll all ``B x N`` of them out together and keep the best
(or a softmax-weighted mean, Remark 3). The label is the cost ``min_h l(x_h)`` of the best concrete
sequence: an under-approximation of V for avoid problems. The only Python loop is over time steps.

With a value function (refinement, spec section 2), the first ``floor(0.4 R)`` iterations optimise
only the effective horizon up to ``t_switch`` with ``V(x, t_switch)`` as terminal cost and continue
the nominal with the learned policy; the remaining iterations score full-horizon trajectory costs.

drone2d and the quadrotor (Euler, no terminal cost) pick their samples with a fused rollout and one
noise draw per call (``_FusedSampler``: each state still gets fresh i.i.d. perturbations at every
iteration); every other case runs the generic iteration. Either way the labels and trajectories come
from the generic rollout of the chosen controls.

Games and reach-avoid. A reach_avoid label is the path cost (:meth:`System.path_cost`). A game's control is
optimised against an opponent: before a value exists (gen-mpc), the worst of ``mpc.disturbance_samples`` = K
random disturbance sequences (:func:`reachcli.method.rollout.sample_disturbances`, drawn once per state and kept for
all R iterations), each control sample scored by its worst cost over the K; once a value exists (refinement),
the learned value's d* = ``optimal_disturbance(x, grad V)`` as a feedback opponent (as MADR does), or, with
``mpc.refine_opponent: sampled`` (a CPU's budget: d* costs a network gradient per sample and step), the K sampled
sequences again, the value then serving as the warm start's terminal cost and policy only. The label
is the chosen control's cost against that opponent and the stored trajectory the path it played against (the
worst of the K). What the labels bound: one-player avoid labels are costs of a feasible control, so lower
bounds of V (reach and reach_avoid: upper bounds); a game's label is the cost of a control against a few (or
one learned) opponents, not the worst one, so it can pass V (by how much is measured in tests/test_games.py).
The fused rollouts are one-player only.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from reachcli.config import MPCConfig
from reachcli.errors import ArgumentError, ReachError
from reachcli.method.context import ONE, RunContext
from reachcli.method.labels import concat_padded
from reachcli.method.rollout import (
    Disturbance,
    PathCost,
    clip_to_box,
    learned_disturbance,
    rollout_trajectory,
    sample_disturbances,
    sequence_disturbance,
    step,
)
from reachcli.rng import batch_generator
from systems.base import System

INF = float("inf")


# ---- building blocks --------------------------------------------------------------------------
def rollout_cost(
    system: System,
    x0: torch.Tensor,
    controls: torch.Tensor,
    steps: torch.Tensor,
    dt: float,
    terminal: Callable[[torch.Tensor], torch.Tensor] | None = None,
    method: str = "euler",
    disturbance: Disturbance | None = None,
) -> torch.Tensor:
    """Cost ``min_{h <= k} l(x_h)`` (the path cost, :class:`reachcli.method.rollout.PathCost`) of time-major control
    sequences ``[H, ..., m]`` from ``x0 [..., n]`` against the opponent ``disturbance(h, x)`` (none by default).

    ``steps [...]`` is each sequence's own horizon k <= H (later controls are ignored). With
    ``terminal``, the cost is also min-ed with ``terminal(x_k)``.
    """
    x = x0
    acc = PathCost(system, x0)
    x_end = x0
    k_min = int(steps.min())
    clamp = system.state_dependent_controls
    for h in range(controls.shape[0]):
        u = controls[h]
        if clamp:
            u = system.clamp_control(x, u)
        x = step(system, x, u, dt, method, None if disturbance is None else disturbance(h, x))
        acc.add(x, None if h < k_min else steps > h)
        if terminal is not None and h + 1 >= k_min:
            x_end = torch.where((steps == h + 1).unsqueeze(-1), x, x_end)
    if terminal is not None:
        return acc.end(terminal(x_end))
    return acc.cost


class NoiseSource:
    """Standard-normal or uniform noise from a fixed number of RNG streams.

    The streams are derived from one generator and each fills its own slice (along the first dimension) of
    a reused buffer, so the noise depends only on the seed, not on the thread count. Torch's CPU samplers
    are single-threaded: with ``torch.get_num_threads() >= 2`` the streams fill their slices on threads of
    their own; at one thread they fill them one after the other on the caller's thread (the same numbers).
    """

    STREAMS = 2
    _pool: ThreadPoolExecutor | None = None

    def __init__(self, generator: torch.Generator) -> None:
        device = generator.device
        seeds = torch.randint(0, 2**62, (self.STREAMS,), generator=generator, device=device).tolist()
        self.gens = []
        for sd in seeds:
            g = torch.Generator(device=device)
            g.manual_seed(int(sd))
            self.gens.append(g)
        self.buf: torch.Tensor | None = None

    def fill(self, shape: tuple[int, ...], kind: str, dtype, device) -> torch.Tensor:
        """The next draw of ``shape`` (a reused buffer: valid until the next call)."""
        if self.buf is None or tuple(self.buf.shape) != tuple(shape) or self.buf.dtype != dtype:
            self.buf = torch.empty(shape, dtype=dtype, device=device)
        parts = self.buf.chunk(self.STREAMS, 0)

        def job(i: int) -> None:
            if kind == "gaussian":
                parts[i].normal_(generator=self.gens[i])
            else:
                parts[i].uniform_(-math.sqrt(3.0), math.sqrt(3.0), generator=self.gens[i])

        if self.buf.device.type == "cpu" and len(parts) > 1 and torch.get_num_threads() > 1:
            if NoiseSource._pool is None:
                NoiseSource._pool = ThreadPoolExecutor(self.STREAMS)
            list(NoiseSource._pool.map(job, range(len(parts))))
        else:
            for i in range(len(parts)):
                job(i)
        return self.buf


def perturb(nominal: torch.Tensor, cfg: MPCConfig, std: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
            noise: NoiseSource) -> torch.Tensor:
    """N perturbed copies ``[H, B, N, m]`` of a time-major ``nominal [H, B, m]``; copy 0 is the nominal.

    Gaussian or uniform (same standard deviation) noise, then clipped to the control box.
    """
    h, b, m = nominal.shape
    u = noise.fill((h, b, cfg.samples, m), cfg.perturbation, nominal.dtype, nominal.device)
    u.mul_(std).add_(nominal.unsqueeze(2))
    u = torch.clamp_(u, lo, hi) if m > 1 else torch.clamp_(u, float(lo), float(hi))
    u[:, :, 0] = nominal
    return u


# ---- fused rollouts of the built-in systems (the MPC's hot loop) -------------------------------
# The generic iteration (perturb, then rollout_cost) keeps states as [B, N, n] and calls the system's
# dynamics and l, which stack and slice along the last dimension: most of its time is those strided
# copies, and the rest is drawing N x H x m normals per state and iteration. For the two case studies
# whose MPC is long (drone2d, the quadrotor; Euler, no terminal cost), the system's own fused rollout
# (System.mpc_fused_costs, beside its dynamics) keeps each state component as its own contiguous [B, N]
# tensor and updates it in place with a few fused ops; the sampler below perturbs one time step at a
# time just before it is integrated (in cache, one component at a time with scalar std and bounds) and
# draws the noise once per optimize call (_FusedSampler: the same law for every state). These only
# pick the best sample: the labels and the stored trajectories are always
# the generic rollout of the chosen controls (solve_batch), so a label is the cost of its stored
# sequence whatever happens here. ``_check_fused`` compares the fused costs with rollout_cost on a few
# sequences at the first iteration of every call and falls back to the generic iteration (with a
# warning) if a system was changed without its fused rollout.
_FUSED = True  # tests and benchmarks switch it off to run the generic iteration
_REUSE = True  # one noise draw per optimize call (see _FusedSampler); False: a fresh draw every iteration
_FUSED_BROKEN: set[type] = set()


def _fused_rollout(system: System, cfg: MPCConfig, terminal) -> Callable | None:
    """The system's fused rollout (``System.mpc_fused_costs``) where it applies: Euler, no terminal cost, and
    the class that defines it also defines the dynamics and l in use (a subclass that changes either
    without its own fused rollout takes the generic iteration)."""
    if not _FUSED or terminal is not None or cfg.integrator != "euler" or type(system) in _FUSED_BROKEN:
        return None
    if system.disturbance_dim or system.mode == "reach_avoid":  # one-player min l only
        return None
    cls = type(system)
    owner = next(c for c in cls.__mro__ if "mpc_fused_costs" in c.__dict__)
    if owner is System or not system.mpc_fused_applies():
        return None
    if cls.dynamics is not owner.dynamics or cls.boundary is not owner.boundary:
        return None
    return cls.mpc_fused_costs


def _check_fused(system: System, x0: torch.Tensor, u: torch.Tensor, steps: torch.Tensor, dt: float,
                 j: torch.Tensor) -> bool:
    """The fused costs of a few sequences against rollout_cost (float32 rounding apart)."""
    b, n = min(4, u.shape[1]), min(8, u.shape[2])
    xs = x0[:b].unsqueeze(1).expand(b, n, x0.shape[-1])
    ref = rollout_cost(system, xs, u[:, :b, :n], steps[:b].unsqueeze(1).expand(b, n), dt)
    ok = bool(((j[:b, :n] - ref).abs() <= 1e-3 + 1e-3 * ref.abs()).all())
    if not ok:
        _FUSED_BROKEN.add(type(system))
        warnings.warn(f"the MPC's fused rollout of {type(system).__name__} disagrees with its dynamics or l: "
                      "using the generic one", RuntimeWarning, stacklevel=3)
    return ok


class _FusedSampler:
    """The samples of every iteration of one :func:`optimize` call on a fused rollout.

    The noise is one draw ``[H, m, P, N]`` (P = max(B, R) rows) per call, not one per iteration: state b
    perturbs its nominal at iteration i with row ``(b + i) mod P``. For each state the R rows of its R
    iterations are distinct (P >= R), so what Alg. 1 draws for one state (N sequences of H x m i.i.d.
    perturbations per iteration, independent of every earlier iteration of that state) is what it gets: the
    same law as fresh draws, so each label has the same distribution. Within an iteration the states use
    distinct rows too. What is shared is a row between two *different* states at two different iterations
    (state b at iteration i and state b + 1 at iteration i - 1), whose optimisations never meet. This
    draws R times fewer normals, most of the MPC's time on a CPU. ``_REUSE = False`` draws P = B fresh
    rows every iteration instead (for m = 1 the old draws, number for number).
    """

    def __init__(self, nom: torch.Tensor, cfg: MPCConfig, std: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                 noise: NoiseSource, iterations: int) -> None:
        h, b, m = nom.shape
        self.cfg, self.noise = cfg, noise
        self.reuse = _REUSE
        self.rows = max(b, iterations) if self.reuse else b
        self.shape = (h, m, self.rows, cfg.samples)
        self.pool = noise.fill(self.shape, cfg.perturbation, nom.dtype, nom.device) if self.reuse else None
        self.u = torch.empty((h, m, b, cfg.samples), dtype=nom.dtype, device=nom.device)
        self.bounds = list(zip(std.tolist(), lo.tolist(), hi.tolist(), strict=True))

    def iteration(self, fused: Callable, system: System, x0: torch.Tensor, steps: torch.Tensor, k_min: int,
                  nom: torch.Tensor, it: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples ``[H, B, N, m]`` (a view of ``[H, m, B, N]``) around ``nom [H, B, m]`` and their costs, each
        time step perturbed just before the fused rollout integrates it."""
        b = nom.shape[1]
        u = self.u
        if self.reuse:
            pool, start = self.pool, it % self.rows
        else:
            pool, start = self.noise.fill(self.shape, self.cfg.perturbation, nom.dtype, nom.device), 0
        nom_t = nom.permute(0, 2, 1).unsqueeze(-1).contiguous()  # [H, m, B, 1]
        bounds = self.bounds
        first = min(b, self.rows - start)  # states 0.. use pool rows start.., the rest rows 0..

        def perturb_step(k: int) -> None:
            # one component at a time with scalar std and bounds: the vectorised kernels (a broadcast tensor
            # std or bound makes add and clamp several times slower); in cache, one step at a time
            for i, (sd, low, high) in enumerate(bounds):
                src, dst, nk = pool[k, i], u[k, i], nom_t[k, i]
                torch.add(nk[:first], src[start:start + first], alpha=sd, out=dst[:first])
                if first < b:
                    torch.add(nk[first:], src[:b - first], alpha=sd, out=dst[first:])
                dst.clamp_(low, high)
            u[k, :, :, 0] = nom_t[k, :, :, 0]  # sample 0 is the nominal (Remark 1)

        j = fused(system, x0, u, steps, k_min, self.cfg.dt, perturb_step)
        return u.permute(0, 2, 3, 1), j


def optimize(
    system: System,
    x0: torch.Tensor,
    steps: torch.Tensor,
    nominal: torch.Tensor,
    cfg: MPCConfig,
    iterations: int,
    generator: torch.Generator,
    terminal: Callable[[torch.Tensor], torch.Tensor] | None = None,
    history: list | None = None,
    opponents: torch.Tensor | None = None,
    disturbance: Disturbance | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """R sampling iterations from ``nominal [B, H, m]``; the best sequence ``[B, H, m]`` and its cost.

    A game's opponent: ``opponents [H, B, K, k]`` (each sample's cost is its worst over the K sequences) or a
    feedback ``disturbance(h, x)`` on states ``[B, N, n]``; neither, no disturbance."""
    b, h, m = nominal.shape
    s = system.sign
    cb = system.control_bounds.to(nominal)
    lo, hi = cb[:, 0], cb[:, 1]
    std = torch.as_tensor(noise_std(system, cfg), dtype=nominal.dtype, device=nominal.device)
    nom = nominal.transpose(0, 1).contiguous()  # time-major [H, B, m]
    best_u = nom
    best_j = torch.full((b,), -s * INF, dtype=nominal.dtype, device=nominal.device)
    xs = x0.unsqueeze(1).expand(b, cfg.samples, x0.shape[-1])
    ks = steps.unsqueeze(1).expand(b, cfg.samples)
    term = None
    if terminal is not None:
        def term(xe: torch.Tensor) -> torch.Tensor:
            return terminal(xe.reshape(-1, xe.shape[-1])).reshape(xe.shape[:-1])
    rows = torch.arange(b, device=nominal.device)
    noise = NoiseSource(generator)
    fused = _fused_rollout(system, cfg, terminal)
    sampler = _FusedSampler(nom, cfg, std, lo, hi, noise, iterations) if fused is not None else None
    k_min = int(steps.min()) if b else 0
    for it in range(iterations):
        u = j = None
        if sampler is not None:
            u, j = sampler.iteration(fused, system, x0, steps, k_min, nom, it)
            if it == 0 and not _check_fused(system, x0, u, steps, cfg.dt, j):
                sampler, u = None, None
        if u is None:
            u = perturb(nom, cfg, std, lo, hi, noise)
            if opponents is None:
                j = rollout_cost(system, xs, u, ks, cfg.dt, term, cfg.integrator, disturbance)
            else:
                j = _worst_cost(system, xs, u, ks, cfg, term, opponents)
        j_top, idx = (s * j).max(1)
        j_top = s * j_top
        if sampler is not None:  # u is a view of [H, m, B, N]: gather along N there
            u_top = sampler.u.gather(3, idx.view(1, 1, b, 1).expand(h, m, b, 1))[..., 0].permute(0, 2, 1)
        else:
            u_top = u[:, rows, idx]
        better = s * j_top > s * best_j
        best_j = torch.where(better, j_top, best_j)
        best_u = torch.where(better[None, :, None], u_top, best_u)
        if cfg.update == "weighted":
            w = torch.softmax(s * (j - j_top.unsqueeze(1)) / cfg.temperature, 1)
            nom = torch.clamp((w[None, :, :, None] * u).sum(2), lo, hi)
        else:
            nom = best_u
        if history is not None:
            history.append(best_j.clone())
    return best_u.transpose(0, 1).contiguous(), best_j


def _worst_cost(system: System, xs: torch.Tensor, u: torch.Tensor, ks: torch.Tensor, cfg: MPCConfig, term,
                opponents: torch.Tensor) -> torch.Tensor:
    """Costs ``[B, N]`` of samples ``u [H, B, N, m]`` from ``xs [B, N, n]``, each the worst over the opponents
    ``[H, B, K, k]`` (min for avoid, max for reach: the disturbance plays against the control)."""
    k = opponents.shape[2]
    x3 = xs.unsqueeze(2).expand(*xs.shape[:2], k, xs.shape[-1])
    seq = opponents.unsqueeze(2)  # [H, B, 1, K, k]
    j = rollout_cost(system, x3, u.unsqueeze(3), ks.unsqueeze(-1).expand(*ks.shape, k), cfg.dt, term,
                     cfg.integrator, sequence_disturbance(system, seq))
    return -system.sign * (-system.sign * j).max(-1).values


def noise_std(system: System, cfg: MPCConfig) -> list[float]:
    std = cfg.noise_std if cfg.noise_std is not None else system.mpc_noise_std()
    if len(std) == 1 and system.control_dim > 1:
        std = std * system.control_dim
    if len(std) != system.control_dim:
        raise ReachError(f"config key 'mpc.noise_std' needs {system.control_dim} values, got {len(std)}")
    return [float(v) for v in std]


def nominal_controls(system: System, cfg: MPCConfig, x0: torch.Tensor, h: int) -> torch.Tensor:
    """The starting nominal ``[B, H, m]``: the config's constant, or the system's default at x0."""
    if cfg.nominal is not None:
        if len(cfg.nominal) != system.control_dim:
            raise ReachError(f"config key 'mpc.nominal' needs {system.control_dim} values")
        u = torch.tensor(cfg.nominal, dtype=x0.dtype, device=x0.device).expand(x0.shape[0], -1)
    else:
        u = system.mpc_nominal_control(x0)
    return system.clamp_control(x0, u).unsqueeze(1).expand(-1, h, -1).contiguous()


# ---- a batch of labels ------------------------------------------------------------------------
@dataclass
class MPCBatch:
    """One batch's result: initial times and states, labels and the best trajectories."""

    t0: torch.Tensor  # [B]
    x0: torch.Tensor  # [B, n]
    v: torch.Tensor  # [B]
    traj_x: torch.Tensor  # [B, H+1, n]
    traj_u: torch.Tensor  # [B, H, m]


def solve_batch(
    system: System,
    x0: torch.Tensor,
    steps: torch.Tensor,
    cfg: MPCConfig,
    generator: torch.Generator,
    value_fn=None,
    t_switch: float | None = None,
    history: list | None = None,
) -> MPCBatch:
    """MPC from ``x0 [B, n]`` at times ``T - steps * dt``; optional learned ``value_fn`` (refinement)."""
    big_t = float(system.horizon)
    dt = cfg.dt
    h_max = int(steps.max())
    t0 = big_t - steps.to(x0.dtype) * dt
    nominal = nominal_controls(system, cfg, x0, h_max)
    iters_full = cfg.iterations
    switch = None
    policy = None
    game = system.disturbance_dim > 0
    opponents = feedback = feedback_1 = None  # the sampled opponents, the learned one on [B, N, n] and on [B, n]
    if game and (value_fn is None or cfg.refine_opponent == "sampled"):
        opponents = sample_disturbances(system, (x0.shape[0], cfg.disturbance_samples), h_max, generator,
                                        x0.device, x0.dtype)
    elif game:
        feedback = learned_disturbance(system, value_fn, t0.unsqueeze(1), dt)
        feedback_1 = learned_disturbance(system, value_fn, t0, dt)
    if value_fn is not None:
        if t_switch is None:
            raise ValueError("a value function needs t_switch, the time where it takes over")
        policy = value_fn.safe_control
        warm = int(math.floor(cfg.warm_start_fraction * cfg.iterations))
        iters_full = cfg.iterations - warm
        switch = torch.ceil((t_switch - t0) / dt - 1e-6).clamp(min=0).long().clamp(max=steps)
        t_end = t0 + switch.to(x0.dtype) * dt
        if warm > 0 and bool((switch > 0).any()):

            def terminal(xe: torch.Tensor) -> torch.Tensor:  # xe: [B x N (x K), n], state-major
                te = t_end.repeat_interleave(xe.shape[0] // t_end.shape[0])
                return value_fn.value(te, clip_to_box(system, xe)).to(xe.dtype)

            h_warm = int(switch.max()) or 1
            nominal, _ = optimize(system, x0, switch, nominal[:, :h_warm], cfg, warm, generator, terminal,
                                  opponents=None if opponents is None else opponents[:h_warm], disturbance=feedback)
            nominal = torch.cat([nominal, nominal_controls(system, cfg, x0, h_max)[:, nominal.shape[1]:]], 1)
        # continue the nominal with the learned policy from the switch step on (against the first sampled opponent
        # where the opponents are sampled)
        if opponents is not None:
            feedback_1 = sequence_disturbance(system, opponents[:, :, 0])
        _, nominal = rollout_trajectory(system, x0, nominal, steps, dt, policy, t0, switch, cfg.integrator,
                                        feedback_1)
        nominal = torch.nan_to_num(nominal, nan=0.0)
    best_u, _ = optimize(system, x0, steps, nominal, cfg, iters_full, generator, history=history,
                         opponents=opponents, disturbance=feedback)
    if opponents is not None:
        traj_x, traj_u = _worst_trajectory(system, x0, best_u, steps, cfg, opponents)
    else:
        traj_x, traj_u = rollout_trajectory(system, x0, best_u, steps, dt, method=cfg.integrator,
                                            disturbance=feedback_1)
    v = masked_path_cost(system, traj_x, steps)
    return MPCBatch(t0=t0, x0=x0, v=v, traj_x=traj_x, traj_u=traj_u)


def masked_path_cost(system: System, traj_x: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """:meth:`System.path_cost` of NaN-padded trajectories ``[B, H + 1, n]``, each up to its own ``steps``."""
    valid = torch.arange(traj_x.shape[1], device=traj_x.device)[None, :] <= steps[:, None]
    x = torch.nan_to_num(traj_x, nan=0.0)
    lx = torch.where(valid, system.boundary(x), INF)
    if system.mode != "reach_avoid":
        return lx.min(1).values
    g = torch.cummax(torch.where(valid, -system.obstacle(x), -INF), 1).values
    return torch.maximum(lx, g).min(1).values


def _worst_trajectory(system: System, x0: torch.Tensor, best_u: torch.Tensor, steps: torch.Tensor,
                      cfg: MPCConfig, opponents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The chosen controls ``[B, H, m]`` played against each of the K opponents ``[H, B, K, k]``: the path
    ``[B, H + 1, n]`` (and controls) against the one that makes its cost worst."""
    b, k = x0.shape[0], opponents.shape[2]
    xk = x0.unsqueeze(1).expand(b, k, x0.shape[-1]).reshape(b * k, -1)
    uk = best_u.unsqueeze(1).expand(b, k, *best_u.shape[1:]).reshape(b * k, *best_u.shape[1:])
    sk = steps.unsqueeze(1).expand(b, k).reshape(-1)
    seq = opponents.reshape(opponents.shape[0], b * k, -1)
    tx, tu = rollout_trajectory(system, xk, uk, sk, cfg.dt, method=cfg.integrator,
                                disturbance=sequence_disturbance(system, seq))
    cost = masked_path_cost(system, tx, sk).reshape(b, k)
    worst = (-system.sign * cost).argmax(1)
    rows = torch.arange(b, device=x0.device) * k + worst
    return tx[rows], tu[rows]


# ---- a whole label set, by batches (the unit of sharding) ------------------------------------
def num_batches(cfg: MPCConfig) -> int:
    return int(math.ceil(cfg.num_states / cfg.batch_size))


def shard_batches(cfg: MPCConfig, shard: tuple[int, int]) -> range:
    """The contiguous batches of shard ``i`` of ``n``."""
    i, n = shard
    nb = num_batches(cfg)
    if n < 1 or not 0 <= i < n:
        raise ArgumentError("shard", f"{i}/{n}: the index must be in 0..n-1")
    if n > nb:
        raise ArgumentError("shard", f"{i}/{n}: only {nb} MPC batches to share (lower n or mpc.batch_size)")
    return range(i * nb // n, (i + 1) * nb // n)


def horizon_steps(system: System, cfg: MPCConfig, batch: int, size: int, g: torch.Generator,
                  horizon: float | None = None) -> torch.Tensor:
    """Per-state horizons in steps: the reference's batch-wise scheme or one per state."""
    t_gen = horizon if horizon is not None else (cfg.horizon if cfg.horizon is not None else system.horizon)
    full = max(1, int(math.ceil(t_gen / cfg.dt - 1e-6)))
    k_max = max(1, int(math.floor((1.0 + cfg.time_margin) * t_gen / cfg.dt + 1e-6)))
    if cfg.horizon_sampling == "per_state":
        return torch.randint(1, k_max + 1, (size,), generator=g, device=g.device)
    if batch == 0:
        return torch.full((size,), full, dtype=torch.long, device=g.device)
    k = int(torch.randint(1, k_max + 1, (1,), generator=g, device=g.device))
    return torch.full((size,), k, dtype=torch.long, device=g.device)


def memory_need(system: System, cfg: MPCConfig, horizon: float | None = None) -> tuple[int, str, str]:
    """The bytes of the largest buffer, the perturbed controls of one chunk ``[H, B, N, m]`` (float32), what it
    is and what lowers it: the stage refuses before allocating when they do not fit in the device's free memory."""
    t_gen = horizon if horizon is not None else (cfg.horizon if cfg.horizon is not None else system.horizon)
    h = max(1, int(math.ceil(t_gen / cfg.dt - 1e-6)))
    need = h * min(cfg.batch_size, cfg.chunk_states, cfg.num_states) * cfg.samples * system.control_dim * 4
    if system.disturbance_dim:  # a game also holds each step's states and costs against the K opponents
        need += (min(cfg.batch_size, cfg.chunk_states, cfg.num_states) * cfg.samples * cfg.disturbance_samples
                 * (system.state_dim + 1) * 4)
    return (need, f"the MPC ({h} steps x {min(cfg.batch_size, cfg.chunk_states)} states x {cfg.samples:,} samples "
                  f"x {system.control_dim} controls)", "lower mpc.samples, mpc.chunk_states or mpc.batch_size")


def generate(
    system: System,
    cfg: MPCConfig,
    seed: int,
    device: str | torch.device = "cpu",
    batches: range | None = None,
    value_fn=None,
    t_switch: float | None = None,
    horizon: float | None = None,
    on_progress: Callable[[int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Labels for the given batches (all by default): arrays t, x, v, traj_x, traj_u, traj_t0, and
    ``batch_horizons``, each batch's longest horizon in seconds (ceil(T_b / dt) steps: it can pass T_b)."""
    device = torch.device(device)
    batches = batches if batches is not None else range(num_batches(cfg))
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("t", "x", "v", "traj_x", "traj_u")}
    horizons = []
    start = time.perf_counter()
    for b in batches:
        g = batch_generator(seed, b, device)
        size = min(cfg.batch_size, cfg.num_states - b * cfg.batch_size)
        x0_all = system.sample_states(size, g, device=device)
        steps_all = horizon_steps(system, cfg, b, size, g, horizon)
        horizons.append(int(steps_all.max()) * cfg.dt)
        for c in range(0, size, cfg.chunk_states):
            sl = slice(c, c + cfg.chunk_states)
            res = solve_batch(system, x0_all[sl], steps_all[sl], cfg, g, value_fn, t_switch)
            out["t"].append(res.t0.cpu().numpy())
            out["x"].append(res.x0.cpu().numpy())
            out["v"].append(res.v.cpu().numpy())
            out["traj_x"].append(res.traj_x.cpu().numpy())
            out["traj_u"].append(res.traj_u.cpu().numpy())
            if on_progress is not None:
                on_progress(int(res.t0.shape[0]))
    n, m = system.state_dim, system.control_dim
    empty = {"t": (0,), "x": (0, n), "v": (0,), "traj_x": (0, 1, n), "traj_u": (0, 0, m)}
    result = {k: concat_padded(v) if v else np.zeros(empty[k], np.float32) for k, v in out.items()}
    result["traj_t0"] = result["t"].copy()
    result["batch_horizons"] = np.asarray(horizons, dtype=np.float64)
    result["seconds"] = np.float64(time.perf_counter() - start)
    return result


def generate_shared(system: System, cfg: MPCConfig, seed: int, device, ctx: RunContext = ONE,
                    **kwargs) -> dict[str, np.ndarray]:
    """:func:`generate` with the batches split over the ranks of ``ctx`` (a torchrun job) and gathered in batch
    order: every rank gets the arrays one process makes (each batch has its own stream)."""
    if ctx.world == 1:
        return generate(system, cfg, seed, device, **kwargs)
    mine = generate(system, cfg, seed, device, batches=ctx.mine(num_batches(cfg)), **kwargs)
    parts = ctx.gather(mine)
    out = {key: concat_padded([p[key] for p in parts])
           for key in ("t", "x", "v", "traj_x", "traj_u", "traj_t0", "batch_horizons")}
    out["seconds"] = np.float64(max(float(p["seconds"]) for p in parts))
    return out
