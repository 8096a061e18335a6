"""The F1TENTH single-track car: the published equations, the mode switch, the control caps and the track."""

import math

import numpy as np
import pytest
import torch

from systems.f1tenth import F1Tenth

P = {"mu": 1.0489, "C_Sf": 4.718, "C_Sr": 5.4562, "lf": 0.15875, "lr": 0.17145, "h": 0.074, "m": 3.74,
     "I": 0.04712, "g": 9.81}


def published(s, u):
    """The paper's appendix (and spec 5.3), one state at a time, written out independently of the system's code."""
    x, y, phi, v, yaw, w, beta = s
    dphi, a = u
    L = P["lf"] + P["lr"]
    mu, m, inertia, g, h, lf, lr, csf, csr = (P[k] for k in ("mu", "m", "I", "g", "h", "lf", "lr", "C_Sf", "C_Sr"))
    if abs(v) < 0.5:
        return np.array([v * math.cos(yaw), v * math.sin(yaw), dphi, a, v / L * math.tan(phi),
                         a / L * math.tan(phi) + v / (L * math.cos(phi) ** 2) * dphi, 0.0])
    wdot = (-mu * m / (v * inertia * L) * (lf**2 * csf * (g * lr - a * h) + lr**2 * csr * (g * lf + a * h)) * w
            + mu * m / (inertia * L) * (lr * csr * (g * lf + a * h) - lf * csf * (g * lr - a * h)) * beta
            + mu * m / (inertia * L) * lf * csf * (g * lr - a * h) * phi)
    bdot = ((mu / (v**2 * L) * (csr * (g * lf + a * h) * lr - csf * (g * lr - a * h) * lf) - 1) * w
            - mu / (v * L) * (csr * (g * lf + a * h) + csf * (g * lr - a * h)) * beta
            + mu / (v * L) * csf * (g * lr - a * h) * phi)
    return np.array([v * math.cos(yaw + beta), v * math.sin(yaw + beta), dphi, a, w, wdot, bdot])


@pytest.fixture(scope="module")
def car():
    return F1Tenth()


def _states(car, n, seed, v=None):
    g = torch.Generator().manual_seed(seed)
    x = car.sample_states(n, g, dtype=torch.float64)
    if v is not None:
        x[:, 3] = torch.as_tensor(v, dtype=torch.float64)
    return x


def test_dynamics_follow_the_published_equations_in_both_modes(car):
    x = _states(car, 400, 0)
    x[:200, 3] = torch.linspace(0.1, 0.499, 200, dtype=torch.float64)  # kinematic rows
    g = torch.Generator().manual_seed(1)
    cb = car.control_bounds
    u = cb[:, 0] + torch.rand(400, 2, generator=g, dtype=torch.float64) * (cb[:, 1] - cb[:, 0])
    got = car.dynamics(x, u).numpy()
    want = np.stack([published(s, c) for s, c in zip(x.numpy(), u.numpy(), strict=True)])
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def test_the_closed_form_dynamics_equal_f0_plus_g_u(car):
    """The rollouts' closed form (one yaw / slip evaluation) against the control-affine f0 + G u it replaces, in
    float64 to 1e-10 and in float32 no farther from the float64 value than f0 + G u itself is."""
    from systems.base import ControlAffineSystem

    x = _states(car, 4000, 5)
    x[:400, 3] = torch.linspace(0.1, 0.499, 400, dtype=torch.float64)  # kinematic rows
    lo, hi = car.control_box(x)
    u = lo + torch.rand(lo.shape, generator=torch.Generator().manual_seed(6), dtype=torch.float64) * (hi - lo)
    plain = ControlAffineSystem.dynamics(car, x, u)
    scale = plain.abs() + 1
    assert float(((car.dynamics(x, u) - plain).abs() / scale).max()) < 1e-10
    x32, u32 = x.float(), u.float()
    fast = ((car.dynamics(x32, u32).double() - plain).abs() / scale).amax(0)
    generic = ((ControlAffineSystem.dynamics(car, x32, u32).double() - plain).abs() / scale).amax(0)
    assert bool((fast <= 1.5 * generic + 1e-7).all()), (fast.tolist(), generic.tolist())


def test_the_mode_switch_at_half_a_metre_per_second(car):
    """Below 0.5 m/s the kinematic model, above it the dynamic one; the equations they share are continuous
    across the switch, the yaw-rate and slip equations jump there as in the published model."""
    base = _states(car, 50, 2)
    base[:, 6] = 0.0  # zero slip: both models move the car along its heading
    eps = 1e-9
    lo, hi = base.clone(), base.clone()
    lo[:, 3], hi[:, 3] = 0.5 - eps, 0.5 + eps
    u = torch.tensor([[1.0, 2.0]], dtype=torch.float64).expand(50, 2)
    flo, fhi = car.dynamics(lo, u), car.dynamics(hi, u)
    np.testing.assert_allclose(flo[:, :4].numpy(), fhi[:, :4].numpy(), atol=1e-8)
    assert bool(torch.equal(car._kinematic(lo), torch.ones(50, dtype=torch.bool)))
    assert not bool(car._kinematic(hi).any())
    assert float((flo[:, 5] - fhi[:, 5]).abs().max()) > 1e-3  # the yaw acceleration differs by construction


