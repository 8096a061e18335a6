"""The learning stages on games and reach-avoid problems: path costs, MPC labels against the grid truths (what they
bound), the game and reach-avoid residuals on values known in closed form, verification's opponents, and the
one-player numbers they must leave alone."""

import math

import pytest
import torch
from test_games import _solve

from reachcli.config import MPCConfig, VerifyConfig
from reachcli.method import losses, verify
from reachcli.method.labels import mpc
from reachcli.method.labels.bootstrap import bootstrap_labels
from reachcli.method.rollout import PathCost, policy_rollout, rollout_trajectory, step
from reachcli.method.valuefn import ValueFunction
from systems import get_system
from systems.base import ControlAffineSystem

DUBINS_RA = "examples.dubins_reach_avoid:DubinsReachAvoid"


# ---- closed-form toys ----------------------------------------------------------------------------
class Line(ControlAffineSystem):
    """x' = u + d on a line, |u| <= u_max, |d| <= d_max (d_max 0: one player), T = 1; ``avoid`` l = |x| - 0.2, or
    ``reach_avoid`` l = |x| - 0.2 with the obstacle x <= -0.6 (g = x + 0.6)."""

    name = "line"
    state_names = ("x",)
    control_names = ("u",)

    def __init__(self, mode: str = "avoid", u_max: float = 1.0, d_max: float = 0.0):
        self.mode, self.u_max, self.d_max = mode, float(u_max), float(d_max)
        self.disturbance_names = ("d",) if d_max > 0 else ()
        super().__init__()

    @property
    def state_bounds(self):
        return torch.tensor([[-1.0, 1.0]], dtype=torch.float64)

    @property
    def control_bounds(self):
        return torch.tensor([[-self.u_max, self.u_max]], dtype=torch.float64)

    @property
    def disturbance_bounds(self):
        return torch.tensor([[-self.d_max, self.d_max]] if self.d_max > 0 else [], dtype=torch.float64).reshape(-1, 2)

    def open_loop_dynamics(self, x):
        return torch.zeros_like(x)

    def control_jacobian(self, x):
        return torch.ones_like(x).unsqueeze(-1)

    def disturbance_jacobian(self, x):
        return torch.ones_like(x).unsqueeze(-1)

    def boundary(self, x):
        return x[..., 0].abs() - 0.2

    def obstacle(self, x):
        return x[..., 0] + 0.6


def _closed_form(fn, t, x):
    """V, dV/dt and dV/dx of a closed-form value by autograd (exact away from its kinks)."""
    t, x = t.clone().requires_grad_(True), x.clone().requires_grad_(True)
    v = fn(t, x)
    dt, dx = torch.autograd.grad(v.sum(), (t, x))
    return v.detach(), dt, dx


def test_the_game_residual_vanishes_on_the_exact_game_value():
    """x' = u + d, |u| <= 0.5 pushes away, |d| <= 1 pulls in: V = |x| - 0.2 - 0.5 (T - t) (the worst net drift is
    0.5 inwards). The HJB-VI residual with the game Hamiltonian is zero on it (away from x = 0); the one-player
    value |x| - 0.2 (the control wins alone) leaves the residual -0.5 (the disturbance's pull)."""
    s = Line("avoid", u_max=0.5, d_max=1.0)
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(400, 1, generator=g, dtype=torch.float64) * 2 - 1)
    x = x[x[:, 0].abs() > 0.05]
    t = torch.rand(x.shape[0], generator=g, dtype=torch.float64)
    v, dvdt, dvdx = _closed_form(lambda t, x: x[:, 0].abs() - 0.2 - 0.5 * (1 - t), t, x)
    assert float(losses.pde_residual(s, x, v, dvdt, dvdx).abs().max()) < 1e-12
    v, dvdt, dvdx = _closed_form(lambda t, x: x[:, 0].abs() - 0.2 + 0 * t, t, x)
    assert torch.allclose(losses.pde_residual(s, x, v, dvdt, dvdx), torch.full_like(v, -0.5))


def _reach_avoid_value(t, x):
    """x' = u, |u| <= 1, reach |x| <= 0.2 without x <= -0.6: V = max(-(x + 0.6), max(|x| - (T - t), 0) - 0.2)."""
    xx = x[:, 0]
    return torch.maximum(-(xx + 0.6), torch.clamp(xx.abs() - (1 - t), min=0) - 0.2)


