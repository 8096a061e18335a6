"""Stages that judge a learned value function: verification, plots and a case's summary."""

from __future__ import annotations

import math
import time
from pathlib import Path

from reachcli import rng, slices
from reachcli.config import Config, check_feasible
from reachcli.errors import ArgumentError, ReachError
from reachcli.method import verify as ver
from reachcli.method.certificate import certificate
from reachcli.method.valuefn import ValueFunction
from reachcli.run import distributed, files
from reachcli.run.artifacts import read_json, read_labels, runtime, write_json
from reachcli.run.case import CaseSpec
from reachcli.run.checkpoint import metrics_path
from reachcli.run.graph import TRAINING, output
from reachcli.run.load import load_value_function
from reachcli.run.stages.common import build_system, resolve_device, run_context
from systems.base import System


def same_system(path, vf: ValueFunction, system: System, what: str) -> None:
    if vf.system.name != system.name or list(vf.system.state_names) != list(system.state_names):
        raise ReachError(f"{path}: {what} of {vf.system.name!r}, not of the config's {system.name!r}")


@files.exclusive
def verify(config: Config, model_path: str | Path, out: str | Path, method: str | None = None,
           ground_truth_path: str | Path | None = None, log=print) -> dict:
    """The verified set of a learned V, its recovered volume, the conformal curve (and metrics against a truth)."""
    system, device = build_system(config), distributed.setup(resolve_device(config.device))
    vc = config.verify
    method = method or vc.method
    if method not in ("scenario", "conformal"):
        raise ArgumentError("method", f"{method!r}: expected scenario or conformal")
    check_feasible(vc, method)
    files.prepare(out)
    vf = load_value_function(model_path, device=device)
    same_system(model_path, vf, system, "a value function")
    truth = load_value_function(ground_truth_path) if ground_truth_path is not None else None
    if truth is not None:
        same_system(ground_truth_path, truth, system, "a ground truth")
    g = ver.Streams(rng.stream_seed(config.seed, 3000), device)  # a stream per chunk: any number of ranks
    log = log if distributed.is_main() else (lambda message: None)
    ctx = run_context()  # the ranks of torchrun share the rollouts and the volume chunks
    start = time.perf_counter()
    res = (ver.scenario if method == "scenario" else ver.conformal)(system, vf, vc, g, device, log, ctx)
    verified = res.pop("verified")
    cb = vc.candidate_batch
    vols = ver.volumes(system, vf, verified, vc.volume_samples, g, device, chunk=cb, ctx=ctx)
    report = {
        "verified_set": verified.kind,  # level | whole_box | empty
        "delta": verified.delta,  # a number for "level", else null
        "learned_volume": vols["learned_volume"],
        "recovered_volume": vols["recovered_volume"],
        "epsilon": vc.epsilon,
        "beta": vc.beta,
        "method": method,
        # a game's guarantee holds against these opponents of every rollout, not against every disturbance
        **({"opponents": ver.opponents(system, vc)} if system.disturbance_dim else {}),
        **res,
        "volume_samples": vols["volume_samples"],
        "dt": vc.dt,
        "integrator": vc.integrator,
        "seed": config.seed,
        "model": str(model_path),
        "system": system.name,
        "mode": system.mode,
        "good_set": system.good_set,
        "config_digest": config.digest(),
        "config": config.to_dict(),
        "parents": [str(model_path), *([str(ground_truth_path)] if ground_truth_path is not None else [])],
        **runtime(),
    }
    report["slices"] = {name: {"fixed": fixed, **ver.volumes(system, vf, verified, vc.volume_samples, g, device,
                                                              fixed, key=201 + i, chunk=cb, ctx=ctx)}
                        for i, (name, fixed) in enumerate(vc.slices.items())}
    if truth is not None:
        report["ground_truth"] = {"file": str(ground_truth_path),
                                  **ver.compare(system, vf, truth, verified, vc.volume_samples, g, device, chunk=cb,
                                                ctx=ctx)}
        for i, (name, fixed) in enumerate(vc.slices.items()):
            report["slices"][name]["ground_truth"] = ver.compare(system, vf, truth, verified, vc.volume_samples, g,
                                                                 device, fixed, key=301 + i, chunk=cb, ctx=ctx)
    report["seconds"] = time.perf_counter() - start
    report["ranks"] = distributed.world()
    if distributed.is_main():
        write_json(out, report)
    distributed.barrier()
    return report


