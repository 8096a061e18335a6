"""One training loop (:func:`loop`) for the three phases of Alg. 2 (pretrain, curriculum with refinement,
finetune; :func:`run_phase`) and for the neural CBF baseline (:func:`reachcli.method.cbf.train_cbf`).

The loop and the steps take tensors, config values and a :class:`reachcli.method.context.RunContext`: signals,
progress, torchrun and the checkpoint cadence come through it from the stage layer. A phase runs steps
``state.step .. end``; each step draws PDE points uniform in X x [t, T] (the window's start t follows the
curriculum) and labels inside the window, computes the losses, updates
lambda by the gradient-norm rule and takes an Adam step. Everything that the next step depends on
(weights, optimiser, lambda, RNG, window, current labels) lives in :class:`TrainState` and in the
checkpoint, so a phase stopped anywhere and resumed gives the same weights.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from reachcli.config import Config
from reachcli.errors import ReachError
from reachcli.method import losses
from reachcli.method.context import ONE, RunContext
from reachcli.method.model import ValueNetwork, micro_batches
from systems.base import System

if TYPE_CHECKING:
    from reachcli.method.labels import LabelSet


@dataclass
class TrainState:
    """What a step needs besides the config; saved whole in every checkpoint."""

    phase: str
    step: int = 0  # steps done in this phase
    lam: float = 1.0
    refinements: int = 0  # refinements done (or, with pending_refine, handed to a refine job)
    pending_refine: bool = False  # the segment stopped where a refinement is due; its labels come next
    labels_path: str = ""  # the label set in use
    history: list = field(default_factory=list)  # (phase, steps) of the phases before this one
    seconds: float = 0.0  # wall time spent in this phase's steps, over all resumes
    parents: list = field(default_factory=list)  # the artifacts this phase started from


class Labels:
    """A label set on the training device, sorted by time so a window is a suffix."""

    def __init__(self, labels: LabelSet, device) -> None:
        order = np.argsort(labels.t, kind="stable")
        self.t = torch.as_tensor(labels.t[order], device=device)
        self.x = torch.as_tensor(labels.x[order], device=device)
        self.v = torch.as_tensor(labels.v[order], device=device)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def window_start(self, t_lo: float) -> int:
        """Index of the first label with t >= t_lo."""
        return int(torch.searchsorted(self.t, torch.tensor(t_lo - 1e-7, device=self.t.device, dtype=self.t.dtype)))

    def sample(self, n: int, t_lo: float, g: torch.Generator):
        """n labels drawn with replacement from those with t >= t_lo (None when there are none)."""
        start = self.window_start(t_lo)
        count = len(self) - start
        if count <= 0:
            return None
        idx = start + torch.randint(0, count, (n,), generator=g, device=self.t.device)
        return self.t[idx], self.x[idx], self.v[idx]


class MixedLabels:
    """A label set plus a pool of hard labels: each draw takes ``fraction`` of its n from the pool."""

    def __init__(self, labels: Labels, pool: Labels, fraction: float) -> None:
        self.labels, self.pool, self.fraction = labels, pool, fraction

    def __len__(self) -> int:
        return len(self.labels)

    def sample(self, n: int, t_lo: float, g: torch.Generator):
        """Like :meth:`Labels.sample`, the pool's share mixed in at random places (all from the set if the
        pool has none in the window)."""
        n_pool = int(round(n * self.fraction)) if len(self.pool) else 0
        hard = self.pool.sample(n_pool, t_lo, g) if n_pool else None
        if hard is None:
            return self.labels.sample(n, t_lo, g)
        rest = self.labels.sample(n - n_pool, t_lo, g) if n > n_pool else None
        parts = [hard] if rest is None else [rest, hard]
        t, x, v = (torch.cat([p[i] for p in parts]) for i in range(3))
        perm = torch.randperm(len(t), generator=g, device=t.device)  # < n when the set has no label in the window
        return t[perm], x[perm], v[perm]


# ---- the window and the refinement schedule (integer steps: no float drift) ----------------------
def window_start(config: Config, phase: str, step: int, big_t: float) -> float:
    """The window's start t after ``step`` steps of a phase: T for pretrain, the curriculum's, 0 after."""
    if phase == "pretrain":
        return big_t
    if phase == "finetune" or not config.curriculum.time_curriculum:
        return 0.0
    n_c = config.curriculum.steps
    return big_t * max(n_c - step, 0) / n_c


def step_below(config: Config, t: float, big_t: float) -> int:
    """The first curriculum step after which the window start is below t: floor(N_c (T - t) / T) + 1."""
    n_c = config.curriculum.steps
    return min(int(math.floor(n_c * (big_t - t) / big_t + 1e-9)) + 1, n_c)


def refine_steps(config: Config, big_t: float) -> list[int]:
    """Steps after which the labels are refined: the window passes T - H_R, T - 2 H_R, ... (> 0)."""
    cc = config.curriculum
    if not (cc.refine and cc.use_data and cc.time_curriculum) or cc.refine_every <= 0:
        return []
    out, k = [], 1
    while big_t - k * cc.refine_every > 1e-9:
        out.append(step_below(config, big_t - k * cc.refine_every, big_t))
        k += 1
    return sorted(set(out))


# ---- one phase --------------------------------------------------------------------------------
def sample_pde(system: System, n: int, t_lo: float, margin: float, g: torch.Generator, device):
    """Collocation points: x uniform in the box, t uniform in [T - (1 + margin)(T - t_lo), T]."""
    big_t = float(system.horizon)
    x = system.sample_states(n, g, device=device)
    width = (1.0 + margin) * (big_t - t_lo)
    t = big_t - torch.rand(n, generator=g, device=device) * width
    return t, x


def make_optimizer(model: ValueNetwork, lr: float) -> torch.optim.Optimizer:
    return torch.optim.Adam(model.parameters(), lr=lr)


@dataclass
class StepResult:
    loss: float
    pde: float
    data: float
    lam: float
    fp: float = 0.0
    stop: int = 0  # under torchrun: a signal held by some rank before this step's all-reduce (its number)


def _pieces(arrays: tuple[torch.Tensor, ...], k: int, ctx: RunContext) -> list[tuple[float, tuple[torch.Tensor, ...]]]:
    """This rank's micro-batches of a global batch, each with its share of the whole (weights sum to 1 over
    all ranks, so the summed gradients are those of the global mean loss)."""
    n = int(arrays[0].shape[0])
    return [(float(sl.stop - sl.start) / n, tuple(a[sl] for a in arrays))
            for sl in ctx.share(n, k) if sl.stop > sl.start]


def train_step(model: ValueNetwork, opt: torch.optim.Optimizer, config: Config, state: TrainState,
               labels: Labels | None, t_lo: float, g: torch.Generator, ctx: RunContext = ONE) -> StepResult:
    """One step of Alg. 2 (pretrain: data only; curriculum/finetune: PDE + lambda data, lambda updated).

    The global batch is drawn whole on every rank; each rank computes the gradients of its slices, and
    one all-reduce (``ctx.all_reduce``) sums the PDE and data gradients (separately: lambda's rule needs both)
    and the losses.
    """
    system = model.system
    tc = config.train
    device = model.x_mid.device
    params = [p for p in model.parameters() if p.requires_grad]
    phase = state.phase
    use_pde = phase != "pretrain"
    use_data = labels is not None and (phase != "curriculum" or config.curriculum.use_data)
    batch = labels.sample(tc.data_points, -math.inf if phase == "pretrain" else t_lo, g) if use_data else None
    if batch is None and not use_pde:
        raise ReachError("pretrain: the label set is empty")
    n_pde = config.finetune.pde_points if phase == "finetune" and config.finetune.pde_points > 0 else tc.pde_points
    pde_pts = sample_pde(system, n_pde, t_lo, tc.time_margin, g, device) if use_pde else None
    k_pde, k_data = (micro_batches(tc.micro_batches, n, config.model.width, device, ctx.world)
                     for n in (n_pde, 0 if batch is None else batch[0].shape[0]))
    g_pde = [torch.zeros_like(p) for p in params]
    g_data = [torch.zeros_like(p) for p in params]
    totals = torch.zeros(4, dtype=torch.float64, device=device)  # pde, data, fp, a held signal
    for w, (t_p, x_p) in _pieces(pde_pts, k_pde, ctx) if pde_pts is not None else []:
        v, dvdt, dvdx = model.value_and_grads(t_p, x_p)
        lp = losses.pde_loss(losses.pde_residual(system, x_p, v, dvdt, dvdx)) * w
        for acc, gr in zip(g_pde, torch.autograd.grad(lp, params, allow_unused=True), strict=True):
            if gr is not None:
                acc.add_(gr)
        totals[0] += lp.detach()
    for w, (t_d, x_d, y_d) in _pieces(batch, k_data, ctx) if batch is not None else []:
        v_d = model(t_d, x_d)
        if phase == "finetune":
            ld = losses.finetune_loss(system, v_d, y_d, config.finetune.lambda_fp, tc.loss) * w
            totals[2] += system.false_positive(v_d, y_d).double().mean() * w
        else:
            ld = losses.data_loss(v_d, y_d, tc.loss) * w
        for acc, gr in zip(g_data, torch.autograd.grad(ld, params, allow_unused=True), strict=True):
            if gr is not None:
                acc.add_(gr)
        totals[1] += ld.detach()
    if ctx.world > 1:
        totals[3] = float(ctx.held() or 0)
        *reduced, totals = ctx.all_reduce([*g_pde, *g_data, totals])
        g_pde, g_data = reduced[:len(params)], reduced[len(params):]
    pde, data, fp, stop = (float(v) for v in totals.cpu())
    rule = config.finetune if phase == "finetune" else config.curriculum  # each phase's lambda keys
    if use_pde and batch is not None and state.step % rule.lambda_every == 0 and data > 1e-8:
        mean_pde = float(torch.cat([a.abs().reshape(-1) for a in g_pde]).mean())
        mean_data = float(torch.cat([a.abs().reshape(-1) for a in g_data]).mean())
        state.lam = losses.update_lambda(state.lam, mean_pde, mean_data, rule.importance, rule.lambda_cap,
                                         rule.lambda_ema)
    lam = state.lam if (use_pde and batch is not None) else 1.0
    for p, a, b in zip(params, g_pde, g_data, strict=True):
        p.grad = a + lam * b if use_pde else b
    opt.step()
    opt.zero_grad(set_to_none=True)
    return StepResult(loss=pde + lam * data, pde=pde, data=data, lam=state.lam, fp=fp, stop=int(stop))


@dataclass
class Step:
    """What one step of a loop tells the loop: ``report(rate)`` (None: nothing to show this step) gives the
    progress bar's numbers, ``keep`` asks for a checkpoint whatever the cadence, ``held`` is a signal some rank
    held before the step's all-reduce (0: none)."""

    report: Callable[[float], dict] | None = None
    keep: bool = False
    held: int = 0


def loop(step: Callable[[TrainState], Step], state: TrainState, end: int, ctx: RunContext, name: str,
         model, opt, sched, gen) -> TrainState:
    """The one training loop: ``step(state)`` (which advances ``state.step`` by one) until ``state.step`` is
    ``end``; the wall time in ``state.seconds``, the bar, and ``ctx.save(model, opt, sched, state, gen)`` on the
    context's cadence, where a step asks, at the end and before a stop (a signal ``ctx.stop`` returns, which
    then raises ``ctx.interrupt``). A loop with nothing left to do saves its input's state."""
    start, first, base_seconds = time.perf_counter(), state.step, state.seconds
    with ctx.bar(name, end) as pb, ctx.guard():
        while state.step < end:
            out = step(state)
            state.seconds = base_seconds + time.perf_counter() - start
            if out.report is not None:
                rate = (state.step - first) / max(time.perf_counter() - start, 1e-9)
                pb.update(state.step, **out.report(rate))
            sig = ctx.stop(out.held)
            if ctx.save is not None and (ctx.due(state.step) or out.keep or state.step == end or sig):
                ctx.save(model, opt, sched, state, gen)
            if sig:
                raise ctx.interrupt(sig, f"at {name} step {state.step} of {end}")
    if first >= end and ctx.save is not None:  # nothing to do (zero steps): the output is the input's state
        ctx.save(model, opt, sched, state, gen)
    return state


def run_phase(
    config: Config,
    system: System,
    model: ValueNetwork,
    opt: torch.optim.Optimizer,
    sched,
    state: TrainState,
    gen: torch.Generator,
    labels: Labels | None,
    end_step: int,
    partial: Path | str,
    metrics: Callable[..., None] | None = None,
    refine_hook: Callable[[float, TrainState], Labels] | None = None,
    relabel_hook: Callable[[TrainState], Labels] | None = None,
    ctx: RunContext = ONE,
) -> tuple[TrainState, Labels | None]:
    """Steps ``state.step .. end_step`` of one phase through :func:`loop`, with metrics, refinement and NaN guards.

    At a refinement step the hook makes new labels; at ``end_step`` itself it is not called: the
    segment stops with ``pending_refine`` set, for a separate ``refine`` job (cluster pipelines).
    ``metrics(**record)`` gets a record every ``train.log_every`` steps (on the main rank); ``partial`` names the
    last good checkpoint in an error.
    """
    tc = config.train
    big_t = float(system.horizon)
    due = set(refine_steps(config, big_t)) if state.phase == "curriculum" else set()
    current = [labels]

    def step(st: TrainState) -> Step:
        t_lo = window_start(config, st.phase, st.step, big_t)
        res = train_step(model, opt, config, st, current[0], t_lo, gen, ctx)
        if not all(math.isfinite(v) for v in (res.loss, res.pde, res.data, res.lam)):
            raise ReachError(f"{st.phase}: the loss became non-finite at step {st.step + 1} "
                             f"(loss {res.loss}, lambda {res.lam}); the last good checkpoint is {partial}")
        if sched is not None:
            sched.step()
        st.step += 1
        t_now = window_start(config, st.phase, st.step, big_t)
        refined = st.step in due
        if refined:
            if st.step < end_step:
                if refine_hook is not None:
                    current[0] = refine_hook(t_now, st)
            else:
                st.pending_refine = True
                st.refinements += 1
        if relabel_hook is not None and st.step % config.finetune.relabel_every == 0 and st.step < end_step:
            current[0] = relabel_hook(st)

        def report(rate: float) -> dict:
            extra = {}
            if model.x_mid.device.type == "cuda":
                extra["gpu_mib"] = torch.cuda.max_memory_allocated(model.x_mid.device) / 2**20
            if metrics is not None:
                metrics(phase=st.phase, step=st.step, loss=res.loss, pde=res.pde, data=res.data, lam=res.lam,
                        fp=res.fp, window=t_now, lr=opt.param_groups[0]["lr"], steps_per_s=rate,
                        refinements=st.refinements, **extra)
            return {"loss": f"{res.loss:.4g}", "pde": f"{res.pde:.3g}", "data": f"{res.data:.3g}",
                    "lam": f"{res.lam:.3g}", "t": f"{t_now:.3f}", "steps_s": f"{rate:.1f}"}

        show = ctx.is_main and (st.step % tc.log_every == 0 or st.step == end_step or refined)
        return Step(report=report if show else None, keep=refined, held=res.stop)

    ctx.broadcast(model)
    loop(step, state, end_step, ctx, state.phase, model, opt, sched, gen)
    return state, current[0]
