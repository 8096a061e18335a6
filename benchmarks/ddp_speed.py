"""Data-parallel training speed: curriculum steps/s at K = 1 (one process) and K = 2 (torchrun, Gloo), one
thread per rank, the same global batch; and the all-reduce volume per step, for projecting GPU scaling.

Each K runs the real ``reach curriculum`` (no refinement, so only steps are timed) from one pretrain
checkpoint; steps/s is the metrics log's last ``steps_per_s`` (steps after the first, divided by their
wall time). Run (a quiet machine: K = 2 needs both cores):
    .venv/bin/python benchmarks/ddp_speed.py [--system quadrotor] [--profile cpu] [--steps 60] [--set k=v ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def reach(args: list[str], k: int = 1) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "REACH_NO_PROGRESS": "1"}
    head = [sys.executable, "-m", "reachcli.cli"] if k == 1 else [
        sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={k}", "-m", "reachcli.cli"]
    r = subprocess.run([*head, *args], cwd=ROOT, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"failed: {' '.join(args[:1])}\n{r.stderr[-2000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="quadrotor")
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--set", dest="sets", action="append", default=[])
    a = ap.parse_args()
    sets = [x for s in [*a.sets, "mpc.num_states=200", "mpc.batch_size=100", "pretrain.steps=1",
                        f"curriculum.steps={a.steps}", "curriculum.refine=false",
                        f"train.log_every={max(1, a.steps // 4)}"] for x in ("--set", s)]
    common = ["--config", str(ROOT / "pipelines" / f"{a.system}.yaml"), "--profile", a.profile, *sets]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        reach(["gen-mpc", *common, "--out", str(d / "mpc.h5")])
        reach(["bootstrap", *common, "--input", str(d / "mpc.h5"), "--out", str(d / "boot.h5")])
        reach(["pretrain", *common, "--input", str(d / "boot.h5"), "--out", str(d / "pre.pt")])
        import torch

        params = sum(v.numel() for k, v in torch.load(d / "pre.pt", weights_only=True)["model"].items()
                     if k.startswith("net."))
        rows = []
        for k in a.ranks:
            out = d / f"k{k}.pt"
            reach(["curriculum", *common, "--checkpoint", str(d / "pre.pt"), "--input", str(d / "boot.h5"),
                   "--out", str(out)], k)
            last = json.loads(out.with_name(out.stem + ".metrics.jsonl").read_text().splitlines()[-1])
            rows.append((k, last["steps_per_s"]))
    volume = 2 * params * 4  # the PDE and the data gradients, float32, summed separately for lambda
    print(f"{a.system} {a.profile}: {params:,} network parameters; all-reduce {volume / 1e6:.2f} MB per step "
          "(ring: 2 (K - 1) / K of it through each link)")
    base = rows[0][1]
    for k, rate in rows:
        print(f"  K = {k}: {rate:.2f} steps/s ({rate / base:.2f}x K = {rows[0][0]}), one thread per rank")


if __name__ == "__main__":
    main()
