"""Verification: the scenario count, planted violations, the conformal curve, metrics and plots; and each
defect of a verification that claimed too much (conditional eps, whole box, NaN rollouts, dt, empty set)."""

import json
import math

import numpy as np
import pytest
import torch

from reachcli.config import GroundTruthConfig, VerifyConfig
from reachcli.method import groundtruth as gt
from reachcli.method import verify as ver
from reachcli.method.rollout import rollout_costs
from reachcli.method.valuefn import GridValueFunction, ValueFunction
from systems import Drone2D


@pytest.fixture(scope="module")
def truth():
    s = Drone2D()
    cfg = GroundTruthConfig(grid=[71, 69, 5], domain=[[-8.0, 6.5], [-16.0, 8.0], [0.0, 12.0]], compile=False,
                            dissipation="local", save_every=0.3)
    g = gt.make_grid(s, cfg, "cpu", torch.float32)
    times, values, _ = gt.solve(s, g, cfg)
    return GridValueFunction(s, [a.numpy() for a in g.axes], times, values)


class Shifted(ValueFunction):
    """A value function that is the truth plus a constant: optimistic by ``shift``, same policy."""

    def __init__(self, vf, shift):
        self.vf, self.shift, self.system, self.device = vf, shift, vf.system, vf.device

    def value(self, t, x):
        return self.vf.value(t, x) + self.shift

    def safe_control(self, t, x):
        return self.vf.safe_control(t, x)


class Boundary(ValueFunction):
    """V = l(x) at every time: grad V = grad l (the policy that pushes l up)."""

    def __init__(self, system):
        self.system, self.device = system, torch.device("cpu")

    def value(self, t, x):
        return self.system.boundary(torch.as_tensor(x))

    def gradient(self, t, x):
        xg = torch.as_tensor(x).detach().requires_grad_(True)
        v = self.value(t, xg).sum()
        return torch.autograd.grad(v, xg)[0] if v.requires_grad else torch.zeros_like(xg)  # l may ignore x


def small(**kw):
    base = dict(epsilon=0.05, beta=1e-3, dt=0.01, rounds=5, volume_samples=20000, candidate_batch=4000,
                max_candidates=400000, conformal_samples=3000, conformal_levels=30)
    return VerifyConfig(**{**base, **kw})


def test_scenario_count():
    assert ver.scenario_count(1e-3, 1e-16) == 75683  # the paper's and the reference's N
    assert ver.scenario_count(0.05, 1e-3) == math.ceil(40 * (math.log(1000) + 1))


def test_planted_violations_raise_delta_to_zero_violations(truth):
    s = Drone2D()
    res = ver.scenario(s, Shifted(truth, 0.3), small(), torch.Generator().manual_seed(0), "cpu", log=lambda m: None)
    rounds = res["rounds"]
    assert rounds[0]["violations"] > 20 and rounds[0]["delta"] is None  # round 1 samples the whole box
    assert rounds[-1]["violations"] == 0 and res["converged"]
    assert res["verified"].kind == "level" and res["verified"].delta >= 0.25  # delta climbs back over the shift
    for a, b in zip(rounds[:-1], rounds[1:], strict=True):  # each round's worst violator sets the next one's delta
        w = a["violator_values"]
        assert b["delta"] == pytest.approx(w["worst"]) and w["worst"] >= w["q99"] >= w["q90"] >= w["median"]
    assert rounds[-1]["violator_values"] is None
    assert res["recheck"]["violations"] == 0 and res["guarantee_holds"]
    # the honest value function needs far less correction than the planted optimism
    honest = ver.scenario(s, truth, small(), torch.Generator().manual_seed(0), "cpu", log=lambda m: None)
    assert honest["verified"].delta < res["verified"].delta - 0.15


