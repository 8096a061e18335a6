"""The safety filter in a game: the double integrator pushed by a bounded wind d (|d| <= 0.5), whose exact value is
the one-player value at the control authority left over (1 - 0.5). blend's half-space holds against every d in the
box, the filters keep the car off the wall against the value's d* and random opponents, and the stage says which
opponent it played."""

import json

import numpy as np
import pytest
import torch
from test_safety_filter import WALL_CASE, ExactDI, WallRacer, into_the_wall

from reachcli.errors import ReachError
from reachcli.method.safety_filter import SafetyFilter
from reachcli.method.valuefn import ValueFunction
from reachcli.run.stages import filter as stage

WIND = 0.5


class WindyWall(WallRacer):
    """dx1 = x2, dx2 = u + d, |u| <= 1, |d| <= WIND; the nominal accelerates into the wall at x1 = 0."""

    name = "windy_wall"
    disturbance_names = ("d",)

    @property
    def disturbance_bounds(self) -> torch.Tensor:
        return torch.tensor([[-WIND, WIND]], dtype=torch.float64)

    def disturbance_jacobian(self, x):
        return self.control_jacobian(x)


class ExactWindy(ValueFunction):
    """The game's exact value: the worst wind (d = -WIND while braking) leaves an authority a = 1 - WIND, so
    V = min over s in [0, T - t] of x1 + x2 s + a s^2 / 2, at s* = clip(-x2 / a, 0, T - t), grad V = (1, s*)."""

    def __init__(self, system, authority: float = 1.0 - WIND):
        self.system, self.device, self.attrs, self.a = system, torch.device("cpu"), {}, authority

    def _s(self, t, x):
        return torch.minimum((-x[:, 1] / self.a).clamp_min(0), self.system.horizon - t.to(x.dtype))

    def value(self, t, x):
        s = self._s(t, x)
        return x[:, 0] + x[:, 1] * s + 0.5 * self.a * s**2

    def gradient(self, t, x):
        return torch.stack([torch.ones_like(x[:, 0]), self._s(t, x)], -1)


def windy_starts(n=8, seed=0):
    """n start states with V(x, 0) > 0.3 moving towards the wall (x2 < 0): the nominal (u = -1) in the worst wind
    (-0.5) hits it within sqrt(2 x1 / 1.5) <= 1.7 s."""
    s = WindyWall()
    vf = ExactWindy(s)
    x0, kept, _ = stage.start_states(s, vf, 8 * n, 0.3, torch.Generator().manual_seed(seed), "cpu")
    x0 = x0[x0[:, 1] < 0][:n]
    assert kept == 8 * n and x0.shape[0] == n
    return s, vf, x0


def test_the_exact_game_value_is_the_worst_winds_value():
    """Against a closed-loop check: braking (u = +1) against d = -WIND from V's minimiser gives V's level."""
    s = WindyWall()
    vf = ExactWindy(s)
    x = torch.tensor([[1.0, -1.2], [0.4, 0.3], [1.5, -2.0]], dtype=torch.float64)
    v = vf.value(torch.zeros(3, dtype=torch.float64), x)
    tt = torch.linspace(0, 3.0, 30001, dtype=torch.float64)[:, None]
    x1 = x[:, 0] + x[:, 1] * tt + 0.5 * (1 - WIND) * tt**2  # the braking car in the worst wind
    torch.testing.assert_close(x1.min(0).values, v, atol=1e-6, rtol=0)
    assert bool((vf.disturbance(torch.zeros(3), x)[x[:, 1] < 0] == -WIND).all())  # the wind pushes to the wall


def test_blend_holds_its_constraint_against_every_disturbance_in_the_box():
    """At random states and nominals, blend's control keeps grad V . f(x, u, d) >= -gamma (V - level) for every
    d in [-WIND, WIND] wherever some box control can; the one-player half-space (d = 0) does not."""
    s, level, gamma = WindyWall(), 0.1, 1.0
    vf = ExactWindy(s)
    g = torch.Generator().manual_seed(1)
    x = s.sample_states(2000, g, dtype=torch.float64)
    u_nom = torch.rand((2000, 1), generator=g, dtype=torch.float64) * 2 - 1
    t = torch.zeros(2000, dtype=torch.float64)
    v, p = vf.value(t, x), vf.gradient(t, x)
    need = -gamma * (v - level)
    winds = torch.linspace(-WIND, WIND, 11, dtype=torch.float64)

    def worst(u):
        return torch.stack([(p * s.dynamics(x, u, torch.full_like(u, d))).sum(-1) for d in winds]).min(0).values

    feasible = worst(torch.ones_like(u_nom)) >= need  # full braking is the best box control here (p2 >= 0)
    u = SafetyFilter(vf, s, gamma, "blend", level).control(t, x, u_nom)
    assert bool((worst(u)[feasible] >= need[feasible] - 1e-9).all())
    assert 50 < int((~feasible).sum()) and int(feasible.sum()) > 500
    calm = SafetyFilter(vf, WallRacer(), gamma, "blend", level).control(t, x, u_nom)  # the same value, d ignored
    assert int((worst(calm)[feasible] < need[feasible] - 1e-6).sum()) > 50


