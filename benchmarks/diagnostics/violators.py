"""Who are the deep violators that set verify's delta? (a diagnostic for a finished pipeline run)

Draws uniform states, keeps those deep inside the learned set (V(x, 0) beyond --depth, on the set's
side), rolls the learned safe policy out on them with the pipeline's verify settings and prints each
violator: its learned V, the true V and the true value's own policy outcome where a ground truth is
given, the pipeline's MPC label from the state (--mpc: is there a safe/reaching trajectory at all?),
l(x) and the state's largest coordinates, and which coordinates the rollout pushed out of the training
box before it failed (there the network only sees the clipped state). Run (after make pubsub, make quadrotor):
    .venv/bin/python benchmarks/diagnostics/violators.py pubsub cpu --depth 0.1 --truth
    .venv/bin/python benchmarks/diagnostics/violators.py quadrotor cpu --depth 2.0 --mpc
"""

from __future__ import annotations

import torch
from runs import deep_state_parser, deep_violators, open_run

from reachcli.method.labels import mpc
from reachcli.method.rollout import policy_step, rollout_costs
from reachcli.run.load import load_value_function


class ZeroedGradient:
    """The learned policy with some costate components set to zero: would a value that ignores them do better?"""

    def __init__(self, vf, dims: list[int]) -> None:
        self.vf, self.dims = vf, dims

    def safe_control(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        p = self.vf.gradient(t, x)
        p[:, self.dims] = 0.0
        return self.vf.system.optimal_control(x.to(p.dtype), p)


def box_exits(s, vf, x0: torch.Tensor, dt: float, method: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Along the verify rollout: the first time each coordinate left the training box (inf: never), its
    largest overshoot beyond the box, and the first time l <= 0 (avoid) or the horizon."""
    sb = s.state_bounds.to(x0)
    steps = int(round(float(s.horizon) / dt))
    x, n = x0, x0.shape[0]
    first_out = torch.full_like(x0, float("inf"))
    over = torch.zeros_like(x0)
    fail = torch.full((n,), float(s.horizon))
    for k in range(steps):
        x = policy_step(s, vf, k * dt, x, dt, method)
        o = torch.maximum(x - sb[:, 1], sb[:, 0] - x).clamp_min(0.0)
        first_out = torch.where((o > 0) & first_out.isinf(), torch.full_like(o, (k + 1) * dt), first_out)
        over = torch.maximum(over, o)
        failed = (s.boundary(x) <= 0) if s.mode == "avoid" else torch.zeros(n, dtype=torch.bool)
        fail = torch.where(failed & (fail >= float(s.horizon)), torch.full_like(fail, (k + 1) * dt), fail)
    return first_out, over, fail


def main() -> None:
    p = deep_state_parser(__doc__, depth=0.1, seed=123)
    p.add_argument("--truth", action="store_true", help="also evaluate groundtruth.h5 of the run")
    p.add_argument("--mpc", action="store_true", help="also run the pipeline's MPC (full T) from each violator")
    p.add_argument("--show", type=int, default=12)
    p.add_argument("--zero-grad", default="", help="comma-separated states: re-roll the violators with dV/dx "
                   "set to zero there (e.g. pz,vz for the quadrotor, whose exact V ignores them)")
    a = p.parse_args()
    d, cfg, s = open_run(a.case, a.profile)
    vf = load_value_function(d / a.checkpoint)
    x, v, cost, bad = deep_violators(s, vf, cfg, a.draw, a.depth, a.seed)
    vc = cfg.verify
    print(f"{a.case}/{a.profile}: {x.shape[0]:,} of {a.draw:,} states have sign*V > {a.depth}; "
          f"{int(bad.sum())} violate under the learned policy ({float(bad.float().mean()):.2e})")
    if not bad.any():
        return
    xb, vb, cb = x[bad], v[bad], cost[bad]
    if a.zero_grad:  # all the deep states again: the zeroed policy may fail where the learned one did not
        alt = ZeroedGradient(vf, [s.state_names.index(nm) for nm in a.zero_grad.split(",")])
        bad_alt = s.is_violation(rollout_costs(s, alt, x, vc.dt, vc.chunk, vc.integrator))
        print(f"with dV/d({a.zero_grad}) = 0 in the policy: {int(bad_alt.sum())} violate "
              f"({int((bad_alt & bad).sum())} of the {int(bad.sum())} above, {int((bad_alt & ~bad).sum())} new)")
    first_out, over, fail = box_exits(s, vf, xb, vc.dt, vc.integrator)
    before = first_out < fail.unsqueeze(-1)
    names = [s.state_names[j] for j in range(s.state_dim) if bool(before[:, j].any())]
    counts = ", ".join(f"{nm} {int(before[:, s.state_names.index(nm)].sum())}" for nm in names)
    print(f"left the training box before failing: {int(before.any(-1).sum())} of {xb.shape[0]} violators"
          + (f" (by coordinate: {counts})" if names else ""))
    order = torch.argsort(vb * s.sign, descending=True)[: a.show]
    xb, vb, cb = xb[order], vb[order], cb[order]
    first_out, over, fail, before = first_out[order], over[order], fail[order], before[order]
    cols = ["V learned", "min l (policy)", "l(x)"]
    extra = {}
    if a.truth:
        gt = load_value_function(d / "groundtruth.h5")
        extra["V true"] = gt.value(torch.zeros(xb.shape[0]), xb)
        extra["min l (true policy)"] = rollout_costs(s, gt, xb, vc.dt, vc.chunk, vc.integrator)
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
        out = "; ".join(f"{s.state_names[j]} +{float(over[i, j]):.2f} at {float(first_out[i, j]):.2f} s"
                        for j in range(s.state_dim) if bool(before[i, j]))
        print(" | ".join(f"{float(r):+.4f}" for r in row) + f" | {coords}"
              + f" | fails at {float(fail[i]):.2f} s" + (f", out of the box first: {out}" if out else ""))


if __name__ == "__main__":
    main()
