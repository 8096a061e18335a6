"""drone2d ground truth: has it converged, is the domain large enough, and what are the safe fractions?

Solves the HJB-VI on the pipeline's grid and on variants (half the resolution, twice the K points,
the box of interest alone as the domain), then compares V(x, 0) at uniform random states of the box:
max and mean |dV|, sign disagreement, and the share of states that a variant calls safe but the
reference does not ("looks safer"). Also prints the safe fraction V(x, 0) > 0 over the box and on
the K = 12 slice (paper: 26.22% over the box). Run:
    .venv/bin/python benchmarks/groundtruth_convergence.py [--profile cpu] [--samples 1000000]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from reachcli.config import load_config
from reachcli.method import groundtruth as gt
from reachcli.method.valuefn import GridValueFunction
from reachcli.run.stages import build_system

ROOT = Path(__file__).resolve().parents[1]


def run(cfg, overrides: list[str], label: str, x: torch.Tensor, x12: torch.Tensor):
    c = load_config(ROOT / "pipelines" / "drone2d.yaml", cfg.profile, overrides)
    s = build_system(c)
    grid = gt.make_grid(s, c.ground_truth, c.device, torch.float32)
    t0 = time.perf_counter()
    times, values, stats = gt.solve(s, grid, c.ground_truth)
    seconds = time.perf_counter() - t0
    vf = GridValueFunction(s, [a.cpu().numpy() for a in grid.axes], times, values)
    z = torch.zeros(len(x))
    v, v12 = vf.value(z, x), vf.value(z, x12)
    shape = "x".join(map(str, grid.shape))
    return {"label": label, "grid": shape, "points": grid.states().shape[0:-1].numel(), "spacing": grid.spacings,
            "seconds": seconds, "steps": stats["steps"], "v": v, "v12": v12,
            "safe": float((v > 0).float().mean()), "safe12": float((v12 > 0).float().mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--threads", type=int, default=2)
    cfg = ap.parse_args()
    torch.set_num_threads(cfg.threads)
    base = load_config(ROOT / "pipelines" / "drone2d.yaml", cfg.profile)
    s = build_system(base)
    x = s.sample_states(cfg.samples, torch.Generator().manual_seed(0))
    x12 = x.clone()
    x12[:, 2] = 12.0
    g = base.ground_truth.grid
    dom = base.ground_truth.domain
    half = [max(2, (n - 1) // 2 + 1) for n in g[:2]] + [g[2]]
    box = s.state_bounds.tolist()
    spacing = [(hi - lo) / (n - 1) for (lo, hi), n in zip(dom, g, strict=True)]
    box_grid = [int(round((hi - lo) / h)) + 1 for (lo, hi), h in zip(box, spacing, strict=True)]
    variants = [
        ([], "pipeline grid"),
        ([f"ground_truth.grid={half}"], "half resolution (z, vz)"),
        ([f"ground_truth.grid={[g[0], g[1], 2 * g[2] - 1]}"], "twice the K points"),
        ([f"ground_truth.grid={box_grid}", f"ground_truth.domain={box}"], "domain = the box only"),
    ]
    print(f"drone2d ground truth, profile {cfg.profile}, {cfg.samples:,} uniform states of the box, t = 0")
    print(f"{'variant':<26} {'grid':>13} {'points':>10} {'steps':>6} {'time s':>7} {'safe %':>7} {'K=12 %':>7} "
          f"{'max|dV|':>8} {'mean|dV|':>9} {'sign %':>7} {'safer %':>8}", flush=True)
    ref = None
    for overrides, label in variants:
        r = run(cfg, overrides, label, x, x12)
        ref = ref or r
        d = (r["v"] - ref["v"]).abs()
        sign = float(((r["v"] > 0) != (ref["v"] > 0)).float().mean()) * 100
        safer = float(((r["v"] > 0) & (ref["v"] <= 0)).float().mean()) * 100
        print(f"{r['label']:<26} {r['grid']:>13} {r['points']:>10,} {r['steps']:>6} {r['seconds']:>7.1f} "
              f"{100 * r['safe']:>7.2f} {100 * r['safe12']:>7.2f} {float(d.max()):>8.4f} {float(d.mean()):>9.5f} "
              f"{sign:>7.3f} {safer:>8.3f}", flush=True)
    print("dV, sign and safer compare each variant with the pipeline grid; 'safer': the variant says safe, "
          "the pipeline grid says unsafe.")


if __name__ == "__main__":
    main()
