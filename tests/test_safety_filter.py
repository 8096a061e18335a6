"""Safety filters: blend is the closest feasible box control (against a dense grid), switch switches at the
threshold, both keep the double integrator off its wall with its exact value where the nominal crashes;
pure pursuit follows a circle; the stage's report is strict JSON."""

import json
import math

import numpy as np
import pytest
import torch
from toy_systems import DoubleIntegrator, drone2d_exact

from reachcli.config import MPCConfig
from reachcli.errors import ReachError
from reachcli.method.pursuit import PurePursuit
from reachcli.method.safety_filter import MPCFilter, SafetyFilter, project
from reachcli.method.valuefn import ValueFunction
from reachcli.run.case import CaseSpec, FilterSpec, PlotSpec
from reachcli.run.stages import filter as stage
from systems import Drone2D
from systems.base import ControlAffineSystem, System
from systems.drone2d import full_thrust


# ---- systems and value functions of the tests ---------------------------------------------------
class Skid(ControlAffineSystem):
    """Three states, two controls with a state-dependent box; G and f0 depend on the state."""

    name = "skid"
    state_names = ("p", "q", "r")
    control_names = ("u1", "u2")
    state_dependent_controls = True

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([[-2.0, 2.0]] * 3, dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-1.5, 1.5], [-1.0, 1.5]], dtype=torch.float64)

    def control_box(self, x):
        lo = torch.stack([-1.0 - 0.5 * torch.tanh(x[..., 0]) ** 2, -0.5 - 0.5 * torch.tanh(x[..., 2]).abs()], -1)
        hi = torch.stack([1.0 + 0.5 * torch.tanh(x[..., 1]), 1.5 - 0.5 * torch.tanh(x[..., 0]).abs()], -1)
        return lo, hi

    def open_loop_dynamics(self, x):
        return torch.stack([x[..., 1], -torch.sin(x[..., 0]), x[..., 2] * x[..., 1]], -1)

    def control_jacobian(self, x):
        p, r = x[..., 0], x[..., 2]
        one, zero = torch.ones_like(p), torch.zeros_like(p)
        rows = [torch.stack([1 + 0.5 * torch.cos(r), 0.3 * one], -1), torch.stack([zero, one], -1),
                torch.stack([0.5 * torch.sin(p), -0.4 * one], -1)]
        return torch.stack(rows, -2)

    def boundary(self, x):
        return x[..., 0] + 1.0


class SkidPlain(System):
    """Skid's dynamics as a general system (no control-affine structure): the filter linearises them."""

    name = "skid_plain"
    state_names, control_names = Skid.state_names, Skid.control_names
    state_dependent_controls = True
    state_bounds, control_bounds = Skid.state_bounds, Skid.control_bounds

    def control_box(self, x):
        return Skid.control_box(self, x)

    def dynamics(self, x, u):
        return Skid().dynamics(x, u)

    def boundary(self, x):
        return x[..., 0] + 1.0


class Quadratic(ValueFunction):
    """V = 0.3 + p - 0.3 q^2 + 0.2 p r, with its gradient in closed form."""

    def __init__(self, system):
        self.system, self.device, self.attrs = system, torch.device("cpu"), {}

    def value(self, t, x):
        return 0.3 + x[:, 0] - 0.3 * x[:, 1] ** 2 + 0.2 * x[:, 0] * x[:, 2]

    def gradient(self, t, x):
        return torch.stack([1 + 0.2 * x[:, 2], -0.6 * x[:, 1], 0.2 * x[:, 0]], -1)


class ExactDI(ValueFunction):
    """The double integrator's exact avoid value: V = min over s in [0, T - t] of x1 + x2 s + s^2 / 2, attained
    at s* = clip(-x2, 0, T - t); by the envelope theorem grad V = (1, s*)."""

    def __init__(self, system):
        self.system, self.device, self.attrs = system, torch.device("cpu"), {}

    def _s(self, t, x):
        return torch.minimum((-x[:, 1]).clamp_min(0), self.system.horizon - t.to(x.dtype))

    def value(self, t, x):
        s = self._s(t, x)
        return x[:, 0] + x[:, 1] * s + 0.5 * s**2

    def gradient(self, t, x):
        return torch.stack([torch.ones_like(x[:, 0]), self._s(t, x)], -1)


class WallRacer(DoubleIntegrator):
    """The double integrator (T = 3 s, long enough to stop from any speed its episodes reach), whose case's nominal
    controller (:func:`into_the_wall`) accelerates into the wall."""

    name = "wall_racer"

    def __init__(self, mode: str = "avoid", horizon: float = 3.0) -> None:
        super().__init__(mode, horizon)


def into_the_wall(system):
    """The wall racer's nominal controller: u = -1."""
    return lambda t, x: -torch.ones((x.shape[0], 1), dtype=x.dtype)


