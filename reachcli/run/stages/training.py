"""The training stages of Alg. 2 (pretrain, curriculum with its refinements, finetune) and ``refine``.

Each builds the config's network, resumes its own interrupted run (``OUT.partial``) if there is one
for the same config, and hands the steps to the one loop in :mod:`reachcli.method.train`.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

from reachcli import rng
from reachcli.config import Config
from reachcli.errors import ArgumentError, ReachError
from reachcli.method import train
from reachcli.method.labels import policy
from reachcli.method.model import build_model
from reachcli.method.train import TrainState
from reachcli.method.valuefn import NetworkValueFunction
from reachcli.run import checkpoint as ckpt
from reachcli.run import distributed, files, signals
from reachcli.run.artifacts import read_labels, stamped, write_labels
from reachcli.run.graph import stage_digest
from reachcli.run.progress import note
from reachcli.run.stages.common import build_system, resolve_device, run_context


def _setup(config: Config, out: str | Path, phase: str, lr: float):
    """System, device, the config's network, Adam, the phase's generator and its interrupted run (or None)."""
    system, device = build_system(config), distributed.setup(resolve_device(config.device))
    files.prepare(out)
    distributed.on_main(lambda: files.remove_stale(ckpt.partial_path(out)))
    torch.manual_seed(config.seed)
    model = build_model(system, config.model, device)
    opt = train.make_optimizer(model, lr)
    gen = rng.generator(device, rng.stream_seed(config.seed, 1))
    resume = ckpt.resumable(out, phase, stage_digest(config, phase))
    if resume is not None:
        note(f"{phase}: resuming the interrupted run {ckpt.partial_path(out)} at step {resume['step']}")
    return system, device, Path(out), model, opt, gen, resume


def _labels(path, system, device) -> train.Labels:
    return train.Labels(read_labels(path, system), device)


class MetricsLog:
    """JSON lines beside a checkpoint; on resume, lines past the resumed step are dropped."""

    def __init__(self, path: Path, phase: str, resume_step: int) -> None:
        self.path = path
        if not distributed.is_main():  # rank 0 keeps the log of a data-parallel run
            return
        kept = []
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if rec.get("phase") != phase or rec.get("step", 0) <= resume_step:
                    kept.append(line)
        files.write_text(path, "".join(ln + "\n" for ln in kept))

    def write(self, **rec) -> None:
        files.append_line(self.path, json.dumps(rec))


@contextlib.contextmanager
def _metrics(out: Path, phase: str, step: int) -> Iterator[MetricsLog]:
    """The phase's metrics log; a run that fails before it kept any checkpoint leaves no log behind either."""
    log = MetricsLog(ckpt.metrics_path(out), phase, step)
    try:
        yield log
    except BaseException:
        if distributed.is_main() and not ckpt.partial_path(out).exists() and not out.exists():
            log.path.unlink(missing_ok=True)
        raise


def _run(config: Config, system, model, opt, sched, state: TrainState, gen, labels, end: int, out: Path,
         refine_hook: Callable | None = None, relabel_hook: Callable | None = None) -> None:
    """One phase's steps through :func:`reachcli.method.train.run_phase`, with this stage's machinery: the partial
    checkpoint (rank 0's) on ``train.checkpoint_every``, the metrics log, signals, and hooks that a signal
    interrupts at once (saying which checkpoint a rerun resumes from)."""
    partial = ckpt.partial_path(out)
    digest = stage_digest(config, state.phase)
    saved = [state.step]

    def save(model_, opt_, sched_, st: TrainState, gen_) -> None:
        if distributed.is_main():
            ckpt.save_checkpoint(partial, model_, opt_, sched_, st, gen_, config, system, digest)
        saved[0] = st.step

    def interruptible(hook: Callable | None) -> Callable | None:
        """Long work between checkpoints (new labels): a signal stops it at once and says what is kept."""
        if hook is None:
            return None

        def run(*args):
            try:
                with signals.immediate():
                    return hook(*args)
            except signals.Interrupted as e:
                if e.kept is None and partial.exists():
                    e.kept = f"kept {partial} at {state.phase} step {saved[0]}; the same command resumes from it"
                raise

        return run

    ctx = run_context(config.train.checkpoint_every, save,
                      lambda where: f"kept {partial} {where}; the same command resumes from it")
    with _metrics(out, state.phase, state.step) as log:
        train.run_phase(config, system, model, opt, sched, state, gen, labels, end, partial,
                        log.write if distributed.is_main() else None, refine_hook=interruptible(refine_hook),
                        relabel_hook=interruptible(relabel_hook), ctx=ctx)


