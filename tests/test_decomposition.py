"""The exact pubsub ground truth by decomposition, against a direct 3-D grid solution and (N - 1) V_2D."""

from __future__ import annotations

import pytest
import torch

from reachcli.config import GroundTruthConfig
from reachcli.method import decomposition as dcp
from reachcli.method import groundtruth as gt
from reachcli.method.valuefn import GridValueFunction
from systems import get_system


def _cfg(n: int, dims: int, save_every: float) -> GroundTruthConfig:
    # the box [-1, 1]^n is invariant under every control, so no value leans on the grid's edge
    return GroundTruthConfig(grid=[n] * dims, domain=[[-1.0, 1.0]] * dims, scheme="eno2", dissipation="local",
                             save_every=save_every, dtype="float64", compile=False)


@pytest.fixture(scope="module")
def pubsub3():
    s = get_system("pubsub", {"n": 3})
    axes, times, w, _, _ = dcp.solve_pairs(s, _cfg(25, 2, 0.01), "cpu", torch.float64)
    return s, dcp.DecomposedValueFunction(s, axes, times, w, dtype=torch.float64)


@pytest.mark.slow
def test_decomposition_matches_a_direct_3d_grid_solution(pubsub3):
    s, vf = pubsub3
    grid = gt.make_grid(s, _cfg(25, 3, 0.05), "cpu", torch.float64)
    times, values, _ = gt.solve(s, grid, _cfg(25, 3, 0.05))
    direct = GridValueFunction(s, [a.numpy() for a in grid.axes], times, values, dtype=torch.float64)
    x = s.sample_states(20000, torch.Generator().manual_seed(0), dtype=torch.float64)
    for t in (0.0, 0.5):
        tt = torch.full((len(x),), t, dtype=torch.float64)
        a, b = vf.value(tt, x), direct.value(tt, x)
        # both on the same 25-point spacing: the two discretisations differ by ~1e-3 on values in [-0.06, 0.55]
        assert float((a - b).abs().max()) < 0.01
        assert float((a - b).abs().mean()) < 5e-4
        assert float(((a < 0) != (b < 0)).double().mean()) < 0.005


def test_value_at_the_horizon_is_the_target_and_decreases_with_time_to_go(pubsub3):
    s, vf = pubsub3
    x = s.sample_states(5000, torch.Generator().manual_seed(1), dtype=torch.float64)
    big_t = torch.full((len(x),), 1.0, dtype=torch.float64)
    h = 2 / 24  # bilinear interpolation of x0^2/2 + xi^2/2 errs by at most h^2/8 per term, on 2 pairs
    assert float((vf.value(big_t, x) - s.boundary(x)).abs().max()) <= 2 * 2 * h**2 / 8 + 1e-12
    prev = vf.value(big_t, x)
    for t in (0.87, 0.5, 0.333, 0.0):  # a reach value can only fall as the time-to-go grows
        v = vf.value(torch.full((len(x),), t, dtype=torch.float64), x)
        assert bool((v <= prev + 1e-12).all())
        prev = v


def test_symmetric_slice_is_n_minus_1_times_the_2d_tube():
    s = get_system("pubsub")  # N = 40
    axes, times, w, _, dec = dcp.solve_pairs(s, _cfg(41, 2, 0.01), "cpu", torch.float64)
    vf = dcp.DecomposedValueFunction(s, axes, times, w, dtype=torch.float64)
    pair = dec["subsystem"]
    grid = gt.make_grid(pair, _cfg(41, 2, 0.01), "cpu", torch.float64)
    t2, v2, _ = gt.solve(pair, grid, _cfg(41, 2, 0.01))  # the tube: min with l after every step
    tube = GridValueFunction(pair, [a.numpy() for a in grid.axes], t2, v2, dtype=torch.float64)
    g = torch.Generator().manual_seed(2)
    plane = pair.sample_states(5000, g, dtype=torch.float64)
    x = torch.cat([plane[:, :1], plane[:, 1:].expand(-1, 39)], 1)
    z = torch.zeros(len(x), dtype=torch.float64)
    a, b = vf.value(z, x), 39 * tube.value(z, plane)
    assert float((a - b).abs().max()) < 0.05 and float((a - b).abs().mean()) < 5e-3  # values span [-1.2, 37]
    # off the slice the sum of the subscribers' 2-D tubes is only a lower bound (min of a sum >= sum of mins)
    y = s.sample_states(5000, g, dtype=torch.float64)
    lower = sum(tube.value(z, torch.stack([y[:, 0], y[:, i]], 1)) for i in range(1, 40))
    assert bool((vf.value(z, y) >= lower - 0.02).all())
