"""Stages that make data: MPC labels (Alg. 1), their bootstrap (Remark 2), shards' merge, the ground truth."""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from reachcli.config import Config
from reachcli.errors import ArgumentError, ReachError
from reachcli.method import groundtruth as gt
from reachcli.method.labels import LabelSet, mpc
from reachcli.method.labels.bootstrap import bootstrap_labels
from reachcli.run import memory
from reachcli.run.artifacts import (
    merge_labels,
    provenance,
    read_labels,
    system_attrs,
    write_groundtruth,
    write_labels,
)
from reachcli.run.files import exclusive, prepare
from reachcli.run.progress import bar
from reachcli.run.stages.common import build_system, resolve_device


def parse_shard(text: str | None, env: Mapping[str, str] | None = None) -> tuple[int, int] | None:
    """``'i/n'`` -> (i, n); ``None`` or ``''`` -> None, or with ``env`` a SLURM array task's
    (``SLURM_ARRAY_TASK_ID`` of ``SLURM_ARRAY_TASK_COUNT``) where it has one."""
    if text is None and env is not None and "SLURM_ARRAY_TASK_ID" in env and "SLURM_ARRAY_TASK_COUNT" in env:
        text = f"{env['SLURM_ARRAY_TASK_ID']}/{env['SLURM_ARRAY_TASK_COUNT']}"
    if text is None or text == "":
        return None
    try:
        i, n = (int(p) for p in text.split("/"))
    except ValueError:
        raise ArgumentError("shard", f"{text!r}: expected i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise ArgumentError("shard", f"{text}: the index must be in 0..n-1 (got {i} of {n})")
    return i, n


@exclusive
def gen_mpc(config: Config, out: str | Path, shard: tuple[int, int] | None = None) -> Path:
    """Alg. 1: MPC labels ``(t, x, V)`` with their optimal trajectories; shard i of n if asked."""
    system = build_system(config)
    device = resolve_device(config.device)
    cfg = config.mpc
    std = mpc.noise_std(system, cfg)
    prepare(out)
    need, what, hint = mpc.memory_need(system, cfg)
    memory.check(need, device, what, hint)
    batches = mpc.shard_batches(cfg, shard) if shard else range(mpc.num_batches(cfg))
    total = sum(min(cfg.batch_size, cfg.num_states - b * cfg.batch_size) for b in batches)
    done = [0]
    start = time.perf_counter()
    with bar("gen-mpc", total) as pb:
        def on_progress(n: int) -> None:
            done[0] += n
            rate = done[0] / max(time.perf_counter() - start, 1e-9)
            pb.update(done[0], states_per_s=f"{rate:,.0f}")

        res = mpc.generate(system, cfg, config.seed, device, batches, on_progress=on_progress)
    attrs = {
        **provenance(config, "gen-mpc"),
        **system_attrs(system),
        "dt": cfg.dt,
        "mpc": {**config.to_dict()["mpc"], "noise_std": std},
        "num_states": int(len(res["t"])),
        "shard": f"{shard[0]}/{shard[1]}" if shard else "",
        "batches": [batches.start, batches.stop],
        "batch_horizons": res["batch_horizons"].tolist(),
        "seconds": float(res["seconds"]),
        "device": str(device),
    }
    labels = LabelSet(t=res["t"], x=res["x"], v=res["v"], attrs=attrs, traj_x=res["traj_x"],
                      traj_u=res["traj_u"], traj_t0=res["traj_t0"])
    return write_labels(out, labels)


@exclusive
def merge(files: list[str | Path], out: str | Path) -> Path:
    """The shards i/n of one gen-mpc run joined into the label set the unsharded run makes."""
    prepare(out)
    return write_labels(out, merge_labels(files))


@exclusive
def bootstrap(config: Config, inp: str | Path, out: str | Path) -> Path:
    """Remark 2: labels along each optimal trajectory of a gen-mpc label set."""
    system = build_system(config)
    prepare(out)
    src = read_labels(inp, system)
    if not src.has_trajectories or src.traj_t0 is None:
        raise ReachError(f"{inp}: the label set carries no trajectories to bootstrap (make it with gen-mpc)")
    dt = float(src.attrs.get("dt"))
    cfg = config.bootstrap
    start = time.perf_counter()
    t, x, v = bootstrap_labels(system, src.traj_x, src.traj_t0, dt, cfg.keep_initial, cfg.box_margin)
    attrs = {
        **provenance(config, "bootstrap", [inp]),
        **system_attrs(system),
        "dt": dt,
        "mpc": src.attrs.get("mpc"),
        "num_states": int(src.attrs.get("num_states", len(src))),
        "batch_horizons": src.attrs.get("batch_horizons"),
        "bootstrap": config.to_dict()["bootstrap"],
        "parent_config_digest": src.attrs.get("config_digest"),
        "shard": "",
        "seconds": time.perf_counter() - start,
    }
    return write_labels(out, LabelSet(t=t, x=x, v=v, attrs=attrs))


def has_ground_truth(config: Config) -> bool:
    """Whether the config's system has a ground truth here: a grid up to 4 dimensions, or a decomposition."""
    system = build_system(config)
    method = config.ground_truth.method
    if method == "decomposition" or (method == "auto" and system.decomposition() is not None):
        return system.decomposition() is not None
    return system.state_dim <= 4


@exclusive
def ground_truth(config: Config, out: str | Path) -> Path:
    """Grid HJB-VI solution (up to 4 dimensions), or the exact solution by decomposition into 2-D pairs."""
    from reachcli.method import decomposition as dcp

    system = build_system(config)
    device = resolve_device(config.device)
    cfg = config.ground_truth
    dec = system.decomposition()
    method = ("decomposition" if dec is not None else "grid") if cfg.method == "auto" else cfg.method
    if method == "grid" and system.state_dim > 4:
        why = "use ground_truth.method: decomposition" if dec is not None else "it has no decomposition either"
        raise ReachError(f"ground-truth: {system.name} has {system.state_dim} dimensions, the grid solver handles "
                         f"up to 4, and {why}; there is no grid answer for it")
    dtype = getattr(torch, cfg.dtype)
    prepare(out)
    with bar("ground-truth", float(system.horizon)) as pb:
        def on_step(s: float, steps: int) -> None:
            if steps % 10 == 0:
                pb.update(round(s, 4), steps=steps, time_to_go=f"{s:.3f}s")

        if method == "decomposition":
            axes, times, values, stats, dec = dcp.solve_pairs(system, cfg, device, dtype, on_step)
        else:
            grid = gt.make_grid(system, cfg, device, dtype)
            times, values, stats = gt.solve(system, grid, cfg, on_step)
            axes = [a.cpu().numpy().astype(np.float64) for a in grid.axes]
    attrs = {
        **provenance(config, "ground-truth"),
        **system_attrs(system),
        "ground_truth": config.to_dict()["ground_truth"],
        "solver": stats,
        "device": str(device),
        "method": method,
    }
    solved = system
    if method == "decomposition":
        solved = dec["subsystem"]
        attrs.update({"grid_state_names": list(solved.state_names), "pair_system": solved.describe(),
                      "pairs": [list(p) for p in dec["pairs"]], "combine": dec["combine"]})
    attrs["periodic_dims"] = list(solved.angle_dims)
    if cfg.store == "box":
        axes, values = gt.crop_to_box(solved, axes, values)
    return write_groundtruth(out, axes, times, values, attrs)
