"""Grid solver: analytic double-integrator values, drone2d closed forms (checked themselves too), interpolation."""

import numpy as np
import pytest
import torch
from toy_systems import DoubleIntegrator, Pendulum, drone2d_exact

from reachcli.config import GroundTruthConfig, load_config
from reachcli.errors import ReachError
from reachcli.method import groundtruth as gt
from reachcli.method.valuefn import GridValueFunction
from systems import Drone2D
from systems.base import ControlAffineSystem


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
    vf, stats = solve(s, [81, 71], DOMAIN)  # cells of 0.1 x 0.1 (the slow test below refines them)
    for t in (0.0, 0.5):
        emax, emean = errors(s, vf, t)
        # first order at the value's kinks: a fraction of a cell at worst (0.013 seen), far less on average
        assert emax < 0.03 and emean < 0.002, (t, emax, emean)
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


# (z, vz, K, t, V) with V from drone2d_exact's closed forms, and the grid's error allowed at the coarse and
# the fine grid: a cell's worth where V is only transported (K = 0, or K < g and falling: one control is best
# all along), more where the diffusion of the scheme smooths V: at the ridge of l (z = 1.5, V = l = 1.5) and
# where the best path ends in a hover (V concave in vz), first order in the cell size there
POINTS = [
    (1.5, 0.0, 12.0, 0.0, 1.5, 0.15, 0.07),  # hovering mid-room: V = l = 1.5 (the ridge)
    (1.5, 0.0, 12.0, 0.6, 1.5, 0.15, 0.07),
    (2.0, 3.0, 0.0, 0.6, 3.0 - (2.0 + 3.0**2 / 19.6), 0.01, 0.005),  # free fall, the apex binds
    (0.5, -1.0, 0.0, 0.8, 0.5 - 0.4 - 4.9 * 0.4**2, 0.01, 0.005),  # free fall, the ground at T binds
    (2.0, -1.0, 6.0, 0.5, 2.0 - 0.7 - 1.9 * 0.7**2, 0.02, 0.005),  # K < g, falling: full thrust up all along
    (2.2, 2.5, 12.0, 0.0, 3.0 - (2.2 + 2.5**2 / 43.6), 0.01, 0.005),  # rising: brake at K + g, apex binds
    (2.9, 3.5, 12.0, 0.0, 3.0 - (2.9 + 3.5**2 / 43.6), 0.01, 0.005),  # too fast under the ceiling: unsafe
    (2.5, -1.0, 12.0, 0.0, 0.5, 0.01, 0.005),  # falling from high up, stops at 2.27: V = l = 0.5
    (1.0, -3.0, 12.0, 0.6, 1.0 - 1.8 + 1.1 * 0.6**2, 0.01, 0.005),  # cannot stop before T: the ground binds
    (1.2, -2.0, 12.0, 0.0, 1.2 - 2.0**2 / 4.4, 0.1, 0.03),  # stops at 0.29, then hovers
    (1.5, 1.0, 12.0, 0.0, 3.0 - (1.5 + 1.0 / 43.6), 0.12, 0.05),  # brakes to 1.52, then hovers (near the ridge)
]
FINE_ONLY = [  # paths that leave the coarse grid's domain
    (2.0, 3.0, 0.0, 0.0, 2.0 + 3.0 * 1.2 - 4.9 * 1.2**2, 0.005),  # free fall to below the ground at T
    (0.5, -3.0, 6.0, 0.0, 0.5 - 3.0 * 1.2 - 1.9 * 1.2**2, 0.005),  # K < g falling fast: far below the ground
    (1.0, -3.0, 12.0, 0.0, 1.0 - 3.0 * 1.2 + 1.1 * 1.2**2, 0.01),
]


def exact_costs(z, vz, k, u, dt):
    """min_h l(z_h) of control sequences ``u [..., H]`` integrated exactly (constant acceleration within a step)."""
    cost = torch.minimum(z, 3.0 - z)
    for h in range(u.shape[-1]):
        acc = k * u[..., h] - 9.8
        z, vz = z + vz * dt + 0.5 * acc * dt**2, vz + acc * dt
        cost = torch.minimum(cost, torch.minimum(z, 3.0 - z))
    return cost