def wall_image(system, xdim, ydim):
    """The wall (x1 <= 0) as an image under the plot, row 0 at the bottom."""
    return (np.linspace(-1, 2, 30)[None, :] <= 0).repeat(20, 0).astype(float), (-1.0, 2.0, -2.0, 2.0)


# the wall racer's case, as its YAML's case: section would name it
WALL_CASE = CaseSpec(plot=PlotSpec(background="test_safety_filter:wall_image"),
                     filter=FilterSpec(nominal="test_safety_filter:into_the_wall"))


def random_inputs(n=400, seed=0):
    s = Skid()
    g = torch.Generator().manual_seed(seed)
    x = s.sample_states(n, g, dtype=torch.float64)
    cb = s.control_bounds
    u = cb[:, 0] - 0.3 + torch.rand((n, 2), generator=g, dtype=torch.float64) * (cb[:, 1] - cb[:, 0] + 0.6)
    return s, x, u


# ---- blend -----------------------------------------------------------------------------------------
def test_blend_is_the_closest_feasible_box_control():
    """Against a 201 x 201 grid of each state's box: where the clamped nominal meets grad V . f >= -gamma V it
    comes back bit for bit; elsewhere the output meets it and is at least as close as every feasible grid
    control (and, the feasible set being convex, each is farther by the projection's inequality); where no
    box control meets it, the output maximises grad V . f over the box."""
    s, x, u_nom = random_inputs(250)
    vf, gamma = Quadratic(s), 1.5
    t = torch.zeros(x.shape[0], dtype=torch.float64)
    filt = SafetyFilter(vf, s, gamma=gamma, kind="blend")
    u = filt.control(t, x, u_nom)
    v, p = vf.value(t, x), vf.gradient(t, x)
    lo, hi = s.control_box(x)
    assert bool(((u >= lo) & (u <= hi)).all())
    u0 = s.clamp_control(x, u_nom)

    def h(xs, us, k):  # p . f(x, u) + gamma V at state k for controls us [M, 2]
        return (p[k] * s.dynamics(xs[k].expand(us.shape[0], 3), us)).sum(-1) + gamma * v[k]

    gains = (s.control_jacobian(x) * p.unsqueeze(-1)).sum(-2)
    best_box = (p * s.open_loop_dynamics(x)).sum(-1) + gamma * v + torch.maximum(gains * lo, gains * hi).sum(-1)
    cases = {"nominal": 0, "projected": 0, "infeasible": 0}
    for k in range(x.shape[0]):
        if h(x, u0[k:k + 1], k) >= 0:
            cases["nominal"] += 1
            assert torch.equal(u[k], u0[k]) and not filt.last_intervened[k]
            inside = bool(((u_nom[k] >= lo[k]) & (u_nom[k] <= hi[k])).all())
            assert not inside or torch.equal(u[k], u_nom[k])
            continue
        assert bool(filt.last_intervened[k]) == (not torch.equal(u[k], u0[k]))  # counted where the control changed
        if best_box[k] < 0:
            cases["infeasible"] += 1
            assert float(h(x, u[k:k + 1], k)) == pytest.approx(float(best_box[k]), abs=1e-9)
            continue
        a1 = torch.linspace(float(lo[k, 0]), float(hi[k, 0]), 201, dtype=torch.float64)
        a2 = torch.linspace(float(lo[k, 1]), float(hi[k, 1]), 201, dtype=torch.float64)
        grid = torch.cartesian_prod(a1, a2)
        ok = h(x, grid, k) >= 0
        if not bool(ok.any()):  # a sliver between grid points: the exact answer is still feasible
            assert float(h(x, u[k:k + 1], k)) >= -1e-9
            continue
        cases["projected"] += 1
        assert float(h(x, u[k:k + 1], k)) >= -1e-9
        d_out = float((u[k] - u_nom[k]).norm())
        d_grid = (grid[ok] - u_nom[k]).norm(dim=-1)
        assert d_out <= float(d_grid.min()) + 1e-9
        assert float(d_grid.min()) <= d_out + 0.03  # the grid's spacing is at most 0.015
        # ||u_g - u*||^2 <= ||u_g - u_nom||^2 - ||u* - u_nom||^2 for every feasible u_g (projection onto a convex set)
        gap = (grid[ok] - u[k]).norm(dim=-1) ** 2 - (d_grid**2 - d_out**2)
        assert float(gap.max()) <= 1e-7
    assert min(cases.values()) >= 15, cases