def test_starting_in_the_learned_set_searches_it_harder(truth):
    """The box's round 1 spends most rollouts on learned-unsafe states, which fail whatever delta becomes; a
    round 1 in S_0 (the same candidate stream, so the box round's S_0 samples are a prefix of its samples)
    finds S_0's worst violator no less often: never more rounds, and a delta no smaller. Both certify."""
    s = Drone2D()
    vf = Shifted(truth, 0.3)
    rounds, deltas = {"box": [], "learned": []}, {"box": [], "learned": []}
    for seed in range(4):
        first = {}
        for start in ("box", "learned"):
            r = ver.scenario(s, vf, small(start=start), torch.Generator().manual_seed(seed), "cpu", log=lambda m: None)
            assert r["converged"] and r["guarantee_holds"] and r["verified"].kind == "level"
            rounds[start].append(len(r["rounds"]))
            deltas[start].append(r["verified"].delta)
            first[start] = r["rounds"][0]
        assert first["box"]["delta"] is None and first["learned"]["delta"] == 0.0
        assert first["box"]["violations"] > 2 * first["learned"]["violations"]
        assert first["learned"]["violator_values"]["worst"] >= first["box"]["violator_values"]["worst"]
    assert all(a <= b for a, b in zip(rounds["learned"], rounds["box"], strict=True))
    assert sum(rounds["learned"]) < sum(rounds["box"])
    assert np.mean(deltas["learned"]) >= np.mean(deltas["box"])


def direct_beta_quantile(q, a, b, n=200001):
    """The q-quantile of Beta(a, b) by integrating its density on a fine grid (no special functions)."""
    x = np.linspace(0, 1, n)
    logpdf = (a - 1) * np.log(np.clip(x, 1e-300, 1)) + (b - 1) * np.log(np.clip(1 - x, 1e-300, 1))
    pdf = np.exp(logpdf - logpdf.max())
    cdf = np.cumsum((pdf[1:] + pdf[:-1]) / 2)
    cdf /= cdf[-1]
    return float(np.interp(q, cdf, x[1:]))


@pytest.mark.parametrize("k, n, beta", [(0, 200, 0.01), (3, 200, 0.05), (10, 400, 1e-3)])
def test_epsilon_matches_a_direct_beta_quantile(k, n, beta):
    eps = ver.epsilon_bound(k, n, beta)
    assert 1 - eps == pytest.approx(direct_beta_quantile(beta, n - k, k + 1), abs=2e-4)
    assert ver.epsilon_bound(0, n, beta) == pytest.approx(1 - beta ** (1 / n), rel=1e-9)


def test_conformal_curve_is_monotone(truth):
    s = Drone2D()
    res = ver.conformal(s, Shifted(truth, 0.3), small(), torch.Generator().manual_seed(1), "cpu",
                        log=lambda m: None)
    whole, *levels = res["curve"]
    assert whole["set"] == "whole_box" and whole["delta"] is None and whole["volume"] == 1.0
    eps = [c["epsilon"] for c in levels]
    vol = [c["volume"] for c in levels]
    deltas = [c["delta"] for c in levels]
    assert deltas == sorted(deltas) and len(eps) == 30
    assert all(a >= b for a, b in zip(vol, vol[1:], strict=False))
    assert whole["epsilon"] > 0.05  # the box as a whole violates too often
    assert res["guarantee_holds"] and res["epsilon_at_delta"] <= 0.05
    assert res["verified"].kind == "level" and res["verified"].delta > 0.0  # the optimism needs a correction


def test_ground_truth_against_itself(truth):
    s = Drone2D()
    at0 = ver.Verified("level", 0.0)
    m = ver.compare(s, truth, truth, at0, 5000, torch.Generator().manual_seed(2), "cpu")
    assert m["mse"] == 0.0 and m["fp_rate"] == 0.0 and m["fn_rate"] == 0.0
    assert m["recovered_volume"] == m["true_volume"] > 0.1
    sl = ver.compare(s, truth, truth, at0, 5000, torch.Generator().manual_seed(2), "cpu", {"K": 12.0})
    assert sl["true_volume"] > m["true_volume"]  # full authority: a larger safe set
    shifted = ver.compare(s, Shifted(truth, 0.3), truth, at0, 5000, torch.Generator().manual_seed(2), "cpu")
    assert shifted["mse"] == pytest.approx(0.09, rel=1e-4) and shifted["fp_rate"] > 0.05