def _finish(out: Path) -> Path:
    """The finished phase's checkpoint under its name (rank 0 renames; every rank returns once it is there)."""
    distributed.on_main(lambda: ckpt.partial_path(out).replace(out))
    return out


def _write_shared(path: Path, make) -> None:
    """``make()`` on every rank (it may share its work over them), written by rank 0; every rank returns once
    the file is there. Whether it exists already is decided before anyone writes."""
    need = not path.exists()
    distributed.barrier()
    if need:
        labels = make()
        distributed.on_main(lambda: write_labels(path, labels))


@files.exclusive
def pretrain(config: Config, inp: str | Path, out: str | Path) -> Path:
    """Alg. 2 lines 1-4: supervised fit of V_theta to a label set; resumes an interrupted run."""
    system, device, out, model, opt, gen, ck = _setup(config, out, "pretrain", config.train.lr)
    labels = _labels(inp, system, device)
    state = TrainState(phase="pretrain", labels_path=str(inp), parents=[str(inp)])
    if ck is not None:
        ckpt.restore(ck, model, opt, None, gen)
        state = ckpt.train_state(ck)
    _run(config, system, model, opt, None, state, gen, labels, config.pretrain.steps, out)
    return _finish(out)


@files.exclusive
def curriculum(config: Config, inp: str | Path | None, init: str | Path | None, out: str | Path,
               from_time: float | None = None, to_time: float | None = None) -> Path:
    """Alg. 2 lines 5-16, or one segment of it (``from_time`` > ``to_time``), refining labels in process.

    A segment that ends where a refinement is due leaves it to a ``refine`` job: the next segment
    takes that job's labels as ``inp``.
    """
    system, device, out, model, opt, gen, ck = _setup(config, out, "curriculum", config.train.lr)
    big_t = float(system.horizon)
    cc = config.curriculum
    state = TrainState(phase="curriculum", lam=cc.lambda_init)
    if ck is not None:
        ckpt.restore(ck, model, opt, None, gen)
        state = ckpt.train_state(ck)
    elif init is not None:
        ick = ckpt.load_checkpoint(init)
        ckpt.check_fits(init, ick, system, config.model)
        ckpt.restore(ick, model, opt, None, gen)
        if ick["phase"] == "curriculum":
            state = ckpt.train_state(ick)
            if state.step >= cc.steps:
                raise ReachError(f"{init}: its curriculum is already complete (step {state.step} of {cc.steps})")
        elif ick["phase"] == "pretrain":
            state.history = [*ick.get("history", []), ["pretrain", int(ick["step"])]]
            state.labels_path = str(ick.get("labels_path", ""))
        else:
            raise ReachError(f"{init}: a {ick['phase']} checkpoint cannot start a curriculum")
        for g in opt.param_groups:
            g["lr"] = config.train.lr
    for arg, value in (("from_time", from_time), ("to_time", to_time)):
        if value is not None and not (math.isfinite(value) and 0.0 <= value <= big_t):
            raise ArgumentError(arg, f"{value}: a window start must be in [0, T = {big_t:g}]")
    if from_time is not None:
        now = train.window_start(config, "curriculum", state.step, big_t)
        if abs(now - from_time) > big_t / cc.steps + 1e-9:
            raise ArgumentError("from_time", f"{from_time}: the checkpoint's window starts at t = {now:.4f}")
    if state.pending_refine and inp is None:
        raise ArgumentError("input", f"missing: a refinement is due after {init}; give its labels (reach refine)")
    if ck is None:
        state.parents = [str(p) for p in (init, inp) if p is not None]
    if inp is not None:
        state.labels_path = str(inp)
        state.pending_refine = False
    if not state.labels_path and cc.use_data:
        raise ArgumentError("input", "missing: the curriculum needs a label set")
    labels = _labels(state.labels_path, system, device) if cc.use_data else None
    end = cc.steps if to_time is None or to_time <= 0 else train.step_below(config, to_time, big_t)
    if end <= state.step:
        raise ArgumentError("to_time", f"{to_time}: the window is already there (step {state.step})")

    def refine_hook(t_now: float, st: TrainState) -> train.Labels:
        st.refinements += 1
        path = out.with_name(f"{out.stem}.refine-{st.refinements}.h5")
        labels = stamped(policy.refinement_labels(config, system, NetworkValueFunction(model), t_now, st.refinements,
                                                  device, run_context()),  # shared over the ranks
                         config, system, "refine", [str(ckpt.partial_path(out))])
        distributed.on_main(lambda: write_labels(path, labels))
        st.labels_path = str(path)
        return _labels(path, system, device)

    _run(config, system, model, opt, None, state, gen, labels, end, out, refine_hook=refine_hook)
    return _finish(out)


