"""The learned-value lookahead against the online MPC filter at batch size 1, side by side: the same states, the
two filters timed in turn on each one (so both see the same machine load; the filter stage's own rule,
:func:`reachcli.run.stages.filter.latencies`), one thread. The states: racing poses in
the value's learned set (the case's start states), where the filters run.

    .venv/bin/python benchmarks/filter_latency.py CONFIG CHECKPOINT [--seed N] [--states 100] [--set key=value ...]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from reachcli import rng
from reachcli.config import load_config
from reachcli.run.case import read_case
from reachcli.run.load import load_value_function
from reachcli.run.stages.common import build_system
from reachcli.run.stages.filter import MPC_ITERATIONS, latencies, lookahead_options, make_filter, start_states


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--states", type=int, default=100)
    ap.add_argument("--set", nargs="*", default=[], dest="overrides")
    a = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(a.config, a.profile, a.overrides, seed=a.seed)
    system = build_system(cfg)
    case = read_case(a.config)
    nominal = case.function("filter.nominal")(system)
    draw = case.function("filter.start_states")
    vf = load_value_function(a.checkpoint)
    fc = cfg.filter
    look = lookahead_options(fc)
    g = rng.generator("cpu", rng.stream_seed(cfg.seed, 4003))
    with torch.no_grad():
        x, _, _ = start_states(system, vf, a.states, 0.0, g, "cpu", draw=draw)
        filters = {name: make_filter(name, system, vf, fc.gamma, fc.margin, cfg.mpc, g, MPC_ITERATIONS, fc.dt, look)
                   for name in ("lookahead", "mpc")}
        ms = latencies(filters, nominal, x)
    med = {k: float(np.median(v)) for k, v in ms.items()}
    for k, v in ms.items():
        print(f"{k:>9}: median {med[k]:.2f} ms, p99 {np.percentile(v, 99):.2f} ms ({len(v)} states)")
    print(f"ratio (online MPC / lookahead, medians): {med['mpc'] / med['lookahead']:.1f}x, torch threads "
          f"{torch.get_num_threads()}")


if __name__ == "__main__":
    main()