def test_blend_linearises_a_general_system_exactly_where_it_is_affine():
    """A system without the control-affine structure (autograd's a and b at the nominal) gets the same controls."""
    s, x, u_nom = random_inputs(200, seed=1)
    t = torch.zeros(x.shape[0], dtype=torch.float64)
    affine = SafetyFilter(Quadratic(s), s, gamma=1.5).control(t, x, u_nom)
    plain = SafetyFilter(Quadratic(s), SkidPlain(), gamma=1.5).control(t, x, u_nom)
    torch.testing.assert_close(plain, affine, rtol=0, atol=1e-9)


def test_project_handles_zero_gains_and_reports_infeasibility():
    """a_j = 0 leaves coordinate j at its clipped nominal; b beyond max a . u is infeasible (the maximiser)."""
    u_nom = torch.tensor([[0.5, 3.0], [0.0, 0.0], [0.2, -0.2]], dtype=torch.float64)
    a = torch.tensor([[1.0, 0.0], [1.0, 1.0], [0.0, 0.0]], dtype=torch.float64)
    b = torch.tensor([0.9, 5.0, -1.0], dtype=torch.float64)
    lo, hi = -torch.ones(3, 2, dtype=torch.float64), torch.ones(3, 2, dtype=torch.float64)
    u, feasible = project(u_nom, a, b, lo, hi)
    torch.testing.assert_close(u, torch.tensor([[0.9, 1.0], [1.0, 1.0], [0.2, -0.2]], dtype=torch.float64))
    assert feasible.tolist() == [True, False, True]


# ---- switch ----------------------------------------------------------------------------------------
def test_switch_uses_the_safe_control_below_the_threshold():
    s, x, u_nom = random_inputs(300, seed=2)
    vf = Quadratic(s)
    t = torch.zeros(x.shape[0], dtype=torch.float64)
    filt = SafetyFilter(vf, s, kind="switch", threshold=0.2)
    u = filt.control(t, x, u_nom)
    low = vf.value(t, x) < 0.2
    assert 20 <= int(low.sum()) <= 280
    torch.testing.assert_close(u[low], s.clamp_control(x, vf.safe_control(t, x))[low], rtol=0, atol=0)
    torch.testing.assert_close(u[~low], s.clamp_control(x, u_nom)[~low], rtol=0, atol=0)
    assert torch.equal(filt.last_intervened, low)
    none = SafetyFilter(vf, s, kind="none")
    assert torch.equal(none.control(t, x, u_nom), s.clamp_control(x, u_nom)) and not none.last_intervened.any()


def test_filters_refuse_reach_problems_and_unknown_kinds():
    with pytest.raises(ValueError, match="avoid"):
        SafetyFilter(None, DoubleIntegrator(mode="reach"))
    with pytest.raises(ValueError, match="unknown"):
        SafetyFilter(None, DoubleIntegrator(), kind="cbf")


# ---- episodes with the exact value ----------------------------------------------------------------------
def wall_starts(n=16, seed=0):
    s = WallRacer()
    vf = ExactDI(s)
    x0, kept, _ = stage.start_states(s, vf, n, 0.2, torch.Generator().manual_seed(seed), "cpu")
    assert kept == n
    return s, vf, x0


def test_exact_value_keeps_the_double_integrator_off_its_wall():
    """From V(x, 0) > 0.2, u = -1 hits the wall within 5 s; blend and switch never do. The switch needs a
    margin: one RK4 step at dt = 0.01 lowers V by up to 2 |x2| dt (0.04 at |x2| = 2), so it switches at 0.1."""
    s, vf, x0 = wall_starts()
    assert bool((vf.value(torch.zeros(16), x0) > 0.2).all())
    res = stage.evaluate_filters(s, vf, into_the_wall(s), x0, ("none", "switch", "blend"), 0.01, 600,
                                 threshold=0.1, method="rk4")
    assert bool(res["none"].collided.all()) and int(res["none"].intervened.sum()) == 0
    for name in ("switch", "blend"):
        ep = res[name]
        assert not bool(ep.collided.any()), name
        assert bool((ep.path[..., 0] > 0).all()), name
        rate = float(ep.intervened.sum() / ep.driven.sum())
        assert 0.2 < rate < 1.0, (name, rate)
        assert bool((ep.driven == 600).all())
    # distance is the path length in x1 (no state named v): the none episodes stop at the wall
    assert bool((res["none"].distance > 0).all()) and bool((res["none"].driven < 600).all())


@pytest.mark.slow
def test_the_online_mpc_keeps_it_off_the_wall_too():
    s, vf, x0 = wall_starts(8, seed=1)
    cfg = MPCConfig(samples=64, dt=0.05)
    g = torch.Generator().manual_seed(0)
    res = stage.evaluate_filters(s, vf, into_the_wall(s), x0, ("mpc",), 0.01, 500, threshold=0.15,
                                 method="rk4", mpc_cfg=cfg, generator=g, mpc_iterations=2)
    assert not bool(res["mpc"].collided.any())
    assert 0.1 < float(res["mpc"].intervened.sum() / res["mpc"].driven.sum()) < 1.0
    filt = MPCFilter(s, cfg, g, 2, 0.15)
    assert len(stage.latency(filt, into_the_wall(s), x0[:5])) == 5