def test_the_reach_avoid_residual_vanishes_on_the_exact_value_and_not_on_wrong_ones():
    """DeepReach's brat form max(min(dV/dt + H, l - V), -g - V): zero on the closed-form reach-avoid value (away
    from its kinks); clearly positive for the reach-only value where the obstacle sets V (it forgets g); and the
    reach-only residual min(dV/dt + H, l - V) is -1 on the exact value there: the obstacle term makes it vanish."""
    s = Line("reach_avoid")
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2000, 1, generator=g, dtype=torch.float64) * 2 - 1
    t = torch.rand(x.shape[0], generator=g, dtype=torch.float64)
    xx, tau = x[:, 0], 1 - t
    away = ((xx.abs() - tau).abs() > 0.02) & (xx.abs() > 0.02) & ((xx + 0.4).abs() > 0.02) & ((xx + 0.6).abs() > 0.02)
    x, t = x[away], t[away]
    v, dvdt, dvdx = _closed_form(_reach_avoid_value, t, x)
    assert float(losses.pde_residual(s, x, v, dvdt, dvdx).abs().max()) < 1e-12
    assert torch.equal(s.terminal_value(x), _reach_avoid_value(torch.ones_like(t), x))  # V(x, T) = max(l, -g)
    reach_only = torch.clamp(x[:, 0].abs() - (1 - t), min=0) - 0.2
    inside = -(x[:, 0] + 0.6) > reach_only + 0.02  # where the obstacle sets V (V = -g)
    assert int(inside.sum()) > 50
    one_player = torch.minimum(dvdt + s.hamiltonian(x, dvdx), s.boundary(x) - v)
    assert torch.allclose(one_player[inside], torch.full_like(v[inside], -1.0))
    v, dvdt, dvdx = _closed_form(lambda t, x: torch.clamp(x[:, 0].abs() - (1 - t), min=0) - 0.2, t, x)
    res = losses.pde_residual(s, x, v, dvdt, dvdx)
    assert float(res[inside].min()) > 0.02 and float(res[inside].median()) > 0.1  # -g - V > 0 there


# ---- path costs and the bootstrap -------------------------------------------------------------------
def test_path_costs_step_by_step_and_the_reach_avoid_bootstrap_are_the_systems():
    """PathCost's running cost equals System.path_cost on random Dubins reach-avoid paths; the bootstrap's label
    at x_i is path_cost of the tail x_i.. (brute force), kept for every i before the running cost's minimum."""
    s = get_system(DUBINS_RA)
    g = torch.Generator().manual_seed(2)
    x0 = s.sample_states(64, g, dtype=torch.float64)
    u = (torch.rand(64, 30, 1, generator=g, dtype=torch.float64) * 2 - 1) * 1.2
    tx, _ = rollout_trajectory(s, x0, u, torch.full((64,), 30), 0.05)
    path = tx.transpose(0, 1)
    acc = PathCost(s, path[0])
    for k in range(1, path.shape[0]):
        acc.add(path[k])
    assert torch.equal(acc.cost, s.path_cost(path))
    t, x, v = bootstrap_labels(s, tx.numpy(), torch.zeros(64).numpy(), 0.05, box_margin=10.0)
    assert len(v) > 100
    rows = {}
    for i in range(64):
        running = torch.maximum(s.boundary(path[:, i]), torch.cummax(-s.obstacle(path[:, i]), 0).values)
        kstar = int(running.argmin())
        for j in range(kstar):
            rows[(round(j * 0.05, 6), *tx[i, j].float().tolist())] = float(s.path_cost(path[j:, i]))
    assert len(rows) == len(v)
    for tj, xj, vj in zip(t, x, v, strict=True):
        assert abs(rows[(round(float(tj), 6), *xj.tolist())] - float(vj)) < 1e-5


# ---- MPC labels against the grid truths -------------------------------------------------------------
@pytest.fixture(scope="module")
def air3d_truth():
    return _solve(get_system("air3d"), [33, 33, 20], 2.0)[2]


@pytest.fixture(scope="module")
def dubins_ra_truth():
    return _solve(get_system(DUBINS_RA), [41, 41, 24], 1.6)[2]


def test_a_reach_avoid_networks_value_is_clipped_to_the_values_bounds(dubins_ra_truth):
    """V in [-g, max(l, -g)] holds for the true reach-avoid value (the grid truth, checked here); the network's value
    is clipped to it, so it is never farther from the truth than the raw network's; an avoid network is untouched."""
    from reachcli.config import ModelConfig
    from reachcli.method.model import ValueNetwork
    from reachcli.method.valuefn import NetworkValueFunction

    s = get_system(DUBINS_RA)
    torch.manual_seed(0)
    net = ValueNetwork(s, ModelConfig(width=32, hidden_layers=2, output_scale=2.0))
    vf = NetworkValueFunction(net)
    x = s.sample_states(4000, torch.Generator().manual_seed(3), verify=True)
    t = torch.rand(4000, generator=torch.Generator().manual_seed(4)) * 1.6
    with torch.no_grad():
        raw = net(t, x)
    v, truth = vf.value(t, x), dubins_ra_truth.value(t, x)
    low, high = -s.obstacle(x), torch.maximum(s.boundary(x), -s.obstacle(x))
    # the bounds of the value, up to the grid's error (0.034 at the target's centre, where l's cone tip falls between
    # nodes 0.08 apart)
    assert bool((truth >= low - 0.05).all() and (truth <= high + 0.05).all())
    assert bool((v >= low - 1e-6).all() and (v <= high + 1e-6).all())
    moved = (v - raw).abs() > 1e-6
    assert int(moved.sum()) > 200  # the untrained network leaves the interval often (344 of 4,000 here)
    assert bool(((v - truth).abs() <= (raw - truth).abs() + 0.05).all())
    assert float((v - truth).abs().mean()) < float((raw - truth).abs().mean())
    torch.testing.assert_close(vf.value_and_gradient(t, x)[0], v)
    avoid = ValueNetwork(get_system("air3d"), ModelConfig(width=32, hidden_layers=2))
    xa = get_system("air3d").sample_states(100, torch.Generator().manual_seed(5))
    with torch.no_grad():
        assert torch.equal(NetworkValueFunction(avoid).value(torch.zeros(100), xa), avoid(torch.zeros(100), xa))


