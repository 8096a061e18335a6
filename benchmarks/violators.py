"""Who are the deep violators that set verify's delta? (a diagnostic for a finished pipeline run)

Draws uniform states, keeps those deep inside the learned set (V(x, 0) beyond --depth, on the set's
side), rolls the learned safe policy out on them with the pipeline's verify settings and prints each
violator: its learned V, the true V and the true value's own policy outcome where a ground truth is
given, the pipeline's MPC label from the state (--mpc: is there a safe/reaching trajectory at all?),
l(x) and the state's largest coordinates. Run (after make pubsub, make quadrotor):
    .venv/bin/python benchmarks/violators.py pubsub cpu --depth 0.1 --truth
    .venv/bin/python benchmarks/violators.py quadrotor cpu --depth 2.0 --mpc
"""

from __future__ import annotations

import argparse

import torch
from runs import open_run

from reachcli import mpc
from reachcli import verify as ver
from reachcli.valuefn import load_value_function


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("case")
    p.add_argument("profile")
    p.add_argument("--checkpoint", default="finetune.pt")
    p.add_argument("--depth", type=float, default=0.1, help="keep states with sign * V > depth")
    p.add_argument("--draw", type=int, default=300_000, help="uniform states drawn")
    p.add_argument("--truth", action="store_true", help="also evaluate groundtruth.h5 of the run")
    p.add_argument("--mpc", action="store_true", help="also run the pipeline's MPC (full T) from each violator")
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--show", type=int, default=12)
    a = p.parse_args()
    d, cfg, s = open_run(a.case, a.profile)
    vf = load_value_function(d / a.checkpoint)
    g = torch.Generator().manual_seed(a.seed)
    x = s.sample_states(a.draw, g, verify=True)
    zero = torch.zeros(x.shape[0])
    v = vf.value(zero, x)
    inner = v * s.sign  # avoid: V > 0 is the set; reach: V < 0, sign -1
    deep = inner > a.depth
    x, v = x[deep], v[deep]
    vc = cfg.verify
    cost = ver.rollout_costs(s, vf, x, vc.dt, vc.chunk, vc.integrator)
    bad = ver.is_violation(s, cost)
    print(f"{a.case}/{a.profile}: {int(deep.sum()):,} of {a.draw:,} states have sign*V > {a.depth}; "
          f"{int(bad.sum())} violate under the learned policy ({float(bad.float().mean()):.2e})")
    if not bad.any():
        return
    xb, vb, cb = x[bad], v[bad], cost[bad]
    order = torch.argsort(vb * s.sign, descending=True)[: a.show]
    xb, vb, cb = xb[order], vb[order], cb[order]
    cols = ["V learned", "min l (policy)", "l(x)"]
    extra = {}
    if a.truth:
        gt = load_value_function(d / "groundtruth.h5")
        extra["V true"] = gt.value(torch.zeros(xb.shape[0]), xb)
        extra["min l (true policy)"] = ver.rollout_costs(s, gt, xb, vc.dt, vc.chunk, vc.integrator)
        cols += list(extra)
    if a.mpc:
        steps = torch.full((xb.shape[0],), int(round(s.horizon / cfg.mpc.dt)), dtype=torch.long)
        extra["MPC label"] = mpc.solve_batch(s, xb, steps, cfg.mpc, torch.Generator().manual_seed(a.seed)).v
        cols.append("MPC label")
    print(" | ".join(cols) + " | the state (the largest 4 coordinates above 13-D)")
    lx = s.boundary(xb)
    for i in range(xb.shape[0]):
        row = [vb[i], cb[i], lx[i], *[e[i] for e in extra.values()]]
        top = torch.argsort(xb[i].abs(), descending=True)[:4].tolist() if s.state_dim > 13 else range(s.state_dim)
        coords = ", ".join(f"{s.state_names[j]}={float(xb[i, j]):+.3f}" for j in top)
        print(" | ".join(f"{float(r):+.4f}" for r in row) + f" | {coords}")


if __name__ == "__main__":
    main()
