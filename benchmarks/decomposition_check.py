"""The pubsub ground truth by decomposition: resolution, evaluation speed, and the check against 3-D.

1. N = 3 against a direct 3-D grid solution (the same scheme and spacing).
2. N = 40 at the pipeline's pair grid (101^2) against 201^2: the largest |dV|, MSE, sign changes,
   and the reachable fraction V(x, 0) < 0 of the box; evaluation speed (states/s).
3. The reference's sum of 2-D tubes against the decomposition, on and off the symmetric plane.
Run:  .venv/bin/python benchmarks/decomposition_check.py [--grid3 41] [--samples 100000]
"""

from __future__ import annotations

import argparse
import time

import torch

from reachcli.config import GroundTruthConfig
from reachcli.method import decomposition as dcp
from reachcli.method import groundtruth as gt
from reachcli.method.valuefn import GridValueFunction
from systems import get_system


def cfg(n: int, dims: int, save_every: float, scheme: str = "weno5", dtype: str = "float64",
        compile_: bool = False) -> GroundTruthConfig:
    return GroundTruthConfig(grid=[n] * dims, domain=[[-1.0, 1.0]] * dims, scheme=scheme, dissipation="local",
                             save_every=save_every, dtype=dtype, compile=compile_)


def pairs(system, n: int, save_every: float = 0.01, dtype=torch.float64):
    t0 = time.perf_counter()
    name = "float64" if dtype == torch.float64 else "float32"
    c = cfg(n, 2, save_every, dtype=name, compile_=n > 150)  # the fine grid's 3,000 steps: compiled
    axes, times, w, stats, dec = dcp.solve_pairs(system, c, "cpu", dtype)
    return dcp.DecomposedValueFunction(system, axes, times, w, dtype=dtype), time.perf_counter() - t0, dec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid3", type=int, default=41)
    ap.add_argument("--samples", type=int, default=100_000)
    a = ap.parse_args()
    g = torch.Generator().manual_seed(0)

    s3 = get_system("pubsub", {"n": 3})
    vf3, sec2, _ = pairs(s3, a.grid3)
    t0 = time.perf_counter()
    grid = gt.make_grid(s3, cfg(a.grid3, 3, 0.05), "cpu", torch.float64)
    times, values, _ = gt.solve(s3, grid, cfg(a.grid3, 3, 0.05))
    sec3 = time.perf_counter() - t0
    direct = GridValueFunction(s3, [x.numpy() for x in grid.axes], times, values, dtype=torch.float64)
    x = s3.sample_states(20000, g, dtype=torch.float64)
    print(f"1. N = 3, {a.grid3}^3 grid ({sec3:.0f} s) against pairs on {a.grid3}^2 ({sec2:.1f} s), WENO5")
    for t in (0.0, 0.5):
        tt = torch.full((len(x),), t, dtype=torch.float64)
        d = vf3.value(tt, x) - direct.value(tt, x)
        print(f"   t = {t}: max |dV| {float(d.abs().max()):.2e}, mean {float(d.abs().mean()):.2e}")

    s = get_system("pubsub")
    coarse, sec_c, dec = pairs(s, 101, dtype=torch.float32)
    fine, sec_f, _ = pairs(s, 201, dtype=torch.float32)
    x = s.sample_states(a.samples, g)
    z = torch.zeros(len(x))
    t0 = time.perf_counter()
    vc = coarse.value(z, x).double()
    rate = len(x) / (time.perf_counter() - t0)
    vf = fine.value(z, x).double()
    d = vc - vf
    flips = 100 * float(((vc < 0) != (vf < 0)).double().mean())
    print(f"2. N = 40: pairs on 101^2 ({sec_c:.0f} s) vs 201^2 ({sec_f:.0f} s): max |dV| {float(d.abs().max()):.2e}, "
          f"MSE {float((d ** 2).mean()):.2e}, sign differs on {flips:.3f}%")
    print(f"   reachable V(x, 0) < 0: {100 * float((vf < 0).double().mean()):.2f}% of the box; "
          f"evaluation {rate:,.0f} states/s")

    pair = dec["subsystem"]
    grid = gt.make_grid(pair, cfg(101, 2, 0.01, dtype="float32"), "cpu", torch.float32)
    t2, v2, _ = gt.solve(pair, grid, cfg(101, 2, 0.01, dtype="float32"))
    tube = GridValueFunction(pair, [q.numpy() for q in grid.axes], t2, v2)
    naive = sum(tube.value(z, torch.stack([x[:, 0], x[:, i]], 1)) for i in range(1, 40)).double()
    gap = vc - naive
    print(f"3. decomposition minus the reference's sum of 2-D tubes: min {float(gap.min()):.2e}, "
          f"max {float(gap.max()):.2e} (>= 0: the sum is a lower bound; = 0 when every pair's best tau is T)")


if __name__ == "__main__":
    main()
