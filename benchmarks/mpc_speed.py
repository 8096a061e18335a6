"""gen-mpc + bootstrap speed with the paper's settings (drone2d: N = 100, R = 10, dt = 0.02; --system quadrotor).

Prints initial states/s, labels/s after bootstrap and peak memory, at |D_MPC| = 300 and 10,000 (batches
of up to 1,000 with the reference's random horizons) and, for a negative size, that many states in one
batch with every state at the full horizon T (the side-by-side figures of ../shared/PERF_NOTES.md).
Each size runs in a fresh subprocess so its peak RSS is its own. To compare two versions of the MPC in
one process, interleaved, use benchmarks/mpc_ab.py. Run:
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/mpc_speed.py --system drone2d --sizes -1000 --threads 1
    .venv/bin/python benchmarks/mpc_speed.py [--sizes 300 10000] [--threads 2] [--device cpu]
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


def child(size: int, threads: int, device: str, system: str, profile: str) -> dict:
    import torch

    from reachcli.config import load_config
    from reachcli.method.labels import mpc
    from reachcli.method.labels.bootstrap import bootstrap_labels
    from reachcli.run.stages import build_system

    torch.set_num_threads(threads)
    full = size < 0  # a negative size: one batch, every state at the full horizon T
    size = abs(size)
    batch = size if full else (min(size, 1000) if size > 300 else 100)
    cfg = load_config(ROOT / "pipelines" / f"{system}.yaml", profile,
                      [f"mpc.num_states={size}", f"mpc.batch_size={batch}"], device=device)
    s = build_system(cfg)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    mpc.generate(s, cfg.mpc.__class__(**{**cfg.mpc.__dict__, "num_states": 20, "batch_size": 20}), 0, device)
    t0 = time.perf_counter()
    res = mpc.generate(s, cfg.mpc, cfg.seed, device)
    t1 = time.perf_counter()
    t, x, v = bootstrap_labels(s, res["traj_x"], res["traj_t0"], cfg.mpc.dt)
    t2 = time.perf_counter()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"size": size if not full else f"{size} (full T)", "batch": batch, "mpc_s": t1 - t0,
            "boot_s": t2 - t1, "labels": len(t),
            "states_per_s": size / (t1 - t0), "labels_per_s": len(t) / (t2 - t0), "peak_mib": peak,
            "base_mib": base_rss, "threads": threads, "device": device}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[300, 10000, -1000],
                    help="|D_MPC| values; a negative one runs as one batch with every state at the full horizon")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--system", default="drone2d")
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child, a.threads, a.device, a.system, a.profile)))
        return
    rows = []
    for size in a.sizes:
        cmd = [sys.executable, __file__, f"--child={size}", "--threads", str(a.threads), "--device", a.device,
               "--system", a.system, "--profile", a.profile]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"gen-mpc {a.system} ({a.profile} profile), {a.threads} threads, device {a.device}")
    print(f"{'|D_MPC|':>14} {'batch':>6} {'mpc s':>7} {'states/s':>9} {'boot s':>7} {'labels':>8} {'labels/s':>9} "
          f"{'peak MiB':>9} {'(import)':>9}")
    for r in rows:
        print(f"{r['size']:>14} {r['batch']:>6} {r['mpc_s']:>7.2f} {r['states_per_s']:>9,.0f} {r['boot_s']:>7.3f} "
              f"{r['labels']:>8,} {r['labels_per_s']:>9,.0f} {r['peak_mib']:>9.0f} {r['base_mib']:>9.0f}")


if __name__ == "__main__":
    main()
