"""The N-D publisher-subscriber system: reach Hamiltonian, the reference's and the paper's constants."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from systems import get_system
from systems.base import ControlAffineSystem


def test_hamiltonian_is_the_min_over_a_dense_control_sample():
    s = get_system("pubsub", {"n": 5})
    assert s.mode == "reach" and s.sign == -1.0
    g = torch.Generator().manual_seed(0)
    x = s.sample_states(64, g, dtype=torch.float64)
    p = torch.randn(64, 5, generator=g, dtype=torch.float64)
    h = s.hamiltonian(x, p)
    u = (torch.rand(4000, 4, generator=g, dtype=torch.float64) - 0.5)  # in [-u_max, u_max], u_max = 0.5
    vertices = torch.tensor(list(itertools.product([-0.5, 0.5], repeat=4)), dtype=torch.float64)

    def pf(uu):
        return (p[:, None] * s.dynamics(x[:, None].expand(-1, len(uu), -1), uu[None].expand(64, -1, -1))).sum(-1)

    assert bool((pf(u).min(1).values >= h - 1e-9).all())
    assert torch.allclose(pf(vertices).min(1).values, h, atol=1e-9)


def test_40d_functions_agree_with_the_generic_control_affine_forms():
    s = get_system("pubsub")
    assert s.state_dim == 40 and s.control_dim == 39
    g = torch.Generator().manual_seed(1)
    x = s.sample_states(32, g, dtype=torch.float64)
    p = torch.randn(32, 40, generator=g, dtype=torch.float64)
    u = s.optimal_control(x, p)
    assert torch.allclose(s.dynamics(x, u), ControlAffineSystem.dynamics(s, x, u))
    assert torch.allclose(s.hamiltonian(x, p), ControlAffineSystem.hamiltonian(s, x, p))
    assert torch.allclose(u, -0.5 * torch.sign(p[:, 1:]))  # the reference's u* = -u_max sign(p_i)


def test_reference_dynamics_and_target_by_hand():
    s = get_system("pubsub", {"n": 3})
    x = torch.tensor([[0.4, -0.2, 0.7]], dtype=torch.float64)
    u = torch.tensor([[0.5, -0.5]], dtype=torch.float64)
    x0 = 0.4
    want = [-0.5 * x0] + [-x0 - 0.5 * xi + 0.4 * ui - 20 * x0**2 * xi for xi, ui in ((-0.2, 0.5), (0.7, -0.5))]
    assert torch.allclose(s.dynamics(x, u), torch.tensor([want], dtype=torch.float64))
    want_l = 0.5 * (2 * x0**2 + 0.04 + 0.49 - 2 * 0.25**2)
    assert math.isclose(float(s.boundary(x)), want_l, rel_tol=1e-12)


def test_paper_form_through_parameters():
    s = get_system("pubsub", {"n": 3, "mu": 20.0, "alpha": 1.0, "gamma": 0.0, "beta": 0.0, "u_max": 1.0,
                              "r": math.sqrt(0.5), "target": "max"})
    x = torch.tensor([[0.3, 0.1, -0.6]], dtype=torch.float64)
    f0 = s.open_loop_dynamics(x)[0]
    assert math.isclose(float(f0[0]), -0.5 * 0.3 + 20 * math.sin(0.3) * 0.09, rel_tol=1e-12)
    assert math.isclose(float(s.boundary(x)), 0.5 * (0.09 + 0.36 - 0.5), rel_tol=1e-12)  # the worst pair
    assert float(s.control_bounds[0, 1]) == 1.0


@pytest.mark.parametrize("bad", [{"n": 1}, {"target": "mean"}])
def test_bad_parameters_are_refused(bad):
    with pytest.raises(ValueError, match="pubsub"):
        get_system("pubsub", bad)