def test_latencies_time_the_filters_in_turn_on_each_state():
    """Side by side: on every state each filter is called once, one after the other, before the next state, so a
    change of the machine's load falls on all of them alike; warm-up states are called but not timed."""
    calls = []

    class Recorder:
        def __init__(self, name):
            self.name = name

        def control(self, t, x, u):
            calls.append((self.name, float(x[0, 0])))
            self.last_intervened = torch.zeros(x.shape[0], dtype=torch.bool)
            return u

    x = torch.arange(4.0).reshape(4, 1).repeat(1, 2)
    ms = stage.latencies({"a": Recorder("a"), "b": Recorder("b")}, lambda t, x: torch.zeros(x.shape[0], 1), x,
                         warmup=2)
    assert [len(v) for v in ms.values()] == [4, 4] and all(m >= 0 for v in ms.values() for m in v)
    assert calls == [(n, float(i)) for i in (0, 1, 0, 1, 2, 3) for n in ("a", "b")]


# ---- pure pursuit -----------------------------------------------------------------------------------------
def test_pure_pursuit_follows_a_circle():
    """A kinematic car (x, y, delta, v, psi) at 2 m/s on a circle of radius 5 m, from on and 0.5 m off the
    line: after 4 s it stays within 5 cm of the circle, at the target speed, going round counterclockwise."""
    radius, wheelbase = 5.0, 0.33
    th = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    pp = PurePursuit(np.stack([radius * np.cos(th), radius * np.sin(th)], 1), wheelbase, lookahead=1.0, speed=2.0,
                     max_steer=0.4)
    x = torch.tensor([[5.0, 0.0, 0.0, 2.0, math.pi / 2], [5.5, 0.0, 0.0, 0.0, math.pi / 2],
                      [0.0, -4.6, 0.1, 1.0, 0.3]], dtype=torch.float64)
    dt, turned, worst = 0.01, torch.zeros(3, dtype=torch.float64), 0.0
    for k in range(2000):
        u = pp(torch.full((3,), k * dt), x)
        u = torch.stack([u[:, 0].clamp(-3.2, 3.2), u[:, 1].clamp(-5, 5)], -1)
        dx = torch.stack([x[:, 3] * torch.cos(x[:, 4]), x[:, 3] * torch.sin(x[:, 4]), u[:, 0], u[:, 1],
                          x[:, 3] * torch.tan(x[:, 2]) / wheelbase], -1)
        ang0 = torch.atan2(x[:, 1], x[:, 0])
        x = x + dt * dx
        turned += torch.remainder(torch.atan2(x[:, 1], x[:, 0]) - ang0 + math.pi, 2 * math.pi) - math.pi
        if k * dt >= 4.0:
            worst = max(worst, float((x[:, :2].norm(dim=-1) - radius).abs().max()))
    assert worst < 0.05
    torch.testing.assert_close(x[:, 3], torch.full((3,), 2.0, dtype=torch.float64), atol=1e-3, rtol=0)
    assert bool((turned > 2 * math.pi).all())  # 40 m in 20 s: more than one lap of 31.4 m


def test_pure_pursuit_slows_for_curvature():
    th = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    line = np.stack([5 * np.cos(th), 5 * np.sin(th)], 1)
    pp = PurePursuit(line, 0.33, 1.0, speed=10.0, lateral_accel=5.0)
    torch.testing.assert_close(pp.v_point, torch.full((400,), 5.0, dtype=torch.float64), rtol=1e-3, atol=0)
    x = torch.tensor([[5.0, 0.0, 0.0, 5.0, math.pi / 2]], dtype=torch.float64)
    assert float(pp(torch.zeros(1), x)[0, 1]) == pytest.approx(0.0, abs=0.02)  # at v = sqrt(a R): no acceleration


# ---- the stage -----------------------------------------------------------------------------------------
def write_exact_checkpoint(path):
    """WallRacer's exact value on a grid, as a ground-truth file (a value function the stage can load)."""
    from reachcli.run.artifacts import system_attrs, write_groundtruth

    s = WallRacer()
    axes = [np.linspace(-1.0, 2.0, 61), np.linspace(-2.0, 2.0, 81)]
    xx = torch.cartesian_prod(torch.tensor(axes[0]), torch.tensor(axes[1]))
    v0 = ExactDI(s).value(torch.zeros(xx.shape[0], dtype=torch.float64), xx).numpy().reshape(61, 81)
    lx = np.broadcast_to(axes[0][:, None], (61, 81))
    write_groundtruth(path, axes, np.array([0.0, 3.0]), np.stack([v0, lx]),
                      {"system": "test_safety_filter:WallRacer", **system_attrs(s)})
    return path


