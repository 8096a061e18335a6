"""Systems: closed-form Hamiltonians and optimal controls against a dense control sample."""

import math

import pytest
import torch
from toy_systems import DoubleIntegrator, Pendulum

from systems import Drone2D, get_system, system_class
from systems.base import System


def dense_max(system: System, x: torch.Tensor, p: torch.Tensor, k: int = 2001) -> torch.Tensor:
    """max (avoid) or min (reach) of <p, f(x, u)> over a dense grid of the (1-D) control box."""
    lo, hi = system.control_bounds[0].tolist()
    u = torch.linspace(lo, hi, k, dtype=x.dtype)
    xs = x.unsqueeze(1).expand(-1, k, -1)
    vals = (p.unsqueeze(1) * system.dynamics(xs, u[None, :, None].expand(x.shape[0], k, 1))).sum(-1)
    return vals.max(1).values if system.mode == "avoid" else vals.min(1).values


@pytest.mark.parametrize("system", [Drone2D(), Drone2D(u_max=0.5), DoubleIntegrator("avoid"),
                                    DoubleIntegrator("reach"), Pendulum()], ids=lambda s: f"{s.name}-{s.mode}")
def test_hamiltonian_is_max_over_controls(system):
    g = torch.Generator().manual_seed(0)
    x = system.sample_states(500, g, dtype=torch.float64)
    p = torch.randn(500, system.state_dim, generator=g, dtype=torch.float64)
    h = system.hamiltonian(x, p)
    torch.testing.assert_close(h, dense_max(system, x, p), atol=1e-9, rtol=0)
    # the optimal control attains it and lies in the box
    u = system.optimal_control(x, p)
    torch.testing.assert_close((p * system.dynamics(x, u)).sum(-1), h, atol=1e-9, rtol=0)
    lo, hi = system.control_bounds[:, 0], system.control_bounds[:, 1]
    assert bool(((u >= lo) & (u <= hi)).all())


def test_drone2d_definition():
    s = Drone2D()
    assert s.state_names == ("z", "vz", "K") and s.horizon == 1.2 and s.mode == "avoid"
    x = torch.tensor([[0.0, 1.0, 12.0], [1.5, -2.0, 6.0], [3.5, 0.0, 0.0]])
    torch.testing.assert_close(s.boundary(x), torch.tensor([0.0, 1.5, -0.5]))
    f = s.dynamics(x, torch.tensor([[1.0], [-1.0], [0.3]]))
    torch.testing.assert_close(f, torch.tensor([[1.0, 12.0 - 9.8, 0.0], [-2.0, -6.0 - 9.8, 0.0], [0.0, -9.8, 0.0]]))
    # the reference's nominal is hover at K = k_max; the "hover" option hovers at the state's own K
    assert s.mpc_nominal_control(x)[0, 0].item() == pytest.approx(9.8 / 12)
    hover = Drone2D(nominal="hover").mpc_nominal_control(x)
    torch.testing.assert_close(hover[:, 0], torch.tensor([9.8 / 12, 1.0, 1.0]))
    assert s.mpc_noise_std() == [pytest.approx(math.sqrt(2))]


def test_optimal_control_respects_u_max():
    # the reference returns sign(p_v) whatever u_max is; ours scales by the bound
    s = Drone2D(u_max=0.5)
    u = s.optimal_control(torch.tensor([[1.0, 0.0, 6.0]]), torch.tensor([[0.0, 1.0, 0.0]]))
    assert u.item() == 0.5