@pytest.mark.parametrize("kind", ["learned", "sampled"])
def test_the_filters_keep_the_windy_car_off_its_wall_against_either_opponent(kind):
    """From V > 0.3, the nominal (u = -1) hits the wall within 2.5 s in every episode; switch, blend and the
    lookahead never do, against the value's d* and against random box corners (keeping V above 0.2: one RK4 step
    of 0.02 s lowers V by up to 2 |x2| dt before the switch acts)."""
    s, vf, x0 = windy_starts()
    opponent = stage.episode_opponent(kind, s, vf, 8, 125, 0.02, torch.Generator().manual_seed(2))
    res = stage.evaluate_filters(s, vf, into_the_wall(s), x0, ("none", "switch", "blend", "lookahead"), 0.02,
                                 125, threshold=0.2, method="rk4", opponent=opponent,
                                 generator=torch.Generator().manual_seed(0), lookahead={"steps": 5, "samples": 8})
    assert bool(res["none"].collided.all())
    for name in ("switch", "blend", "lookahead"):
        assert not bool(res[name].collided.any()), (kind, name)
        assert bool((res[name].driven == 125).all())


def test_a_filter_that_ignores_the_wind_crashes_in_it():
    """blend built on the one-player problem (the calm value and a half-space without d) hits the wall in the worst
    wind; the game's filter on the game's value, from the same start states, does not."""
    s, vf, x0 = windy_starts(8, seed=4)
    opponent = stage.episode_opponent("learned", s, vf, 8, 125, 0.02)
    calm = SafetyFilter(ExactDI(WallRacer()), WallRacer(), 1.0, "blend", 0.1)
    ep = stage.run_episodes(s, vf, into_the_wall(s), calm, x0, 0.02, 125, "rk4", opponent=opponent)
    assert int(ep.collided.sum()) >= 2
    game = SafetyFilter(vf, s, 1.0, "blend", 0.1)
    assert not bool(stage.run_episodes(s, vf, into_the_wall(s), game, x0, 0.02, 125, "rk4",
                                       opponent=opponent).collided.any())


def test_episode_opponents():
    s = WindyWall()
    vf = ExactWindy(s)
    x = s.sample_states(50, torch.Generator().manual_seed(5), dtype=torch.float64)
    rows = torch.arange(50)
    assert stage.episode_opponent("none", s, vf, 50, 100, 0.01) is None
    assert stage.episode_opponent("learned", WallRacer(), vf, 50, 100, 0.01) is None  # one player: no opponent
    learned = stage.episode_opponent("learned", s, vf, 50, 100, 0.01)
    torch.testing.assert_close(learned(7, x, rows), vf.disturbance(torch.zeros(50), x))
    steps, dt = 700, 0.01  # 7 s: a fresh corner every T = 3 s, so 3 blocks
    sampled = stage.episode_opponent("sampled", s, vf, 50, steps, dt, torch.Generator().manual_seed(6))
    seq = torch.stack([sampled(k, x, rows) for k in range(steps)])[..., 0]  # [steps, 50]
    assert set(seq.unique().tolist()) <= {-WIND, WIND}
    switches = (seq[1:] != seq[:-1]).sum(0)
    assert int(switches.max()) <= 2 and int(switches.sum()) > 0
    torch.testing.assert_close(sampled(3, x[10:20], rows[10:20]), seq[3, 10:20, None].to(x.dtype))  # by row
    with pytest.raises(ValueError, match="generator"):
        stage.episode_opponent("sampled", s, vf, 50, steps, dt)


def test_the_stage_plays_the_configured_opponent_and_refuses_reach_avoid(tmp_path):
    from conftest import ROOT

    from reachcli.config import load_config
    from reachcli.run.artifacts import system_attrs, write_groundtruth

    s = WindyWall()
    axes = [np.linspace(-1.0, 2.0, 61), np.linspace(-2.0, 2.0, 81)]
    xx = torch.cartesian_prod(torch.tensor(axes[0]), torch.tensor(axes[1]))
    v0 = ExactWindy(s).value(torch.zeros(xx.shape[0], dtype=torch.float64), xx).numpy().reshape(61, 81)
    ck = write_groundtruth(tmp_path / "v.h5", axes, np.array([0.0, 3.0]),
                           np.stack([v0, np.broadcast_to(axes[0][:, None], (61, 81))]),
                           {"system": "test_games_filter:WindyWall", **system_attrs(s)})
    for kind, filters in (("learned", ("none", "blend", "mpc")), ("sampled", ("none", "lookahead"))):
        cfg = load_config(None, None, ["mpc.dt=0.1", "mpc.samples=16", "mpc.disturbance_samples=2",
                                       "filter.certify_samples=10", "filter.lookahead_samples=4",
                                       "filter.lookahead_steps=3", f"filter.opponent={kind}"],
                          system="test_games_filter:WindyWall")
        out = tmp_path / kind / "filter.json"
        stage.run_filter(cfg, ck, out, episodes=4, filters=filters, horizon_s=1.0, dt=0.02, log=lambda m: None,
                         threshold=0.2, latency_samples=2, mpc_iterations=1, case=WALL_CASE)
        r = json.loads(out.read_text())
        assert r["opponent"]["kind"] == kind and r["opponent"]["disturbance"] == ["d"]
        kept = r["filters"][filters[1]]
        assert r["filters"]["none"]["collisions"] >= 1 and kept["collisions"] == 0
        assert kept["certified"]["violations"]["episode"] == 0
    cfg = load_config(ROOT / "examples" / "dubins_reach_avoid.yaml", "smoke")
    with pytest.raises(ReachError, match=r"filter keeps a system out of its failure set.*'reach_avoid' has a target"):
        stage.run_filter(cfg, tmp_path / "none.pt", tmp_path / "ra.json")
    assert not (tmp_path / "ra.json").exists()