def test_the_stage_writes_a_strict_json_report_and_a_plot(tmp_path):
    from reachcli.config import load_config
    from reachcli.run.artifacts import write_json

    ck = write_exact_checkpoint(tmp_path / "v.h5")
    write_json(tmp_path / "verify.json", {"verified_set": "level", "delta": 0.25, "method": "scenario",
                                          "system": "wall_racer", "guarantee_holds": True})
    cfg = load_config(None, None, ["verify.integrator=rk4", "mpc.dt=0.1", "mpc.samples=32",
                                   "filter.certify_samples=30"], system="test_safety_filter:WallRacer")
    out = tmp_path / "filter" / "filter.json"
    report = stage.run_filter(cfg, ck, out, episodes=4, horizon_s=2.0, dt=0.02, log=lambda m: None,
                              verify_json=tmp_path / "verify.json", threshold=0.1, latency_samples=10, case=WALL_CASE)
    on_disk = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"non-strict JSON: {c}"))
    assert on_disk == json.loads(json.dumps(report))
    for key in ("episodes", "horizon_s", "dt", "gamma", "threshold", "delta", "system", "model", "seed",
                "torch_version", "torch_threads", "filters"):
        assert key in on_disk, key
    assert on_disk["delta"] == 0.25 and on_disk["episodes"] == 4 and on_disk["system"] == "wall_racer"
    assert (on_disk["level"], on_disk["level_source"], on_disk["start_set"]) == (0.1, "config", "verified")
    assert list(on_disk["filters"]) == list(stage.FILTERS)
    for name, r in on_disk["filters"].items():
        for key in ("collision_rate", "mean_distance_m", "intervention_rate", "latency_ms_median", "latency_ms_p99",
                    "collisions", "distances"):
            assert key in r, (name, key)
        assert len(r["distances"]) == 4 and r["latency_calls"] == 10
        assert r["latency_ms_p99"] >= r["latency_ms_median"] > 0
    assert on_disk["certify_start_set"] == "verified"
    for name in ("none", "switch", "blend", "lookahead"):  # the default filter.certify: every learned-value filter
        c = on_disk["filters"][name]["certified"]
        assert c["samples"] == 30 and c["beta"] == cfg.verify.beta and c["horizon_episode_s"] == pytest.approx(2.0)
        assert c["violations"]["T"] <= c["violations"]["episode"]
    assert on_disk["filters"]["blend"]["certified"]["violations"]["episode"] == 0
    assert on_disk["filters"]["mpc"]["certified"] is None
    from reachcli.run.report import format_filter

    blend_row = next(r for r in format_filter(report).splitlines() if r.split()[0] == "blend")
    eps = on_disk["filters"]["blend"]["certified"]["epsilon_T"]
    assert "0 / 0 of 30" in blend_row and f"{eps:.3g}" in blend_row
    assert on_disk["filters"]["none"]["intervention_rate"] == 0.0
    assert on_disk["filters"]["blend"]["collisions"] == 0
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"


def test_the_stage_refuses_in_one_line(tmp_path):
    from reachcli.config import load_config
    from reachcli.run.artifacts import write_json

    cfg = load_config(None, None, [], system="toy_systems:DoubleIntegrator")
    with pytest.raises(ReachError, match="no nominal controller"):
        stage.run_filter(cfg, tmp_path / "missing.pt", tmp_path / "f.json")
    cfg = load_config(None, None, [], system="test_safety_filter:WallRacer")
    write_json(tmp_path / "verify.json", {"verified_set": "empty", "delta": None, "method": "scenario"})
    with pytest.raises(ReachError, match="missing.pt: no such checkpoint"):
        stage.run_filter(cfg, tmp_path / "missing.pt", tmp_path / "f.json", verify_json=tmp_path / "verify.json",
                         case=WALL_CASE)
    with pytest.raises(ReachError, match="filters"):
        stage.run_filter(cfg, tmp_path / "missing.pt", tmp_path / "f.json", filters=("cbf",), case=WALL_CASE)
    assert not (tmp_path / "f.json").exists()


# ---- the level the filters keep, and where the episodes start (numbers you can trust, item 3) --------------
FAILED = {"verified_set": "level", "delta": 0.25, "method": "scenario", "system": "wall_racer", "epsilon": 1e-3,
          "guarantee_holds": False, "converged": True,
          "recheck": {"samples": 1000, "violations": 3, "epsilon_bound": 8.3e-3}}


