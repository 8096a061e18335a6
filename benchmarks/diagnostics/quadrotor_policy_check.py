"""How safe is the learned quadrotor policy from the MPC's own initial states? (a quick training experiment)

Trains pretrain + an 8,000-step curriculum from artifacts/quadrotor/cpu/boot.h5 with extra --set
items, then rolls the learned safe policy out (dt 0.01, RK4) from the first 1,000 full-horizon MPC
states of artifacts/quadrotor/cpu/mpc.h5 and prints the fraction that stays safe, and the fraction
the MPC keeps safe but the policy does not. Run (after make quadrotor):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnostics/quadrotor_policy_check.py NAME [model.omega=10 ...]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from reachcli.config import load_config
from reachcli.method.rollout import rollout_costs
from reachcli.run import stages
from reachcli.run.artifacts import read_labels
from reachcli.run.load import load_value_function

ROOT = Path(__file__).resolve().parents[2]
CASE = ROOT / "artifacts" / "quadrotor" / "cpu"


def main() -> None:
    name, sets = sys.argv[1], sys.argv[2:]
    d = CASE / "policy_check" / name
    d.mkdir(parents=True, exist_ok=True)
    cfg = load_config(ROOT / "pipelines" / "quadrotor.yaml", "cpu", ["curriculum.steps=8000", *sets])
    boot = CASE / "boot.h5"
    t0 = time.time()
    if not (d / "pre.pt").exists():
        stages.pretrain(cfg, boot, d / "pre.pt")
    if not (d / "cur.pt").exists():
        stages.curriculum(cfg, boot, d / "pre.pt", d / "cur.pt")
    s = stages.build_system(cfg)
    lab = read_labels(CASE / "mpc.h5", s)
    keep = np.abs(lab.t) < 1e-6  # the states of the full-horizon batch
    x, y = torch.as_tensor(lab.x[keep][:1000]), torch.as_tensor(lab.v[keep][:1000])
    for f in ("pre.pt", "cur.pt"):
        vf = load_value_function(d / f)
        cost = rollout_costs(s, vf, x, 0.01, 100000, "rk4")
        safe = cost > 0
        print(f"{name} {f}: policy safe {float(safe.float().mean()):.3f}, MPC safe but policy fails "
              f"{float(((y > 0) & ~safe).float().mean()):.3f}, ({(time.time() - t0) / 60:.1f} min)", flush=True)


if __name__ == "__main__":
    main()
