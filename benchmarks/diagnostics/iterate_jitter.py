"""Is a finished network's error optimiser noise? Go on with its finetune and compare the iterates.

Continues the finetune (PDE + lambda x data on one of its label sets, at a fixed lr) from a checkpoint
and reports, every few steps, how far the iterate moved and its error against the exact V, then the
error of the mean of the last half of the snapshots: if averaging does not lower the band's error, the
error is not the optimiser's jitter. Run (after a pubsub finetune):
    .venv/bin/python benchmarks/diagnostics/iterate_jitter.py pubsub cpu finetune.pt finetune.labels-0.h5 --lr 6.4e-6
"""

from __future__ import annotations

import argparse

import torch
from runs import error_stats, open_run

from reachcli.method import train
from reachcli.method.model import build_model
from reachcli.method.valuefn import NetworkValueFunction
from reachcli.run.artifacts import read_labels
from reachcli.run.checkpoint import TrainState, load_checkpoint
from reachcli.run.load import load_value_function


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("case")
    p.add_argument("profile")
    p.add_argument("checkpoint")
    p.add_argument("labels")
    p.add_argument("--lr", type=float, required=True, help="e.g. the finetune's last lr (its metrics file)")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--every", type=int, default=30)
    a = p.parse_args()
    d, cfg, s = open_run(a.case, a.profile)
    gt = load_value_function(d / "groundtruth.h5")
    x = s.sample_states(100_000, torch.Generator().manual_seed(5), verify=True)
    zero = torch.zeros(x.shape[0])
    w = gt.value(zero, x)
    band = w.abs() < 0.05
    ck = load_checkpoint(d / a.checkpoint)
    model = build_model(s, cfg.model, "cpu")
    model.load_state_dict(ck["model"])
    opt = train.make_optimizer(model, a.lr)
    if ck.get("optimizer"):
        opt.load_state_dict(ck["optimizer"])
    for group in opt.param_groups:
        group["lr"] = a.lr
    state = TrainState(phase="finetune", lam=float(ck["lambda"]))
    labels = train.Labels(read_labels(d / a.labels, s), "cpu")
    gen = torch.Generator().manual_seed(123)

    def report(tag: str, v: torch.Tensor) -> None:
        e = v - w
        print(f"{tag}: rms {float(e.pow(2).mean().sqrt()):.4f}; true |V| < 0.05: {error_stats(e[band])}")

    prev = NetworkValueFunction(model).value(zero, x)
    report("start", prev)
    snaps = []
    for k in range(1, a.steps + 1):
        train.train_step(model, opt, cfg, state, labels, 0.0, gen)
        state.step += 1
        if k % a.every == 0:
            v = NetworkValueFunction(model).value(zero, x)
            report(f"step {k:>4} (moved rms {float((v - prev).pow(2).mean().sqrt()):.4f})", v)
            snaps.append(v)
            prev = v
    report(f"mean of the last {len(snaps) - len(snaps) // 2} snapshots", torch.stack(snaps[len(snaps) // 2:]).mean(0))


if __name__ == "__main__":
    main()
