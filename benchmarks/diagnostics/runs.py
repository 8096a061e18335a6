"""A finished pipeline run's folder, its config and its system, for the diagnostic benchmarks.

The folder follows the Makefile's convention: artifacts/<case>/<profile>[-seed<N>].
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from reachcli.config import Config, load_config
from reachcli.method.rollout import rollout_costs
from reachcli.run import stages
from systems.base import System

ROOT = Path(__file__).resolve().parents[2]


def open_run(case: str, folder: str) -> tuple[Path, Config, System]:
    """(run folder, the config that made it, its system) for artifacts/<case>/<folder>."""
    profile, _, seed = folder.partition("-seed")
    cfg = load_config(ROOT / "pipelines" / f"{case}.yaml", profile, [], seed=int(seed) if seed else None)
    return ROOT / "artifacts" / case / folder, cfg, stages.build_system(cfg)


def error_stats(e: torch.Tensor) -> str:
    """'mean, rms, 0.1% quantile' of value errors (the optimistic tail is what the verify's delta cuts)."""
    return (f"mean {float(e.mean()):+.4f}, rms {float(e.pow(2).mean().sqrt()):.4f}, "
            f"0.1% {float(torch.quantile(e, 0.001)):+.3f}")


def deep_state_parser(doc: str, depth: float, seed: int) -> argparse.ArgumentParser:
    """The arguments of the diagnostics that roll out states deep inside a run's learned set."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("case")
    p.add_argument("profile")
    p.add_argument("--checkpoint", default="finetune.pt")
    p.add_argument("--depth", type=float, default=depth, help="keep states with sign * V > depth")
    p.add_argument("--draw", type=int, default=300_000, help="uniform states drawn")
    p.add_argument("--seed", type=int, default=seed)
    return p


def deep_violators(s: System, vf, cfg: Config, draw: int, depth: float, seed: int):
    """Uniform states with sign * V(x, 0) > depth, their V, their verify rollout costs and which violate."""
    x = s.sample_states(draw, torch.Generator().manual_seed(seed), verify=True)
    v = vf.value(torch.zeros(x.shape[0]), x)
    deep = v * s.sign > depth  # avoid: V > 0 is the set; reach: V < 0, sign -1
    x, v = x[deep], v[deep]
    vc = cfg.verify
    cost = rollout_costs(s, vf, x, vc.dt, vc.chunk, vc.integrator)
    return x, v, cost, s.is_violation(cost)