def _gap(system, vf, cfg, seed=2, **kw):
    """label - truth (reach: truth - label), for the labels at t >= 0 (where the truth is stored)."""
    r = mpc.generate(system, cfg, seed=seed, **kw)
    t, x, v = (torch.as_tensor(r[k], dtype=torch.float64) for k in ("t", "x", "v"))
    keep = t >= 0
    return system.depth(v[keep] - vf.value(t[keep], x[keep]))


def test_reach_avoid_labels_are_upper_bounds_of_the_grid_truth(dubins_ra_truth):
    """One player, reach_avoid: a label is the path cost of a concrete control sequence, so V <= label (up to the
    grid's error and Euler's: 0.050 at most over these 200 states, mean gap 0.099)."""
    s = get_system(DUBINS_RA)
    cfg = MPCConfig(num_states=200, batch_size=200, samples=64, iterations=5, dt=0.02)
    gap = _gap(s, dubins_ra_truth, cfg)  # depth: -(label - V) for reach
    assert gap.numel() == 200 and float(gap.max()) < 0.06


def test_game_labels_against_sampled_opponents_can_exceed_the_truth(air3d_truth):
    """Air3D (avoid): the label of a control against K sampled disturbance sequences is its worst over the K, not
    over all disturbances, so it is no lower bound of V. Measured on 200 states (33 x 33 x 20 grid truth,
    seed 2): K = 1: 15% of the labels exceed V by more than 0.05, by 0.30 at most; K = 4: 3.5%, 0.19;
    K = 16: 0.5%, 0.06. More opponents, fewer and smaller excesses."""
    s = get_system("air3d")
    share, worst = {}, {}
    for k in (1, 16):
        cfg = MPCConfig(num_states=200, batch_size=200, samples=64, iterations=5, dt=0.02, disturbance_samples=k)
        gap = _gap(s, air3d_truth, cfg)
        share[k], worst[k] = float((gap > 0.05).double().mean()), float(gap.max())
    assert share[1] > 0.05 and worst[1] > 0.2, (share, worst)  # not lower bounds
    assert share[16] < share[1] / 5 and worst[16] < 0.1, (share, worst)


def test_refinement_labels_play_the_values_disturbance(air3d_truth, monkeypatch):
    """With a value (refinement), a game's MPC plays the value's d* = optimal_disturbance(x, grad V) in every
    rollout, and the sampled opponents are not drawn; against the grid truth's d* the labels stay within 0.1 of V
    (the coarse grid's d* is not exactly the worst)."""
    s = get_system("air3d")
    calls = []
    orig = ValueFunction.disturbance

    def spy(self, t, x):
        calls.append(x.shape[0])
        return orig(self, t, x)

    monkeypatch.setattr(ValueFunction, "disturbance", spy)
    monkeypatch.setattr(mpc, "sample_disturbances", lambda *a, **k: pytest.fail("sampled opponents with a value"))
    cfg = MPCConfig(num_states=60, batch_size=60, samples=32, iterations=5, dt=0.02)
    gap = _gap(s, air3d_truth, cfg, value_fn=air3d_truth, t_switch=0.0, horizon=1.0)
    assert calls and max(calls) == 60 * 32
    assert float(gap.max()) < 0.1 and float(gap.mean()) < 0.05


