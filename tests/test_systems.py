"""Systems: closed-form Hamiltonians and optimal controls against a dense control sample."""

import math

import pytest
import torch
from toy_systems import DoubleIntegrator, Pendulum

from systems import Drone2D, get_system, system_class
from systems.base import ControlAffineSystem, System


class _TwoPlayers(ControlAffineSystem):
    """Two controls and two disturbances with state-dependent G, G_d and boxes (an asymmetric box too): what the
    derived game Hamiltonian must handle beyond Air3D's one and one."""

    name = "two_players"
    state_names = ("a", "b", "c")
    control_names = ("u1", "u2")
    disturbance_names = ("d1", "d2")

    def __init__(self, mode: str = "avoid") -> None:
        self.mode = mode
        super().__init__()

    @property
    def state_bounds(self):
        return torch.tensor([[-1.0, 1.0], [-2.0, 2.0], [-1.0, 3.0]], dtype=torch.float64)

    @property
    def control_bounds(self):
        return torch.tensor([[-1.0, 2.0], [-0.5, 0.5]], dtype=torch.float64)

    @property
    def disturbance_bounds(self):
        return torch.tensor([[-0.3, 0.7], [-1.0, 1.0]], dtype=torch.float64)

    def disturbance_box(self, x):
        lo, hi = super().disturbance_box(x)
        return lo * (1.0 + 0.5 * torch.sigmoid(x[..., 1:2])), hi

    def open_loop_dynamics(self, x):
        return torch.stack([x[..., 1], torch.sin(x[..., 0]) * x[..., 2], -x[..., 2]], -1)

    def control_jacobian(self, x):
        one = torch.ones_like(x[..., 0])
        return torch.stack([torch.stack([one, 0 * one], -1), torch.stack([x[..., 0], 2 * one], -1),
                            torch.stack([0 * one, torch.cos(x[..., 1])], -1)], -2)

    def disturbance_jacobian(self, x):
        one = torch.ones_like(x[..., 0])
        return torch.stack([torch.stack([0.5 * one, x[..., 2]], -1), torch.stack([0 * one, one], -1),
                            torch.stack([x[..., 1], 0 * one], -1)], -2)

    def boundary(self, x):
        return x[..., 0]

    def obstacle(self, x):
        return x[..., 1] + 1.5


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
            DoubleIntegrator("reach"), Pendulum(), FarWall(), Blowup(), get_system("examples.dubins3d:Dubins3D"),
            get_system("examples.dubins_reach_avoid:DubinsReachAvoid"), get_system("air3d", {"speed": 0.5}),
            _TwoPlayers("avoid"), _TwoPlayers("reach"), _TwoPlayers("reach_avoid")]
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
    umax = torch.maximum(lo.abs(), hi.abs())
    bound = f0.abs() + (G.abs() * umax.unsqueeze(1)).sum(-1)
    if system.disturbance_dim:
        k = system.disturbance_dim
        Gd = system.disturbance_jacobian(x)
        assert Gd.shape == (b, n, k)
        dlo, dhi = system.disturbance_box(x)
        d = dlo + torch.rand(b, k, generator=g, dtype=torch.float64) * (dhi - dlo)
        torch.testing.assert_close(system.dynamics(x, u, d), system.dynamics(x, u) + torch.einsum("bnk,bk->bn", Gd, d),
                                   **close)
        dgains = torch.einsum("bnk,bn->bk", Gd, p)
        torch.testing.assert_close(system.disturbance_gains(x, p), dgains, **close)
        worst = torch.where(system.sign * dgains > 0, dlo, dhi)  # the disturbance opposes the control
        torch.testing.assert_close(system.optimal_disturbance(x, p), worst, **close)
        best_h = (p * f0).sum(-1) + (gains * best).sum(-1) + (dgains * worst).sum(-1)
        bound = bound + (Gd.abs() * torch.maximum(dlo.abs(), dhi.abs()).unsqueeze(1)).sum(-1)
    else:
        best_h = (p * f0).sum(-1) + (gains * best).sum(-1)
        assert system.disturbance_bounds.shape == (0, 2) and system.disturbance_jacobian(x).shape == (b, n, 0)
    torch.testing.assert_close(system.max_abs_dynamics(x), bound, **close)
    h = system.hamiltonian(x, p)
    torch.testing.assert_close(h, best_h, **close)
    ustar = system.optimal_control(x, p)
    fstar = system.dynamics(x, ustar, system.optimal_disturbance(x, p)) if system.disturbance_dim else \
        system.dynamics(x, ustar)
    torch.testing.assert_close(h, (p * fstar).sum(-1), **close)
    # no sampled control beats u* (vertices and interior points of the box)
    k = 64
    r = torch.rand(b, k, m, generator=g, dtype=torch.float64)
    us = torch.where(torch.rand(b, k, m, generator=g, dtype=torch.float64) < 0.5, r.round(), r)  # half on vertices
    us = lo.unsqueeze(1) + us * (hi - lo).unsqueeze(1)
    if system.disturbance_dim:  # against the worst disturbance
        ds = system.optimal_disturbance(x, p).unsqueeze(1).expand(b, k, system.disturbance_dim)
        vals = (p.unsqueeze(1) * system.dynamics(x.unsqueeze(1).expand(b, k, n), us, ds)).sum(-1)
    else:
        vals = (p.unsqueeze(1) * system.dynamics(x.unsqueeze(1).expand(b, k, n), us)).sum(-1)
    assert bool((system.sign * (h.unsqueeze(1) - vals) >= -1e-9).all())