def test_the_level_is_the_verified_delta_plus_the_margin():
    from reachcli.method.certificate import certificate

    held = certificate({**FAILED, "guarantee_holds": True, "recheck": None})
    assert stage.filter_level(held, None, 0.05) == (pytest.approx(0.3), "verified")
    assert stage.filter_level(held, 0.0, 0.05) == (0.0, "config")  # a number keeps its old meaning
    assert stage.filter_level(certificate(FAILED), None, 0.05) == (0.05, "learned")  # a failed guarantee
    assert stage.filter_level(None, None, 0.0) == (0.0, "learned")


@pytest.mark.parametrize("report", ["failed", "empty", "tiny"])
def test_the_stage_starts_in_the_learned_set_without_a_usable_verified_one(tmp_path, report):
    """A failed guarantee, an empty set and a set too small for the episodes: the filter starts its episodes in
    the learned set, says why in filter.json, keeps V above the learned level, and exits normally."""
    from reachcli.config import load_config
    from reachcli.run.artifacts import write_json

    ck = write_exact_checkpoint(tmp_path / "v.h5")
    planted = {"failed": FAILED,
               "empty": {"verified_set": "empty", "delta": None, "method": "scenario", "guarantee_holds": False},
               "tiny": {**FAILED, "delta": 50.0, "guarantee_holds": True, "recheck": None}}[report]
    write_json(tmp_path / "verify.json", planted)
    cfg = load_config(None, None, ["filter.dt=0.05", "filter.margin=0.02"], system="test_safety_filter:WallRacer")
    said = []
    r = stage.run_filter(cfg, ck, tmp_path / "f.json", episodes=4, filters=("none", "switch"), horizon_s=1.0,
                         log=said.append, verify_json=tmp_path / "verify.json", margin=0.02, latency_samples=2,
                         case=WALL_CASE)
    assert r["start_set"] == "learned" and r["dt"] == 0.05  # the default step is filter.dt
    # a verified level stays the level kept, even where its set is too small to start in
    assert (r["level"], r["level_source"]) == ((pytest.approx(50.02), "verified") if report == "tiny" else
                                               (pytest.approx(0.02), "learned"))
    want = {"failed": "re-check found 3 violations", "empty": "empty", "tiny": "only 0 of 4 start states"}[report]
    assert want in r["start_set_reason"] and any("start in the learned set" in m for m in said)
    assert r["delta"] == (50.0 if report == "tiny" else None)
    x0 = torch.tensor([p for p in json.loads((tmp_path / "f.json").read_text())["filters"]["none"]["distances"]])
    assert x0.numel() == 4


def test_blend_falls_back_to_the_safe_control_where_the_gradient_is_flat():
    """Where grad V = 0 no control moves grad V . f: below the level blend takes the safe control (as switch),
    above it keeps the nominal; an intervention is counted only where the control changed."""
    s = DoubleIntegrator()

    class Flat(ExactDI):
        def gradient(self, t, x):
            return torch.zeros_like(x)

        def safe_control(self, t, x):
            return torch.ones((x.shape[0], 1), dtype=x.dtype)

    f = SafetyFilter(Flat(s), s, 1.0, "blend", threshold=0.5)
    x = torch.tensor([[0.1, 0.0], [1.5, 0.0], [0.2, 0.5]], dtype=torch.float64)  # V = 0.1, 1.5, 0.2
    u_nom = torch.tensor([[-1.0], [-1.0], [1.0]], dtype=torch.float64)
    u = f.control(torch.zeros(3, dtype=torch.float64), x, u_nom)
    assert u[:, 0].tolist() == [1.0, -1.0, 1.0]
    assert f.last_intervened.tolist() == [True, False, False]  # the third: the safe control is the nominal


