"""The checkpoint format: a ``torch.save`` of plain data (loadable with ``weights_only=True``), written
atomically; what a training phase saves, how it resumes, and the checks before going on from one.

A checkpoint holds the weights, Adam's (and the scheduler's) state, the :class:`TrainState`, the RNG
state, the system and the config, so a phase stopped anywhere and resumed gives the same weights.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import torch

from reachcli.config import Config, ModelConfig
from reachcli.errors import ReachError
from reachcli.method.model import ValueNetwork, build_model
from reachcli.method.train import TrainState
from reachcli.run.artifacts import check_system, runtime
from reachcli.run.files import atomic_buffer
from systems import get_system
from systems.base import System

FORMAT = 1


def partial_path(out: str | Path) -> Path:
    """The resumable checkpoint beside a training stage's output."""
    return Path(str(out) + ".partial")


def metrics_path(out: str | Path) -> Path:
    """The metrics log (JSON lines) beside a training stage's output."""
    out = Path(out)
    return out.with_name(out.stem + ".metrics.jsonl")


def save_checkpoint(path: str | Path, model: ValueNetwork, opt: torch.optim.Optimizer, sched, state: TrainState,
                    gen: torch.Generator, config: Config, system: System, stage_digest: str,
                    extra: dict | None = None) -> Path:
    """Plain data only, written atomically; ``stage_digest`` is the hash of the config sections the stage
    reads (a resumed run must match it). The value network's and the barrier's (:class:`reachcli.method.cbf.
    BarrierNetwork`, whose ``extra`` says ``network: barrier`` and holds its settings) alike."""
    payload = {
        "format": FORMAT,
        "kind": "checkpoint",
        "model": model.state_dict(),
        "model_config": model.config_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict() if sched is not None else None,
        "phase": state.phase,
        "step": state.step,
        "lambda": state.lam,
        "refinements": state.refinements,
        "pending_refine": state.pending_refine,
        "labels_path": state.labels_path,
        "history": state.history,
        "seconds": state.seconds,
        "parents": state.parents,
        "rng": gen.get_state(),
        "rng_device": str(gen.device),
        "system": config.system,
        "system_name": system.name,
        "system_params": system.params(),
        "state_names": list(system.state_names),
        "horizon": float(system.horizon),
        "mode": system.mode,
        "normalization": {"mid": model.x_mid.cpu(), "half": model.x_half.cpu()},
        "config": config.to_dict(),
        "config_digest": config.digest(),
        "stage_digest": stage_digest,
        "seed": config.seed,
        **runtime(),
        **(extra or {}),
    }
    with atomic_buffer(path) as buf:
        torch.save(payload, buf)
    return Path(path)


def load_checkpoint(path: str | Path) -> dict:
    """A checkpoint's plain data; a missing, truncated, foreign or unsafe file is a one-line ReachError."""
    path = Path(path)
    if not path.is_file():
        raise ReachError(f"{path}: no such checkpoint")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - truncated, foreign or unsafe pickle
        why = str(e).splitlines()[0][:120] if str(e) else ""
        raise ReachError(f"{path}: not a readable checkpoint ({type(e).__name__}: {why})") from e
    if not isinstance(ck, dict) or ck.get("kind") != "checkpoint":
        raise ReachError(f"{path}: not a reach checkpoint")
    if ck.get("format") != FORMAT:
        raise ReachError(f"{path}: checkpoint format {ck.get('format')} (this version reads {FORMAT})")
    return ck


def network(ck: dict, device="cpu") -> ValueNetwork:
    """The checkpoint's network in eval mode, its system rebuilt from the recorded name and parameters."""
    if ck.get("network", "value") != "value":
        raise ReachError(f"a {ck['network']} checkpoint (of the neural CBF baseline) is not a value network")
    try:
        system = get_system(ck["system"], ck.get("system_params") or {})
    except ValueError as e:
        raise ReachError(f"checkpoint of system {ck.get('system')!r}: {e}") from None
    model = build_model(system, ck["model_config"], device)
    model.load_state_dict(ck["model"])
    return model.eval()


def restore(ck: dict, model, opt, sched, gen) -> None:
    """Load a checkpoint's weights, optimiser, scheduler and RNG state into live objects (those not None)."""
    model.load_state_dict(ck["model"])
    if opt is not None and ck.get("optimizer") is not None:
        opt.load_state_dict(ck["optimizer"])
    if sched is not None and ck.get("scheduler") is not None:
        sched.load_state_dict(ck["scheduler"])
    if gen is not None:
        gen.set_state(ck["rng"])


def train_state(ck: dict, phase: str | None = None) -> TrainState:
    """The checkpoint's :class:`TrainState` (under another phase name if given)."""
    return TrainState(phase=phase or ck["phase"], step=int(ck["step"]), lam=float(ck["lambda"]),
                      refinements=int(ck.get("refinements", 0)), pending_refine=bool(ck.get("pending_refine")),
                      labels_path=str(ck.get("labels_path", "")), history=list(ck.get("history", [])),
                      seconds=float(ck.get("seconds", 0.0)), parents=list(ck.get("parents", [])))


def check_fits(path, ck: dict, system: System, model_cfg: ModelConfig) -> None:
    """A stage that goes on from a checkpoint: its system and network must be the config's.

    A different omega or output scale loads without a shape error and would silently train another function.
    """
    check_system(path, {"system_name": ck.get("system_name"), "state_names": ck.get("state_names"),
                        "horizon": ck.get("horizon")}, system)
    mine = asdict(model_cfg)
    for key, theirs in (ck.get("model_config") or {}).items():
        if key in mine and mine[key] != theirs:
            raise ReachError(f"{path}: its network has model.{key} = {theirs}, the config's is {mine[key]} "
                             f"(set model.{key} to {theirs} to go on from it)")


def resumable(out: str | Path, phase: str, stage_digest: str) -> dict | None:
    """The partial checkpoint of an interrupted run of this stage with the same config, if there is one."""
    partial = partial_path(out)
    if not partial.exists():
        return None
    ck = load_checkpoint(partial)
    if ck.get("phase") != phase or ck.get("stage_digest") != stage_digest:
        raise ReachError(f"{partial}: an interrupted {ck.get('phase')} run with another config; "
                         "delete it to start over")
    return ck
