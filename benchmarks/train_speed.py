"""Training-step speed: seconds per step, peak memory and where a step's time goes (any case study; drone2d by default).

Cases: the paper profile's network at 65K PDE + 10K data points (in one batch, in 8 micro-batches, and with the
default ``train.micro_batches``: auto), and the pipeline's cpu profile. Each case runs in a fresh subprocess (its
own peak RSS), one warm-up step then ``--steps`` timed ones; the CPU time of the process is reported beside the
wall time (at one thread on a shared machine the CPU time is the steadier of the two).

``--ab OLD_TREE`` times another checkout of the code (e.g. ``git archive HEAD | tar -x -C /tmp/old``) against this
one, case by case, old and new interleaved ``--repeats`` times, and prints medians and ratios. A tree whose config
has no ``auto`` micro-batches runs its default (one batch) for the auto case; ``--new-only CASE`` skips the old
tree for a case and compares it with the first case's old time (the auto case against the old one batch).
``--breakdown`` also times the parts of one step (no micro-batching): forward with the input gradient, the PDE
loss's backward, the data loss's forward + backward, and Adam. Run:
    .venv/bin/python benchmarks/train_speed.py --system quadrotor --threads 1 --steps 3 --ab /tmp/old
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ["train.pde_points=65000", "train.data_points=10000"]
CASES = {  # name -> (profile, --set items)
    "paper, one batch": ("paper", [*PAPER, "train.micro_batches=1"]),
    "paper, 8 micro-batches": ("paper", [*PAPER, "train.micro_batches=8"]),
    "paper, default (auto)": ("paper", PAPER),
    "cpu profile, one batch": ("cpu", ["train.micro_batches=1"]),
    "cpu profile, default (auto)": ("cpu", []),
}


def sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def child(case: str, steps: int, threads: int, device: str, system: str, tree: Path, breakdown: bool) -> dict:
    sys.path.insert(0, str(tree))  # the code under test (this checkout or --ab's)
    import torch

    from reachcli.config import load_config
    from reachcli.method import losses, train
    from reachcli.method.labels import LabelSet
    from reachcli.method.model import build_model
    from reachcli.run.checkpoint import TrainState
    from reachcli.run.stages import build_system

    torch.set_num_threads(threads)
    profile, sets = CASES[case]
    try:
        cfg = load_config(ROOT / "pipelines" / f"{system}.yaml", profile, sets, device=device)
    except Exception:  # noqa: BLE001 - an older tree without micro_batches = auto: its default
        cfg = load_config(ROOT / "pipelines" / f"{system}.yaml", profile,
                          [s for s in sets if "micro_batches" not in s], device=device)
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
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        train.train_step(model, opt, cfg, state, labels, mid, g)
    sync(device)
    step_s, cpu_s = (time.perf_counter() - t0) / steps, (time.process_time() - c0) / steps
    parts = {}
    if breakdown:  # the parts of one step, timed one by one (no micro-batching)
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
            "micro": cfg.train.micro_batches, "step_s": step_s, "cpu_s": cpu_s, "parts": parts, "peak_mib": peak,
            "gpu_mib": gpu}


def run_child(a, case: str, tree: Path) -> dict:
    cmd = [sys.executable, __file__, "--child", case, "--steps", str(a.steps), "--threads", str(a.threads),
           "--device", a.device, "--system", a.system, "--tree", str(tree)] + (["--breakdown"] if a.breakdown else [])
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--cases", nargs="+", default=list(CASES))
    ap.add_argument("--system", default="drone2d")
    ap.add_argument("--ab", type=Path, help="another checkout to time against this one, interleaved")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--breakdown", action="store_true")
    ap.add_argument("--new-only", nargs="*", default=[], help="cases to time in this checkout alone (with --ab)")
    ap.add_argument("--tree", type=Path, default=ROOT, help=argparse.SUPPRESS)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child, a.steps, a.threads, a.device, a.system, a.tree, a.breakdown)))
        return
    head = (f"training step (curriculum: PDE + lambda x data, lambda updated), {a.system}, {a.threads} threads, "
            f"{a.device}")
    if a.ab is None:
        rows = [run_child(a, case, ROOT) for case in a.cases]
        print(head)
        print(f"{'case':<30} {'s/step':>7} {'cpu s':>7} {'micro':>6} {'peak MiB':>9}   breakdown (s)")
        for r in rows:
            br = ", ".join(f"{k} {v:.3f}" for k, v in r["parts"].items())
            print(f"{r['case']:<30} {r['step_s']:>7.3f} {r['cpu_s']:>7.3f} {r['micro']!s:>6} "
                  f"{r['peak_mib']:>9.0f}   {br}")
        return
    res: dict = {(c, w): [] for c in a.cases for w in ("old", "new")}
    for rep in range(a.repeats):
        for case in a.cases:
            for which, tree in (("old", a.ab), ("new", ROOT)) if rep % 2 == 0 else (("new", ROOT), ("old", a.ab)):
                if which == "old" and case in a.new_only:
                    continue
                r = run_child(a, case, tree)
                res[(case, which)].append(r)
                print(f"  repeat {rep + 1}, {case}, {which}: {r['step_s']:.3f} s wall, {r['cpu_s']:.3f} s cpu",
                      file=sys.stderr, flush=True)
    print(head + f"; medians of {a.repeats} interleaved runs of {a.steps} steps; old = {a.ab}")
    print(f"{'case':<30} {'old s':>7} {'new s':>7} {'ratio':>6} {'old cpu':>8} {'new cpu':>8} {'ratio':>6} "
          f"{'new MiB':>8}")
    for case in a.cases:
        n = res[(case, "new")]
        nw, nc = statistics.median(r["step_s"] for r in n), statistics.median(r["cpu_s"] for r in n)
        o = res[(case, "old")] or res[(a.cases[0], "old")]  # a new-only case: against the first case's old
        ow, oc = statistics.median(r["step_s"] for r in o), statistics.median(r["cpu_s"] for r in o)
        print(f"{case:<30} {ow:>7.3f} {nw:>7.3f} {ow / nw:>5.2f}x {oc:>8.3f} {nc:>8.3f} {oc / nc:>5.2f}x "
              f"{max(r['peak_mib'] for r in n):>8.0f}")


if __name__ == "__main__":
    main()