def test_verify_stage_and_plots(tmp_path, smoke_case):
    from reachcli.config import load_config
    from reachcli.run import stages
    from reachcli.run.load import load_value_function
    from reachcli.run.plots import plot_slice, plot_training

    cfg = load_config(__import__("conftest").PIPELINE, "smoke")
    drone = smoke_case("drone2d")  # the shared smoke pipeline's pretrain checkpoint and grid truth, verified here
    report = stages.verify(cfg, drone / "pretrain.pt", tmp_path / "verify.json", None, drone / "groundtruth.h5",
                           log=lambda m: None)
    on_disk = json.loads((tmp_path / "verify.json").read_text())
    for key in ("verified_set", "delta", "learned_volume", "recovered_volume", "epsilon", "beta", "method", "rounds",
                "scenario_samples", "ground_truth", "slices", "curve"):
        assert key in on_disk
    assert on_disk["epsilon"] == 0.05 and report["method"] == "scenario"
    assert "K=12" in on_disk["slices"] and "mse" in on_disk["ground_truth"]
    vf = load_value_function(drone / "pretrain.pt")
    p = plot_slice(vf.system, vf, tmp_path / "plots" / "s.png", "z", "vz", {"K": 12.0}, 0.1,
                   load_value_function(drone / "groundtruth.h5"))
    t = plot_training([drone / "pretrain.metrics.jsonl"], tmp_path / "plots" / "t.png")
    for f in (p, t):
        assert f.stat().st_size > 10_000 and f.read_bytes()[:4] == b"\x89PNG"


def test_reach_problem_planted_optimism_lowers_delta():
    """Reach: the verified set is V < delta; an optimistic V (too low) needs a negative delta."""
    from toy_systems import DoubleIntegrator

    s = DoubleIntegrator("reach")
    cfg = GroundTruthConfig(grid=[121, 161], domain=[[-3.0, 4.0], [-3.0, 3.0]], compile=False, dissipation="local",
                            save_every=0.25)
    g = gt.make_grid(s, cfg, "cpu", torch.float32)
    times, values, _ = gt.solve(s, g, cfg)
    truth = GridValueFunction(s, [a.numpy() for a in g.axes], times, values)
    res = ver.scenario(s, Shifted(truth, -0.3), small(), torch.Generator().manual_seed(3), "cpu", log=lambda m: None)
    assert res["rounds"][0]["violations"] > 20 and res["rounds"][-1]["violations"] == 0
    assert res["verified"].delta <= -0.2  # delta falls back under (most of) the planted shift
    assert res["guarantee_holds"]
    vols = ver.volumes(s, Shifted(truth, -0.3), res["verified"], 20000, torch.Generator().manual_seed(4), "cpu")
    assert vols["recovered_volume"] < vols["learned_volume"]


# ---- the defects of a verification that claimed too much --------------------------------------------
def test_conformal_eps_is_conditional_on_the_verified_set():
    """1e6 uniform samples, a set of 25% of the box with 600 violations inside: P(violation | set) is bounded by
    3.3e-3, which fails eps = 1e-3; dividing by all 1e6 samples (P(set and violation)) gave 8.2e-4 and passed."""
    g = torch.Generator().manual_seed(0)
    n = 1_000_000
    v = torch.rand(n, generator=g, dtype=torch.float64) * 4.0 - 3.0  # V > 0 on a quarter of the samples
    inside = torch.nonzero(v > 0).squeeze(1)
    bad = v < -1.0  # deep in the learned unsafe set the rollouts fail (so the whole box is no candidate)
    bad[inside[torch.randperm(len(inside), generator=g)[:600]]] = True
    curve = ver.conformal_curve(Drone2D(), v, bad, np.linspace(0.0, 1.0, 20), beta=1e-16)
    at0 = next(c for c in curve if c["set"] == "level" and c["delta"] == 0.0)
    assert at0["in_set"] == pytest.approx(250_000, rel=0.01) and at0["violations"] == 600
    assert at0["epsilon"] > 3.3e-3 > 1e-3  # conditional, with beta split over the 21 candidates
    assert ver.epsilon_bound(600, n, 1e-16) < 1e-3  # what dividing by every sample would have claimed
    # the violators are spread evenly through the set: no super-level set of it is safer, none passes
    assert ver.choose(curve, 1e-3) == ver.Verified("empty")
    assert ver.choose(curve, 5e-3) == ver.Verified("level", 0.0)


