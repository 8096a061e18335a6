"""Training-step speed: steps/s, peak memory and where a step's time goes (any case study; drone2d by default).

Cases: the paper's 3 x 512 network at 65K PDE + 10K data points, and the pipeline's cpu profile.
The breakdown times the parts of one curriculum step separately: the forward pass with the input
gradient (create_graph), the PDE loss's backward pass, the data loss's forward + backward pass, and
Adam. Lambda's rule needs the two per-loss gradients, which the step then combines, so it costs no
third backward pass. Each case runs in a fresh subprocess (its own peak RSS). Run:
    .venv/bin/python benchmarks/train_speed.py [--system drone2d|quadrotor|pubsub] [--steps 5] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASES = {
    "paper 3x512, 65K+10K": ["model.width=512", "train.pde_points=65000", "train.data_points=10000"],
    "paper 3x512, 65K+10K, 8 micro-batches": ["model.width=512", "train.pde_points=65000",
                                              "train.data_points=10000", "train.micro_batches=8"],
    "cpu profile": [],
}


def sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def child(case: str, steps: int, threads: int, device: str, system: str = "drone2d") -> dict:
    import torch

    from reachcli import losses, train
    from reachcli.artifacts import LabelSet
    from reachcli.checkpoint import TrainState
    from reachcli.config import load_config
    from reachcli.model import build_model
    from reachcli.stages import build_system

    torch.set_num_threads(threads)
    profile = "cpu"
    cfg = load_config(ROOT / "pipelines" / f"{system}.yaml", profile, CASES[case], device=device)
    s = build_system(cfg)
    dev = torch.device(device)
    torch.manual_seed(0)
    model = build_model(s, cfg.model, dev)
    opt = train.make_optimizer(model, cfg.train.lr)
    g = torch.Generator(device=dev).manual_seed(0)
    n = 20000
    x = s.sample_states(n, torch.Generator().manual_seed(1))
    lab = LabelSet(t=torch.rand(n).numpy() * s.horizon, x=x.numpy(), v=s.boundary(x).numpy())
    labels = train.Labels(lab, dev)
    state = TrainState(phase="curriculum")
    mid = 0.5 * s.horizon  # the curriculum half-way: PDE points over [mid - 10%, T]
    train.train_step(model, opt, cfg, state, labels, mid, g)  # warm-up
    sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        train.train_step(model, opt, cfg, state, labels, mid, g)
    sync(device)
    step_s = (time.perf_counter() - t0) / steps
    # the parts of one step, timed one by one (no micro-batching)
    params = list(model.parameters())
    parts = {"forward + input gradient": 0.0, "PDE backward": 0.0, "data forward + backward": 0.0, "Adam": 0.0}
    for _ in range(max(1, steps // 2)):
        t_p, x_p = train.sample_pde(s, cfg.train.pde_points, mid, 0.1, g, dev)
        a = time.perf_counter()
        v, dvdt, dvdx = model.value_and_grads(t_p, x_p)
        lp = losses.pde_loss(losses.pde_residual(s, x_p, v, dvdt, dvdx))
        sync(device)
        b = time.perf_counter()
        gp = torch.autograd.grad(lp, params)
        sync(device)
        c = time.perf_counter()
        t_d, x_d, y_d = labels.sample(cfg.train.data_points, mid, g)
        gd = torch.autograd.grad(losses.data_loss(model(t_d, x_d), y_d), params)
        sync(device)
        d = time.perf_counter()
        for p, u, w in zip(params, gp, gd, strict=True):
            p.grad = u + w
        opt.step()
        opt.zero_grad()
        sync(device)
        e = time.perf_counter()
        for k, dt in zip(parts, (b - a, c - b, d - c, e - d), strict=True):
            parts[k] += dt / max(1, steps // 2)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    gpu = torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda") else 0.0
    return {"case": case, "width": cfg.model.width, "pde": cfg.train.pde_points, "data": cfg.train.data_points,
            "micro": cfg.train.micro_batches, "step_s": step_s, "parts": parts, "peak_mib": peak, "gpu_mib": gpu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--cases", nargs="+", default=list(CASES))
    ap.add_argument("--system", default="drone2d")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child, a.steps, a.threads, a.device, a.system)))
        return
    rows = []
    for case in a.cases:
        cmd = [sys.executable, __file__, "--child", case, "--steps", str(a.steps), "--threads", str(a.threads),
               "--device", a.device, "--system", a.system]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"training step (curriculum: PDE + lambda x data, lambda updated), {a.system}, {a.threads} threads, "
          f"{a.device}")
    print(f"{'case':<40} {'s/step':>7} {'steps/s':>8} {'peak MiB':>9} {'GPU MiB':>8}   breakdown (s)")
    for r in rows:
        br = ", ".join(f"{k} {v:.3f}" for k, v in r["parts"].items())
        print(f"{r['case']:<40} {r['step_s']:>7.3f} {1 / r['step_s']:>8.2f} {r['peak_mib']:>9.0f} {r['gpu_mib']:>8.0f}"
              f"   {br}")


if __name__ == "__main__":
    main()
