"""The compiled grid solver against the eager one, at the settings users run (ground_truth.compile: true), for
every system with a grid truth; and drone2d's compiled truth at the cpu profile's spacing against its exact value.

A grid truth once changed by 0.23 under torch.compile (inductor miscompiled the costate's in-place column
writes, reachcli.method.groundtruth.hamiltonian_rate) while every solver test ran eager: these tests compile.
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from toy_systems import drone2d_exact

from reachcli.config import load_config
from reachcli.method import decomposition
from reachcli.method import groundtruth as gt
from reachcli.method.valuefn import GridValueFunction
from reachcli.run.stages.common import build_system

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow  # each compiles a solver step (15-55 s cold)

# each case's cpu settings on a small grid over the same domain: (config, grid)
CASES = {
    "drone2d": ("pipelines/drone2d.yaml", [40, 35, 3]),
    "dubins3d": ("examples/dubins3d.yaml", [25, 25, 12]),
    "pubsub-pair": ("pipelines/pubsub.yaml", [31, 31]),
    "air3d": ("pipelines/air3d.yaml", [25, 25, 12]),  # a game: the disturbance's terms compiled too
    "dubins-reach-avoid": ("examples/dubins_reach_avoid.yaml", [26, 26, 12]),  # the obstacle's max every step
}


def _solve(config, grid, compile_: bool, fast: bool = True):
    cfg = load_config(ROOT / config, "cpu")
    system = build_system(cfg)
    gcfg = replace(cfg.ground_truth, grid=grid, compile=compile_)
    dtype = getattr(torch, gcfg.dtype)
    if system.decomposition() is not None:
        _, times, values, stats, _ = decomposition.solve_pairs(system, gcfg, "cpu", dtype, fast=fast)
    else:
        times, values, stats = gt.solve(system, gt.make_grid(system, gcfg, "cpu", dtype), gcfg, fast=fast)
    return times, values, stats


@pytest.mark.parametrize("case", list(CASES))
def test_the_compiled_solver_equals_the_eager_one(case):
    """What users run (compile on, the control-affine fast path) against the plain path (eager, the generic
    Hamiltonian): the same V at every stored time, to 1e-5 of max |V|; and the run did compile on the fast path
    (a silent fallback to eager, or to the generic path, would make this test pass for nothing)."""
    config, grid = CASES[case]
    t_on, v_on, s_on = _solve(config, grid, True)
    t_off, v_off, s_off = _solve(config, grid, False, fast=False)
    assert s_on["compiled"] and not s_off["compiled"]
    assert (s_on["path"], s_off["path"]) == ("affine", "generic")
    np.testing.assert_array_equal(t_on, t_off)
    scale = float(np.abs(v_off).max())
    err = np.abs(v_on - v_off).reshape(len(t_on), -1).max(1)
    assert float(err.max()) <= 1e-5 * scale, (case, err.tolist(), scale)
    if case == "drone2d":  # the generic path compiled: what a system with its own Hamiltonian runs
        t_gen, v_gen, s_gen = _solve(config, grid, True, fast=False)
        assert s_gen["compiled"] and s_gen["path"] == "generic"
        assert float(np.abs(v_gen - v_off).max()) <= 1e-5 * scale


def test_drone2d_cpu_truth_matches_the_exact_value():
    """drone2d's truth as `reach ground-truth --profile cpu` computes it (its grid spacing dz = 0.05, dvz = 0.1,
    domain, WENO5, local dissipation, float32, compiled) against drone2d_exact at t = 0 on uniform states of the
    box: mean absolute error <= 0.01. K is never differentiated (dK = 0: each K slice is its own 2-D problem), so
    the grid keeps three K slices (0, 6, 12) and the states lie on them: K = 6 holds the rising drones that
    cannot hover (down-then-up thrust, the grid's largest errors), 0 free fall, 12 the cases that hover."""
    cfg = load_config(ROOT / "pipelines/drone2d.yaml", "cpu")
    system = build_system(cfg)
    gcfg = cfg.ground_truth
    assert gcfg.compile and gcfg.grid[:2] == [471, 341]  # the profile's settings, as users run them
    gcfg = replace(gcfg, grid=[471, 341, 3], domain=[*gcfg.domain[:2], [0.0, 12.0]])
    grid = gt.make_grid(system, gcfg, "cpu", torch.float32)
    times, values, stats = gt.solve(system, grid, gcfg)
    assert stats["compiled"]
    vf = GridValueFunction(system, [a.numpy() for a in grid.axes], times, values, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    x = system.sample_states(8000, g, dtype=torch.float64, verify=True)
    x[:, 2] = torch.tensor([0.0, 6.0, 12.0], dtype=torch.float64)[torch.randint(0, 3, (8000,), generator=g)]
    exact = drone2d_exact(x[:, 0], x[:, 1], x[:, 2], 1.2)
    err = (vf.value(torch.zeros(8000, dtype=torch.float64), x) - exact).abs()
    per_k = {k: float(err[x[:, 2] == k].mean()) for k in (0.0, 6.0, 12.0)}
    assert float(err.mean()) <= 0.01, per_k
