"""The grid solver's two paths side by side in one process: the generic Hamiltonian (the costate stacked) and the
control-affine fast path (f0, G and the control box evaluated once), compiled, on drone2d at the cpu profile's
domain and settings; each solved twice in alternation (the second with the compile cache warm), timed after its
third step, and compared value for value.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/groundtruth_speed.py --threads 2 --grid 236x171x13
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from reachcli.config import load_config
from reachcli.method import groundtruth as gt
from reachcli.run.stages.common import build_system


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--grid", default="236x171x13", help="points per dimension (the cpu profile: 471x341x25)")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config("pipelines/drone2d.yaml", "cpu")
    system = build_system(cfg)
    gcfg = cfg.ground_truth
    gcfg.grid = [int(n) for n in args.grid.split("x")]
    grid = gt.make_grid(system, gcfg, "cpu", getattr(torch, gcfg.dtype))
    print(f"drone2d {args.grid}, {args.threads} threads, compile {gcfg.compile}, {gcfg.scheme}, {gcfg.dissipation}")
    values = {}
    for rep in range(args.repeats):
        for fast in (False, True):
            mark = {}

            def on_step(s, k, mark=mark):
                if k == 3:
                    mark["t3"] = time.perf_counter()
                mark["k"] = k

            start = time.perf_counter()
            _, v, stats = gt.solve(system, grid, gcfg, on_step=on_step, fast=fast)
            wall = time.perf_counter() - start
            steady = time.perf_counter() - mark["t3"]
            values[fast] = v
            print(f"repeat {rep} {stats['path']:>7}: wall {wall:.1f} s, after step 3 {steady:.1f} s "
                  f"({1e3 * steady / (mark['k'] - 3):.1f} ms/step, {stats['steps']} steps), "
                  f"compiled {stats['compiled']}", flush=True)
    diff = float(np.abs(values[True] - values[False]).max())
    scale = float(np.abs(values[False]).max())
    print(f"max |V_affine - V_generic| over every stored time: {diff:.3g} (max |V| {scale:.3g})")


if __name__ == "__main__":
    main()