def test_the_control_caps(car):
    x = _states(car, 6, 3)
    x[:, 2] = torch.tensor([0.41, -0.41, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    x[:, 3] = torch.tensor([5.0, 5.0, 9.0, 7.0, 0.1, 0.35], dtype=torch.float64)
    lo, hi = car.control_box(x)
    assert hi[0, 0] == 0.0 and lo[0, 0] == -3.2 and lo[1, 0] == 0.0 and hi[1, 0] == 3.2  # the steering limit
    assert math.isclose(float(hi[2, 1]), 9.51 * 7.319 / 9.0) and float(hi[3, 1]) == 9.51  # the high-speed cap
    assert float(lo[2, 1]) == -9.51 and float(lo[4, 1]) == 0.0  # no braking at the lowest speed
    assert math.isclose(float(lo[5, 1]), -9.51 * 0.25 / 0.5)


@pytest.mark.parametrize("dt", [0.0025, 0.02, 0.05])
def test_full_braking_never_takes_the_speed_below_the_box(car, dt):
    from reachcli.method.rollout import step

    x = _states(car, 64, 4)
    x[:, 3] = torch.linspace(0.1, 10.0, 64, dtype=torch.float64)
    for _ in range(int(3.0 / dt)):
        u = torch.stack([torch.zeros(64, dtype=torch.float64), torch.full((64,), -9.51, dtype=torch.float64)], -1)
        x = step(car, x, car.clamp_control(x, u), dt)
        assert float(x[:, 3].min()) >= 0.1 - 1e-12
        assert bool(torch.isfinite(x).all())
    assert float(x[:, 3].max()) < 0.1 + 1e-3  # and it does stop


def test_the_hamiltonian_is_the_max_over_a_dense_control_sample_within_the_caps(car):
    x = _states(car, 256, 5)
    x[:64, 2] = 0.415  # at the steering limit
    x[64:128, 3] = torch.linspace(7.4, 10.0, 64, dtype=torch.float64)  # under the high-speed cap
    x[128:160, 3] = torch.linspace(0.1, 0.6, 32, dtype=torch.float64)  # under the braking guard
    p = torch.randn(256, 7, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    lo, hi = car.control_box(x)
    k = 41
    w = torch.linspace(0.0, 1.0, k, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(w, w, indexing="ij"), -1).reshape(-1, 2)  # [k^2, 2]
    u = lo[:, None] + grid[None] * (hi - lo)[:, None]  # [B, k^2, 2]
    xs = x[:, None].expand(-1, k * k, -1)
    best = (p[:, None] * car.dynamics(xs, u)).sum(-1).max(1).values
    h = car.hamiltonian(x, p)
    np.testing.assert_allclose(h.numpy(), best.numpy(), rtol=1e-9, atol=1e-9)  # the box's corners are on the grid
    ustar = car.optimal_control(x, p)
    assert bool(((ustar >= lo - 1e-12) & (ustar <= hi + 1e-12)).all())


def test_states_are_drawn_near_the_track_for_training_and_on_it_for_verification(car):
    g = torch.Generator().manual_seed(7)
    train = car.sample_states(5000, g)
    ver = car.sample_states(5000, g, verify=True)
    assert float(car.boundary(train).min()) >= -1.0 and float(car.boundary(ver).min()) >= 0.0
    vb = car.verify_bounds.float()
    assert bool(((ver >= vb[:, 0]) & (ver <= vb[:, 1])).all())
    again = car.sample_states(5000, torch.Generator().manual_seed(7))
    assert torch.equal(again, train)


def test_the_failure_function_has_the_track_gradient(car):
    x = _states(car, 200, 8).requires_grad_(True)
    (g,) = torch.autograd.grad(car.boundary(x).sum(), x)
    assert bool((g[:, 2:] == 0).all())
    eps = 1e-4
    d = torch.zeros(7, dtype=torch.float64)
    for i in (0, 1):
        d.zero_()
        d[i] = eps
        fd = (car.boundary(x.detach() + d) - car.boundary(x.detach() - d)) / (2 * eps)
        ok = (fd - g[:, i]).abs() < 1e-3 + 1e-3 * g[:, i].abs()
        assert float(ok.double().mean()) > 0.97  # a few points sit on a kink of the distance (the medial axis)


def test_the_f1tenth_gym_example_map_loads_as_the_issue_says():
    """--set system_params.map=.../example_map.yaml --set system_params.start=[0.0,0.0] (read from ../shared)."""
    from conftest import ROOT

    gym = ROOT.parent / "shared" / "data" / "f1tenth" / "example_map.yaml"
    if not gym.is_file():
        pytest.skip(f"{gym} is absent (it is never committed)")
    car = F1Tenth(map=str(gym), start=(0.0, 0.0))
    sb = car.state_bounds
    assert 50 < float(sb[0, 1] - sb[0, 0]) < 62 and 40 < float(sb[1, 1] - sb[1, 0]) < 52
    assert float(car.boundary(torch.tensor([[0.0, 0.0, 0, 5, 0, 0, 0]])).item()) > 0