def read_report(path: str | Path) -> dict:
    """A verify.json, checked to be one."""
    r = read_json(path)
    if not isinstance(r, dict) or "verified_set" not in r or "method" not in r:
        raise ReachError(f"{path}: not a verify report (no 'verified_set')")
    return r


def plot(config: Config, model_path: str | Path, folder: str | Path, xdim: str | None = None,
         ydim: str | None = None, fixed: dict | None = None, slice_names: list[str] | None = None,
         verify_json: str | Path | None = None, ground_truth_path: str | Path | None = None,
         labels_path: str | Path | None = None, rollouts: int = 0, t: float = 0.0, *,
         case: CaseSpec | None = None) -> list[Path]:
    """The paper's Fig. 3 style: value slices with learned, verified and true contours; training curves.

    Slices are ``slice_names`` of ``verify.slices`` (``["all"]``: each one) with ``fixed`` on top, or
    ``fixed`` alone; rollouts are verify's closed loop at ``verify.dt`` and ``verify.integrator``; each slice
    draws the case's ``plot.background`` and ``plot.obstacles`` (:meth:`CaseSpec.scenery`).
    """
    from reachcli.run import plots

    system, device = build_system(config), resolve_device(config.device)
    xdim, ydim = xdim or system.state_names[0], ydim or system.state_names[1]
    for flag, name in (("x", xdim), ("y", ydim)):
        if name not in system.state_names:
            raise ArgumentError(flag, f"{name!r}: {system.name}'s states are {list(system.state_names)}")
    if xdim == ydim:
        raise ArgumentError("y", f"{ydim!r}: the two axes need two different states")
    if not (math.isfinite(t) and 0.0 <= t <= float(system.horizon)):
        raise ArgumentError("time", f"{t}: the slice's time must be in [0, T = {system.horizon:g}]")
    if rollouts < 0:
        raise ArgumentError("rollouts", f"{rollouts}: must be >= 0")
    fixed = dict(fixed or {})
    slices.resolve(system, fixed, "the fixed states")
    named = config.verify.slices
    chosen = list(named) if slice_names == ["all"] else list(slice_names or [])
    for name in chosen:
        if name not in named:
            raise ArgumentError("slice", f"{name!r}: the config's verify.slices are {list(named)}")
    jobs = [(name, {**named[name], **fixed}) for name in chosen]
    if not jobs:
        if not fixed and named:
            first = next(iter(named))
            jobs = [(first, dict(named[first]))]
        else:
            jobs = [("_".join(f"{k}{v:g}" if not isinstance(v, str) else f"{k}-{v}" for k, v in fixed.items()), fixed)]
    vf = load_value_function(model_path, device=device)
    same_system(model_path, vf, system, "a value function")
    delta = certificate(read_report(verify_json)).delta if verify_json is not None else None  # None unless verified
    truth = load_value_function(ground_truth_path) if ground_truth_path is not None else None
    lab = read_labels(labels_path, system) if labels_path is not None else None
    vc = config.verify
    background, circles = (case or CaseSpec()).scenery(system, xdim, ydim)
    folder = files.prepare(folder, folder=True)
    written = []
    for name, spec in jobs:
        safe = "".join(c if c.isalnum() or c in "-." else "_" for c in name.replace("=", ""))
        tag = "_".join(filter(None, [xdim, ydim, safe]))
        title = f"{system.name}: V at t = {t:g}, slice {name}" if name and len(spec) > 4 else ""
        written.append(plots.plot_slice(system, vf, folder / f"slice_{tag}.png", xdim, ydim, spec, delta, truth, lab,
                                        title=title, t=t, rollouts=rollouts, rollout_dt=vc.dt,
                                        integrator=vc.integrator, background=background, obstacles=circles))
    folder_of = Path(model_path).parent
    segments = sorted(folder_of.glob("curriculum.seg*.metrics.jsonl"),  # a curriculum run as cluster segments
                      key=lambda q: int("".join(ch for ch in q.name.split(".")[1] if ch.isdigit()) or 0))
    logs = [log for phase in TRAINING
            for log in ([*segments] if phase == "curriculum" else []) + [metrics_path(folder_of / output(phase))]]
    written.append(plots.plot_training(logs, folder / "training.png"))
    return written
