"""Where the F1TENTH lookahead crashes, and which selection keeps the car on the track (LOG.md, "The lookahead's
selection").

``crashes``: the lookahead's episodes (the filter stage's start states, its 25 s loop) and, for every crashed
episode, the state 0.2 .. 4 s before the crash with the learned V(x, 0) and the label MPC's estimate over T from
there (plain, and with V as the warm start): is V above the level where the MPC calls the state unsafe?
``variants``: the episodes only, for each variant ``select[:steps[:samples[:hysteresis]]]`` (e.g. ``best:5``,
``closest:10:16:0.02``), collisions, mean distance, interventions and mean speed. Run:
    .venv/bin/python benchmarks/diagnostics/f1tenth_lookahead.py CONFIG CHECKPOINT crashes
    .venv/bin/python benchmarks/diagnostics/f1tenth_lookahead.py CONFIG CHECKPOINT variants best:5 closest:10 \
        --episodes 100
"""

from __future__ import annotations

import argparse
import time

import torch

from reachcli import rng
from reachcli.config import load_config
from reachcli.method.labels import mpc
from reachcli.method.rollout import clip_to_box
from reachcli.run.case import NEED_NOMINAL, CaseSpec, read_case
from reachcli.run.load import load_value_function
from reachcli.run.stages.common import build_system
from reachcli.run.stages.filter import lookahead_options, make_filter, run_episodes, start_states


def episodes(cfg, case: CaseSpec, system, vf, n: int, look: dict, level: float):
    """The filter stage's n start states (its stream, the case's filter.start_states) and the lookahead's 25 s
    episodes from them, driven by the case's filter.nominal."""
    g = rng.generator("cpu", rng.stream_seed(cfg.seed, 4000))
    x0, _, _ = start_states(system, vf, n, 0.0, g, "cpu", draw=case.function("filter.start_states"))
    filt = make_filter("lookahead", system, vf, 1.0, level, cfg.mpc, g, 2, cfg.filter.dt, look)
    steps = int(round(cfg.filter.horizon / cfg.filter.dt))
    nominal = case.function("filter.nominal", need=NEED_NOMINAL)(system)
    return run_episodes(system, vf, nominal, filt, x0, cfg.filter.dt, steps, cfg.filter.integrator, keep_every=10)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("what", choices=("crashes", "variants"))
    ap.add_argument("variants", nargs="*", default=["best:5", "closest:10"])
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--level", type=float, default=0.1)
    a = ap.parse_args()
    torch.set_num_threads(1)
    cfg, case = load_config(a.config, a.profile), read_case(a.config)
    system = build_system(cfg)
    vf = load_value_function(a.checkpoint)
    fc = cfg.filter
    base = lookahead_options(fc)
    with torch.no_grad():
        if a.what == "variants":
            for spec in a.variants:
                parts = spec.split(":")
                look = {**base, "select": parts[0]}
                keys = (("steps", int), ("samples", int), ("hysteresis", float))
                for (key, cast), val in zip(keys, parts[1:], strict=False):
                    look[key] = cast(val)
                start = time.perf_counter()
                ep = episodes(cfg, case, system, vf, a.episodes, look, a.level)
                iv = float(ep.intervened.sum()) / max(1, int(ep.driven.sum()))
                print(f"{spec:>22}: collisions {int(ep.collided.sum())} / {a.episodes}, distance "
                      f"{float(ep.distance.mean()):.1f} m, interventions {100 * iv:.1f}%, mean speed "
                      f"{float(ep.path[:, :, 3].mean()):.2f} m/s ({time.perf_counter() - start:.0f} s)", flush=True)
            return
        ep = episodes(cfg, case, system, vf, a.episodes, base, a.level)
        rows = []
        for b in ep.collided.nonzero().squeeze(1).tolist():
            k_end = int(ep.driven[b]) // 10  # the path keeps every 10th step
            rows += [(b, back / 10, ep.path[max(0, k_end - back), b]) for back in (2, 5, 10, 20, 40)]
        print(f"{int(ep.collided.sum())} of {a.episodes} crashed")
        if not rows:
            return
        x = torch.stack([r[2] for r in rows])
        v = vf.value(torch.zeros(len(x)), clip_to_box(system, x))
        steps = torch.full((len(x),), int(round(system.horizon / cfg.mpc.dt)), dtype=torch.long)
        gm = torch.Generator().manual_seed(0)
        plain = mpc.solve_batch(system, x, steps, cfg.mpc, gm).v
        warm = mpc.solve_batch(system, x, steps, cfg.mpc, gm, value_fn=vf, t_switch=0.0).v
        print("episode  s before     x       y      v     psi      V    MPC  MPC+V")
        for (b, s, xs), vv, m, mv in zip(rows, v.tolist(), plain.tolist(), warm.tolist(), strict=True):
            print(f"{b:7d} {s:9.1f} {xs[0]:6.1f} {xs[1]:7.1f} {xs[3]:6.2f} {xs[4]:6.2f} {vv:6.3f} {m:6.3f} {mv:6.3f}")


if __name__ == "__main__":
    main()