def test_refinement_can_play_the_sampled_opponents_instead(air3d_truth, monkeypatch):
    """``mpc.refine_opponent: sampled``: the refinement's rollouts play the K sampled sequences (no network gradient
    per sample and step), the value only as the warm start's terminal cost and the policy; its labels then stand
    to V as gen-mpc's do (measured here: within 0.2 above V at most)."""
    s = get_system("air3d")
    monkeypatch.setattr(ValueFunction, "disturbance", lambda *a: pytest.fail("d* asked for"))
    drawn = []
    orig = mpc.sample_disturbances

    def spy(system, shape, *a, **k):
        drawn.append(shape)
        return orig(system, shape, *a, **k)

    monkeypatch.setattr(mpc, "sample_disturbances", spy)
    cfg = MPCConfig(num_states=30, batch_size=30, samples=16, iterations=4, dt=0.02, refine_opponent="sampled")
    gap = _gap(s, air3d_truth, cfg, value_fn=air3d_truth, t_switch=0.5, horizon=1.0)  # a warm start of 0.5 s
    assert drawn == [(30, cfg.disturbance_samples)]
    assert gap.numel() == 30 and float(gap.max()) < 0.2


# ---- verification's opponents -----------------------------------------------------------------------
class Exact(ValueFunction):
    """The drift game's V = |x| - 0.2 - 0.5 (T - t) (gradient by autograd)."""

    def __init__(self, system):
        self.system, self.device, self.attrs = system, torch.device("cpu"), {}

    def value(self, t, x):
        return x[:, 0].abs() - 0.2 - 0.5 * (1 - t.to(x.dtype))


def test_verify_counts_a_violation_if_any_opponent_breaks_the_rollout():
    """From x = 0.6 the learned d* pulls the state into |x| <= 0.2 within T (V = -0.1): a violation, though
    without the disturbance the control holds it out; from x = 1 (V = 0.3) no opponent breaks it; the report lists
    the opponents."""
    s = Line("avoid", u_max=0.5, d_max=1.0)
    vf = Exact(s)
    x = torch.tensor([[0.6], [1.0], [-1.0]])
    cfg = VerifyConfig(dt=0.01, chunk=2, disturbance_samples=3)
    assert verify.opponents(s, cfg) == ["learned", "sampled:3"]
    assert verify.violations(s, vf, x, cfg, seed=1).tolist() == [True, False, False]
    alone = policy_rollout(s, vf, x, 0.0, 0.01)[0]  # no opponent: d = 0
    assert bool((alone > 0).all())
    assert verify.opponents(Line("avoid"), cfg) == []


# ---- one player: the same operations ------------------------------------------------------------------
def test_one_player_costs_are_the_old_arithmetic():
    """Without a disturbance and not reach_avoid, the MPC's rollout_cost and the closed loop's cost are the chain
    of torch.minimum over l they were before games (torch.equal on the drone)."""
    s = get_system("drone2d")
    g = torch.Generator().manual_seed(3)
    x0 = s.sample_states(32, g)
    u = torch.rand(20, 32, s.control_dim, generator=g) * 10
    steps = torch.randint(5, 21, (32,), generator=g)
    x, cost = x0, s.boundary(x0)
    for h in range(20):
        x = step(s, x, u[h], 0.05)
        cost = torch.minimum(cost, s.boundary(x)) if h < 5 else torch.where(steps > h, torch.minimum(
            cost, s.boundary(x)), cost)
    assert torch.equal(mpc.rollout_cost(s, x0, u, steps, 0.05), cost)
    assert not math.isnan(float(cost.sum()))


# ---- the chain ----------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("case", ["air3d", "dubins_reach_avoid"])
def test_smoke_chain_of_a_game_and_a_reach_avoid_problem(case, tmp_path):
    """gen-mpc, bootstrap, pretrain, curriculum (with its refinements), finetune, ground truth and verify run on
    the smoke profiles; the game's report names its opponents, the reach-avoid's labels are path costs."""
    from conftest import ROOT

    from reachcli.config import load_config
    from reachcli.run import runner, stages
    from reachcli.run.artifacts import read_labels
    from reachcli.run.case import read_case

    path = ROOT / ("pipelines/air3d.yaml" if case == "air3d" else "examples/dubins_reach_avoid.yaml")
    cfg = load_config(path, "smoke")
    runner.run(cfg, read_case(path), tmp_path, ["verify"], log=lambda m: None, show=lambda m: None)
    report = stages.read_report(tmp_path / "verify.json")
    system = stages.build_system(cfg)
    labels = read_labels(tmp_path / "mpc.h5", system)
    assert len(labels.v) == cfg.mpc.num_states and bool(torch.isfinite(torch.as_tensor(labels.v)).all())
    assert "ground_truth" in report and report["mode"] == system.mode
    if case == "air3d":
        assert report["opponents"] == ["learned", f"sampled:{cfg.verify.disturbance_samples}"]
    else:
        assert "opponents" not in report
        x = torch.as_tensor(labels.x, dtype=torch.float64)
        v = torch.as_tensor(labels.v, dtype=torch.float64)
        assert bool((v >= -system.obstacle(x) - 1e-5).all())  # a path cost is at least -g(x_0)
        assert bool((v <= system.terminal_value(x) + 1e-5).all())  # and at most max(l, -g) at x_0