def test_drone2d_exact_is_attained_and_never_beaten():
    """No control sequence beats drone2d_exact (up to the sampling of l in time: (K + g) dt^2 / 8); a deadbeat
    feedback (brake flat out, then hover) attains it where that is optimal, and down-then-up thrust switched at
    drone2d_switch's time attains it where the drone rises and cannot hover (0 < K < g)."""
    from toy_systems import drone2d_switch

    g = torch.Generator().manual_seed(0)
    dt = 0.01
    for tau in (1.2, 0.5):
        n, h = 400, round(tau / dt)
        x = Drone2D().sample_states(n, g, dtype=torch.float64)
        x[:, 2] = torch.tensor([0.0, 4.0, 9.8, 11.0, 12.0, 2.0, 7.0], dtype=torch.float64)[
            torch.randint(0, 7, (n,), generator=g)]
        z, vz, k = x.unbind(-1)
        v = drone2d_exact(z, vz, k, tau)
        assert bool(torch.isfinite(v).all())
        switched = (vz > 0) & (k > 0) & (k < 9.8)
        assert 0.15 * n < int(switched.sum()) < 0.5 * n
        # 300 sequences for every state: i.i.d. uniform, constant, and bang-bang with a random switch
        rand = 2 * torch.rand(100, 1, h, generator=g, dtype=torch.float64) - 1
        const = (2 * torch.rand(100, 1, 1, generator=g, dtype=torch.float64) - 1).expand(-1, 1, h)
        first, second = (torch.randint(0, 2, (2, 100, 1, 1), generator=g) * 2 - 1).double()
        switch = torch.randint(0, h + 1, (100, 1, 1), generator=g)
        bang = torch.where(torch.arange(h) < switch, first, second)
        u = torch.cat([rand, const, bang]).expand(-1, n, h)
        costs = exact_costs(z, vz, k, u, dt)
        assert float((costs - v).max()) <= 21.8 * dt**2 / 8 + 1e-9
        # the deadbeat feedback, step by step
        cost, zz, vv = torch.minimum(z, 3.0 - z), z.clone(), vz.clone()
        for _ in range(h):
            uu = ((9.8 - vv / dt) / k.clamp_min(1e-9)).clamp(-1, 1)
            c = exact_costs(zz, vv, k, uu[:, None], dt)
            acc = k * uu - 9.8
            zz, vv = zz + vv * dt + 0.5 * acc * dt**2, vv + acc * dt
            cost = torch.minimum(cost, c)
        tol = 21.8 * dt**2 / 2 + 21.8 * dt**2 / 8
        torch.testing.assert_close(cost[~switched], v[~switched], atol=tol, rtol=0)
        # down-then-up at the switch time; the step holding the switch thrusts at its average
        down = (drone2d_switch(z, vz, k, tau) / dt)[:, None] - torch.arange(h, dtype=torch.float64)
        seq = (1 - 2 * down.clamp(0, 1))[switched]
        torch.testing.assert_close(exact_costs(z[switched], vz[switched], k[switched], seq, dt), v[switched],
                                   atol=tol, rtol=0)


def drone2d_grid(grid, domain):
    # K slices are independent (dK = 0): three of them, K = 0, 6 and 12
    return solve(Drone2D(), grid, domain, dissipation="local")[0]


def grid_errors(vf, points):
    p = torch.tensor([row[:5] for row in points], dtype=torch.float64)
    exact = drone2d_exact(p[:, 0], p[:, 1], p[:, 2], 1.2 - p[:, 3])
    torch.testing.assert_close(exact, p[:, 4], atol=1e-12, rtol=0)  # the closed forms, written out by hand
    return (vf.value(p[:, 3], p[:, :3]) - exact).abs()


def slice_errors(vf, k, t, n=3000):
    """|grid - exact| on random box states of one K slice."""
    g = torch.Generator().manual_seed(int(k * 10 + t * 100))
    x = Drone2D().sample_states(n, g, dtype=torch.float64)
    x[:, 2] = k
    exact = drone2d_exact(x[:, 0], x[:, 1], k, 1.2 - t)
    return (vf.value(torch.full((len(x),), t, dtype=torch.float64), x) - exact).abs()


COARSE = ([51, 33, 3], [[-3.5, 6.5], [-8.0, 8.0], [0.0, 12.0]])  # cells of 0.2 m x 0.5 m/s; z = 1.5, vz = 0 on it
FINE = ([146, 97, 3], [[-8.0, 6.5], [-16.0, 8.0], [0.0, 12.0]])  # 0.1 m x 0.25 m/s