def test_a_fully_verified_box_is_the_whole_box(tmp_path):
    """l > 0 along every trajectory and a braking policy: no rollout fails, so the whole box is verified (it
    was reported as an empty set with delta null)."""
    from toy_systems import FarWall

    from reachcli.config import load_config
    from reachcli.run import stages
    from reachcli.run.artifacts import system_attrs, write_groundtruth

    s = FarWall()
    res = ver.scenario(s, Boundary(s), small(start="box"), torch.Generator().manual_seed(0), "cpu", log=lambda m: None)
    assert res["rounds"][0]["violations"] == 0 and res["verified"] == ver.Verified("whole_box")
    assert res["guarantee_holds"]
    vols = ver.volumes(s, Boundary(s), res["verified"], 5000, torch.Generator().manual_seed(1), "cpu")
    assert vols["recovered_volume"] == 1.0
    # through the stage: V = l stored as a value function on a grid
    axes = [np.linspace(-1.0, 2.0, 31), np.linspace(-2.0, 2.0, 41)]
    x1 = np.broadcast_to(axes[0][:, None], (31, 41))
    write_groundtruth(tmp_path / "v.h5", axes, np.array([1.0, 0.0]), np.stack([x1 + 10.0] * 2),
                      {"system": "toy_systems:FarWall", **system_attrs(s)})
    cfg = load_config(None, None, ["verify.start=box", "verify.epsilon=0.05", "verify.beta=0.001", "verify.dt=0.01",
                                   "verify.volume_samples=5000", "verify.candidate_batch=5000"],
                      system="toy_systems:FarWall")
    report = stages.verify(cfg, tmp_path / "v.h5", tmp_path / "verify.json", log=lambda m: None)
    on_disk = json.loads((tmp_path / "verify.json").read_text())
    assert on_disk["verified_set"] == "whole_box" and on_disk["delta"] is None
    assert on_disk["recovered_volume"] == 1.0 and report["guarantee_holds"]


def test_a_diverging_rollout_is_a_violation():
    """dx = x^3 escapes to infinity while l = 1: the non-finite states make every rollout a violation (NaN
    compared as safe before)."""
    from toy_systems import Blowup

    s = Blowup()
    x0 = s.sample_states(50, torch.Generator().manual_seed(0))
    cost = rollout_costs(s, Boundary(s), x0, 0.01)
    assert bool(torch.isnan(cost).all())
    assert bool(ver.violations(s, Boundary(s), x0, small()).all())
    assert bool(s.is_violation(torch.tensor([math.nan, math.inf, -math.inf])).all())
    assert DoubleIntegratorReach().is_violation(torch.tensor([math.nan, -math.inf, -1.0])).tolist() == [True, True,
                                                                                                         False]


def DoubleIntegratorReach():
    from toy_systems import DoubleIntegrator

    return DoubleIntegrator("reach")


def test_an_empty_verified_set_holds_no_guarantee():
    """Every rollout of the blow-up fails and V = 1 everywhere: no level has a sample above it, the set is
    empty, and an empty set guarantees nothing (it reported guarantee_holds true)."""
    from toy_systems import Blowup

    s = Blowup()
    res = ver.scenario(s, Boundary(s), small(), torch.Generator().manual_seed(0), "cpu", log=lambda m: None)
    assert res["verified"].kind == "empty" and not res["guarantee_holds"]
    vols = ver.volumes(s, Boundary(s), res["verified"], 1000, torch.Generator().manual_seed(1), "cpu")
    assert vols["recovered_volume"] == 0.0 and vols["learned_volume"] == 1.0


class Flat(Boundary):
    """V = 1 everywhere (and no gradient): every violator sits at V = 1."""

    def value(self, t, x):
        return torch.ones(torch.as_tensor(x).shape[0], dtype=torch.float64)


@pytest.mark.parametrize("mode, side", [("avoid", "above"), ("reach", "below")])
def test_an_empty_set_is_logged_on_its_own_side_of_delta(mode, side):
    """A flat V's violators all sit at V = 1, so no state lies strictly inside {V > 1} (avoid) or {V < 1}
    (reach): the log names the side the verified set is on."""
    from toy_systems import DoubleIntegrator

    s, said = DoubleIntegrator(mode), []
    res = ver.scenario(s, Flat(s), small(), torch.Generator().manual_seed(0), "cpu", log=said.append)
    assert res["verified"].kind == "empty"
    assert any(f"states {side} delta 1 in" in m and "the verified set is empty" in m for m in said), said


