"""The safety-filter stage (paper Sec. IV-D): a racing nominal controller, filtered, over long episodes.

The nominal controller and where the episodes start are the case's (``case.filter.nominal`` and
``case.filter.start_states`` of its YAML, :mod:`reachcli.run.case`); the functions below take them as arguments.
Episodes start inside the verified set; every filter drives the same start states, batched, until
``horizon_s`` or the first collision (l(x) <= 0) or non-finite state, which freezes that episode and
counts as a collision. The report gives, per filter, the collision rate, the distance travelled, the
share of steps the filter changed the nominal control, and the latency of one call at batch size 1 (every filter
timed in turn on the same states, which the filters' episodes visited).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from reachcli import rng
from reachcli.config import Config, FilterConfig, MPCConfig
from reachcli.errors import ArgumentError, ReachError
from reachcli.method.certificate import Certificate, certificate
from reachcli.method.rollout import clip_to_box, learned_disturbance, sample_disturbances, step
from reachcli.method.safety_filter import MPCFilter, SafetyFilter
from reachcli.method.verify import epsilon_bound
from reachcli.run import files, progress
from reachcli.run.artifacts import runtime, write_json
from reachcli.run.case import NEED_NOMINAL, CaseSpec
from reachcli.run.load import load_value_function
from reachcli.run.stages.common import build_system, resolve_device
from reachcli.run.stages.evaluate import read_report, same_system
from systems.base import System

FILTERS = ("none", "switch", "blend", "lookahead", "mpc")
MPC_ITERATIONS = 2  # online, warm-started from the previous step's plan: config.mpc.iterations is for labels
MAX_POINTS = 500  # trajectory points kept per episode for the plot
OPPONENT_RULES = {  # what a game's disturbance plays in the episodes and the certified loops (filter.opponent)
    "learned": "d*(x) = optimal_disturbance(x, grad V(x, 0)): the worst case the value knows",
    "sampled": "a random corner of the disturbance box per episode, switched every T",
    "none": "d = 0",
}


@dataclass
class Episodes:
    """One filter's batch of episodes: per-episode outcomes and the subsampled trajectories."""

    collided: torch.Tensor  # [B] bool: l(x) <= 0 or a non-finite state
    distance: torch.Tensor  # [B] float64
    intervened: torch.Tensor  # [B] steps the filter changed the nominal
    driven: torch.Tensor  # [B] steps driven
    path: torch.Tensor  # [K, B, n] states every few steps (a stopped episode repeats its last state)
    value: torch.Tensor  # [K, B] V(x, 0) along the path


def lookahead_options(fc: FilterConfig) -> dict:
    """The lookahead's settings from the config's ``filter.lookahead_*`` keys, as :func:`make_filter` takes them."""
    return {"steps": fc.lookahead_steps, "samples": fc.lookahead_samples, "noise": fc.lookahead_noise,
            "method": fc.lookahead_integrator or fc.integrator, "dt": fc.lookahead_dt, "policy": fc.lookahead_policy,
            "lattice": fc.lookahead_lattice, "select": fc.lookahead_select, "hysteresis": fc.lookahead_hysteresis}


def make_filter(name: str, system: System, vf, gamma: float = 1.0, threshold: float = 0.0,
                mpc_cfg: MPCConfig | None = None, generator: torch.Generator | None = None,
                mpc_iterations: int = MPC_ITERATIONS, dt: float | None = None, lookahead: dict | None = None):
    """A filter by name: a :class:`SafetyFilter` kind, or ``mpc`` (needs ``mpc_cfg`` and ``generator``; ``dt``,
    the time between its calls, advances its warm start). ``lookahead``: the lookahead's ``steps``, ``samples``,
    ``noise``, ``method``, ``policy``, ``lattice``, ``select``, ``hysteresis`` and ``dt`` (None or absent: the
    filter's ``dt``)."""
    if name == "mpc":
        if mpc_cfg is None or generator is None:
            raise ValueError("the mpc filter needs an MPC config and a generator")
        return MPCFilter(system, mpc_cfg, generator, mpc_iterations, threshold, dt)
    if name == "lookahead":  # its own stream, derived without drawing from the one the mpc filter uses
        own = None if generator is None else torch.Generator(device=generator.device).manual_seed(
            rng.stream_seed(generator.initial_seed(), 7))
        look = dict(lookahead or {})
        own_dt = look.pop("dt", None)
        step_dt = own_dt if own_dt is not None else (dt if dt is not None else 0.01)
        return SafetyFilter(vf, system, gamma, name, threshold, dt=float(step_dt), generator=own, **look)
    return SafetyFilter(vf, system, gamma, name, threshold)