def test_drone2d_closed_forms_on_a_coarse_grid():
    """The grid solver against the closed forms on a coarse grid: hand-picked points within their tolerance,
    and on random states of the K = 0, 6 and 12 slices (where a closed form holds) small errors on average."""
    vf = drone2d_grid(*COARSE)
    err = grid_errors(vf, POINTS)
    tol = torch.tensor([row[5] for row in POINTS], dtype=torch.float64)
    assert bool((err <= tol).all()), [(row[:4], float(e)) for row, e in zip(POINTS, err, strict=True) if e > row[5]]
    x = Drone2D().sample_states(2000, torch.Generator().manual_seed(1), dtype=torch.float64)
    assert bool((vf.value(torch.zeros(2000, dtype=torch.float64), x) <= Drone2D().boundary(x) + 1e-9).all())
    for k in (0.0, 6.0, 12.0):
        for t in (0.0, 0.6):
            e = slice_errors(vf, k, t)
            assert float(e.mean()) < 0.05 and float(e.median()) < 0.005, (k, t, float(e.mean()), float(e.median()))


@pytest.mark.slow
def test_drone2d_points_known_by_hand():
    """The same on a grid of half the cell size: closer to the closed forms (convergence), also where paths
    leave the coarse domain; V never exceeds l and equals it at T."""
    s = Drone2D()
    vf = drone2d_grid(*FINE)
    err = grid_errors(vf, POINTS)
    tol = torch.tensor([row[6] for row in POINTS], dtype=torch.float64)
    assert bool((err <= tol).all()), [(row[:4], float(e)) for row, e in zip(POINTS, err, strict=True) if e > row[6]]
    # halving the cells brings the grid closer to the closed forms where the coarse grid was off
    coarse_vf = drone2d_grid(*COARSE)
    coarse = grid_errors(coarse_vf, POINTS)
    off = coarse > 0.01
    assert int(off.sum()) >= 3 and bool((err[off] < 0.6 * coarse[off]).all())
    err = grid_errors(vf, FINE_ONLY)
    assert bool((err <= torch.tensor([row[5] for row in FINE_ONLY], dtype=torch.float64)).all()), err
    # K = 6 holds the rising drones that cannot hover, where the grid sits below the exact value near the
    # states whose apex and final height balance (the switch of down-then-up thrust): about first order in the
    # cell there (mean 0.042 on the coarse grid, 0.018 here, 0.011 at the cpu profile's cells, which
    # test_groundtruth_compiled.py holds to an MAE of 0.01 over the box), so it is held to converging
    for k in (0.0, 6.0, 12.0):
        for t in (0.0, 0.6):
            e = slice_errors(vf, k, t)
            if k == 6.0:
                assert float(e.mean()) < 0.6 * float(slice_errors(coarse_vf, k, t).mean()) and float(e.mean()) < 0.025
                continue
            assert float(e.mean()) < 0.01 and float(e.quantile(0.95)) < 0.04, (k, t, float(e.mean()))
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


class _TwoControls(ControlAffineSystem):
    """Two controls, a state-dependent box and G: what the fast path's precomputed terms must carry."""

    name = "two_controls"
    state_names = ("x", "y")
    control_names = ("a", "b")
    horizon = 0.5

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([[-1.0, 1.0], [-1.0, 1.0]], dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-1.0, 1.0], [-0.5, 2.0]], dtype=torch.float64)

    def control_box(self, x):
        lo, hi = super().control_box(x)
        return lo, hi * (1.0 + 0.5 * torch.tanh(x[..., :1]))

    def open_loop_dynamics(self, x):
        return torch.stack([x[..., 1], -x[..., 0] + 0.3 * x[..., 1] ** 2], -1)

    def control_jacobian(self, x):
        one = torch.ones_like(x[..., 0])
        return torch.stack([torch.stack([0.2 * one, torch.zeros_like(one)], -1),
                            torch.stack([1.0 + 0.5 * x[..., 0], 0.7 * one], -1)], -2)

    def boundary(self, x):
        return 0.6 - x.norm(dim=-1)


