"""Why do the learned-value filters crash the F1TENTH car sooner than the nominal racer alone?

From racing poses (the filter's start distribution: on the centreline, heading along the lap) at speeds drawn
uniformly in [0.5, 8] m/s, by speed band: l(x), the sampling MPC's estimate J of V(x, 0) (Alg. 1, the
profile's MPC at ``--iterations`` rounds), each checkpoint's learned V(x, 0), and the cost (min l over [0, T])
and crash share of its own safe policy rolled out over the horizon, as verify rolls it out. A value that
matches J while its policy crashes has the right level but no usable slope in the controlled states.
Then ``--filter-check``: along one blend-filtered episode of the last checkpoint, the filter's first-order
prediction grad V . f(x, u) against the V change of the integration step it took. ``--sweep`` races the filter
stage's 30 episodes (25 s) through switch and blend for each checkpoint at thresholds 0.1, 0.4 and gamma 1, 5.
Run (after make f1tenth):
    .venv/bin/python benchmarks/diagnostics/f1tenth_policy_bands.py f1tenth cpu curriculum.pt finetune.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from runs import open_run  # noqa: E402

from reachcli import rng  # noqa: E402
from reachcli.method.labels import mpc  # noqa: E402
from reachcli.method.rollout import clip_to_box, policy_rollout, step  # noqa: E402
from reachcli.method.safety_filter import SafetyFilter, value_and_gradient  # noqa: E402
from reachcli.run.load import load_value_function  # noqa: E402
from reachcli.run.stages.filter import evaluate_filters, start_states  # noqa: E402
from systems.f1tenth import pure_pursuit, racing_poses  # noqa: E402

BANDS = ((0.5, 2.0), (2.0, 4.0), (4.0, 6.0), (6.0, 8.0))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("case")
    p.add_argument("folder", help="run folder under artifacts/<case>/, e.g. cpu or cpu-seed1")
    p.add_argument("checkpoints", nargs="+", help="checkpoint files in the run folder")
    p.add_argument("--states", type=int, default=300)
    p.add_argument("--iterations", type=int, default=10, help="MPC rounds for J")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--filter-check", type=int, default=60, help="steps of the blend check (0: none)")
    p.add_argument("--sweep", action="store_true", help="the filter settings sweep (minutes)")
    a = p.parse_args()
    torch.set_num_threads(1)
    d, cfg, s = open_run(a.case, a.folder)
    g = torch.Generator().manual_seed(a.seed)
    x = racing_poses(s, a.states, g, "cpu")
    x[:, 3] = 0.5 + 7.5 * torch.rand(a.states, generator=g)
    h = int(round(s.horizon / cfg.mpc.dt))
    steps = torch.full((a.states,), h, dtype=torch.long)
    _, j = mpc.optimize(s, x, steps, mpc.nominal_controls(s, cfg.mpc, x, h).contiguous(), cfg.mpc, a.iterations, g)
    lx = s.boundary(x)
    print(f"{a.states} racing poses, MPC J at {a.iterations} rounds of {cfg.mpc.samples} samples; policy rollouts "
          f"at dt {cfg.verify.dt:g} ({cfg.verify.integrator})")
    print("| checkpoint | speed m/s | l | MPC J | learned V | policy cost | policy crashes |")
    print("|---|---|---|---|---|---|---|")
    vf = None
    for name in a.checkpoints:
        vf = load_value_function(d / name, device=torch.device("cpu"))
        with torch.no_grad():
            v = vf.value(torch.zeros(a.states), clip_to_box(s, x))
            cost, _ = policy_rollout(s, vf, x, 0.0, cfg.verify.dt, cfg.verify.integrator)
        for lo, hi in BANDS:
            m = (x[:, 3] >= lo) & (x[:, 3] < hi)
            print(f"| {name} | {lo:g}-{hi:g} | {lx[m].mean():.3f} | {j[m].mean():.3f} | {v[m].mean():.3f} | "
                  f"{cost[m].mean():.3f} | {(cost[m] <= 0).double().mean():.0%} |")
    if a.sweep:
        sweep(d, cfg, s, a.checkpoints)
    if a.filter_check <= 0 or vf is None:
        return
    nominal, dt = pure_pursuit(s), cfg.verify.dt
    f = SafetyFilter(vf, s, 1.0, "blend", cfg.filter.threshold)
    xe = racing_poses(s, 1, g, "cpu")
    pred, real = [], []
    with torch.no_grad():
        for k in range(a.filter_check):
            u = f.control(torch.zeros(1), xe, nominal(torch.full((1,), k * dt), xe).float())
            v0, grad = value_and_gradient(vf, torch.zeros(1), clip_to_box(s, xe))
            xn = step(s, xe, u, dt, cfg.verify.integrator)
            pred.append(float((grad * s.dynamics(xe, u)).sum()))
            real.append(float((vf.value(torch.zeros(1), clip_to_box(s, xn)) - v0) / dt))
            if not float(s.boundary(xn)) > 0:
                break
            xe = xn
    pr, re = torch.tensor(pred), torch.tensor(real)
    print(f"blend, {len(pred)} steps of dt {dt:g}: predicted dV/dt median {pr.median():+.2f} (min {pr.min():+.2f}), "
          f"realised median {re.median():+.2f} (min {re.min():+.2f}); realised below predicted by more than 1/s "
          f"in {(re < pr - 1).double().mean():.0%} of the steps")


def sweep(d: Path, cfg, s, checkpoints: list[str]) -> None:
    """Collisions and distance of switch and blend over the filter stage's episodes, per threshold and gamma."""
    dt, n = cfg.verify.dt, int(round(25.0 / cfg.verify.dt))
    print("| checkpoint | threshold | gamma | switch: collisions, distance | blend: collisions, distance |")
    print("|---|---|---|---|---|")
    for name in checkpoints:
        vf = load_value_function(d / name, device=torch.device("cpu"))
        with torch.no_grad():
            x0 = start_states(s, vf, 30, 0.0, rng.generator(torch.device("cpu"), rng.stream_seed(cfg.seed, 4000)),
                              "cpu", draw=racing_poses)
            for thr in (0.1, 0.4):
                for gamma in (1.0, 5.0):
                    r = evaluate_filters(s, vf, pure_pursuit(s), x0, ["switch", "blend"], dt, n,
                                         gamma=gamma, threshold=thr, method=cfg.verify.integrator)
                    cells = [f"{int(e.collided.sum())} / 30, {float(e.distance.mean()):.1f} m" for e in r.values()]
                    print(f"| {name} | {thr:g} | {gamma:g} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
