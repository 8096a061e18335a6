r"""Learned V minus the exact V by band of the true V (where the verified set's delta is decided).

A mean offset can be removed by the finetune; the spread and the optimistic tail near V = 0 are
what the zero-violation scenario scheme has to cut below. A label set (.h5) is checked the same way at
its own (t, x): how far the MPC labels the network learns from are from the exact V. Run (after make pubsub):
    .venv/bin/python benchmarks/diagnostics/value_error_bands.py pubsub cpu pretrain.pt curriculum.pt finetune.pt
    .venv/bin/python benchmarks/diagnostics/value_error_bands.py pubsub cpu \
        boot.h5 curriculum.refine-4.h5 finetune.labels-0.h5
With --by-state x0, the states with true |V| < 0.1 are also split by |x0| (where on the boundary the tail is).
"""

from __future__ import annotations

import argparse

import torch
from runs import error_stats, open_run

from reachcli.run.artifacts import read_labels
from reachcli.run.load import load_value_function

BANDS = [(-1.5, -0.5), (-0.5, -0.2), (-0.2, -0.05), (-0.05, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 2.0),
         (2.0, float("inf"))]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("case")
    p.add_argument("profile")
    p.add_argument("checkpoints", nargs="+", help="files in artifacts/CASE/PROFILE")
    p.add_argument("--states", type=int, default=200_000)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--by-state", help="also split the band |V| < 0.1 by |this state| (a state name)")
    a = p.parse_args()
    d, cfg, s = open_run(a.case, a.profile)
    if a.by_state is not None and a.by_state not in s.state_names:
        p.error(f"--by-state: {a.by_state!r} is not a state of {s.name} {list(s.state_names)}")
    gt = load_value_function(d / "groundtruth.h5")
    x = s.sample_states(a.states, torch.Generator().manual_seed(a.seed), verify=True)
    zero = torch.zeros(x.shape[0])
    w = gt.value(zero, x)
    q = torch.tensor([0.001, 0.01, 0.5, 0.99])
    for name in a.checkpoints:
        if name.endswith(".h5"):  # a label set: its labels against the exact V at their (t, x)
            lab = read_labels(d / name, s)
            lt, lx = torch.as_tensor(lab.t, dtype=torch.float64), torch.as_tensor(lab.x, dtype=torch.float64)
            w_lab = gt.value(lt, lx)
            e, w_now = torch.as_tensor(lab.v, dtype=torch.float64) - w_lab, w_lab
        else:
            e, w_now = load_value_function(d / name).value(zero, x) - w, w
        print(f"{name}: rms {float(e.pow(2).mean().sqrt()):.4f}, mean {float(e.mean()):+.4f}")
        for lo, hi in BANDS:
            m = (w_now >= lo) & (w_now < hi)
            if int(m.sum()) < 10:
                continue
            ee = e[m]
            qs = torch.quantile(ee, q.to(ee.dtype)).tolist()
            print(f"  true V in [{lo:+.2f}, {hi:+.2f}): n {int(m.sum()):>6}, mean {float(ee.mean()):+.4f}, "
                  f"rms {float(ee.pow(2).mean().sqrt()):.4f}, 0.1% {qs[0]:+.3f}, 1% {qs[1]:+.3f}, "
                  f"median {qs[2]:+.3f}, 99% {qs[3]:+.3f}")
        if a.by_state is not None and not name.endswith(".h5"):
            by_state(e, w, x[:, s.state_names.index(a.by_state)].abs(), a.by_state)


def by_state(e: torch.Tensor, w: torch.Tensor, size: torch.Tensor, state: str) -> None:
    """The error of the states with true |V| < 0.1, by bins of one state's magnitude."""
    band = w.abs() < 0.1
    edges = [0.0, 0.05, 0.1, 0.2, 0.3, 0.35, 0.39, 0.41, 0.45, 0.5, 0.7, float("inf")]
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = band & (size >= lo) & (size < hi)
        ee = e[m]
        if len(ee) < 10:
            continue
        print(f"    |V| < 0.1, |{state}| in [{lo:.2f}, {hi:.2f}): n {int(m.sum()):>5}, {error_stats(ee)}")


if __name__ == "__main__":
    main()