@pytest.mark.parametrize("key", ["verify.dt", "finetune.dt"])
def test_a_step_that_does_not_divide_the_horizon_is_refused(key):
    """T = 1.2: dt 0.007 is 171.4 steps; the rollouts would cover [0, 1.197] or [0, 1.204] instead of [0, T]."""
    from reachcli.config import load_config
    from reachcli.errors import ReachError
    from reachcli.run.stages import build_system

    cfg = load_config(__import__("conftest").PIPELINE, "smoke", [f"{key}=0.007"])
    with pytest.raises(ReachError, match=rf"config key '{key}' = 0.007 does not divide the horizon T = 1.2"):
        build_system(cfg)
    build_system(load_config(__import__("conftest").PIPELINE, "smoke", [f"{key}=0.004"]))  # 300 steps: fine


def test_plot_rollouts_use_the_verify_step_and_integrator(tmp_path, monkeypatch, smoke_case):
    """The plotted closed loop is verify's: verify.dt and verify.integrator (it was a fixed dt 0.01 and RK4)."""
    from reachcli.config import load_config
    from reachcli.run import plots, stages

    cfg = load_config(__import__("conftest").PIPELINE, "smoke", ["verify.dt=0.024", "verify.integrator=euler",
                                                                  "pretrain.steps=2"])
    # the labels of the shared smoke pipeline: gen-mpc and bootstrap read none of the sections set here
    stages.pretrain(cfg, smoke_case("drone2d") / "boot.h5", tmp_path / "pretrain.pt")
    seen = []
    real = plots.policy_rollout

    def spy(system, vf, x0, t0, dt, method="euler", keep_path=False):
        seen.append((dt, method))
        return real(system, vf, x0, t0, dt, method, keep_path)

    monkeypatch.setattr(plots, "policy_rollout", spy)
    stages.plot(cfg, tmp_path / "pretrain.pt", tmp_path / "plots", "z", "vz", {"K": 12.0}, rollouts=4)
    assert seen == [(0.024, "euler")]


def test_the_curves_candidates_are_fixed_before_the_judged_samples(truth):
    """The candidate levels come from V alone on a stream of their own (no rollout, none of the judged samples):
    0 and the quantiles k / L of the learned set's depth, so candidate k keeps about 1 - k / L of the set."""
    s, cfg = Drone2D(), small(conformal_levels=10, candidate_batch=20000)
    vf = Shifted(truth, 0.3)
    grid = ver.candidate_levels(s, vf, 10, cfg, torch.Generator().manual_seed(1), "cpu")
    assert len(grid) == 10 and grid[0] == 0.0 and bool((np.diff(grid) > 0).all())
    x = s.sample_states(40000, torch.Generator().manual_seed(7), verify=True)
    deep = vf.value(torch.zeros(len(x)), x).double().numpy()
    learned = deep[deep > 0]
    kept = [(learned > lev).mean() for lev in grid]
    np.testing.assert_allclose(kept, 1 - np.arange(10) / 10, atol=0.02)
    res = ver.conformal(s, vf, cfg, torch.Generator().manual_seed(1), "cpu", log=lambda m: None)
    assert [c["delta"] for c in res["curve"][1:]] == pytest.approx(grid.tolist())  # the same family


def test_a_learned_start_scales_the_curve_by_every_accepted_state():
    """verify.start learned: the curve's volumes are scaled by the learned set's share of the box, counted over
    every accepted candidate (it was the n kept, cut to the batch: a set of half the box read 0.378)."""
    from toy_systems import DoubleIntegrator

    class Half(Boundary):  # V = x1 - 0.5: exactly half of the box [-1, 2] in x1
        def value(self, t, x):
            return torch.as_tensor(x)[..., 0] - 0.5

    s = DoubleIntegrator()
    cfg = small(start="learned", epsilon=0.2, beta=0.1, candidate_batch=4000)  # n = 43 scenarios, one big batch
    res = ver.scenario(s, Half(s), cfg, torch.Generator().manual_seed(0), "cpu", log=lambda m: None)
    at0 = res["curve"][0]
    assert at0["delta"] == 0.0 and at0["in_set"] == ver.scenario_count(0.2, 0.1) < 4000 // 2
    assert at0["volume"] == pytest.approx(0.5, abs=0.03)