class _Game(_TwoControls):
    """_TwoControls with two disturbances (a state-dependent box and G_d, one row of G_d zero everywhere)."""

    name = "two_controls_game"
    disturbance_names = ("d1", "d2")

    def __init__(self, mode: str = "avoid") -> None:
        self.mode = mode
        super().__init__()

    @property
    def disturbance_bounds(self) -> torch.Tensor:
        return torch.tensor([[-0.4, 0.6], [-0.3, 0.3]], dtype=torch.float64)

    def disturbance_box(self, x):
        lo, hi = super().disturbance_box(x)
        return lo * (1.0 + 0.3 * torch.cos(x[..., 1:2])), hi

    def disturbance_jacobian(self, x):
        zero = torch.zeros_like(x[..., 0])
        return torch.stack([torch.stack([zero, zero], -1), torch.stack([1.0 + 0.0 * zero, x[..., 1]], -1)], -2)

    def obstacle(self, x):
        return (x[..., 0] - 0.9).abs() - 0.2


class _OwnHamiltonian(_TwoControls):
    def hamiltonian(self, x, p):
        return ControlAffineSystem.hamiltonian(self, x, p)


@pytest.mark.parametrize("case", ["avoid", "reach", "pendulum", "two-controls", "drone2d-local", "game-avoid",
                                  "game-reach", "game-reach-avoid", "air3d", "dubins-reach-avoid"])
def test_the_affine_fast_path_equals_the_generic_hamiltonian(case):
    """The solver's precomputed f0 / G (/ G_d) path (the default for control-affine systems) gives the generic
    Hamiltonian's values, eager: the same numbers up to the order of the sums (1e-12 of max |V| in float64), for
    games (a disturbance) and reach-avoid problems too."""
    from systems import get_system

    system, grid, domain, kw = {
        "avoid": (DoubleIntegrator("avoid"), [41, 36], DOMAIN, {}),
        "reach": (DoubleIntegrator("reach"), [41, 36], DOMAIN, {}),
        "pendulum": (Pendulum(), [40, 41], None, {}),
        "two-controls": (_TwoControls(), [33, 31], [[-1.5, 1.5], [-1.5, 1.5]], {"dissipation": "local"}),
        "drone2d-local": (Drone2D(), [48, 35, 3], [[-13.0, 10.5], [-17.0, 17.0], [0.0, 12.0]],
                          {"dissipation": "local"}),
        "game-avoid": (_Game("avoid"), [33, 31], [[-1.5, 1.5], [-1.5, 1.5]], {"dissipation": "local"}),
        "game-reach": (_Game("reach"), [33, 31], [[-1.5, 1.5], [-1.5, 1.5]], {}),
        "game-reach-avoid": (_Game("reach_avoid"), [33, 31], [[-1.5, 1.5], [-1.5, 1.5]], {"dissipation": "local"}),
        "air3d": (get_system("air3d"), [21, 21, 12], [[-2.0, 2.0], [-2.0, 2.0], [-3.1416, 3.1416]],
                  {"dissipation": "local"}),
        "dubins-reach-avoid": (get_system("examples.dubins_reach_avoid:DubinsReachAvoid"), [21, 21, 12],
                               [[-1.6, 1.6], [-1.6, 1.6], [-3.1416, 3.1416]], {"dissipation": "local"}),
    }[case]
    cfg = GroundTruthConfig(grid=grid, domain=domain, compile=False, save_every=0.1, **kw)
    g = gt.make_grid(system, cfg, "cpu", torch.float64)
    _, fast, s_fast = gt.solve(system, g, cfg)
    _, plain, s_plain = gt.solve(system, g, cfg, fast=False)
    assert (s_fast["path"], s_plain["path"]) == ("affine", "generic")
    assert np.abs(fast - plain).max() <= 1e-12 * np.abs(plain).max()
    assert np.abs(fast[-1] - fast[0]).max() > 0.05  # the value moved: the Hamiltonian was not zero


def test_a_system_with_its_own_hamiltonian_takes_the_generic_path():
    cfg = GroundTruthConfig(grid=[9, 9], domain=[[-1.5, 1.5], [-1.5, 1.5]], compile=False, save_every=0.1)
    system = _OwnHamiltonian()
    _, _, stats = gt.solve(system, gt.make_grid(system, cfg, "cpu", torch.float64), cfg)
    assert stats["path"] == "generic"
