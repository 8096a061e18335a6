"""Labels that a learned value function guides: refinement (MPC with V as terminal cost and policy,
spec 2), the finetune's costs of the learned safe policy (spec 4), and the pool of its false positives.

Each function returns a :class:`LabelSet` with the attributes of how it was made; the stages add the provenance
and the system's attributes and write them. Work shared over torchrun's ranks goes through the ``ctx`` the stage
gives (:class:`reachcli.method.context.RunContext`; one process by default).
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from reachcli.config import Config
from reachcli.errors import ReachError
from reachcli.method.context import ONE, RunContext
from reachcli.method.labels import LabelSet, mpc
from reachcli.method.labels.bootstrap import bootstrap_labels
from reachcli.method.rollout import learned_disturbance, rollout_trajectory
from reachcli.rng import batch_generator, stream_seed
from systems.base import System


def refinement_labels(config: Config, system: System, vf, t_switch: float, index: int, device,
                      ctx: RunContext = ONE) -> LabelSet:
    """MPC labels over [t_switch - H_R, T] guided by a learned V, bootstrapped (refinement ``index``); the MPC
    batches are split over the ranks of ``ctx`` and gathered. A game's controls are optimised against the
    learned value's d* (:func:`reachcli.method.labels.mpc.solve_batch`)."""
    big_t = float(system.horizon)
    horizon = min((big_t - t_switch) + config.curriculum.refine_every, big_t)
    res = mpc.generate_shared(system, config.mpc, stream_seed(config.seed, 1000 + index), device, ctx, value_fn=vf,
                              t_switch=t_switch, horizon=horizon)
    t, x, v = bootstrap_labels(system, res["traj_x"], res["traj_t0"], config.mpc.dt,
                               config.bootstrap.keep_initial, config.bootstrap.box_margin)
    attrs = {"dt": config.mpc.dt, "mpc": config.to_dict()["mpc"], "num_states": int(len(res["t"])),
             "refinement": int(index), "t_switch": float(t_switch), "mpc_horizon": float(horizon),
             "seconds": float(res["seconds"]), "batch_horizons": res["batch_horizons"].tolist(), "shard": ""}
    return LabelSet(t=t, x=x, v=v, attrs=attrs)


def near_boundary_states(system: System, vf, n: int, t: float, band: float, g: torch.Generator, device,
                         chunk: int = 20_000, max_draws: int = 2_000_000) -> torch.Tensor:
    """``n`` uniform states with |V(t, x)| < band (rejection sampling): where the verified level is decided."""
    found, have, drawn = [], 0, 0
    while have < n:
        if drawn >= max_draws:
            raise ReachError(f"config key 'finetune.boundary_band' ({band:g}): only {have} of {drawn} uniform "
                             f"states have abs(V) below it, {n} wanted; widen the band")
        x = system.sample_states(chunk, g, device=device)
        with torch.no_grad():
            v = vf.value(torch.full((chunk,), t, dtype=x.dtype, device=device), x)
        found.append(x[v.abs() < band])
        have += len(found[-1])
        drawn += chunk
    return torch.cat(found)[:n]


def policy_labels(config: Config, system: System, vf, index: int, device, ctx: RunContext = ONE) -> LabelSet:
    """Finetune labels (spec 4): costs of rolling out the learned safe policy, bootstrapped and thinned.

    The first half of the batches (and the first) start at t = 0 and roll out over exactly [0, T]
    (``finetune.dt`` divides T); the others start at a random multiple of dt up to (1 + margin) T. The batches are
    split over the ranks of ``ctx`` and gathered. A game's policy plays the learned value's d*
    (MADR's opponent): the labels are costs against it, not against the worst disturbance.
    """
    fc = config.finetune
    big_t = float(system.horizon)
    full = int(round(big_t / fc.dt))
    k_max = int(math.floor((1.0 + config.train.time_margin) * big_t / fc.dt + 1e-6))
    nb = int(math.ceil(fc.num_states / fc.batch_size))
    seed = stream_seed(config.seed, 2000 + index)
    ts, xs, vs = [], [], []
    start = time.perf_counter()
    for b in ctx.mine(nb):  # this rank's batches (all of them in one process)
        g = batch_generator(seed, b, device)
        size = min(fc.batch_size, fc.num_states - b * fc.batch_size)
        x0 = system.sample_states(size, g, device=device)
        k = full if b <= int(math.ceil(nb / 2)) else int(torch.randint(1, k_max + 1, (1,), generator=g, device=device))
        steps = torch.full((size,), k, dtype=torch.long, device=device)
        t0 = big_t - steps.to(x0.dtype) * fc.dt
        n_edge = int(round(size * fc.boundary_fraction)) if k == full else 0  # t0 = 0, where verify looks
        if n_edge:
            x0[:n_edge] = near_boundary_states(system, vf, n_edge, 0.0, fc.boundary_band, g, device)
        zeros = torch.zeros(size, k, system.control_dim, device=device)
        opponent = learned_disturbance(system, vf, t0, fc.dt) if system.disturbance_dim else None
        traj_x, _ = rollout_trajectory(system, x0, zeros, steps, fc.dt, vf.safe_control, t0,
                                       torch.zeros_like(steps), config.mpc.integrator, opponent)
        t, x, v = bootstrap_labels(system, traj_x.cpu().numpy(), t0.cpu().numpy(), fc.dt,
                                   config.bootstrap.keep_initial, config.bootstrap.box_margin)
        keep = np.abs(t) < fc.dt / 2
        keep |= torch.rand(len(t), generator=g, device=device).cpu().numpy() < fc.keep_fraction
        ts.append(t[keep])
        xs.append(x[keep])
        vs.append(v[keep])
    seconds = time.perf_counter() - start
    if ctx.world > 1:
        parts = ctx.gather((ts, xs, vs, seconds))
        ts, xs, vs = ([a for p in parts for a in p[i]] for i in range(3))
        seconds = max(p[3] for p in parts)
    attrs = {"dt": fc.dt, "num_states": fc.num_states, "relabel": int(index), "seconds": seconds, "shard": ""}
    return LabelSet(t=np.concatenate(ts), x=np.concatenate(xs), v=np.concatenate(vs), attrs=attrs)


def failure_pool(system: System, vf, new: LabelSet, previous: LabelSet | None) -> LabelSet:
    """The previous pool plus the false positives of ``new`` under ``vf`` (labels bad where the network
    says good): the rare failures that a uniform draw of the labels would rarely show the finetune."""
    v = vf.value(torch.as_tensor(new.t), torch.as_tensor(new.x))
    keep = system.false_positive(v, torch.as_tensor(new.v, device=v.device)).cpu().numpy()
    t, x, val = new.t[keep], new.x[keep], new.v[keep]
    if previous is not None:
        t, x, val = np.concatenate([previous.t, t]), np.concatenate([previous.x, x]), np.concatenate([previous.v, val])
    attrs = {"found": int(keep.sum()), "relabel": int(new.attrs.get("relabel", 0)), "shard": ""}
    return LabelSet(t=t, x=x, v=val, attrs=attrs)
