"""Verification: the scenario count, planted violations, the conformal curve, metrics and plots."""

import json
import math

import numpy as np
import pytest
import torch

from reachcli import groundtruth as gt
from reachcli import verify as ver
from reachcli.config import GroundTruthConfig, VerifyConfig
from reachcli.valuefn import GridValueFunction
from systems import Drone2D


@pytest.fixture(scope="module")
def truth():
    s = Drone2D()
    cfg = GroundTruthConfig(grid=[71, 69, 5], domain=[[-8.0, 6.5], [-16.0, 8.0], [0.0, 12.0]], compile=False,
                            dissipation="local", save_every=0.3)
    g = gt.make_grid(s, cfg, "cpu", torch.float32)
    times, values, _ = gt.solve(s, g, cfg)
    return GridValueFunction(s, [a.numpy() for a in g.axes], times, values)


class Shifted:
    """A value function that is the truth plus a constant: optimistic by ``shift``, same policy."""

    def __init__(self, vf, shift):
        self.vf, self.shift, self.system = vf, shift, vf.system

    def value(self, t, x):
        return self.vf.value(t, x) + self.shift

    def safe_control(self, t, x):
        return self.vf.safe_control(t, x)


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
    assert rounds[0]["violations"] > 20  # round 1 samples the whole box (delta = -inf)
    assert rounds[-1]["violations"] == 0 and res["converged"]
    assert res["delta"] >= 0.25  # delta climbs back over (most of) the planted shift
    for a, b in zip(rounds[:-1], rounds[1:], strict=True):  # each round's worst violator sets the next round's delta
        w = a["violator_values"]
        assert b["delta"] == pytest.approx(w["worst"]) and w["worst"] >= w["q99"] >= w["q90"] >= w["median"]
    assert rounds[-1]["violator_values"] is None
    assert res["recheck"]["violations"] == 0 and res["guarantee_holds"]
    # the honest value function needs far less correction than the planted optimism
    honest = ver.scenario(s, truth, small(), torch.Generator().manual_seed(0), "cpu", log=lambda m: None)
    assert honest["delta"] < res["delta"] - 0.15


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
    eps = [c["epsilon"] for c in res["curve"]]
    vol = [c["volume"] for c in res["curve"]]
    deltas = [c["delta"] for c in res["curve"]]
    assert deltas == sorted(deltas) and len(eps) == 30
    assert all(a >= b for a, b in zip(eps, eps[1:], strict=False))  # a higher delta never loosens eps
    assert all(a >= b for a, b in zip(vol, vol[1:], strict=False))
    assert res["guarantee_holds"] and res["epsilon_at_delta"] <= 0.05
    assert res["delta"] > 0.0  # the planted optimism needs a positive correction


def test_ground_truth_against_itself(truth):
    s = Drone2D()
    m = ver.compare(s, truth, truth, 0.0, 5000, torch.Generator().manual_seed(2), "cpu")
    assert m["mse"] == 0.0 and m["fp_rate"] == 0.0 and m["fn_rate"] == 0.0
    assert m["recovered_volume"] == m["true_volume"] > 0.1
    sl = ver.compare(s, truth, truth, 0.0, 5000, torch.Generator().manual_seed(2), "cpu", {"K": 12.0})
    assert sl["true_volume"] > m["true_volume"]  # full authority: a larger safe set
    shifted = ver.compare(s, Shifted(truth, 0.3), truth, 0.0, 5000, torch.Generator().manual_seed(2), "cpu")
    assert shifted["mse"] == pytest.approx(0.09, rel=1e-4) and shifted["fp_rate"] > 0.05


def test_verify_stage_and_plots(tmp_path):
    from reachcli import stages
    from reachcli.config import load_config
    from reachcli.plots import plot_slice, plot_training
    from reachcli.valuefn import load_value_function

    cfg = load_config(__import__("conftest").PIPELINE, "smoke")
    stages.gen_mpc(cfg, tmp_path / "mpc.h5")
    stages.bootstrap(cfg, tmp_path / "mpc.h5", tmp_path / "boot.h5")
    stages.pretrain(cfg, tmp_path / "boot.h5", tmp_path / "pretrain.pt")
    stages.ground_truth(cfg, tmp_path / "gt.h5")
    report = stages.verify(cfg, tmp_path / "pretrain.pt", tmp_path / "verify.json", None, tmp_path / "gt.h5",
                           log=lambda m: None)
    on_disk = json.loads((tmp_path / "verify.json").read_text())
    for key in ("delta", "learned_volume", "recovered_volume", "epsilon", "beta", "method", "rounds",
                "scenario_samples", "ground_truth", "slices"):
        assert key in on_disk
    assert on_disk["epsilon"] == 0.05 and report["method"] == "scenario"
    assert "K=12" in on_disk["slices"] and "mse" in on_disk["ground_truth"]
    vf = load_value_function(tmp_path / "pretrain.pt")
    p = plot_slice(vf.system, vf, tmp_path / "plots" / "s.png", "z", "vz", {"K": 12.0}, 0.1,
                   load_value_function(tmp_path / "gt.h5"))
    t = plot_training([tmp_path / "pretrain.metrics.jsonl"], tmp_path / "plots" / "t.png")
    for f in (p, t):
        assert f.stat().st_size > 10_000 and f.read_bytes()[:4] == b"\x89PNG"


class Recorder:
    """The truth's policy, remembering every state the policy was asked at."""

    def __init__(self, vf):
        self.vf, self.system, self.seen = vf, vf.system, []

    def value(self, t, x):
        return self.vf.value(t, x)

    def safe_control(self, t, x):
        self.seen.append(x.clone())
        return self.vf.safe_control(t, x)


def test_plot_rollouts_are_verify_rollouts(truth):
    from reachcli.plots import policy_rollouts

    s = truth.system
    lo, hi = s.state_bounds[:, 0], s.state_bounds[:, 1]
    x0 = s.sample_states(64, torch.Generator().manual_seed(3))
    x0[:16, 1] = hi[1] - 0.05  # fast climbers at the box's vz edge: the closed loop leaves the box
    rec = Recorder(truth)
    path, cost = policy_rollouts(s, rec, x0, 0.0, 0.05, "euler")
    seen = torch.cat(rec.seen)
    assert bool(((seen >= lo) & (seen <= hi)).all())  # the network is never asked outside its box
    assert bool((torch.as_tensor(path) > hi).any())  # ... although the trajectories leave it
    want = ver.rollout_costs(s, truth, x0, 0.05, method="euler")
    assert np.allclose(cost, want.numpy(), atol=1e-6)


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
    assert res["delta"] <= -0.2  # delta falls back under (most of) the planted shift
    assert res["guarantee_holds"]
    vols = ver.volumes(s, Shifted(truth, -0.3), res["delta"], 20000, torch.Generator().manual_seed(4), "cpu")
    assert vols["recovered_volume"] < vols["learned_volume"]
