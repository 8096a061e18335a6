"""The 13-D quadrotor: Hamiltonian, quaternion integration, failure function (reference and exact)."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from reachcli.method.rollout import step
from systems import get_system
from systems.quadrotor import body_z

ARM, R = 0.17, 0.5


def _poses(n: int, seed: int = 0, spread: float = 1.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    sys_ = get_system("quadrotor")
    x = sys_.sample_states(n, g, dtype=torch.float64)
    x[:, :2] *= spread
    return x


def brute_force_l(x: torch.Tensor, radii: int = 300, angles: int = 1440) -> torch.Tensor:
    """min over a dense sample of the filled rotor disc of its horizontal distance to the axis, minus R."""
    out = []
    r = torch.linspace(0, 1, radii, dtype=torch.float64)[:, None] * ARM
    th = torch.linspace(0, 2 * math.pi, angles, dtype=torch.float64)[None]
    for xi in x:
        n = body_z(xi[3:7])
        helper = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
        if abs(float(n[0])) > 0.9:
            helper = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
        e1 = torch.linalg.cross(n, helper)
        e1 = e1 / e1.norm()
        e2 = torch.linalg.cross(n, e1)
        pts = xi[:2, None, None] + r * (torch.cos(th) * e1[:2, None, None] + torch.sin(th) * e2[:2, None, None])
        out.append(pts.norm(dim=0).min() - R)
    return torch.stack(out)


def test_hamiltonian_is_the_max_over_a_dense_control_sample():
    s = get_system("quadrotor")
    g = torch.Generator().manual_seed(1)
    x = _poses(64, 1)
    p = torch.randn(64, 13, generator=g, dtype=torch.float64)
    h = s.hamiltonian(x, p)
    cb = s.control_bounds
    u = cb[:, 0] + torch.rand(4000, 4, generator=g, dtype=torch.float64) * (cb[:, 1] - cb[:, 0])
    vertices = torch.tensor(list(itertools.product(*cb.tolist())), dtype=torch.float64)
    pf = lambda uu: (p[:, None] * s.dynamics(x[:, None].expand(-1, len(uu), -1), uu[None].expand(64, -1, -1))).sum(-1)  # noqa: E731
    assert bool((pf(u).max(1).values <= h + 1e-9).all())
    assert torch.allclose(pf(vertices).max(1).values, h, atol=1e-9)
    assert torch.allclose((p * s.dynamics(x, s.optimal_control(x, p))).sum(-1), h, atol=1e-9)


def test_integrator_keeps_the_quaternion_unit():
    s = get_system("quadrotor")
    x = _poses(256, 2)
    u = torch.zeros(256, 4, dtype=torch.float64)
    u[:, 1:] = 8.0
    raw = x.clone()
    for method in ("euler", "rk4"):
        y = x.clone()
        for _ in range(100):
            y = step(s, y, u, 0.02, method)
        assert torch.allclose(y[:, 3:7].norm(dim=-1), torch.ones(256, dtype=torch.float64), atol=1e-12)
    for _ in range(100):  # without the renormalisation the norm drifts: the test above can fail
        raw = raw + 0.02 * s.dynamics(raw, u)
    assert float((raw[:, 3:7].norm(dim=-1) - 1).abs().max()) > 1e-2


def test_sampled_states_have_unit_quaternions():
    s = get_system("quadrotor")
    x = s.sample_states(1000, torch.Generator().manual_seed(3))
    assert torch.allclose(x[:, 3:7].norm(dim=-1), torch.ones(1000), atol=1e-6)


@pytest.mark.slow
def test_exact_failure_function_matches_a_brute_force_disc():
    s = get_system("quadrotor", {"failure": "exact"})
    x = torch.cat([_poses(40, 4, spread=0.3), _poses(40, 5)])  # many discs near or across the axis
    assert torch.allclose(s.boundary(x), brute_force_l(x), atol=2e-3)


@pytest.mark.slow
def test_reference_failure_function_within_its_approximation():
    s = get_system("quadrotor")
    x = torch.cat([_poses(40, 6, spread=0.3), _poses(40, 7)])
    l_ref, l_bf = s.boundary(x), brute_force_l(x)
    nz = body_z(x[:, 3:7])[:, 2].abs()
    # both lie between the disc's half-extents r|nz| and r: they differ by at most r (1 - |nz|)
    assert bool(((l_ref - l_bf).abs() <= ARM * (1 - nz) + 2e-3).all())
    # and agree when the disc's normal lies in the vertical plane through the axis (pitch towards it)
    y = _poses(40, 8)
    ang = torch.atan2(y[:, 1], y[:, 0])
    tilt = torch.rand(40, generator=torch.Generator().manual_seed(9), dtype=torch.float64) * 1.2
    axis = torch.stack([-torch.sin(ang), torch.cos(ang), torch.zeros_like(ang)], -1)  # rotate about d x e3
    y[:, 3] = torch.cos(tilt / 2)
    y[:, 4:7] = torch.sin(tilt / 2)[:, None] * axis
    y[:, :2] = y[:, :2].clamp(-3, 3)
    assert torch.allclose(s.boundary(y), brute_force_l(y), atol=2e-3)


@pytest.mark.parametrize("failure", ["reference", "exact"])
def test_failure_function_has_no_nan_on_the_axis(failure):
    s = get_system("quadrotor", {"failure": failure})
    x = _poses(8, 10)
    x[:4, :2] = 0.0  # on the cylinder axis
    x[4:, 3:7] = torch.tensor([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0], dtype=torch.float64)
    x[4:, 0], x[4:, 1] = 1.0, 0.0  # a vertical disc edge-on (nz = 0, d.n = 0): the reference's 0 / 0
    xg = x.clone().requires_grad_(True)
    lx = s.boundary(xg)
    (grad,) = torch.autograd.grad(lx.sum(), xg)
    assert bool(torch.isfinite(lx).all()) and bool(torch.isfinite(grad).all())
    assert torch.allclose(lx[:4], torch.full((4,), -R, dtype=torch.float64))
    assert torch.allclose(lx[4:], torch.full((4,), 1.0 - ARM - R, dtype=torch.float64), atol=1e-6)


def test_hover_nominal_holds_a_level_quadrotor():
    s = get_system("quadrotor", {"nominal": "hover"})
    x = torch.zeros(1, 13, dtype=torch.float64)
    x[0, 3] = 1.0
    u = s.mpc_nominal_control(x)
    assert abs(float(s.dynamics(x, u)[0, 9])) < 1e-12
    assert float(get_system("quadrotor").mpc_nominal_control(x).abs().sum()) == 0.0  # the reference's zero thrust


def test_training_box_widens_the_rates_and_verification_keeps_the_reference_box():
    s = get_system("quadrotor", {"training_rate_range": [5.0, 5.0, 9.0]})
    assert s.state_bounds[12].tolist() == [-9.0, 9.0] and s.verify_bounds[12].tolist() == [-5.0, 5.0]
    assert torch.equal(s.state_bounds[:12], s.verify_bounds[:12])
    g = torch.Generator().manual_seed(4)
    train, ver = s.sample_states(20000, g), s.sample_states(20000, g, verify=True)
    assert float(train[:, 12].abs().max()) > 8.0 and float(ver[:, 12].abs().max()) <= 5.0
    assert torch.equal(get_system("quadrotor").state_bounds, get_system("quadrotor").verify_bounds)
    with pytest.raises(ValueError, match="training_rate_range"):
        get_system("quadrotor", {"training_rate_range": [5.0, 5.0, 4.0]})
