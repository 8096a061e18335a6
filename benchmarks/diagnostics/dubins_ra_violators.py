"""Who sets the Dubins reach-avoid example's verified level? The learned set's violators by depth, at verify's
step and a finer one, and (with ``--truth``) the grid truth's V and dV/dtheta beside the network's at the deepest.

Run (after make dubins_reach_avoid):
    .venv/bin/python benchmarks/diagnostics/dubins_ra_violators.py artifacts/dubins_reach_avoid/cpu/finetune.pt \\
        --level -0.05 --truth artifacts/dubins_reach_avoid/cpu/groundtruth.h5
"""

from __future__ import annotations

import argparse
import time

import torch

from reachcli.config import load_config
from reachcli.method.rollout import rollout_costs
from reachcli.run.load import load_value_function
from reachcli.run.stages.common import build_system


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--config", default="examples/dubins_reach_avoid.yaml")
    ap.add_argument("--level", type=float, default=0.0, help="states with V(x, 0) below this (the set's inside)")
    ap.add_argument("--states", type=int, default=80_000)
    ap.add_argument("--dts", default="0.02", help="verify steps to roll out at, comma-separated")
    ap.add_argument("--truth", default=None, help="the pipeline's groundtruth.h5")
    ap.add_argument("--show", type=int, default=30)
    a = ap.parse_args()
    torch.set_num_threads(1)
    system = build_system(load_config(a.config, "cpu"))
    vf = load_value_function(a.checkpoint)
    g = torch.Generator().manual_seed(5)
    x = system.sample_states(40 * a.states, g)
    v = vf.value(torch.zeros(len(x)), x)
    x, v = x[v < a.level][: a.states], v[v < a.level][: a.states]
    print(f"{len(x)} states with V < {a.level}")
    bad = None
    for dt in (float(d) for d in a.dts.split(",")):
        start = time.perf_counter()
        cost = rollout_costs(system, vf, x, dt, method="rk4")
        b = ~(cost < 0)
        bad = b if bad is None else bad
        print(f"dt {dt}: {int(b.sum())} violators ({time.perf_counter() - start:.0f} s)", flush=True)
    xb, vb = x[bad][: a.show], v[bad][: a.show]
    t = torch.zeros(len(xb))
    _, grad = vf.value_and_gradient(t, xb)
    truth = load_value_function(a.truth) if a.truth else None
    tv = truth.value(t, xb) if truth else torch.full_like(vb, float("nan"))
    tg = truth.gradient(t, xb)[:, 2] if truth else torch.full_like(vb, float("nan"))
    print("     x      y  theta  V net  V true  dV/dth net  dV/dth true      l      g")
    for i in range(len(xb)):
        xi = xb[i : i + 1]
        print(f"{xb[i, 0]:6.3f} {xb[i, 1]:6.3f} {xb[i, 2]:6.3f} {vb[i]:6.3f} {tv[i]:7.3f} {grad[i, 2]:11.3f} "
              f"{tg[i]:12.3f} {float(system.boundary(xi)):6.3f} {float(system.obstacle(xi)):6.3f}")


if __name__ == "__main__":
    main()
