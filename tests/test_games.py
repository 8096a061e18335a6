"""Grid truths of games and reach-avoid problems against independent checks: Air3D's structure (V <= l, its
mirror symmetry, V = l where the evader holds the relative heading at 0) and closed-loop games played with the
grid's own optimal policies; the Dubins reach-avoid set against straight-line paths and the grid policy's paths."""

import math

import pytest
import torch

from reachcli.config import GroundTruthConfig
from reachcli.method import groundtruth as gt
from reachcli.method.valuefn import GridValueFunction
from systems import get_system


def _solve(system, grid, half_width):
    """V of ``system`` on ``grid`` points over [-w, w]^2 x the periodic angle, float64, eager, slices every 0.05 s."""
    domain = [[-half_width, half_width], [-half_width, half_width], [-math.pi, math.pi]]
    cfg = GroundTruthConfig(grid=grid, domain=domain, compile=False, save_every=0.05, dissipation="local",
                            dtype="float64")
    g = gt.make_grid(system, cfg, "cpu", torch.float64)
    times, values, _ = gt.solve(system, g, cfg)
    return g, torch.as_tensor(values), GridValueFunction(system, [a.numpy() for a in g.axes], times, values,
                                                           dtype=torch.float64)


@pytest.fixture(scope="module")
def air3d():
    """Air3D on 33 x 33 x 20 points over [-2, 2]^2 (cells of 0.125 m and 18 degrees; about 5 s)."""
    s = get_system("air3d")
    return (s, *_solve(s, [33, 33, 20], 2.0))


@pytest.fixture(scope="module")
def dubins_ra():
    """The Dubins reach-avoid example on 41 x 41 x 24 points over [-1.6, 1.6]^2 (about 4 s)."""
    s = get_system("examples.dubins_reach_avoid:DubinsReachAvoid")
    return (s, *_solve(s, [41, 41, 24], 1.6))


def test_air3d_value_structure(air3d):
    """V(., T) = l; l - 2 v (T - t) <= V(., t) <= l (the turn terms rotate (x, y) without changing its norm, so
    ||(x, y)|| shrinks at most at 2 v); V falls as the horizon grows; V is symmetric under (y, psi) -> (-y, -psi);
    and V = l on the slice psi = 0, where the evader copies the pursuer's turn (u = d) and the distance stays put
    (within the scheme's diffusion across psi)."""
    s, g, values, _ = air3d
    x = g.states()
    lx = s.boundary(x)
    times = torch.linspace(1.0, 0.0, values.shape[0], dtype=torch.float64)
    assert torch.equal(values[0], lx)
    for k, t in enumerate(times.tolist()):
        assert float((values[k] - lx).max()) <= 1e-12
        assert float((lx - 2 * s.speed * (1.0 - t) - values[k]).max()) <= 1e-9, t
    # stored T, ..., 0: a longer horizon, no higher V (the scheme overshoots by 0.0056 at most on this grid)
    assert float((values[1:] - values[:-1]).max()) <= 0.01
    n = g.shape[2]
    mirror = values[:, :, torch.arange(g.shape[1] - 1, -1, -1)][..., [(-k) % n for k in range(n)]]
    assert float((mirror - values).abs().max()) <= 1e-9 * float(values.abs().max())
    k0 = n // 2
    assert abs(float(g.axes[2][k0])) < 1e-12
    box = (g.axes[0].abs() <= 1.0)[:, None] & (g.axes[1].abs() <= 1.0)[None, :]
    err = (values[-1, :, :, k0] - lx[:, :, k0]).abs()[box]
    assert float(err.max()) < 0.08 and float(err.mean()) < 0.03, (float(err.max()), float(err.mean()))
    # the game is not trivial: a share of the box is captured beyond the capture disc itself
    v0 = values[-1][box]
    assert float((v0 < 0).double().mean()) > 1.5 * float((lx[box] < 0).double().mean())


