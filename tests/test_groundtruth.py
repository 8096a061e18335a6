"""Grid solver: analytic double-integrator values, drone2d points known by hand, interpolation."""

import numpy as np
import pytest
import torch
from toy_systems import DoubleIntegrator

from reachcli import groundtruth as gt
from reachcli.config import GroundTruthConfig, load_config
from reachcli.errors import ReachError
from reachcli.valuefn import GridValueFunction
from systems import Drone2D


def solve(system, grid, domain, **kw):
    cfg = GroundTruthConfig(grid=grid, domain=domain, compile=False, save_every=0.1, **kw)
    g = gt.make_grid(system, cfg, "cpu", torch.float64)
    times, values, stats = gt.solve(system, g, cfg)
    return GridValueFunction(system, [a.numpy() for a in g.axes], times, values, dtype=torch.float64), stats


def errors(system, vf, t, n=4000):
    x = system.sample_states(n, torch.Generator().manual_seed(0), dtype=torch.float64)
    tt = torch.full((n,), t, dtype=torch.float64)
    e = (vf.value(tt, x) - system.analytic_value(tt, x)).abs()
    return float(e.max()), float(e.mean())


# the domain holds every trajectory from the box [-1, 2] x [-2, 2] over T = 1
DOMAIN = [[-3.5, 4.5], [-3.5, 3.5]]


@pytest.mark.parametrize("mode", ["avoid", "reach"])
def test_double_integrator_against_the_analytic_value(mode):
    s = DoubleIntegrator(mode)
    vf, stats = solve(s, [161, 141], DOMAIN)
    for t in (0.0, 0.5):
        emax, emean = errors(s, vf, t)
        # first order at the value's kinks: a few cells of error at worst, far less on average
        assert emax < 0.06 and emean < 0.006, (t, emax, emean)
    assert stats["steps"] > 10


@pytest.mark.slow
def test_weno5_beats_first_order_and_converges():
    s = DoubleIntegrator("avoid")
    coarse, _ = solve(s, [81, 71], DOMAIN)
    fine, _ = solve(s, [161, 141], DOMAIN)
    low, _ = solve(s, [161, 141], DOMAIN, scheme="upwind1")
    eno, _ = solve(s, [161, 141], DOMAIN, scheme="eno2", dissipation="global")
    e_coarse, e_fine = errors(s, coarse, 0.0)[1], errors(s, fine, 0.0)[1]
    assert e_fine < 0.7 * e_coarse
    assert errors(s, fine, 0.0)[1] < errors(s, low, 0.0)[1]
    assert errors(s, eno, 0.0)[1] < 0.02


@pytest.mark.slow
def test_drone2d_points_known_by_hand():
    s = Drone2D()
    # K slices are independent (dK = 0): three of them, on the K values asked about
    vf, _ = solve(s, [146, 97, 3], [[-8.0, 6.5], [-16.0, 8.0], [0.0, 12.0]], dissipation="local")
    x = torch.tensor([
        [1.5, 0.0, 12.0],  # hovering mid-room with K = 12: can hold z = 1.5, so V = l = 1.5
        [1.5, -4.0, 0.0],  # K = 0 < g, falling fast: free fall hits the ground, V = l(z(T)) << 0
        [0.5, -3.0, 6.0],  # K < g, near the ground, falling: unsafe
        [2.9, 3.5, 12.0],  # rising fast just below the ceiling: unsafe even with full thrust down
        [1.5, 1.0, 12.0],  # mid-room, mild speed, full authority: safe
    ], dtype=torch.float64)
    v = vf.value(torch.zeros(5, dtype=torch.float64), x)
    assert v[0] == pytest.approx(1.5, abs=0.15)  # the ridge of V at z = 1.5 is smoothed by a cell or so
    z_t = 1.5 - 4.0 * 1.2 - 0.5 * 9.8 * 1.2**2  # free fall for the whole horizon
    assert v[1] == pytest.approx(z_t, abs=0.3)
    assert v[2] < -0.1 and v[3] < 0 and v[4] > 0.5
    # V never exceeds l and equals l at t = T
    grid_x = s.sample_states(2000, torch.Generator().manual_seed(1), dtype=torch.float64)
    assert bool((vf.value(torch.zeros(2000, dtype=torch.float64), grid_x) <= s.boundary(grid_x) + 1e-9).all())
    torch.testing.assert_close(vf.value(torch.full((2000,), 1.2, dtype=torch.float64), grid_x),
                               s.boundary(grid_x), atol=1e-9, rtol=0)


def test_interpolation_is_exact_on_multilinear_functions():
    s = DoubleIntegrator()
    axes = [np.linspace(-1, 2, 7), np.linspace(-2, 2, 5)]
    times = np.array([1.0, 0.5, 0.0])
    X, Y = np.meshgrid(*axes, indexing="ij")
    values = np.stack([0.3 + 2 * X - Y + 0.5 * X * Y + 4 * t for t in times])
    vf = GridValueFunction(s, axes, times, values, dtype=torch.float64)
    x = s.sample_states(100, torch.Generator().manual_seed(0), dtype=torch.float64)
    t = torch.rand(100, dtype=torch.float64)
    want = 0.3 + 2 * x[:, 0] - x[:, 1] + 0.5 * x[:, 0] * x[:, 1] + 4 * t
    torch.testing.assert_close(vf.value(t, x), want)
    grad = vf.gradient(t, x)
    torch.testing.assert_close(grad[:, 0], 2 + 0.5 * x[:, 1])
    torch.testing.assert_close(grad[:, 1], -1 + 0.5 * x[:, 0])
    u = vf.safe_control(t, x)  # brake when dV/dx2 > 0 (avoid maximises)
    torch.testing.assert_close(u[:, 0], torch.where(grad[:, 1] >= 0, 1.0, -1.0).to(u.dtype))


def test_crop_keeps_the_box_covered():
    s = Drone2D()
    axes = [np.linspace(-13, 10.5, 471), np.linspace(-17, 17, 341), np.linspace(0, 12, 25)]
    values = np.zeros((2, 471, 341, 25), np.float32)
    new_axes, new_values = gt.crop_to_box(s, axes, values)
    assert new_values.shape == (2, *(len(a) for a in new_axes))
    for a, (lo, hi) in zip(new_axes, s.state_bounds.tolist(), strict=True):
        assert a[0] <= lo and a[-1] >= hi
    assert len(new_axes[0]) < 100 and len(new_axes[1]) < 90


def test_grid_errors_are_named():
    s = Drone2D()
    with pytest.raises(ReachError, match="'ground_truth.grid' needs 3 entries"):
        gt.make_grid(s, GroundTruthConfig(grid=[10, 10]), "cpu", torch.float32)
    with pytest.raises(ReachError, match="ground_truth.domain"):
        gt.make_grid(s, GroundTruthConfig(grid=[5, 5, 5], domain=[[0, 1], [1, 0], [0, 1]]), "cpu", torch.float32)
    with pytest.raises(ReachError, match="config key 'ground_truth.scheme' must be one of 'weno5', 'eno2', 'upwind1'"):
        load_config(None, None, ["ground_truth.scheme=weno9"], system="drone2d")
