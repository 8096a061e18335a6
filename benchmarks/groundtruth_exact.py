"""drone2d's grid truth (a groundtruth.h5) against its exact value (tests/toy_systems.py's drone2d_exact):
the mean / max absolute error and the true safe share on uniform states of the verification box, at t = 0.

    python benchmarks/groundtruth_exact.py artifacts/drone2d/cpu/groundtruth.h5 [--states 200000]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from toy_systems import drone2d_exact  # noqa: E402

from reachcli.run.load import load_value_function  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("truth")
    ap.add_argument("--states", type=int, default=200_000)
    a = ap.parse_args()
    vf = load_value_function(a.truth)
    s = vf.system
    x = s.sample_states(a.states, torch.Generator().manual_seed(0), dtype=torch.float64, verify=True)
    exact = drone2d_exact(x[:, 0], x[:, 1], x[:, 2], s.horizon)
    grid = vf.value(torch.zeros(a.states, dtype=torch.float64), x).double()
    err = (grid - exact).abs()
    rising = (x[:, 1] > 0) & (x[:, 2] > 0) & (x[:, 2] < s.gravity)
    share = float(rising.double().mean())
    print(f"{a.truth}: MAE {float(err.mean()):.4f}, max {float(err.max()):.3f}, mean signed "
          f"{float((grid - exact).mean()):+.4f}; rising with K < g (vz > 0, 0 < K < g, {share:.1%} of the box): "
          f"MAE {float(err[rising].mean()):.4f}; elsewhere {float(err[~rising].mean()):.4f}")
    print(f"safe share: grid {float((grid > 0).double().mean()):.2%}, exact {float((exact > 0).double().mean()):.2%}; "
          f"sign disagreements {float(((grid > 0) != (exact > 0)).double().mean()):.3%}")


if __name__ == "__main__":
    main()
