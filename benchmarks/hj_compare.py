"""Our torch grid HJ solver (``reachcli.method.groundtruth``) against ``hj_reachability`` on drone2d: run time and
differences.

Measures, on this machine's CPU, the wall time of ``groundtruth.solve`` with ``torch.compile`` (first solve, which
includes the compile, and a second solve) and eager (``ground_truth.compile=false``), loads the hj_reachability
solution written by ``benchmarks/hj_compare_jax.py`` on the same grid, checks that the grid points coincide, and
prints the largest and mean |V_ours - V_hj| at t = 0 (time-to-go 1.2 s) over the whole grid and inside the box of
interest (z in [-0.5, 3.5], vz in [-4, 4], all K), the largest difference over every stored time, and the fraction
of box points where the safe-set indicator V > 0 differs. torch.compile starts from an empty inductor cache unless
``--warm-cache``; the compiled solves (global, then local) run one after another in one process.

Two dissipation conventions are compared (see ``hj_compare_jax.py``): ours ``global`` (alpha maximised over the
grid) against hj with that grid maximum, ours ``local`` (alpha per grid point) against hj's stock
``global_lax_friedrichs`` (which is per grid point for control-affine dynamics), and ours ``global`` against hj's
stock one (the same word, two conventions). The dissipation is pinned with ``--set``-style overrides
(``pipelines/drone2d.yaml`` may choose either). ``--dtype float64`` (with the JAX half in x64 mode) separates
scheme differences from float32 round-off.

Run everything with ``benchmarks/hj_compare.sh [NZ NVZ NK [float32|float64]]``, or this half alone (after the
JAX half)::

    .venv/bin/python benchmarks/hj_compare.py --grid 41 49 3 --npz /tmp/hj_drone2d.npz
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

if "--warm-cache" not in sys.argv:  # a cold torch.compile: inductor's on-disk cache in a fresh folder
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="hj_compare_inductor_")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from reachcli.config import load_config  # noqa: E402
from reachcli.method import groundtruth as gt  # noqa: E402
from systems import get_system  # noqa: E402

DOMAIN = "[[-1, 4], [-12, 12], [0, 12]]"
BOX = {0: (-0.5, 3.5), 1: (-4.0, 4.0)}  # z, vz: the box of interest (all K)


def run_ours(grid: list[int], dtype: str, extra: list[str]) -> tuple[np.ndarray, np.ndarray, dict, float, gt.Grid]:
    """One ``groundtruth.solve`` on our grid and its wall time (grid set-up, compile and march)."""
    overrides = [f"ground_truth.grid=[{', '.join(map(str, grid))}]", f"ground_truth.domain={DOMAIN}",
                 f"ground_truth.dtype={dtype}", *extra]
    cfg = load_config("pipelines/drone2d.yaml", None, overrides).ground_truth
    system = get_system("drone2d")
    start = time.perf_counter()
    g = gt.make_grid(system, cfg, "cpu", getattr(torch, cfg.dtype))
    times, values, stats = gt.solve(system, g, cfg)
    return times, values, stats, time.perf_counter() - start, g


def box_mask(axes: list[np.ndarray]) -> np.ndarray:
    mask = np.ones([len(a) for a in axes], dtype=bool)
    for i, (lo, hi) in BOX.items():
        inside = (axes[i] >= lo - 1e-5) & (axes[i] <= hi + 1e-5)
        shape = [1] * len(axes)
        shape[i] = len(axes[i])
        mask &= inside.reshape(shape)
    return mask


def compare(ours: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> dict:
    """``ours``/``ref``: [n_times, *grid] indexed by time-to-go 0, 0.1, .., T (t = 0 is the last slice)."""
    d = np.abs(ours.astype(np.float64) - ref.astype(np.float64))
    d0 = d[-1]
    return {
        "max_all": d0.max(), "max_box": d0[mask].max(), "mean_box": d0[mask].mean(),
        "max_all_times": d.max(), "sign_box": np.mean((ours[-1] > 0)[mask] != (ref[-1] > 0)[mask]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, nargs=3, default=[101, 161, 13], metavar=("NZ", "NVZ", "NK"))
    parser.add_argument("--npz", default="/tmp/hj_drone2d.npz", help="hj_compare_jax.py output (default: %(default)s)")
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    parser.add_argument("--warm-cache", action="store_true",
                        help="keep inductor's usual on-disk cache (default: a fresh one: the first compile is cold)")
    args = parser.parse_args()
    ref = np.load(args.npz)
    hj_values = {k[len("values_"):]: ref[k] for k in ref.files if k.startswith("values_")}
    first = next(iter(hj_values.values()))
    if list(first.shape[1:]) != args.grid or str(ref["dtype"]) != args.dtype:
        raise SystemExit(f"{args.npz} holds a {first.shape[1:]} {ref['dtype']} grid, not {args.grid} {args.dtype}")

    glob, local = "ground_truth.dissipation=global", "ground_truth.dissipation=local"
    comp, eager = "ground_truth.compile=true", "ground_truth.compile=false"
    runs = {}
    runs["global compiled, 1st"] = run_ours(args.grid, args.dtype, [glob, comp])
    runs["global compiled, 2nd"] = run_ours(args.grid, args.dtype, [glob, comp])
    runs["global eager"] = run_ours(args.grid, args.dtype, [glob, eager])
    runs["local compiled"] = run_ours(args.grid, args.dtype, [local, comp])

    times, values, stats, _, g = runs["global compiled, 1st"]
    axes = [a.numpy() for a in g.axes]
    point_gap = max(float(np.abs(a - ref[f"axis_{i}"]).max()) for i, a in enumerate(axes))
    spacing_gap = max(abs(s - float(h)) for s, h in zip(g.spacings, ref["spacings"], strict=True))
    time_gap = float(np.abs((times[0] - times) - (-ref["hj_times"])).max())
    for name, run in runs.items():
        if name.startswith("global") and not np.array_equal(run[1], values):
            print(f"note: '{name}' differs from the first compiled solve by {np.abs(run[1] - values).max():.3g}")
    mask = box_mask(axes)

    n = "x".join(map(str, args.grid))
    print(f"\ndrone2d, grid {n} ({np.prod(args.grid)} points, {stats['steps']} steps of dt {stats['max_dt']:.6f}),"
          f" {args.dtype}, CPU: {os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads),"
          f" {', '.join(map(str, ref['versions']))}")
    print(f"grid points: max |ours - hj| = {point_gap:.3g}; spacings {spacing_gap:.3g};"
          f" stored times (time-to-go) {time_gap:.3g}")
    print("\n| solver | run | seconds |\n|---|---|---|")
    for name, run in runs.items():
        print(f"| ours | {name} | {run[3]:.2f} |")
    for name in hj_values:
        first, second = ref[f"seconds_{name}"]
        print(f"| hj ({name}) | 1st call (with JIT) | {first:.2f} |")
        print(f"| hj ({name}) | 2nd call | {second:.2f} |")

    pairs = [("ours global vs hj gridmax (matched)", "global compiled, 1st", "gridmax"),
             ("ours local vs hj stock (matched)", "local compiled", "stock"),
             ("ours global vs hj stock (both named global)", "global compiled, 1st", "stock")]
    print("\n| comparison, t = 0 | max abs diff, grid | max abs diff, box | mean abs diff, box "
          "| max abs diff, all times | sign differs, box |\n|---|---|---|---|---|---|")
    for label, ours, hjname in pairs:
        if hjname not in hj_values:
            continue
        c = compare(runs[ours][1], hj_values[hjname], mask)
        print(f"| {label} | {c['max_all']:.3e} | {c['max_box']:.3e} | {c['mean_box']:.3e} "
              f"| {c['max_all_times']:.3e} | {100 * c['sign_box']:.3f} % |")


if __name__ == "__main__":
    main()
