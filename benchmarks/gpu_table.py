"""One table of the hot loops at the paper's sizes, for every case study: gen-mpc states/s, training steps/s,
verify rollouts/s, the ground truth's time, and the peak GPU memory of each.

Each (case, part) runs in a fresh subprocess, so its peak memory is its own and one failure (out of memory)
costs one cell, not the table. ``--quick`` shrinks every size (a check that the script runs, on a CPU).
    python benchmarks/gpu_table.py --device cuda            (benchmarks/gpu.sh runs it)
    python benchmarks/gpu_table.py --device cpu --quick
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASES = ("drone2d", "quadrotor", "pubsub", "f1tenth")
PARTS = ("gen-mpc", "train", "verify", "ground-truth")


def sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def child(case: str, part: str, device: str, quick: bool) -> dict:
    """One cell: the case's paper profile (the quick one: tiny sizes), timed after a warm-up."""
    import torch

    from reachcli.config import load_config
    from reachcli.method import train
    from reachcli.method.labels import mpc
    from reachcli.method.model import build_model
    from reachcli.method.rollout import rollout_costs
    from reachcli.method.valuefn import NetworkValueFunction
    from reachcli.run.stages import build_system

    small = {"gen-mpc": ["mpc.samples=20", "mpc.iterations=2"], "train": ["model.width=64", "train.pde_points=2000",
             "train.data_points=500"], "verify": ["verify.dt=0.05"], "ground-truth": []}
    cfg = load_config(ROOT / "pipelines" / f"{case}.yaml", "paper", small[part] if quick else [], device=device)
    s = build_system(cfg)
    dev = torch.device(device)
    torch.manual_seed(0)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    if part == "gen-mpc":  # one batch, every state at the full horizon
        n = 200 if quick else min(cfg.mpc.num_states, 10_000)
        c = cfg.mpc.__class__(**{**cfg.mpc.__dict__, "num_states": n, "batch_size": n})
        mpc.generate(s, c.__class__(**{**c.__dict__, "num_states": 20, "batch_size": 20}), 0, dev)  # warm-up
        sync(device)
        t0 = time.perf_counter()
        mpc.generate(s, c, 0, dev)
        sync(device)
        rate, unit = n / (time.perf_counter() - t0), "states/s"
    elif part == "train":  # curriculum steps half-way through the window, labels = l(x) at random times
        from reachcli.method.labels import LabelSet
        from reachcli.run.checkpoint import TrainState

        model = build_model(s, cfg.model, dev)
        opt = train.make_optimizer(model, cfg.train.lr)
        g = torch.Generator(device=dev).manual_seed(0)
        x = s.sample_states(20_000, torch.Generator().manual_seed(1))
        labels = train.Labels(LabelSet(t=torch.rand(20_000).numpy() * s.horizon, x=x.numpy(),
                                       v=s.boundary(x).numpy()), dev)
        state = TrainState(phase="curriculum")
        steps = 2 if quick else 10
        train.train_step(model, opt, cfg, state, labels, 0.5 * s.horizon, g)
        sync(device)
        t0 = time.perf_counter()
        for _ in range(steps):
            train.train_step(model, opt, cfg, state, labels, 0.5 * s.horizon, g)
        sync(device)
        rate, unit = steps / (time.perf_counter() - t0), "steps/s"
    elif part == "verify":  # the safe policy's rollouts over [0, T] at verify.dt, a network of the paper's size
        vf = NetworkValueFunction(build_model(s, cfg.model, dev))
        n = 500 if quick else min(cfg.verify.chunk, 100_000)
        x = s.sample_states(n, torch.Generator(device=dev).manual_seed(2), device=dev, verify=True)
        rollout_costs(s, vf, x[:64], cfg.verify.dt, cfg.verify.chunk, cfg.verify.integrator)  # warm-up
        sync(device)
        t0 = time.perf_counter()
        rollout_costs(s, vf, x, cfg.verify.dt, cfg.verify.chunk, cfg.verify.integrator)
        sync(device)
        rate, unit = n / (time.perf_counter() - t0), "rollouts/s"
    else:  # the ground truth of the paper profile: a grid solve, or the exact decomposition
        from reachcli.run import stages

        if quick:
            cfg = load_config(ROOT / "pipelines" / f"{case}.yaml", "smoke", [], device=device)
        out = Path(f"/tmp/reach-gpu-table-{case}.h5")
        out.unlink(missing_ok=True)
        t0 = time.perf_counter()
        stages.ground_truth(cfg, out)
        rate, unit = time.perf_counter() - t0, "s"
        out.unlink(missing_ok=True)
    gpu = torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda") else None
    return {"value": rate, "unit": unit, "gpu_mib": gpu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--cases", nargs="+", default=list(CASES))
    ap.add_argument("--parts", nargs="+", default=list(PARTS))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child[0], a.child[1], a.device, a.quick)))
        return
    cells: dict[tuple[str, str], str] = {}
    for case in a.cases:
        for part in a.parts:
            cmd = [sys.executable, __file__, "--child", case, part, "--device", a.device] + (["--quick"] * a.quick)
            r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                               env={**os.environ, "REACH_NO_PROGRESS": "1", "PYTHONPATH": str(ROOT)})
            if r.returncode != 0:
                last = (r.stderr.strip().splitlines() or ["?"])[-1]
                cells[case, part] = "n/a" if "has no ground truth" in last or "no grid answer" in last else "failed"
                print(f"{case} {part}: {last[:160]}", file=sys.stderr)
                continue
            res = json.loads(r.stdout.strip().splitlines()[-1])
            mem = f", {res['gpu_mib']:,.0f} MiB" if res["gpu_mib"] is not None else ""
            cells[case, part] = f"{res['value']:,.1f} {res['unit']}{mem}"
            print(f"{case} {part}: {cells[case, part]}", file=sys.stderr, flush=True)
    print(f"| case | {' | '.join(a.parts)} |")
    print("|---" * (len(a.parts) + 1) + "|")
    for case in a.cases:
        print(f"| {case} | " + " | ".join(cells.get((case, p), "") for p in a.parts) + " |")


if __name__ == "__main__":
    main()