def _apply(filt, t: torch.Tensor, x: torch.Tensor, u: torch.Tensor, rows: torch.Tensor | None = None):
    if isinstance(filt, MPCFilter):
        return filt.control(t, x, u, rows)
    return filt.control(t, x, u)


Opponent = Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]  # (step k, states [R, n], their rows) -> d
StartStates = Callable[[System, int, torch.Generator, object], torch.Tensor]  # (system, n, generator, device) -> x


def box_starts(system: System, n: int, generator: torch.Generator | None, device=None) -> torch.Tensor:
    """Candidate start states uniform in the box of interest: those of a case that names no
    ``case.filter.start_states``."""
    return system.sample_states(n, generator, device=device, verify=True)


def episode_opponent(kind: str, system: System, vf, batch: int, steps: int, dt: float,
                     generator: torch.Generator | None = None) -> Opponent | None:
    """A game's opponent in the episodes (None for a one-player system or ``none``, d = 0): ``learned``, the value's
    d*(x) at t = 0, the worst case the value knows; ``sampled``, a random corner of the disturbance box per
    episode, switched every T (:func:`reachcli.method.rollout.sample_disturbances`, drawn once for ``batch`` rows)."""
    if not system.disturbance_dim or kind == "none":
        return None
    if kind == "learned":
        d_star = learned_disturbance(system, vf, 0.0, 0.0)  # the value's clock stays at t = 0, as the filters'
        return lambda k, x, rows: d_star(k, x)
    if kind != "sampled":
        raise ValueError(f"unknown opponent {kind!r} (expected learned, sampled or none)")
    if generator is None:
        raise ValueError("sampled opponents need a generator")
    blocks = max(1, math.ceil(steps * dt / float(system.horizon) - 1e-9))
    seq = sample_disturbances(system, (batch,), steps, generator, generator.device, blocks=blocks)

    def sampled(k: int, x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        lo, hi = system.disturbance_box(x)
        return torch.maximum(torch.minimum(seq[k, rows].to(x.dtype), hi), lo)
    return sampled


def run_episodes(system: System, vf, nominal: Callable, filt, x0: torch.Tensor, dt: float, steps: int,
                 method: str = "euler", keep_every: int = 1, on_step: Callable[[int, int], None] | None = None,
                 opponent: Opponent | None = None) -> Episodes:
    """All episodes of one filter, batched: the nominal at episode time k dt, filtered at the value's t = 0; a
    game's disturbance plays ``opponent`` (:func:`episode_opponent`; None: d = 0)."""
    x = x0.clone()
    b = x.shape[0]
    collided = ~(system.boundary(x) > 0) | ~torch.isfinite(x).all(-1)
    active = ~collided
    distance = torch.zeros(b, dtype=torch.float64, device=x.device)
    intervened = torch.zeros(b, dtype=torch.long, device=x.device)
    driven = torch.zeros(b, dtype=torch.long, device=x.device)
    iv = system.state_names.index("v") if "v" in system.state_names else None
    path = [x.clone()]
    if isinstance(filt, MPCFilter):
        filt.reset(b)
    for k in range(steps):
        rows = active.nonzero().squeeze(1)
        if rows.numel() > 0:
            xa = x[rows]
            t_ep = torch.full((rows.numel(),), k * dt, dtype=x.dtype, device=x.device)
            u = _apply(filt, torch.zeros_like(t_ep), xa, nominal(t_ep, xa).to(x.dtype), rows)
            xn = step(system, xa, u, dt, method, None if opponent is None else opponent(k, xa, rows))
            finite = torch.isfinite(xn).all(-1)
            hit = ~(system.boundary(xn) > 0) | ~finite
            if iv is not None:
                moved = 0.5 * dt * (xa[:, iv].abs() + xn[:, iv].abs())
            else:
                moved = (xn[:, :2] - xa[:, :2]).norm(dim=-1)
            distance[rows] += torch.where(finite, moved.to(torch.float64), 0.0)
            x[rows] = torch.where(finite.unsqueeze(-1), xn, xa)  # a non-finite state stops at the last finite one
            collided[rows] |= hit
            active[rows] = ~hit
            intervened[rows] += filt.last_intervened.long()
            driven[rows] += 1
        if (k + 1) % keep_every == 0 or k + 1 == steps:
            path.append(x.clone())
        if on_step is not None:
            on_step(k + 1, int(collided.sum()))
    path = torch.stack(path)
    flat = clip_to_box(system, path.reshape(-1, path.shape[-1]))
    value = vf.value(torch.zeros(flat.shape[0], dtype=flat.dtype, device=flat.device), flat).reshape(path.shape[:2])
    return Episodes(collided, distance, intervened, driven, path, value.detach())


def evaluate_filters(system: System, vf, nominal: Callable, x0: torch.Tensor, filters: Sequence[str], dt: float,
                     steps: int, *, gamma: float = 1.0, threshold: float = 0.0, method: str = "euler",
                     mpc_cfg: MPCConfig | None = None, generator: torch.Generator | None = None,
                     mpc_iterations: int = MPC_ITERATIONS, keep_every: int = 1,
                     on_step: Callable[[str, int, int], None] | None = None,
                     lookahead: dict | None = None, opponent: Opponent | None = None) -> dict[str, Episodes]:
    """Each filter's episodes from the same start states ``x0 [B, n]`` (and, in a game, against the same
    ``opponent``): the stage's core, no files."""
    out = {}
    for name in filters:
        look = {"method": method, **(lookahead or {})}
        filt = make_filter(name, system, vf, gamma, threshold, mpc_cfg, generator, mpc_iterations, dt, look)
        hook = (lambda k, c, name=name: on_step(name, k, c)) if on_step is not None else None
        out[name] = run_episodes(system, vf, nominal, filt, x0, dt, steps, method, keep_every, hook, opponent)
    return out


def latencies(filters: dict, nominal: Callable, states: torch.Tensor, warmup: int = 3) -> dict[str, list[float]]:
    """Milliseconds of one call at batch size 1 of each filter on each state, the filters timed in turn on every
    state (side by side: all see the same machine load, so their ratio holds while the load moves), after
    ``warmup`` untimed states (the nominal is computed outside the timing)."""
    zero = torch.zeros(1, dtype=states.dtype, device=states.device)
    sync = torch.cuda.synchronize if states.device.type == "cuda" else (lambda: None)
    order = [*range(min(warmup, states.shape[0])), *range(states.shape[0])]
    ms: dict[str, list[float]] = {name: [] for name in filters}
    for n, i in enumerate(order):
        x = states[i:i + 1]
        u = nominal(zero, x).to(x.dtype)
        for name, filt in filters.items():
            sync()
            start = time.perf_counter()
            _apply(filt, zero, x, u)
            sync()
            if n >= len(order) - states.shape[0]:
                ms[name].append(1e3 * (time.perf_counter() - start))
    return ms


def latency(filt, nominal: Callable, states: torch.Tensor, warmup: int = 3) -> list[float]:
    """:func:`latencies` of one filter."""
    return latencies({"filter": filt}, nominal, states, warmup)["filter"]


def start_states(system: System, vf, n: int, delta: float, generator: torch.Generator, device,
                 max_draws: int = 2_000_000, draw: StartStates | None = None) -> tuple[torch.Tensor, int, int]:
    """``(states, kept, drawn)``: up to n states with V(x, 0) > delta and l(x) > 0, by rejection from
    ``draw(system, n, generator, device)`` (the case's ``filter.start_states``; None: :func:`box_starts`)."""
    draw = draw or box_starts
    batch = max(1024, 4 * n)
    found, drawn, kept = [], 0, 0
    while kept < n and drawn < max_draws:
        cand = draw(system, batch, generator, device)
        drawn += cand.shape[0]
        v = vf.value(torch.zeros(cand.shape[0], device=cand.device), clip_to_box(system, cand))
        ok = (v > delta) & (system.boundary(cand) > 0) & torch.isfinite(cand).all(-1)
        found.append(cand[ok])
        kept += int(ok.sum())
    return torch.cat(found)[:n], min(kept, n), drawn


def certify(system: System, vf, nominal: Callable, filt, x0: torch.Tensor, dt: float, steps: int, horizon_t: float,
            beta: float, method: str = "euler", opponent: Opponent | None = None) -> dict:
    """The filtered loop's own guarantee: the nominal through ``filt`` from each state of ``x0`` (drawn in the start
    set) for ``steps`` steps; a violation is a collision (l <= 0 or a non-finite state), counted within the value's
    horizon T and within the whole episode, each with its one-sided scenario bound eps at ``beta`` (the verify
    stage's :func:`reachcli.method.verify.epsilon_bound`): with confidence 1 - beta, a start state drawn as these were
    collides with probability at most eps (in a game: against ``opponent``, not every opponent)."""
    ep = run_episodes(system, vf, nominal, filt, x0, dt, steps, method, keep_every=steps, opponent=opponent)
    n = int(x0.shape[0])
    steps_t = min(steps, max(1, int(round(horizon_t / dt))))
    k_t = int((ep.collided & (ep.driven <= steps_t)).sum())
    k_ep = int(ep.collided.sum())
    return {"samples": n, "violations": {"T": k_t, "episode": k_ep}, "beta": beta,
            "epsilon_T": epsilon_bound(k_t, n, beta), "epsilon_episode": epsilon_bound(k_ep, n, beta),
            "horizon_T_s": steps_t * dt, "horizon_episode_s": steps * dt}


def read_certificate(verify_json, system: System) -> Certificate | None:
    """The certificate of the verify report the filter uses (None without one)."""
    if verify_json is None:
        return None
    r = read_report(verify_json)
    if r.get("system") not in (None, system.name):
        raise ReachError(f"{verify_json}: a verify report of {r.get('system')!r}, not of {system.name!r}")
    return certificate(r)


def filter_level(cert: Certificate | None, threshold: float | None, margin: float) -> tuple[float, str]:
    """``(level, source)``: the level the filters keep V above. A number in ``filter.threshold`` is taken as it is
    (``config``); else the verified delta + margin (``verified``), or, without a verified level (no report, an
    empty or failed set, the whole box), the learned set's 0 + margin (``learned``)."""
    if threshold is not None:
        return float(threshold), "config"
    if cert is not None and cert.kind == "level":
        return float(cert.delta) + margin, "verified"
    return float(margin), "learned"


def choose_start_states(system: System, vf, n: int, cert: Certificate | None, generator: torch.Generator, device,
                        log=print, draw: StartStates | None = None) -> tuple[torch.Tensor, str, str | None, float]:
    """``(states, start_set, reason, level)``: n episode starts (drawn by ``draw``, see :func:`start_states`) in the
    verified set where it holds n of them, else in the learned set (V > 0), else anywhere in the box with l > 0;
    ``reason`` says why a fallback was taken. The filter never refuses for want of start states."""
    if cert is not None and cert.verified:
        delta = float(cert.delta) if cert.kind == "level" else -math.inf
        x, kept, drawn = start_states(system, vf, n, delta, generator, device, draw=draw)
        if kept == n:
            return x, "verified", None, delta
        reason = f"only {kept} of {n} start states in the verified set (V(x, 0) > {delta:g}) in {drawn:,} draws"
    elif cert is None:
        reason = "no verify report"
    else:
        reason = cert.reason
    x, kept, drawn = start_states(system, vf, n, 0.0, generator, device, draw=draw)
    if kept == n:
        log(f"filter: {reason}: the episodes start in the learned set (V > 0) instead")
        return x, "learned", reason, 0.0
    reason += f"; only {kept} of {n} in the learned set (V(x, 0) > 0) in {drawn:,} draws"
    log(f"filter: {reason}: the episodes start anywhere in the box with l > 0")
    x, kept, drawn = start_states(system, vf, n, -math.inf, generator, device, draw=draw)
    if kept < n:
        raise ReachError(f"system {system.name}: only {kept} of {n} filter start states with l > 0 in {drawn:,} "
                         "draws (the case's filter.start_states)")
    return x, "box", reason, -math.inf


def _summary(ep: Episodes, lat: list[float]) -> dict:
    b = int(ep.collided.shape[0])
    driven = int(ep.driven.sum())
    per = (ep.intervened.double() / ep.driven.clamp_min(1).double()).tolist()
    return {
        "collision_rate": float(ep.collided.double().mean()),
        "mean_distance_m": float(ep.distance.mean()),
        "intervention_rate": float(ep.intervened.sum()) / driven if driven else 0.0,
        "latency_ms_median": float(np.median(lat)) if lat else None,
        "latency_ms_p99": float(np.percentile(lat, 99)) if lat else None,
        "latency_calls": len(lat),
        "collisions": int(ep.collided.sum()),
        "episodes": b,
        "distances": ep.distance.tolist(),
        "collided": ep.collided.tolist(),
        "intervention_rates": per,
        "steps_driven": ep.driven.tolist(),
    }


def run_filter(config: Config, checkpoint: str | Path, out: str | Path, episodes: int = 30,
               filters: Sequence[str] = FILTERS, horizon_s: float = 25.0, dt: float | None = None, log=print, *,
               verify_json: str | Path | None = None, gamma: float = 1.0, threshold: float | None = None,
               margin: float = 0.0, mpc_iterations: int = MPC_ITERATIONS, latency_samples: int = 100,
               case: CaseSpec | None = None) -> dict:
    """Race the case's nominal controller (``case.filter.nominal``) through each filter from start states in the
    verified set (see :func:`choose_start_states`; drawn by ``case.filter.start_states``), the filters keeping V
    above :func:`filter_level`; write the report ``out`` (JSON) and the trajectories ``out.with_suffix('.png')``
    (over the case's plot background and obstacles). ``dt`` defaults to ``filter.dt``."""
    case = case or CaseSpec()
    system = build_system(config)
    if system.mode != "avoid":
        raise ReachError(f"system {system.name}: the safety filter keeps a system out of its failure set (an avoid "
                         f"problem); {system.mode!r} has a target to reach, whose filter is not built")
    device = resolve_device(config.device)
    filters = list(dict.fromkeys(filters.split(",") if isinstance(filters, str) else filters))
    bad = [f for f in filters if f not in FILTERS]
    if not filters or bad:
        raise ArgumentError("filters", f"{bad or filters}: choose from {list(FILTERS)}")
    dt = float(config.filter.dt if dt is None else dt)
    for arg, value, ok in (("episodes", episodes, episodes >= 1), ("horizon_s", horizon_s, horizon_s > 0),
                           ("dt", dt, 0 < dt <= horizon_s), ("gamma", gamma, gamma >= 0),
                           ("threshold", 0.0 if threshold is None else threshold, True), ("margin", margin, True),
                           ("mpc_iterations", mpc_iterations, mpc_iterations >= 1),
                           ("latency_samples", latency_samples, latency_samples >= 0)):
        if not (ok and math.isfinite(value)):
            raise ArgumentError(arg, f"{value}: out of range")
    nominal = case.function("filter.nominal", need=NEED_NOMINAL)(system)
    draw = case.function("filter.start_states")
    cert = read_certificate(verify_json, system)
    level, level_source = filter_level(cert, threshold, margin)
    out = files.prepare(out)
    png = files.prepare(out.with_suffix(".png"))
    vf = load_value_function(checkpoint, device=device)
    same_system(checkpoint, vf, system, "a value function")
    method = config.filter.integrator
    g = rng.generator(device, rng.stream_seed(config.seed, 4000))
    start = time.perf_counter()
    with torch.no_grad():
        x0, start_set, start_reason, start_level = choose_start_states(system, vf, episodes, cert, g, device, log,
                                                                       draw)
        steps = max(1, int(round(horizon_s / dt)))
        log(f"filter: {episodes} episodes of {steps} steps (dt = {dt:g} s) x {len(filters)} filters "
            f"{filters}, from the {start_set} set (V(x, 0) > {start_level:g}), keeping V above {level:g} "
            f"({level_source})")
        with progress.bar("filter", len(filters) * steps) as bar:
            done = {"n": 0}

            def on_step(name, k, collided):
                bar.update(done["n"] + k, filter=name, collided=collided)
                if k == steps:
                    done["n"] += steps

            fc = config.filter
            look = lookahead_options(fc)
            game = system.disturbance_dim > 0
            go = rng.generator(device, rng.stream_seed(config.seed, 4002)) if game else None
            opponent = episode_opponent(fc.opponent, system, vf, episodes, steps, dt, go)
            results = evaluate_filters(system, vf, nominal, x0, filters, dt, steps, gamma=gamma, threshold=level,
                                       method=method, mpc_cfg=config.mpc, generator=g, mpc_iterations=mpc_iterations,
                                       keep_every=max(1, steps // MAX_POINTS), on_step=on_step, lookahead=look,
                                       opponent=opponent)
        pool = torch.cat([ep.path.reshape(-1, ep.path.shape[-1]) for ep in results.values()])  # states they visit
        pool = pool[torch.isfinite(pool).all(-1) & (system.boundary(pool) > 0)]
        pick = torch.randperm(pool.shape[0], generator=g, device=pool.device)[:latency_samples]
        lat = latencies({name: make_filter(name, system, vf, gamma, level, config.mpc, g, mpc_iterations, dt, look)
                         for name in results}, nominal, pool[pick])
        certified = {}
        todo = [f for f in filters if f in fc.certify] if fc.certify_samples > 0 else []
        if todo:
            gc = rng.generator(device, rng.stream_seed(config.seed, 4001))
            xc, kept, drawn = start_states(system, vf, fc.certify_samples, start_level, gc, device, draw=draw)
            log(f"filter: certifying {todo} from {kept:,} start states in the {start_set} set "
                f"({drawn:,} drawn), over T = {float(system.horizon):g} s and the episode's {horizon_s:g} s")
            for name in todo:
                filt = make_filter(name, system, vf, gamma, level, config.mpc, gc, mpc_iterations, dt, look)
                oc = episode_opponent(fc.opponent, system, vf, kept, steps, dt, go)
                certified[name] = certify(system, vf, nominal, filt, xc, dt, steps, float(system.horizon),
                                          config.verify.beta, method, oc)
                c = certified[name]
                log(f"  {name:>9}: {c['violations']['T']} / {c['violations']['episode']} of {kept:,} collide "
                    f"within T / the episode: eps {c['epsilon_T']:.3g} / {c['epsilon_episode']:.3g} at beta "
                    f"{c['beta']:g}")
    report = {
        "system": system.name,
        "model": str(checkpoint),
        "episodes": episodes,
        "horizon_s": horizon_s,
        "dt": dt,
        "steps": steps,
        "integrator": method,
        "gamma": gamma,
        "threshold": threshold,
        "margin": margin,
        "level": level,
        "level_source": level_source,
        "delta": cert.delta if cert is not None else None,
        "verified_set": cert.kind if cert is not None else None,
        "start_set": start_set,
        "start_set_reason": start_reason,
        "verify_json": str(verify_json) if verify_json is not None else None,
        "seed": config.seed,
        "config_digest": config.digest(),
        "lookahead": {**look, "dt": look["dt"] if look["dt"] is not None else dt},
        **({"opponent": {"kind": fc.opponent, "disturbance": list(system.disturbance_names),
                         "rule": OPPONENT_RULES[fc.opponent]}} if game else {}),
        "mpc": {"samples": config.mpc.samples, "iterations": mpc_iterations, "dt": config.mpc.dt,
                "horizon_steps": max(1, int(math.ceil(float(system.horizon) / config.mpc.dt - 1e-6))),
                "rule": "first control of the best sequence where its cost min_k l(x_k) < threshold, else nominal"},
        **runtime(),
        "certify_start_set": start_set if certified else None,
        "filters": {name: {**_summary(ep, lat[name]), "certified": certified.get(name)}
                    for name, ep in results.items()},
        "plot": str(png),
        "seconds": time.perf_counter() - start,
    }
    write_json(out, report)
    background, circles = case.scenery(system, system.state_names[0], system.state_names[1])
    plot_episodes(system, results, png, level, background, circles)
    for name, r in report["filters"].items():
        log(f"  {name:>6}: collisions {r['collisions']}/{episodes}, distance {r['mean_distance_m']:.3g}, "
            f"intervention {100 * r['intervention_rate']:.1f}%, latency {r['latency_ms_median'] or 0:.3g} ms "
            f"(p99 {r['latency_ms_p99'] or 0:.3g})")
    return report


def plot_episodes(system: System, results: dict[str, Episodes], out: str | Path, level: float = 0.0,
                  background=None, obstacles: Sequence[tuple[float, float, float]] = ()) -> Path:
    """One panel per filter: trajectories on the first two states coloured by V(x, 0), start dots, collision
    crosses, over ``background`` (an image and its extent (left, right, bottom, top), drawn with row 0 at the
    bottom: the case's ``plot.background``) and the circles ``obstacles`` (centre x, centre y, radius)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.colors import TwoSlopeNorm

    names = list(results)
    xname, yname = system.state_names[0], system.state_names[1]
    fig, axes = plt.subplots(1, len(names), figsize=(5.0 * len(names), 4.6), constrained_layout=True, squeeze=False)
    vals = torch.cat([ep.value.reshape(-1) for ep in results.values()]).cpu().numpy()
    vals = vals[np.isfinite(vals)]
    lim = max(float(np.abs(vals).max()) if vals.size else 1.0, 1e-6)
    norm = TwoSlopeNorm(vcenter=0.0, vmin=-lim, vmax=lim)
    lc = None
    for ax, name in zip(axes[0], names, strict=True):
        ep = results[name]
        path, value = ep.path.cpu().numpy(), ep.value.cpu().numpy()
        if background is not None:
            image, extent = background
            ax.imshow(image, extent=extent, origin="lower", cmap="Greys", alpha=0.6, zorder=0)
            ax.set_aspect("equal")
        for cx, cy, r in obstacles:
            ax.add_patch(plt.Circle((cx, cy), r, facecolor="0.35", edgecolor="k", alpha=0.8, zorder=1))
        for k in range(path.shape[1]):
            pts = path[:, k, :2]
            segs = np.stack([pts[:-1], pts[1:]], 1)
            lc = LineCollection(segs, cmap="RdBu", norm=norm, linewidths=1.2, zorder=2)
            lc.set_array(value[:-1, k])
            ax.add_collection(lc)
        ax.plot(path[0, :, 0], path[0, :, 1], "o", color="k", ms=3, zorder=3, label="start")
        hit = ep.collided.cpu().numpy()
        if hit.any():
            ax.plot(path[-1, hit, 0], path[-1, hit, 1], "x", color="crimson", ms=7, mew=2, zorder=4, label="collision")
        rate = float(ep.intervened.sum()) / max(1, int(ep.driven.sum()))
        ax.set_title(f"{name}: {int(hit.sum())}/{len(hit)} collided, intervened {100 * rate:.0f}%")
        ax.set_xlabel(f"{xname} [{system.unit(xname)}]" if system.unit(xname) else xname)
        ax.set_ylabel(f"{yname} [{system.unit(yname)}]" if system.unit(yname) else yname)
        ax.autoscale_view()
        ax.legend(loc="upper right", fontsize=8)
    if lc is not None:
        kept = f"  (the filters keep V > {level:.3g})" if math.isfinite(level) else ""
        fig.colorbar(lc, ax=axes[0].tolist(), label="V(x, 0)" + kept)
    fig.suptitle(f"{system.name}: safety filters")
    out = Path(out)
    try:
        with files.atomic_buffer(out) as buf:
            fig.savefig(buf, dpi=110, format="png")
    finally:
        plt.close(fig)
    return out