def test_sample_states_in_box_and_seeded():
    s = Drone2D()
    a = s.sample_states(1000, torch.Generator().manual_seed(3))
    b = s.sample_states(1000, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    sb = s.state_bounds.float()
    assert bool(((a >= sb[:, 0]) & (a <= sb[:, 1])).all())


def test_angles_wrap():
    p = Pendulum()
    x = torch.tensor([[math.pi + 0.1, 0.0], [-math.pi - 0.1, 1.0], [0.5, 2.0]], dtype=torch.float64)
    w = p.wrap_state(x)
    torch.testing.assert_close(w[:, 0], torch.tensor([-math.pi + 0.1, math.pi - 0.1, 0.5], dtype=torch.float64))
    torch.testing.assert_close(w[:, 1], x[:, 1])


def test_registry_and_user_systems():
    assert system_class("drone2d") is Drone2D
    assert system_class("toy_systems:DoubleIntegrator") is DoubleIntegrator
    assert get_system("toy_systems:DoubleIntegrator", {"mode": "reach"}).mode == "reach"
    with pytest.raises(ValueError, match="unknown system 'nope'"):
        system_class("nope")
    with pytest.raises(ValueError, match="not a System subclass"):
        system_class("toy_systems:torch")
    with pytest.raises(ValueError, match="cannot import module"):
        system_class("no_such_module_xyz:Foo")
    with pytest.raises(ValueError, match="bad system_params"):
        get_system("drone2d", {"kmax": 3})


# ---- conformance of every system: closed-form overrides against f0 + G u, and against sampled controls ------
def conformance_systems():
    from toy_systems import Blowup, FarWall

    from systems import REGISTRY

    out = [cls() for cls in REGISTRY.values()]
    out += [get_system("quadrotor", {"failure": "exact"}), get_system("pubsub", {"n": 5, "target": "max"}),
            DoubleIntegrator("reach"), Pendulum(), FarWall(), Blowup(), get_system("examples.dubins3d:Dubins3D")]
    return out


@pytest.mark.parametrize("system", conformance_systems(), ids=lambda s: f"{s.name}-{s.mode}-{s.state_dim}")
def test_every_system_agrees_with_its_control_affine_form(system):
    """f, G^T p, H, u* and the dissipation bound of every system (closed forms where it gives them) equal what
    f0(x) and G(x) imply, and H is the best of <p, f(x, u)> over sampled controls of the box."""
    from systems.base import ControlAffineSystem

    assert isinstance(system, ControlAffineSystem)
    g = torch.Generator().manual_seed(0)
    b, n, m = 256, system.state_dim, system.control_dim
    x = system.sample_states(b, g, dtype=torch.float64)
    p = torch.randn(b, n, generator=g, dtype=torch.float64)
    G = system.control_jacobian(x)
    assert G.shape == (b, n, m)
    lo, hi = system.control_box(x)
    u = lo + torch.rand(b, m, generator=g, dtype=torch.float64) * (hi - lo)
    f0 = system.open_loop_dynamics(x)
    close = dict(atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(system.dynamics(x, u), f0 + torch.einsum("bnm,bm->bn", G, u), **close)
    gains = torch.einsum("bnm,bn->bm", G, p)
    torch.testing.assert_close(system.control_gains(x, p), gains, **close)
    best = torch.where(system.sign * gains >= 0, hi, lo)
    torch.testing.assert_close(system.optimal_control(x, p), best, **close)
    h = system.hamiltonian(x, p)
    torch.testing.assert_close(h, (p * f0).sum(-1) + (gains * best).sum(-1), **close)
    torch.testing.assert_close(h, (p * system.dynamics(x, system.optimal_control(x, p))).sum(-1), **close)
    umax = torch.maximum(lo.abs(), hi.abs())
    torch.testing.assert_close(system.max_abs_dynamics(x), f0.abs() + (G.abs() * umax.unsqueeze(1)).sum(-1), **close)
    # no sampled control beats u* (vertices and interior points of the box)
    k = 64
    r = torch.rand(b, k, m, generator=g, dtype=torch.float64)
    us = torch.where(torch.rand(b, k, m, generator=g, dtype=torch.float64) < 0.5, r.round(), r)  # half on vertices
    us = lo.unsqueeze(1) + us * (hi - lo).unsqueeze(1)
    vals = (p.unsqueeze(1) * system.dynamics(x.unsqueeze(1).expand(b, k, n), us)).sum(-1)
    assert bool((system.sign * (h.unsqueeze(1) - vals) >= -1e-9).all())


@pytest.mark.parametrize("system", conformance_systems(), ids=lambda s: f"{s.name}-{s.state_dim}")
def test_parameters_are_declared_once(system):
    """params() reads the constructor's arguments back: rebuilding from them gives the same system."""
    again = type(system)(**system.params())
    assert again.params() == system.params() and again.describe() == system.describe()
