"""How close the profile's network gets to the exact V(0, x) when fitted to it directly (no PDE, no MPC).

A ceiling for the pipeline: supervised L1 on exact values at t = 0, Adam with a cosine decay to zero, so
the result is a converged fit of this network size after this many steps. The error in the band
|V| < 0.1 is what the verify's delta has to cut below. Run (after make pubsub):
    .venv/bin/python benchmarks/diagnostics/value_fit_ceiling.py pubsub cpu --steps 6000
    .venv/bin/python benchmarks/diagnostics/value_fit_ceiling.py pubsub cpu --steps 20000
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from runs import error_stats, open_run

from reachcli.method.model import ValueNetwork
from reachcli.run.load import load_value_function


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("case")
    p.add_argument("profile")
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--batch", type=int, default=2000)
    p.add_argument("--train-states", type=int, default=200_000)
    p.add_argument("--width", type=int, help="default: the profile's")
    p.add_argument("--omega", type=float, help="default: the profile's")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    d, cfg, s = open_run(a.case, a.profile)
    gt = load_value_function(d / "groundtruth.h5")
    mc = dataclasses.replace(cfg.model, width=a.width or cfg.model.width, omega=a.omega or cfg.model.omega)
    torch.manual_seed(a.seed)
    model = ValueNetwork(s, mc)
    g = torch.Generator().manual_seed(a.seed + 1)
    x_tr = s.sample_states(a.train_states, g, verify=True)
    y_tr = gt.value(torch.zeros(len(x_tr)), x_tr)
    x_te = s.sample_states(200_000, torch.Generator().manual_seed(7), verify=True)
    y_te = gt.value(torch.zeros(len(x_te)), x_te)
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.steps)
    zeros = torch.zeros(a.batch)
    start = time.perf_counter()
    for _ in range(a.steps):
        idx = torch.randint(0, len(x_tr), (a.batch,), generator=g)
        loss = (model(zeros, x_tr[idx]) - y_tr[idx]).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        v = torch.cat([model(torch.zeros(len(c)), c) for c in x_te.split(20_000)])
    e = v - y_te
    band = y_te.abs() < 0.1
    print(f"{a.case}/{a.profile}: width {mc.width}, omega {mc.omega}, {a.steps} steps at lr {a.lr} "
          f"({time.perf_counter() - start:.0f} s): rms {float(e.pow(2).mean().sqrt()):.4f}; |V| < 0.1: "
          f"n {int(band.sum())}, {error_stats(e[band])}")


if __name__ == "__main__":
    main()