def _play(system, vf, x0, control, disturbance, dt=0.01):
    """min_k l(x_k) of the closed-loop game from t = 0 to T (Euler), each side a feedback ``(x, grad V) -> action``."""
    x, path = x0.clone(), [x0]
    for k in range(round(float(system.horizon) / dt)):
        p = vf.gradient(torch.full((x.shape[0],), k * dt, dtype=x.dtype), x)
        x = system.wrap_state(x + dt * system.dynamics(x, control(x, p), disturbance(x, p)))
        path.append(x)
    return system.path_cost(torch.stack(path))


def test_air3d_closed_loop_games_with_the_grids_policies(air3d):
    """Games played with the grid's u* and d* (argmax / argmin of <grad V, f>): both optimal, the cost of the play
    is V (up to the grid's error: 0.012 on average); the evader's u* keeps every state of V > 0.15 uncaptured
    against u*-blind pursuers (turning flat out either way, going straight) and against d*; the pursuer's d*
    captures every state of V < -0.05 against such evaders and against u*."""
    s, _, _, vf = air3d
    x0 = s.sample_states(150, torch.Generator().manual_seed(0), dtype=torch.float64)
    x0[:, :2] *= 0.9  # so that the plays stay on the grid's domain
    v = vf.value(torch.zeros(150, dtype=torch.float64), x0)
    safe, caught = v > 0.15, v < -0.05
    assert int(safe.sum()) > 80 and int(caught.sum()) > 5

    def const(c):
        return lambda x, p: torch.full((x.shape[0], 1), c, dtype=x.dtype)

    def ustar(x, p):
        return s.optimal_control(x, p)

    def dstar(x, p):
        return s.optimal_disturbance(x, p)

    both = _play(s, vf, x0, ustar, dstar)
    assert float((both - v).abs().mean()) < 0.025, float((both - v).abs().mean())
    for other in (const(-3.0), const(0.0), const(3.0)):
        assert float(_play(s, vf, x0[safe], ustar, other).min()) > 0
        assert float(_play(s, vf, x0[caught], other, dstar).max()) < 0
    assert float(both[safe].min()) > 0 and float(both[caught].max()) < 0


def test_dubins_reach_avoid_set_against_straight_paths_and_the_obstacle(dubins_ra):
    """Every state whose straight path (u = 0) enters the target within T, 0.02 deep, without coming within 0.02
    of the obstacle before is in the set (V < 0: going straight is one of the controls the minimum is over); every
    state in the obstacle is out (V >= -g > 0) and every state 0.01 deep in the target in; on the grid
    -g <= V <= max(l, -g) at every time, and V(., T) = max(l, -g)."""
    s, g, values, vf = dubins_ra
    x = g.states()
    torch.testing.assert_close(values[0], torch.maximum(s.boundary(x), -s.obstacle(x)), atol=0, rtol=0)
    assert bool((values >= -s.obstacle(x) - 1e-12).all())
    assert bool((values <= torch.maximum(s.boundary(x), -s.obstacle(x)) + 1e-12).all())
    x0 = s.sample_states(4000, torch.Generator().manual_seed(0), dtype=torch.float64)
    v = vf.value(torch.zeros(4000, dtype=torch.float64), x0)
    heading = torch.stack([torch.cos(x0[:, 2]), torch.sin(x0[:, 2]), torch.zeros(4000, dtype=torch.float64)], -1)
    straight = x0 + torch.linspace(0.0, 1.5, 301, dtype=torch.float64)[:, None, None] * heading  # [K + 1, B, 3]
    lx, gx = s.boundary(straight), s.obstacle(straight)
    cost = torch.maximum(lx, torch.cummax(0.02 - gx, 0).values).min(0).values  # 0.02 clear of the obstacle
    reaches = cost < -0.02
    assert int(reaches.sum()) > 300
    assert float(v[reaches].max()) < 0
    inside = s.obstacle(x0) < 0
    assert int(inside.sum()) > 50 and float(v[inside].min()) > 0
    target = s.boundary(x0) < -0.01
    assert int(target.sum()) > 100 and float(v[target].max()) < 0
    share = float((v < 0).double().mean())
    assert 0.15 < share < 0.5, share  # more than the straight paths, less than everything