# ---- the lookahead filter (F1TENTH issue, item 1) --------------------------------------------------------
def test_the_lookahead_scores_by_the_dynamic_programming_principle():
    """J = min(min_k l(x_k), V(x_h, t + h)), recomputed here step by step with the exact value: each candidate held,
    except the safe control's row, which follows the value's policy (held too with ``policy=False``). At T = 1 s,
    V(x_h, t + h) and V(x_h, t) differ where the car is fast (x2 < -0.65)."""
    from reachcli.method.rollout import step

    class Steering(ExactDI):  # a safe control that changes along the way, so following and holding differ
        def safe_control(self, t, x):
            return (-x[:, 1:2]).clamp(-1, 1)

    s = WallRacer(horizon=1.0)
    vf = Steering(s)
    x = torch.tensor([[0.6, -1.2], [1.5, 0.3], [1.9, -1.5]], dtype=torch.float64)
    t = torch.zeros(3, dtype=torch.float64)
    h = 7 * 0.05
    end = torch.full((3,), h, dtype=torch.float64)
    assert float((vf.value(end, x) - vf.value(t, x)).abs().max()) > 0.01
    for policy in (True, False):
        f = SafetyFilter(vf, s, kind="lookahead", threshold=0.1, steps=7, samples=6, dt=0.05, method="rk4",
                         policy=policy)
        cand = f.candidates(t, x, x, torch.tensor([[-1.0], [0.2], [0.0]], dtype=torch.float64))
        assert cand.shape == (6, 3, 1) and bool((cand.abs() <= 1).all())
        assert cand[0, :, 0].tolist() == [-1.0, 0.2, 0.0] and cand[1, :, 0].tolist() == [1.0, -0.3, 1.0]
        assert cand[2:5, :, 0].tolist() == [[-1.0] * 3, [0.0] * 3, [1.0] * 3]  # the box's lattice, then noise
        j = f.scores(t, x, cand)
        for k in range(6):
            xs, low, u = x.clone(), s.boundary(x), cand[k]
            for i in range(7):
                if k == 1 and policy and i > 0:
                    u = vf.safe_control(t + i * 0.05, xs)
                xs = step(s, xs, u, 0.05, "rk4")
                low = torch.minimum(low, s.boundary(xs))
            torch.testing.assert_close(j[k], torch.minimum(low, vf.value(end, xs)))


def test_the_lookahead_replaces_a_failing_nominal_by_the_closest_candidate_that_clears_the_level():
    """Where the nominal's J falls below the level, ``closest`` (the default) applies the candidate nearest to the
    nominal among those with J >= level (``best``: the highest J): recomputed here from the candidates and their
    scores. Rows where the nominal clears keep it; where none clears, both take the best."""
    s = WallRacer(horizon=1.0)
    vf = ExactDI(s)
    x1 = torch.linspace(0.05, 1.5, 40, dtype=torch.float64)
    x = torch.stack([x1, -torch.linspace(0.2, 1.6, 40, dtype=torch.float64).flip(0)], -1)
    t = torch.zeros(40, dtype=torch.float64)
    u0 = -torch.ones(40, 1, dtype=torch.float64)
    out = {}
    for select, hyst in (("closest", 0.0), ("closest", 0.15), ("best", 0.0)):
        f = SafetyFilter(vf, s, kind="lookahead", threshold=0.1, steps=10, samples=12, dt=0.03, method="rk4",
                         generator=torch.Generator().manual_seed(1), select=select, hysteresis=hyst)
        u = f.control(t, x, u0)
        f.generator = torch.Generator().manual_seed(1)  # the same perturbations again
        cand = f.candidates(t, x, x, u0)
        j = f.scores(t, x, cand)
        clear = j >= 0.1 + hyst
        dist = torch.where(clear, (cand - u0).abs().squeeze(-1), math.inf)
        pick = torch.where(clear.any(0), dist.argmin(0), j.argmax(0)) if select == "closest" else j.argmax(0)
        want = torch.where((j[0] >= 0.1).unsqueeze(-1), u0, cand[pick, torch.arange(40)])
        torch.testing.assert_close(u, want, rtol=0, atol=0)
        out[select, hyst] = u
    failing = ~(j[0] >= 0.1) & (j >= 0.25).any(0)
    assert int(failing.sum()) >= 5
    loose, tight, best = ((out[k] - u0).abs() for k in (("closest", 0.0), ("closest", 0.15), ("best", 0.0)))
    assert bool((loose[failing] <= tight[failing]).all() & (tight[failing] <= best[failing]).all())
    assert float((best - loose)[failing].max()) > 0.3  # closest corrects less than best, the hysteresis in between
    with pytest.raises(ValueError, match="lookahead selection"):
        SafetyFilter(vf, s, kind="lookahead", select="nearest")
    with pytest.raises(ValueError, match="hysteresis"):
        SafetyFilter(vf, s, kind="lookahead", hysteresis=-0.1)


@pytest.mark.parametrize("select", ["closest", "best"])
def test_the_lookahead_keeps_the_double_integrator_off_its_wall(select):
    """From V(x, 0) > 0.2, the nominal (u = -1) hits the wall within 5 s; the lookahead, reading only V's level at
    the end of 0.1 s, never does, keeps the nominal where it clears the level, and intervenes only where the
    control changed."""
    s, vf, x0 = wall_starts()
    res = stage.evaluate_filters(s, vf, into_the_wall(s), x0, ("lookahead",), 0.01, 600, threshold=0.1,
                                 method="rk4", generator=torch.Generator().manual_seed(0),
                                 lookahead={"steps": 10, "samples": 8, "select": select})
    ep = res["lookahead"]
    assert not bool(ep.collided.any()) and bool((ep.path[..., 0] > 0).all())
    assert bool((ep.driven == 600).all())
    rate = float(ep.intervened.sum() / ep.driven.sum())
    assert 0.2 < rate < 1.0, rate
    assert float(ep.value.min()) > 0.0  # V(x, 0) stays positive along every episode


