"""Verification (paper Sec. III-C, spec 7): a correction delta so that the super-delta level set is safe.

``scenario`` (the paper's numbers): N = ceil((2/eps)(ln(1/beta) + 1)) states uniform in the verified
set S_delta (the whole box in round 1) are rolled out under the learned safe policy with the true
dynamics; delta rises to the largest V among violators and the round repeats (at most M times).
Unlike the reference, the final delta is re-checked on fresh samples. ``conformal``: the Lin & Bansal
trade-off curve eps(delta) at confidence 1 - beta from one batch of uniform rollouts, and the
smallest delta whose eps meets the requested one. Both bound P(violation | x in S_delta).

The outcome is a :class:`Verified` set: ``level`` (S_delta for a number delta), ``whole_box`` (no
rollout of the box failed) or ``empty`` (no level is safe enough).

A game's state is rolled out against each opponent of :func:`opponents` (the learned value's d*, then
``verify.disturbance_samples`` random disturbance sequences) and violates if any of them breaks it: the
guarantee holds against those opponents, not every disturbance. A reach_avoid rollout violates when its path
cost is > 0 (the target not reached before the obstacle is touched).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from reachcli import slices
from reachcli.config import VerifyConfig, scenario_count
from reachcli.method.context import ONE, RunContext
from reachcli.method.rollout import (
    learned_disturbance,
    rollout_costs,
    sample_disturbances,
    sequence_disturbance,
    steps_to_end,
)
from reachcli.rng import batch_generator, stream_seed
from systems.base import System

SETS = ("level", "whole_box", "empty")


# ---- the Beta quantile, through the binomial tail -------------------------------------------------
def _log_choose(k: int, n: int) -> np.ndarray:
    """log C(n, j) for j = 0..min(k, n)."""
    j = torch.arange(0, min(k, n) + 1, dtype=torch.float64)
    return (math.lgamma(n + 1) - torch.lgamma(j + 1) - torch.lgamma(n - j + 1)).numpy()


def _cdf(logc: np.ndarray, n: int, p: float) -> float:
    j = np.arange(len(logc), dtype=np.float64)
    terms = logc + j * math.log(p) + (n - j) * math.log1p(-p)
    m = terms.max()
    return float(math.exp(m) * np.exp(terms - m).sum())


def binomial_cdf(k: int, n: int, p: float) -> float:
    """P(Binomial(n, p) <= k), summed in log space (stable for n in the millions)."""
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 1.0 if k >= n else 0.0
    return _cdf(_log_choose(k, n), n, p)


def epsilon_bound(k: int, n: int, beta: float) -> float:
    """The eps with P(Binomial(n, eps) <= k) = beta, i.e. 1 - eps = BetaInv(beta; n - k, k + 1).

    With confidence 1 - beta, a set whose n samples showed k violations violates with probability
    at most eps (Lin & Bansal; Clopper-Pearson). k = 0 gives 1 - beta^(1/n); n = 0 gives 1.
    """
    if n <= 0 or k >= n:
        return 1.0
    logc = _log_choose(k, n)
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid > 0.0 and _cdf(logc, n, mid) > beta:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-15:
            break
    return hi


# ---- the verified set -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Verified:
    """What verification certified: ``kind`` in SETS and, for ``level``, the delta of S_delta."""

    kind: str
    delta: float | None = None

    def level(self, system: System) -> float:
        """The level whose (strict) super- or sub-level set is this set: +-inf for the whole box and for none."""
        if self.kind == "level":
            return float(self.delta)
        whole = -system.sign * math.inf  # every finite V is above it (avoid) or below it (reach)
        return whole if self.kind == "whole_box" else -whole

    def contains(self, system: System, v: torch.Tensor) -> torch.Tensor:
        return system.in_set(v, self.level(system))


def _unbounded(system: System, level: float) -> bool:
    """True for the level of the whole box (round 1 of the scenario scheme)."""
    return math.isinf(level) and system.in_set(torch.tensor(0.0), level).item()


# ---- random streams per chunk, and the share of each rank ----------------------------------------
class Streams:
    """One random stream per (purpose, chunk) from one seed: a chunk's draws do not depend on which rank of a
    torchrun job, or which process, makes them, so a sharded verification repeats a single process's."""

    def __init__(self, seed: int, device) -> None:
        self.seed, self.device = int(seed), torch.device(device)

    def chunk(self, key: int, i: int) -> torch.Generator:
        return batch_generator(stream_seed(self.seed, key), i, self.device)


def as_streams(g, device) -> Streams:
    """A :class:`Streams` (a torch generator gives its seed)."""
    return g if isinstance(g, Streams) else Streams(g.initial_seed(), device)