def _box_grid(lo: torch.Tensor, hi: torch.Tensor, points: int) -> torch.Tensor:
    """``[b, points^j, j]``: a tensor grid of each state's box ``lo, hi [b, j]`` (its vertices among the points)."""
    b, j = lo.shape
    r = torch.linspace(0.0, 1.0, points, dtype=lo.dtype)
    unit = torch.stack(torch.meshgrid(*([r] * j), indexing="ij"), -1).reshape(-1, j) if j else r.new_zeros((1, 0))
    return lo.unsqueeze(1) + unit.unsqueeze(0) * (hi - lo).unsqueeze(1)


@pytest.mark.parametrize("system", [s for s in conformance_systems() if s.control_dim + s.disturbance_dim <= 4],
                         ids=lambda s: f"{s.name}-{s.mode}-{s.state_dim}")  # a tensor grid of up to 4 dimensions
def test_the_game_hamiltonian_is_the_best_over_dense_controls_and_disturbances(system):
    """H(x, p) = max_u min_d <p, f(x, u, d)> (avoid; min_u max_d for reach and reach_avoid) over a dense tensor grid
    of the control box times the disturbance box (their vertices included, so the optimum is on it exactly);
    u* and d* attain it and neither side gains by leaving them alone; max_abs_dynamics bounds |f| on every
    sample. Systems without a disturbance: the same over the control grid alone."""
    g = torch.Generator().manual_seed(1)
    b, n, m, k = 48, system.state_dim, system.control_dim, system.disturbance_dim
    x = system.sample_states(b, g, dtype=torch.float64)
    p = torch.randn(b, n, generator=g, dtype=torch.float64)
    points = max(3, int(round(3000 ** (1 / (m + k)))))
    us = _box_grid(*system.control_box(x), points)  # [b, U, m]
    ds = _box_grid(*system.disturbance_box(x), points)  # [b, D, k]
    nu, nd = us.shape[1], ds.shape[1]
    xs = x[:, None, None].expand(b, nu, nd, n)
    uu = us[:, :, None].expand(b, nu, nd, m)
    if k:
        f = system.dynamics(xs, uu, ds[:, None].expand(b, nu, nd, k))
    else:
        f = system.dynamics(xs, uu)
    vals = (p[:, None, None] * f).sum(-1)  # [b, U, D]
    s = system.sign
    inner = -s * (-s * vals).max(2).values  # the disturbance's best answer to each control
    dense = s * (s * inner).max(1).values
    h = system.hamiltonian(x, p)
    close = dict(atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(h, dense, **close)
    ustar, dstar = system.optimal_control(x, p), system.optimal_disturbance(x, p)
    assert dstar.shape == (b, k)
    # against u*, no disturbance of the grid does better for its side; against d*, no control does
    f_u = system.dynamics(x[:, None].expand(b, nd, n), ustar[:, None].expand(b, nd, m), ds) if k else \
        system.dynamics(x, ustar)[:, None]
    assert bool((s * ((p[:, None] * f_u).sum(-1) - h[:, None]) >= -1e-9).all())
    f_d = system.dynamics(x[:, None].expand(b, nu, n), us, dstar[:, None].expand(b, nu, k)) if k else \
        system.dynamics(x[:, None].expand(b, nu, n), us)
    assert bool((s * (h[:, None] - (p[:, None] * f_d).sum(-1)) >= -1e-9).all())
    assert bool((f.abs() <= system.max_abs_dynamics(x)[:, None, None] + 1e-9).all())


@pytest.mark.parametrize("system", conformance_systems(), ids=lambda s: f"{s.name}-{s.state_dim}")
def test_parameters_are_declared_once(system):
    """params() reads the constructor's arguments back: rebuilding from them gives the same system."""
    again = type(system)(**system.params())
    assert again.params() == system.params() and again.describe() == system.describe()


# ---- without a disturbance, the base computes what it did before disturbances existed (bit for bit) --------
def _before_hamiltonian(system, x, p):
    """ControlAffineSystem.hamiltonian as it was before disturbances (commit 36bde32), verbatim."""
    gains = system.control_gains(x, p)
    lo, hi = system.control_box(x)
    u = torch.where(system.sign * gains >= 0, hi, lo)
    return (p * system.open_loop_dynamics(x)).sum(-1) + (gains * u).sum(-1)


def _before_max_abs_dynamics(system, x):
    lo, hi = system.control_box(x)
    umax = torch.maximum(lo.abs(), hi.abs()).unsqueeze(-2)
    return system.open_loop_dynamics(x).abs() + (system.control_jacobian(x).abs() * umax).sum(-1)


def _before_dynamics(system, x, u):
    return system.open_loop_dynamics(x) + system.control_effect(x, u)


@pytest.mark.parametrize("spec", ["drone2d", "examples.dubins3d:Dubins3D", "toy_systems:Pendulum"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=str)
def test_no_disturbance_is_bit_for_bit_what_it_was(spec, dtype):
    """H, u*, the dissipation bound and the base's f0 + G u of a system without a disturbance are torch.equal to
    the formulas before disturbances existed: the same floating-point operations, in the same order."""
    from systems.base import ControlAffineSystem

    system = get_system(spec)
    g = torch.Generator().manual_seed(0)
    x = system.sample_states(300, g, dtype=dtype)
    p = torch.randn(300, system.state_dim, generator=g, dtype=dtype)
    assert system.disturbance_dim == 0
    assert torch.equal(system.hamiltonian(x, p), _before_hamiltonian(system, x, p))
    assert torch.equal(system.max_abs_dynamics(x), _before_max_abs_dynamics(system, x))
    u = system.optimal_control(x, p)
    lo, hi = system.control_box(x)
    assert torch.equal(u, torch.where(system.sign * system.control_gains(x, p) >= 0, hi, lo))
    assert torch.equal(ControlAffineSystem.dynamics(system, x, u), _before_dynamics(system, x, u))
    assert torch.equal(ControlAffineSystem.dynamics(system, x, u, torch.zeros(300, 0, dtype=dtype)),
                       _before_dynamics(system, x, u))


def test_reach_avoid_takes_the_reach_flips_and_its_path_cost_orders_target_and_obstacle():
    """reach_avoid: the control minimises (sign -1), the good set is {V < 0}; a path's cost is <= 0 exactly when
    it is in the target at some step without having touched the obstacle by then (hand-made paths of the
    Dubins example: target disc r 0.25 at (0.6, 0), obstacle disc r 0.2 at the origin)."""
    s = get_system("examples.dubins_reach_avoid:DubinsReachAvoid")
    assert (s.mode, s.sign, s.good_set) == ("reach_avoid", -1.0, "reach-avoid")
    v = torch.tensor([-0.1, 0.0, 0.2])
    assert s.in_set(v).tolist() == [True, False, False] and torch.equal(s.depth(v), -v)
    assert s.false_positive(v, torch.tensor([0.3, 0.3, -0.3])).tolist() == [True, True, False]

    def path(*xy):
        return torch.tensor([[x, y, 0.0] for x, y in xy], dtype=torch.float64).unsqueeze(1)  # [K + 1, 1, 3]

    straight = path((-0.5, 0.5), (0.0, 0.5), (0.6, 0.1), (0.9, 0.0))  # reaches (0.6, 0.1): l = -0.15
    through = path((-0.5, 0.0), (0.0, 0.05), (0.6, 0.0))  # the obstacle (g = -0.15) before the target
    after = path((0.6, 0.0), (0.1, 0.0))  # the target first (l = -0.25), the obstacle after (g = -0.1)
    never = path((-0.9, 0.9), (-0.8, 0.9))
    cost = torch.cat([s.path_cost(q) for q in (straight, through, after, never)])
    torch.testing.assert_close(cost, torch.tensor([-0.15, 0.15, -0.25, math.hypot(1.4, 0.9) - 0.25],
                                                  dtype=torch.float64))
    assert s.is_violation(cost).tolist() == [False, True, False, True]
    # avoid and reach keep min_k l(x_k)
    d = Drone2D()
    z = torch.tensor([[1.0, 0, 12], [0.2, 0, 12], [2.5, 0, 12]], dtype=torch.float64).unsqueeze(1)
    torch.testing.assert_close(d.path_cost(z), torch.tensor([0.2], dtype=torch.float64))


def test_a_reach_avoid_system_needs_its_obstacle_and_a_disturbance_its_box():
    from toy_systems import DoubleIntegrator

    class NoObstacle(DoubleIntegrator):
        mode = "reach_avoid"

        def __init__(self):
            super().__init__("reach_avoid")

    with pytest.raises(ValueError, match="needs obstacle"):
        NoObstacle()

    class BadBox(DoubleIntegrator):
        disturbance_names = ("d",)

    with pytest.raises(ValueError, match="disturbance_bounds must be"):
        BadBox()