def test_the_filtered_loop_is_certified_with_the_scenario_bound():
    """Each filter's own closed loop, from states in its start set: the nominal (u = -1) collides where the
    analytic time to the wall x2 + sqrt(x2^2 + 2 x1) falls within T = 3 s (and always within the episode);
    switch, blend and the lookahead never, so their eps is the scenario bound's k = 0 value 1 - beta^(1/n)."""
    s, vf, x0 = wall_starts(64, seed=3)
    hit_at = x0[:, 1] + torch.sqrt(x0[:, 1] ** 2 + 2 * x0[:, 0])
    assert float((hit_at - 3.0).abs().min()) > 0.02  # no start within a step of the T boundary
    beta = 1e-6
    look = {"steps": 10, "samples": 8}
    for name in ("none", "switch", "blend", "lookahead"):
        filt = stage.make_filter(name, s, vf, 1.0, 0.1, generator=torch.Generator().manual_seed(0), dt=0.01,
                                 lookahead=look)
        c = stage.certify(s, vf, into_the_wall(s), filt, x0, 0.01, 600, 3.0, beta, "rk4")
        assert c["samples"] == 64 and c["beta"] == beta and c["horizon_T_s"] == pytest.approx(3.0)
        if name == "none":
            assert c["violations"] == {"T": int((hit_at <= 3.0).sum()), "episode": 64}
            assert 0 < c["violations"]["T"] < 64
            assert c["epsilon_episode"] == 1.0 and c["epsilon_T"] > c["violations"]["T"] / 64
        else:
            assert c["violations"] == {"T": 0, "episode": 0}, name
            assert c["epsilon_T"] == c["epsilon_episode"] == pytest.approx(1 - beta ** (1 / 64), rel=1e-9)


# ---- a second case, graded against its exact value: drone2d ---------------------------------------------
class ExactDrone2D(ValueFunction):
    """drone2d's exact value (tests/toy_systems.drone2d_exact) at time-to-go T - t; the gradient by central
    differences (K, a parameter, is never differentiated: its column is 0)."""

    def __init__(self, system, h: float = 1e-5):
        self.system, self.device, self.attrs, self.h = system, torch.device("cpu"), {}, h

    def value(self, t, x):
        x = x.to(torch.float64)
        tau = (float(self.system.horizon) - t.to(torch.float64)).clamp_min(0)
        return drone2d_exact(x[:, 0], x[:, 1], x[:, 2], tau, iters=36)  # sigma to 2e-11 s

    def gradient(self, t, x):
        cols = []
        for i in range(2):
            e = torch.zeros_like(x, dtype=torch.float64)
            e[:, i] = self.h
            cols.append((self.value(t, x + e) - self.value(t, x - e)) / (2 * self.h))
        return torch.stack([*cols, torch.zeros_like(cols[0])], -1).to(x.dtype)


def test_the_filters_keep_drone2d_between_floor_and_ceiling_with_its_exact_value():
    """Full thrust up (drone2d's nominal) leaves [0, 3] within T = 1.2 s from a third or more of the states the
    exact value calls safe (V > 0.2); switch, blend and the lookahead, reading the exact value, keep every one of
    them inside over T, as the exact value promises; blend's certificate counts 0 violations of 16."""
    s = Drone2D()
    vf = ExactDrone2D(s)
    x0, kept, _ = stage.start_states(s, vf, 16, 0.2, torch.Generator().manual_seed(4), "cpu")
    assert kept == 16 and bool((vf.value(torch.zeros(16), x0) > 0.2).all())
    nominal = full_thrust(s)
    look = {"steps": 10, "samples": 8}  # the defaults' h = 0.1 s at the filter's dt
    res = stage.evaluate_filters(s, vf, nominal, x0, ("none", "switch", "blend", "lookahead"), 0.01, 120,
                                 threshold=0.05, method="rk4", generator=torch.Generator().manual_seed(0),
                                 lookahead=look)
    assert float(res["none"].collided.double().mean()) >= 1 / 3  # the nominal fails from many
    for name in ("switch", "blend", "lookahead"):
        ep = res[name]
        assert not bool(ep.collided.any()), name
        assert bool((ep.path[..., 0] > 0).all() & (ep.path[..., 0] < 3).all()), name
    filt = stage.make_filter("blend", s, vf, 1.0, 0.05)
    c = stage.certify(s, vf, nominal, filt, x0, 0.01, 120, 1.2, 1e-3, "rk4")
    assert c["violations"] == {"T": 0, "episode": 0} and c["epsilon_T"] == pytest.approx(1 - 1e-3 ** (1 / 16))
