"""Angles: the grid solver's periodic axes and the interpolation that wraps them (examples/dubins3d.py)."""

import math

import numpy as np
import pytest
import torch

from reachcli.config import GroundTruthConfig
from reachcli.method import groundtruth as gt
from reachcli.method.valuefn import GridValueFunction, locate
from systems import get_system


def dubins():
    return get_system("examples.dubins3d:Dubins3D")


def test_an_angle_axis_is_periodic_without_its_end_point():
    s = dubins()
    g = gt.make_grid(s, GroundTruthConfig(grid=[5, 5, 8], domain=[[-2, 2], [-2, 2], [0, 1]]), "cpu", torch.float64)
    theta = g.axes[2]
    assert g.periodic == (False, False, True)
    torch.testing.assert_close(theta, torch.linspace(-math.pi, math.pi, 9, dtype=torch.float64)[:-1])
    i0, i1, w = locate(torch.tensor([math.pi - 1e-9, -math.pi, 3 * math.pi - 0.1], dtype=torch.float64), theta, True)
    assert i0.tolist() == [7, 0, 7] and i1.tolist() == [0, 1, 0]
    assert w[0].item() == pytest.approx(1.0, abs=1e-6) and w[1].item() == 0.0


def test_interpolation_wraps_the_angle():
    """V = cos(theta) sampled on the periodic axis: the interpolant is continuous across +-pi and 2 pi periodic
    (clamping at the edges would flatten it between the last point and pi)."""
    s = dubins()
    axes = [np.linspace(-1, 1, 3), np.linspace(-1, 1, 3), np.linspace(-math.pi, math.pi, 65)[:-1]]
    values = np.broadcast_to(np.cos(axes[2]), (2, 3, 3, 64)).copy()
    vf = GridValueFunction(s, axes, np.array([1.0, 0.0]), values)
    th = torch.linspace(-math.pi, math.pi, 401, dtype=torch.float64)
    x = torch.stack([torch.zeros_like(th), torch.zeros_like(th), th], -1)
    v = vf.value(torch.zeros(401), x)
    torch.testing.assert_close(v, torch.cos(th), atol=2.5e-3, rtol=0)
    shifted = vf.value(torch.zeros(401), x + torch.tensor([0.0, 0.0, 2 * math.pi], dtype=torch.float64))
    torch.testing.assert_close(shifted, v, atol=1e-9, rtol=0)


def test_the_dubins_solution_is_symmetric_under_a_quarter_turn():
    """The disc at the origin and the square domain are invariant under (x, y, theta) -> (-y, x, theta + pi / 2),
    so is V; on a grid whose quarter turn maps points to points the solution must repeat itself. Along theta this
    holds only if the axis wraps (an extrapolated edge at +-pi would break it)."""
    s = dubins()
    cfg = GroundTruthConfig(grid=[41, 41, 24], domain=[[-2.0, 2.0], [-2.0, 2.0], [-math.pi, math.pi]],
                            dissipation="local", save_every=0.5, compile=False, dtype="float64")
    g = gt.make_grid(s, cfg, "cpu", torch.float64)
    _, values, _ = gt.solve(s, g, cfg)
    v = values[-1]  # t = 0
    turned = np.roll(np.rot90(v, k=-1, axes=(0, 1)), -6, axis=2)  # V(-y, x, theta + pi/2) on the grid
    assert np.abs(turned - v).max() < 1e-6
    assert v.min() < 0 < v.max() and not np.allclose(v[..., 0], v[..., 12])  # theta matters