def test_dubins_reach_avoid_policy_reaches_without_touching(dubins_ra):
    """The grid's optimal control (argmin of <grad V, f>) followed from states of V < -0.05 reaches the target
    within T without touching the obstacle (path_cost <= 0), including a state behind the obstacle that must
    turn around it; from the state right behind it (blocked, V > 0) it does not."""
    s, _, _, vf = dubins_ra
    x0 = s.sample_states(2000, torch.Generator().manual_seed(1), dtype=torch.float64)
    v = vf.value(torch.zeros(2000, dtype=torch.float64), x0)
    start = torch.cat([x0[v < -0.05][:200], torch.tensor([[-0.9, 0.0, 0.0]], dtype=torch.float64)])
    behind = torch.tensor([[-0.5, 0.0, 0.0]], dtype=torch.float64)
    assert float(vf.value(torch.zeros(1, dtype=torch.float64), start[-1:])) < 0
    assert float(vf.value(torch.zeros(1, dtype=torch.float64), behind)) > 0

    def run(x):
        xs, dt = [x], 0.005
        for k in range(round(1.5 / dt)):
            u = vf.safe_control(torch.full((x.shape[0],), k * dt, dtype=x.dtype), x)
            x = s.wrap_state(x + dt * s.dynamics(x, u))
            xs.append(x)
        return torch.stack(xs)

    path = run(start)
    cost = s.path_cost(path)
    assert float(cost.max()) <= 0, (start[cost > 0], cost[cost > 0])
    assert float(s.obstacle(path[:, -1]).min()) > 0  # the state behind the obstacle went around it, not through
    assert float(s.path_cost(run(behind))) > 0


def test_the_neural_cbf_refuses_a_game_in_one_line(tmp_path):
    """compare's neural CBF is an avoid barrier without a disturbance: asked for Air3D it says so before reading
    any labels (compare's default rows leave it out for a game)."""
    from conftest import ROOT

    from reachcli.config import load_config
    from reachcli.errors import ReachError
    from reachcli.run.stages.compare import _cbf_row

    cfg = load_config(ROOT / "pipelines" / "air3d.yaml", "smoke")
    with pytest.raises(ReachError, match=r"compare: air3d is a game \(it has a disturbance\); the neural CBF"):
        _cbf_row(cfg, tmp_path, tmp_path, "cpu", None, print)


def test_compare_says_why_it_runs_no_neural_cbf_row():
    """A game or a reach-avoid problem gets no CBF row in Table II, and the table says why in a line."""
    from conftest import ROOT

    from reachcli.config import load_config
    from reachcli.run.stages.common import build_system
    from reachcli.run.stages.compare import cbf_refusal, format_table

    air = build_system(load_config(ROOT / "pipelines" / "air3d.yaml", "smoke"))
    ra = build_system(load_config(ROOT / "examples" / "dubins_reach_avoid.yaml", "smoke"))
    assert cbf_refusal(build_system(load_config(ROOT / "pipelines" / "drone2d.yaml", "smoke"))) is None
    assert "air3d is a game" in cbf_refusal(air)
    assert "reach_avoid problem" in cbf_refusal(ra)
    row = {"method": "vanilla", "learned_volume": 0.5, "recovered_volume": 0.25, "mse": 0.01,
           "rollout_failure_rate": None, "train_seconds": 3.0}
    text = format_table({"slice": None, "rows": [row], "not_run": {"neural_cbf": cbf_refusal(air)}})
    assert text.splitlines()[2].startswith("| vanilla | 50.00% | 25.00% |")
    assert text.splitlines()[-1] == f"neural_cbf: not run: {cbf_refusal(air)}"