def _gathered(pieces: list[torch.Tensor], device, ctx: RunContext) -> list[torch.Tensor]:
    """Every rank's pieces, in rank (so chunk) order, on every rank."""
    if ctx.world == 1:
        return pieces
    parts = ctx.gather([p.cpu() for p in pieces])
    return [p.to(device) for part in parts for p in part]


# ---- rollouts and sampling ------------------------------------------------------------------------
OPPONENT_KEY = 7000  # the random streams of the sampled opponents: one per (sample, chunk of states)


def opponents(system: System, cfg: VerifyConfig) -> list[str]:
    """The opponents each rollout plays (what the guarantee holds against): ``[]`` without a disturbance, else
    ``learned`` (d* of the learned value) and ``sampled:K`` for K random sequences."""
    if not system.disturbance_dim:
        return []
    return ["learned", *([f"sampled:{cfg.disturbance_samples}"] if cfg.disturbance_samples else [])]


def _game_violations(system: System, vf, x: torch.Tensor, cfg: VerifyConfig, chunk: int, seed: int) -> torch.Tensor:
    """Chunk ``chunk``'s violations against every opponent: the learned d*, then each sampled sequence (a random
    stream per sample and chunk, so the draws do not depend on the ranks)."""
    dt = cfg.dt
    bad = system.is_violation(rollout_costs(system, vf, x, dt, cfg.chunk, cfg.integrator,
                                            lambda xc, _: learned_disturbance(system, vf, 0.0, dt)))
    n_steps = steps_to_end(float(system.horizon), 0.0, dt)
    for k in range(cfg.disturbance_samples):
        g = batch_generator(stream_seed(seed, OPPONENT_KEY + k), chunk, x.device)
        seq = sample_disturbances(system, (x.shape[0],), n_steps, g, x.device, x.dtype)
        bad |= system.is_violation(rollout_costs(system, vf, x, dt, cfg.chunk, cfg.integrator,
                                                 lambda xc, i, seq=seq: sequence_disturbance(system,
                                                                                            seq[:, i:i + xc.shape[0]])))
    return bad


