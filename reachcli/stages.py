"""Stages: ``(config, input paths, output path) -> output path``; each validates, writes atomically.

The CLI is a thin layer over these functions; tests call them directly.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from reachcli import groundtruth as gt
from reachcli import mpc
from reachcli.artifacts import LabelSet, provenance, read_labels, write_groundtruth, write_labels
from reachcli.bootstrap import bootstrap_labels
from reachcli.config import Config
from reachcli.errors import ReachError
from reachcli.progress import bar
from systems import get_system
from systems.base import System


def build_system(config: Config) -> System:
    try:
        return get_system(config.system, config.system_params)
    except ValueError as e:
        raise ReachError(str(e)) from e


def resolve_device(name: str) -> torch.device:
    """``cpu`` or ``cuda[:i]``; asking for CUDA where there is none is a clear error."""
    if name != "cpu" and not name.startswith("cuda"):
        raise ReachError(f"--device {name!r}: expected cpu or cuda")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ReachError(f"--device {name}: CUDA is not available on this machine")
    return torch.device(name)


def system_attrs(system: System) -> dict:
    d = system.describe()
    return {
        "system_name": system.name,
        "system_params": d["params"],
        "state_names": list(system.state_names),
        "control_names": list(system.control_names),
        "horizon": float(system.horizon),
        "mode": system.mode,
    }


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``'i/n'`` -> (i, n); ``None`` -> None. Bad forms are one-line errors naming --shard."""
    if text is None or text == "":
        return None
    try:
        i, n = (int(p) for p in text.split("/"))
    except ValueError:
        raise ReachError(f"--shard {text!r}: expected i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise ReachError(f"--shard {text}: the index must be in 0..n-1 (got {i} of {n})")
    return i, n


def gen_mpc(config: Config, out: str | Path, shard: tuple[int, int] | None = None,
            value_fn=None, t_switch: float | None = None, parents: list | None = None) -> Path:
    """Alg. 1: MPC labels ``(t, x, V)`` with their optimal trajectories; shard i of n if asked."""
    system = build_system(config)
    device = resolve_device(config.device)
    cfg = config.mpc
    mpc.validate(cfg)
    mpc.noise_std(system, cfg)
    batches = mpc.shard_batches(cfg, shard) if shard else range(mpc.num_batches(cfg))
    total = sum(min(cfg.batch_size, cfg.num_states - b * cfg.batch_size) for b in batches)
    done = [0]
    start = time.perf_counter()
    with bar("gen-mpc", total) as pb:
        def on_progress(n: int) -> None:
            done[0] += n
            rate = done[0] / max(time.perf_counter() - start, 1e-9)
            pb.update(done[0], states_per_s=f"{rate:,.0f}")

        res = mpc.generate(system, cfg, config.seed, device, batches, value_fn, t_switch,
                           on_progress=on_progress)
    attrs = {
        **provenance(config, "gen-mpc", parents),
        **system_attrs(system),
        "dt": cfg.dt,
        "mpc": {**config.to_dict()["mpc"], "noise_std": mpc.noise_std(system, cfg)},
        "num_states": int(len(res["t"])),
        "shard": f"{shard[0]}/{shard[1]}" if shard else "",
        "batches": [batches.start, batches.stop],
        "seconds": float(res["seconds"]),
        "device": str(device),
    }
    labels = LabelSet(t=res["t"], x=res["x"], v=res["v"], attrs=attrs, traj_x=res["traj_x"],
                      traj_u=res["traj_u"], traj_t0=res["traj_t0"])
    return write_labels(out, labels)


def bootstrap(config: Config, inp: str | Path, out: str | Path) -> Path:
    """Remark 2: labels along each optimal trajectory of a gen-mpc label set."""
    system = build_system(config)
    src = read_labels(inp, system)
    if not src.has_trajectories or src.traj_t0 is None:
        raise ReachError(f"{inp}: the label set carries no trajectories to bootstrap (make it with gen-mpc)")
    dt = float(src.attrs.get("dt"))
    cfg = config.bootstrap
    t, x, v = bootstrap_labels(system, src.traj_x, src.traj_t0, dt, cfg.keep_initial, cfg.box_margin)
    attrs = {
        **provenance(config, "bootstrap", [inp]),
        **system_attrs(system),
        "dt": dt,
        "mpc": src.attrs.get("mpc"),
        "num_states": int(src.attrs.get("num_states", len(src))),
        "bootstrap": config.to_dict()["bootstrap"],
        "parent_config_digest": src.attrs.get("config_digest"),
        "shard": "",
    }
    return write_labels(out, LabelSet(t=t, x=x, v=v, attrs=attrs))


def ground_truth(config: Config, out: str | Path) -> Path:
    """Grid HJB-VI solution for a system of up to 4 dimensions."""
    system = build_system(config)
    device = resolve_device(config.device)
    cfg = config.ground_truth
    if cfg.dtype not in ("float32", "float64"):
        raise ReachError("config key 'ground_truth.dtype' must be float32 or float64")
    dtype = getattr(torch, cfg.dtype)
    grid = gt.make_grid(system, cfg, device, dtype)
    with bar("ground-truth", float(system.horizon)) as pb:
        def on_step(s: float, steps: int) -> None:
            if steps % 10 == 0:
                pb.update(round(s, 4), steps=steps, time_to_go=f"{s:.3f}s")

        times, values, stats = gt.solve(system, grid, cfg, on_step)
    attrs = {
        **provenance(config, "ground-truth"),
        **system_attrs(system),
        "ground_truth": config.to_dict()["ground_truth"],
        "solver": stats,
        "device": str(device),
    }
    axes = [a.cpu().numpy().astype(np.float64) for a in grid.axes]
    if cfg.store == "box":
        axes, values = gt.crop_to_box(system, axes, values)
    elif cfg.store != "full":
        raise ReachError("config key 'ground_truth.store' must be box or full")
    return write_groundtruth(out, axes, times, values, attrs)