@files.exclusive
def refine(config: Config, init: str | Path, out: str | Path, time_: float | None = None) -> Path:
    """Standalone refinement: a checkpoint and a window start -> new labels (what curriculum does in process)."""
    from reachcli.run.load import load_value_function

    system, device = build_system(config), resolve_device(config.device)
    files.prepare(out)
    ck = ckpt.load_checkpoint(init)
    ckpt.check_fits(init, ck, system, config.model)
    big_t = float(system.horizon)
    if time_ is not None and not (math.isfinite(time_) and 0.0 <= time_ <= big_t):
        raise ArgumentError("time", f"{time_}: the window start must be in [0, T = {big_t:g}]")
    t_now = time_ if time_ is not None else train.window_start(config, ck["phase"], int(ck["step"]), big_t)
    index = int(ck.get("refinements", 0)) + (0 if ck.get("pending_refine") else 1)
    vf = load_value_function(init, device=device)
    labels = policy.refinement_labels(config, system, vf, t_now, index, device, run_context())
    return write_labels(out, stamped(labels, config, system, "refine", [str(init)]))


@files.exclusive
def finetune(config: Config, init: str | Path, out: str | Path) -> Path:
    """Alg. 2 lines 17-18: PDE + lambda x FP-weighted data loss at t = 0, on learned-policy labels."""
    fc = config.finetune
    system, device, out, model, opt, gen, ck = _setup(config, out, "finetune", fc.lr)
    ick = ckpt.load_checkpoint(init)
    ckpt.check_fits(init, ick, system, config.model)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, fc.lr_decay)
    if ck is not None:
        ckpt.restore(ck, model, opt, sched, gen)
        state = ckpt.train_state(ck)
    else:
        ckpt.restore(ick, model, opt, None, gen)
        for g in opt.param_groups:
            g["lr"] = fc.lr
            g["initial_lr"] = fc.lr
        sched = torch.optim.lr_scheduler.ExponentialLR(opt, fc.lr_decay)
        state = TrainState(phase="finetune", lam=float(ick["lambda"]), parents=[str(init)],
                           history=[*ick.get("history", []), [ick["phase"], int(ick["step"])]])

    def relabel(st: TrainState):
        index = st.step // fc.relabel_every
        path = out.with_name(f"{out.stem}.labels-{index}.h5")
        vf = NetworkValueFunction(model)
        _write_shared(path, lambda: stamped(policy.policy_labels(config, system, vf, index, device, run_context()),
                                            config, system, "policy-labels", [str(init)]))
        st.labels_path = str(path)
        labels = _labels(path, system, device)
        if fc.failure_fraction <= 0.0:
            return labels
        pool = out.with_name(f"{out.stem}.failures-{index}.h5")

        def write_pool() -> None:  # the network now is the one that drew these labels (also on a resume)
            if pool.exists():
                return
            previous = out.with_name(f"{out.stem}.failures-{index - 1}.h5") if index else None
            old = read_labels(previous, system) if previous is not None else None
            parents = [str(path)] + ([str(previous)] if previous is not None else [])
            found = policy.failure_pool(system, vf, read_labels(path, system), old)
            write_labels(pool, stamped(found, config, system, "failure-pool", parents))

        distributed.on_main(write_pool)
        return train.MixedLabels(labels, _labels(pool, system, device), fc.failure_fraction)

    labels = relabel(state)
    _run(config, system, model, opt, sched, state, gen, labels, fc.steps, out, relabel_hook=relabel)
    return _finish(out)