def violations(system: System, vf, x: torch.Tensor, cfg: VerifyConfig, seed: int = 0,
               ctx: RunContext = ONE) -> torch.Tensor:
    """Which states' safe-policy rollouts over [0, T] fail (non-finite rollouts included); a game's, against any
    of its :func:`opponents`. Over the ranks of ``ctx`` each rank rolls out whole chunks of ``verify.chunk`` states
    (the batches one process makes) and they are gathered."""
    def chunk(i: int) -> torch.Tensor:
        xc = x[i * cfg.chunk:(i + 1) * cfg.chunk]
        if system.disturbance_dim:
            return _game_violations(system, vf, xc, cfg, i, seed)
        return system.is_violation(rollout_costs(system, vf, xc, cfg.dt, cfg.chunk, cfg.integrator))

    out = _gathered([chunk(i) for i in ctx.mine(-(-x.shape[0] // cfg.chunk))], x.device, ctx)
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.bool, device=x.device)


def sample_in_set(system: System, vf, level: float, n: int, cfg: VerifyConfig, g, device, key: int = 0,
                  accepted: list | None = None, ctx: RunContext = ONE):
    """``(states, drawn)``: n states uniform in {V in_set level} by rejection, candidate batch i from its own
    stream (None when max_candidates draws do not yield n). Over the ranks of ``ctx`` they draw batches side by side
    and the first n accepted in batch order are kept: the states one process keeps. ``accepted`` (a list) gets
    how many of the ``drawn`` states were inside, before the cut to n: the set's share of the box is that / drawn."""
    streams = as_streams(g, device)
    k, r = ctx.world, ctx.rank
    max_b = -(-cfg.max_candidates // cfg.candidate_batch)
    got: list[torch.Tensor] = []
    count, b = 0, 0
    while count < n and b < max_b:
        wave_end = min(b + k, max_b)  # batches b .. wave_end - 1, one per rank
        mine = []
        if b + r < wave_end:
            x = system.sample_states(cfg.candidate_batch, streams.chunk(key, b + r), device=device, verify=True)
            mine.append(x[system.in_set(vf.value(torch.zeros(x.shape[0], device=device), x), level)])
        for keep in _gathered(mine, device, ctx):
            b += 1
            got.append(keep)
            count += keep.shape[0]
            if count >= n:
                break
    drawn = b * cfg.candidate_batch
    if accepted is not None:
        accepted.append(count)
    if count < n:
        return None, drawn
    return torch.cat(got)[:n], drawn


def violator_values(system: System, v: torch.Tensor) -> dict | None:
    """Where the violators' V lie (the inner end first): the next delta is the first, and how far the
    others trail it says whether a few outliers or a broad band of policy failures set it."""
    if v.numel() == 0:
        return None
    deep = system.depth(v.double())
    q = torch.quantile(deep, torch.tensor([1.0, 0.99, 0.9, 0.5], dtype=torch.float64, device=v.device))
    q = system.depth(q).tolist()
    return {"worst": q[0], "q99": q[1], "q90": q[2], "median": q[3]}


# ---- the conformal curve ---------------------------------------------------------------------------
def candidate_levels(system: System, vf, levels: int, cfg: VerifyConfig, g, device, key: int = 97) -> np.ndarray:
    """The conformal curve's candidate levels (depths, larger is deeper), fixed before the judged samples are drawn:
    0, then the quantiles k / levels (k = 1 .. levels - 1) of the depth of V inside the learned set over
    ``candidate_batch`` uniform states of their own stream, so each candidate keeps a distinct share of the set.
    A union bound over the candidates needs the family fixed in advance: levels read off the judged samples
    (the deepest violator among them, as before) are not."""
    x = uniform_states(system, cfg.candidate_batch, as_streams(g, device), key, cfg.candidate_batch, range(1))
    deep = system.depth(vf.value(torch.zeros(x.shape[0], device=x.device), x).double()).cpu()
    deep = deep[deep > 0]
    if levels <= 1 or deep.numel() == 0:
        return np.zeros(1)
    q = torch.quantile(deep, torch.arange(1, levels, dtype=torch.float64) / levels)
    return np.concatenate([[0.0], q.numpy()])


def conformal_curve(system: System, v: torch.Tensor, bad: torch.Tensor, grid: np.ndarray, beta: float,
                    share: float | None = None) -> list[dict]:
    """eps(delta) from uniform samples of the box (or, with ``share``, of the learned set, which holds that
    share of the box): V at each sample and whether its rollout failed.

    The candidates are the whole box (only from samples of the box), then the depths ``grid`` (fixed before the
    samples were drawn: :func:`candidate_levels`). At each, eps bounds P(violation | x in S_delta) with
    confidence 1 - beta over all candidates at once: n counts the samples inside S_delta, k the violators among
    them, and each candidate gets beta / (len(grid) + 1) (a union bound over the fixed family). Samples uniform
    in the learned set are uniform in each S_delta inside it, so its levels keep their bound.
    """
    deep = system.depth(v.double()).cpu().numpy()
    bad = bad.cpu().numpy()
    b = beta / (len(grid) + 1)
    curve = []
    if share is None:
        curve.append({"set": "whole_box", "delta": None, "in_set": int(deep.size), "violations": int(bad.sum()),
                      "volume": 1.0, "epsilon": epsilon_bound(int(bad.sum()), int(deep.size), b)})
    for lev in grid:
        inside = deep > lev
        n_in, k = int(inside.sum()), int((bad & inside).sum())
        curve.append({"set": "level", "delta": float(system.depth(torch.tensor(float(lev)))), "in_set": n_in,
                      "violations": k, "volume": n_in / deep.size * (1.0 if share is None else share),
                      "epsilon": epsilon_bound(k, n_in, b)})
    return curve


def choose(curve: list[dict], epsilon: float) -> Verified:
    """The largest candidate set (the first on the curve) whose eps meets the requested one."""
    for c in curve:
        if c["epsilon"] <= epsilon and c["in_set"] > 0:
            return Verified(c["set"], c["delta"])
    return Verified("empty")


# ---- the two schemes -------------------------------------------------------------------------------
def scenario(system: System, vf, cfg: VerifyConfig, g: torch.Generator, device, log=print,
             ctx: RunContext = ONE) -> dict:
    """The iterative zero-violation scenario scheme, a re-check of the final delta, and the conformal curve of
    round 1's samples.

    Round 1 samples the whole box (``verify.start: box``, the paper's and the reference's) or the learned
    set S_0 (``learned``). From the box, most learned-unsafe samples fail and only the violators inside S_0
    can set the next delta, so a round in S_0 searches it with all N samples. The guarantee is the same
    either way (it comes from the last round, N fresh samples of the final S_delta with no violation, and
    the fresh re-check), but the delta is not: the thorough first search finds S_0's worse violators
    more often, so the learned start ends at a delta no smaller than the box start's (measured in
    tests/test_verify.py and benchmarks/LOG.md), for a round fewer at times. The box start stays the
    default for that, and because it alone can certify the whole box (no rollout of it fails).
    """
    n = scenario_count(cfg.epsilon, cfg.beta)
    level = 0.0 if cfg.start == "learned" else -system.sign * math.inf
    rounds, curve, empty = [], None, False
    grid = candidate_levels(system, vf, cfg.conformal_levels, cfg, g, device)  # before any judged sample
    for r in range(cfg.rounds):
        t0 = time.perf_counter()
        inside: list[int] = []
        x, drawn = sample_in_set(system, vf, level, n, cfg, g, device, key=100 + r, accepted=inside, ctx=ctx)
        whole = _unbounded(system, level)
        where = "the whole box" if whole else f"delta {level:.4g}"
        if x is None:
            empty = True
            rounds.append({"round": r + 1, "delta": None if whole else level, "drawn": drawn, "samples": 0,
                           "violations": None})
            side = "above" if system.mode == "avoid" else "below"  # the set is V > delta, or V < delta for reach
            log(f"round {r + 1}: fewer than {n:,} states {side} {where} in {drawn:,} draws: the verified set is empty")
            break
        v = vf.value(torch.zeros(n, device=device), x)
        bad = violations(system, vf, x, cfg, stream_seed(as_streams(g, device).seed, 100 + r), ctx)
        nv = int(bad.sum())
        sec = time.perf_counter() - t0
        if r == 0:
            share = None if whole else inside[0] / max(drawn, 1)  # S_0's share of the box: all accepted / drawn
            curve = conformal_curve(system, v, bad, grid, cfg.beta, share)
        w = violator_values(system, v[bad])
        rounds.append({"round": r + 1, "delta": None if whole else level, "samples": n, "drawn": drawn,
                       "violations": nv, "seconds": sec, "rollouts_per_s": n / sec, "violator_values": w})
        log(f"round {r + 1}: {where}: {nv} violations among {n:,} rollouts ({n / sec:,.0f} rollouts/s)"
            + (f"; violators' V: worst {w['worst']:.4g}, 99% {w['q99']:.4g}, median {w['median']:.4g}" if w else ""))
        if nv == 0:
            break
        level = w["worst"]  # the largest V among the violators (the smallest for reach)
    converged = not empty and rounds[-1]["violations"] == 0
    if empty:
        verified = Verified("empty")
    elif _unbounded(system, level):
        verified = Verified("whole_box")
    else:
        verified = Verified("level", level)
    recheck = None
    if cfg.recheck and not empty:
        t0 = time.perf_counter()
        x, drawn = sample_in_set(system, vf, level, n, cfg, g, device, key=99, ctx=ctx)
        if x is None:
            recheck = {"samples": 0, "drawn": drawn, "violations": None}
        else:
            nv = int(violations(system, vf, x, cfg, stream_seed(as_streams(g, device).seed, 99), ctx).sum())
            recheck = {"samples": n, "drawn": drawn, "violations": nv, "seconds": time.perf_counter() - t0,
                       "epsilon_bound": epsilon_bound(nv, n, cfg.beta)}
            log(f"re-check: {nv} violations among {n:,} fresh rollouts of the verified set")
    # The guarantee: with confidence 1 - beta, P(violation | S_delta) <= eps. The fresh re-check
    # samples bound it directly (Clopper-Pearson); without a re-check, the zero-violation round does.
    if empty:
        holds = False
    elif recheck is not None and recheck.get("violations") is not None:
        holds = recheck["epsilon_bound"] <= cfg.epsilon
    else:
        holds = converged
    return {"verified": verified, "rounds": rounds, "scenario_samples": n, "recheck": recheck,
            "converged": converged, "guarantee_holds": bool(holds), "curve": curve,
            "curve_source": "round 1: uniform over the box" if cfg.start == "box" else
            "round 1: uniform over the learned set (volumes scaled by its share of the draws)", "start": cfg.start}


def conformal(system: System, vf, cfg: VerifyConfig, g: torch.Generator, device, log=print,
              ctx: RunContext = ONE) -> dict:
    """eps(delta) from one batch of uniform rollouts; the largest candidate set whose eps <= cfg.epsilon."""
    n = cfg.conformal_samples
    t0 = time.perf_counter()
    grid = candidate_levels(system, vf, cfg.conformal_levels, cfg, g, device)  # before the judged samples
    x = uniform_states(system, n, as_streams(g, device), 98, cfg.candidate_batch, range(-(-n // cfg.candidate_batch)))
    v = vf.value(torch.zeros(n, device=device), x)
    bad = violations(system, vf, x, cfg, stream_seed(as_streams(g, device).seed, 98), ctx)
    sec = time.perf_counter() - t0
    curve = conformal_curve(system, v, bad, grid, cfg.beta)
    verified = choose(curve, cfg.epsilon)
    if verified.kind == "empty":
        log(f"conformal: no level of the curve reaches eps <= {cfg.epsilon:g}; the verified set is empty")
    chosen = next((c for c in curve if (c["set"], c["delta"]) == (verified.kind, verified.delta)), None)
    return {"verified": verified, "curve": curve, "curve_source": "conformal_samples uniform over the box",
            "conformal_samples": n, "violations": int(bad.sum()), "rollouts_per_s": n / sec, "seconds": sec,
            "guarantee_holds": chosen is not None, "epsilon_at_delta": chosen["epsilon"] if chosen else None}


# ---- volumes, and metrics against a ground truth ---------------------------------------------------
def uniform_states(system: System, n: int, streams: Streams, key: int, chunk: int, which: range,
                   fixed: dict | None = None) -> torch.Tensor:
    """Chunks ``which`` of n uniform states of the box of interest, chunk i from stream (key, i) (on a slice with
    ``fixed``)."""
    xs = [system.sample_states(min(chunk, n - i * chunk), streams.chunk(key, i), device=streams.device, verify=True)
          for i in which]
    x = torch.cat(xs) if xs else torch.zeros(0, system.state_dim, device=streams.device)
    return slices.apply(system, x, fixed) if fixed else x


def _chunk_sums(system: System, n: int, streams: Streams, key: int, chunk: int, fixed, fn,
                ctx: RunContext) -> torch.Tensor:
    """``fn(x)`` (a vector of sums) of every chunk of n uniform states, added up in chunk order: each rank
    evaluates its chunks, and the same float64 sums come out whatever the number of ranks."""
    nc = -(-n // chunk)
    mine = [fn(uniform_states(system, n, streams, key, chunk, range(i, i + 1), fixed)).double()
            for i in ctx.mine(nc)]
    parts = _gathered(mine, streams.device, ctx)
    total = torch.zeros_like(parts[0])
    for part in parts:
        total = total + part
    return total


def volumes(system: System, vf, verified: Verified, n: int, g, device, fixed: dict | None = None,
            key: int = 200, chunk: int = 100_000, ctx: RunContext = ONE) -> dict:
    """Learned (V in_set 0) and recovered (in the verified set) volumes: fractions of n uniform states of the
    box of interest (on a slice with ``fixed``), evaluated chunk by chunk (shared over the ranks of ``ctx``)."""
    def counts(x: torch.Tensor) -> torch.Tensor:
        v = vf.value(torch.zeros(x.shape[0], device=x.device), x)
        return torch.stack([system.in_set(v, 0.0).sum(), verified.contains(system, v).sum()])

    learned, recovered = _chunk_sums(system, n, as_streams(g, device), key, chunk, fixed, counts, ctx).tolist()
    return {"learned_volume": learned / n, "recovered_volume": recovered / n, "volume_samples": n}


def compare(system: System, vf, truth, verified: Verified, n: int, g, device, fixed: dict | None = None,
            key: int = 300, chunk: int = 100_000, ctx: RunContext = ONE) -> dict:
    """MSE of V(x, 0) against a ground truth, FP and FN rates of the verified set, the true volume."""
    def sums(x: torch.Tensor) -> torch.Tensor:
        z = torch.zeros(x.shape[0], device=x.device)
        v = vf.value(z, x).double()
        gt = truth.value(z.cpu(), x.cpu()).double().to(v.device)
        ver, true_good = verified.contains(system, v), system.in_set(gt, 0.0)
        return torch.stack([((v - gt) ** 2).sum(), ver.sum(), true_good.sum(), (ver & ~true_good).sum(),
                            (~ver & true_good).sum(), (ver & true_good).sum(), system.in_set(v, 0.0).sum()])

    sq, n_ver, n_true, fp, fn, hit, learned = _chunk_sums(system, n, as_streams(g, device), key, chunk, fixed,
                                                          sums, ctx).tolist()
    good = system.good_set
    return {
        "samples": n,
        "mse": sq / n,
        "true_volume": n_true / n,
        "recovered_volume": n_ver / n,
        "learned_volume": learned / n,
        "fp_rate": (fp / n_ver) if n_ver else 0.0,
        "fp_rate_denominator": "states in the verified set",
        "fp_of_all": fp / n,
        "fn_rate": (fn / n_true) if n_true else 0.0,
        "fn_rate_denominator": f"truly {good} states",
        "recovered_of_true": (hit / n_true) if n_true else 0.0,
    }
