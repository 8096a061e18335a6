"""Verification (paper Sec. III-C, spec 7): a correction delta so that the super-delta level set is safe.

``scenario`` (the paper's numbers): N = ceil((2/eps)(ln(1/beta) + 1)) states uniform in the box
with V(x, 0) > delta are rolled out under the learned safe policy with the true dynamics; delta
rises to the largest V among violators and the round repeats (at most M times). Unlike the
reference, the final delta is re-checked on fresh samples and the report says whether the
guarantee holds. ``conformal``: the Lin & Bansal trade-off curve eps(delta) at confidence 1 - beta,
from one set of uniform rollouts, and the delta chosen for a requested eps.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from reachcli import slices
from reachcli.config import VerifyConfig
from reachcli.mpc import clip_to_box, step
from systems.base import System


def scenario_count(epsilon: float, beta: float) -> int:
    """N = ceil((2 / eps) (ln(1 / beta) + 1)): 75,683 for eps = 1e-3, beta = 1e-16."""
    return int(math.ceil((2.0 / epsilon) * (math.log(1.0 / beta) + 1.0)))


# ---- the Beta quantile, through the binomial tail -------------------------------------------------
def binomial_cdf(k: int, n: int, p: float) -> float:
    """P(Binomial(n, p) <= k), summed in log space (stable for n in the millions)."""
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 1.0 if k >= n else 0.0
    j = np.arange(0, min(k, n) + 1, dtype=np.float64)
    logc = math.lgamma(n + 1) - np.array([math.lgamma(a + 1) + math.lgamma(n - a + 1) for a in j])
    terms = logc + j * math.log(p) + (n - j) * math.log1p(-p)
    m = terms.max()
    return float(math.exp(m) * np.exp(terms - m).sum())


def epsilon_bound(k: int, n: int, beta: float) -> float:
    """The eps with P(Binomial(n, eps) <= k) = beta, i.e. 1 - eps = BetaInv(beta; n - k, k + 1).

    With confidence 1 - beta, a set whose n samples showed k violations violates with probability
    at most eps (Lin & Bansal; Clopper-Pearson). k = 0 gives 1 - beta^(1/n).
    """
    if n <= 0:
        return 1.0
    if k >= n:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if binomial_cdf(k, n, mid) > beta:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-15:
            break
    return hi


# ---- rollouts under the learned policy ------------------------------------------------------------
def policy_step(system: System, vf, t: float, x: torch.Tensor, dt: float, method: str = "euler") -> torch.Tensor:
    """One step of the learned safe policy as verify rolls it: the network at the box-clipped state."""
    tt = torch.full((x.shape[0],), t, dtype=x.dtype, device=x.device)
    u = system.clamp_control(x, vf.safe_control(tt, clip_to_box(system, x)).to(x.dtype))
    return step(system, x, u, dt, method)


def rollout_costs(system: System, vf, x0: torch.Tensor, dt: float, chunk: int = 100_000,
                  method: str = "euler") -> torch.Tensor:
    """min_k l(x_k) along the learned safe policy from t = 0 to T (forward Euler, dt); network at the
    box-clipped state, dynamics on the true one."""
    big_t = float(system.horizon)
    steps = int(round(big_t / dt))
    out = []
    for i in range(0, x0.shape[0], chunk):
        x = x0[i:i + chunk]
        cost = system.boundary(x)
        for k in range(steps):
            x = policy_step(system, vf, k * dt, x, dt, method)
            cost = torch.minimum(cost, system.boundary(x))
        out.append(cost)
    return torch.cat(out) if out else torch.zeros(0, device=x0.device)


def is_violation(system: System, cost: torch.Tensor) -> torch.Tensor:
    """Avoid: the rollout failed (min l <= 0). Reach: it never reached the target (min l > 0)."""
    return cost <= 0 if system.mode == "avoid" else cost > 0


def in_set(system: System, v: torch.Tensor, delta: float) -> torch.Tensor:
    """The verified set S_delta: V > delta (avoid) or V < delta (reach)."""
    return v > delta if system.mode == "avoid" else v < delta


def sample_in_set(system: System, vf, delta: float, n: int, cfg: VerifyConfig, g: torch.Generator, device):
    """n states uniform in S_delta by rejection (None when max_candidates draws do not yield n)."""
    got, drawn = [], 0
    count = 0
    while count < n and drawn < cfg.max_candidates:
        x = system.sample_states(cfg.candidate_batch, g, device=device, verify=True)
        drawn += cfg.candidate_batch
        v = vf.value(torch.zeros(x.shape[0], device=device), x)
        keep = x[in_set(system, v, delta)]
        got.append(keep)
        count += keep.shape[0]
    if count < n:
        return None, drawn
    return torch.cat(got)[:n], drawn


def volumes(system: System, vf, delta: float, n: int, g: torch.Generator, device) -> dict:
    """Learned (V > 0) and recovered (V > delta) volumes: fractions of n uniform states of the box."""
    x = system.sample_states(n, g, device=device, verify=True)
    v = vf.value(torch.zeros(n, device=device), x)
    return {"learned_volume": float(in_set(system, v, 0.0).float().mean()),
            "recovered_volume": float(in_set(system, v, delta).float().mean()) if math.isfinite(delta) else 0.0,
            "volume_samples": n}


def violator_values(system: System, v: torch.Tensor) -> dict | None:
    """Where the violators' V lie (the inner end first): the next delta is the first, and how far the
    others trail it says whether a few outliers or a broad band of policy failures set it."""
    if v.numel() == 0:
        return None
    inner = v * system.sign  # larger is deeper inside the learned set, for avoid and reach alike
    q = torch.quantile(inner.double(), torch.tensor([1.0, 0.99, 0.9, 0.5], dtype=torch.float64, device=v.device))
    q = (q * system.sign).tolist()
    return {"worst": q[0], "q99": q[1], "q90": q[2], "median": q[3]}


def scenario(system: System, vf, cfg: VerifyConfig, g: torch.Generator, device, log=print) -> dict:
    """The iterative zero-violation scenario scheme, plus a re-check of the final delta."""
    n = scenario_count(cfg.epsilon, cfg.beta)
    s = system.sign
    delta = -s * math.inf
    rounds = []
    empty = False
    for r in range(cfg.rounds):
        t0 = time.perf_counter()
        x, drawn = sample_in_set(system, vf, delta, n, cfg, g, device)
        if x is None:
            empty = True
            rounds.append({"round": r + 1, "delta": delta, "drawn": drawn, "samples": 0, "violations": None})
            break
        v = vf.value(torch.zeros(n, device=device), x)
        bad = is_violation(system, rollout_costs(system, vf, x, cfg.dt, cfg.chunk, cfg.integrator))
        nv = int(bad.sum())
        sec = time.perf_counter() - t0
        rounds.append({"round": r + 1, "delta": delta, "samples": n, "drawn": drawn, "violations": nv,
                       "seconds": sec, "rollouts_per_s": n / sec, "violator_values": violator_values(system, v[bad])})
        w = rounds[-1]["violator_values"]
        log(f"round {r + 1}: delta {delta:.4g}, {nv} violations among {n:,} rollouts ({n / sec:,.0f} rollouts/s)"
            + (f"; violators' V: worst {w['worst']:.4g}, 99% {w['q99']:.4g}, median {w['median']:.4g}" if w else ""))
        if nv == 0:
            break
        delta = w["worst"]  # the largest V among the violators (the smallest for reach)
    if empty:
        delta = s * math.inf
    last = rounds[-1]
    converged = last["violations"] == 0
    recheck = None
    if cfg.recheck and not empty and math.isfinite(delta):
        t0 = time.perf_counter()
        x, drawn = sample_in_set(system, vf, delta, n, cfg, g, device)
        if x is None:
            recheck = {"samples": 0, "drawn": drawn, "violations": None}
        else:
            nv = int(is_violation(system, rollout_costs(system, vf, x, cfg.dt, cfg.chunk, cfg.integrator)).sum())
            recheck = {"samples": n, "drawn": drawn, "violations": nv, "seconds": time.perf_counter() - t0,
                       "epsilon_bound": epsilon_bound(nv, n, cfg.beta)}
            log(f"re-check: delta {delta:.4g}, {nv} violations among {n:,} fresh rollouts")
    # The guarantee: with confidence 1 - beta, P(violation | S_delta) <= eps. The fresh re-check
    # samples bound it directly (Clopper-Pearson); without a re-check, the zero-violation round does.
    if empty:
        holds = True
    elif recheck is not None and recheck.get("violations") is not None:
        holds = recheck["epsilon_bound"] <= cfg.epsilon
    else:
        holds = converged
    return {"delta": delta, "rounds": rounds, "scenario_samples": n, "recheck": recheck, "empty": empty,
            "converged": converged, "guarantee_holds": bool(holds)}


def conformal(system: System, vf, cfg: VerifyConfig, g: torch.Generator, device, log=print) -> dict:
    """eps(delta) from one batch of uniform rollouts; the smallest delta whose eps <= cfg.epsilon."""
    n = cfg.conformal_samples
    t0 = time.perf_counter()
    x = system.sample_states(n, g, device=device, verify=True)
    v = vf.value(torch.zeros(n, device=device), x)
    bad = is_violation(system, rollout_costs(system, vf, x, cfg.dt, cfg.chunk, cfg.integrator))
    sec = time.perf_counter() - t0
    s = system.sign
    vs = s * v  # larger = safer in both modes
    bad_safe = vs[bad & (vs >= 0)]
    top = float(bad_safe.max()) if bad_safe.numel() else 0.0
    levels = np.linspace(0.0, top, cfg.conformal_levels) if top > 0 else np.array([0.0])
    curve = []
    vs_np, bad_np = vs.cpu().numpy(), bad.cpu().numpy()
    for lev in levels:
        inside = vs_np > lev
        k = int((bad_np & inside).sum())
        curve.append({"delta": float(s * lev), "violations": k, "in_set": int(inside.sum()),
                      "epsilon": epsilon_bound(k, n, cfg.beta), "volume": float(inside.mean())})
    ok = [c for c in curve if c["epsilon"] <= cfg.epsilon]
    chosen = ok[0] if ok else None
    if chosen is None:
        log(f"conformal: no level of the curve reaches eps <= {cfg.epsilon}; the verified set is empty")
    delta = chosen["delta"] if chosen else s * math.inf
    return {"delta": delta, "curve": curve, "conformal_samples": n, "violations": int(bad_np.sum()),
            "rollouts_per_s": n / sec, "seconds": sec, "guarantee_holds": chosen is not None,
            "epsilon_at_delta": chosen["epsilon"] if chosen else None}


# ---- against a ground truth ----------------------------------------------------------------------
def slice_states(system: System, x: torch.Tensor, fixed: dict) -> torch.Tensor:
    """States moved onto a named slice (fixed values and ties, see :mod:`reachcli.slices`)."""
    return slices.apply(system, x, fixed)


def compare(system: System, vf, truth, delta: float, n: int, g: torch.Generator, device,
            fixed: dict | None = None) -> dict:
    """MSE of V(x, 0) against a ground truth, FP and FN rates of the verified set, the true volume."""
    x = system.sample_states(n, g, device=device, verify=True)
    if fixed:
        x = slice_states(system, x, fixed)
    z = torch.zeros(n, device=device)
    v = vf.value(z, x).double()
    gt = truth.value(z.cpu(), x.cpu()).double().to(v.device)
    verified = in_set(system, v, delta) if math.isfinite(delta) else torch.zeros_like(v, dtype=torch.bool)
    learned = in_set(system, v, 0.0)
    true_safe = in_set(system, gt, 0.0)
    n_ver, n_true = int(verified.sum()), int(true_safe.sum())
    return {
        "samples": n,
        "mse": float(((v - gt) ** 2).mean()),
        "true_volume": n_true / n,
        "recovered_volume": n_ver / n,
        "learned_volume": float(learned.float().mean()),
        "fp_rate": (int((verified & ~true_safe).sum()) / n_ver) if n_ver else 0.0,
        "fp_rate_denominator": "states in the verified set",
        "fp_of_all": int((verified & ~true_safe).sum()) / n,
        "fn_rate": (int((~verified & true_safe).sum()) / n_true) if n_true else 0.0,
        "fn_rate_denominator": "truly safe states" if system.mode == "avoid" else "truly reachable states",
        "recovered_of_true": (int((verified & true_safe).sum()) / n_true) if n_true else 0.0,
    }
