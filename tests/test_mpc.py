"""MPC labels (Alg. 1): bounds, monotone improvement, Remark 1 and 3 options, sharding, refinement."""

import math

import numpy as np
import pytest
import torch
from toy_systems import DoubleIntegrator

from reachcli.config import MPCConfig, load_config
from reachcli.errors import ReachError
from reachcli.labels import mpc
from reachcli.rollout import step
from systems import Drone2D


def small(**kw) -> MPCConfig:
    base = dict(num_states=60, batch_size=30, samples=32, iterations=4, dt=0.02)
    return MPCConfig(**{**base, **kw})


def trajectory_cost(system, res):
    xs = torch.from_numpy(res["traj_x"])
    lx = system.boundary(torch.nan_to_num(xs))
    return torch.where(torch.isnan(xs).any(-1), torch.inf, lx).min(1).values.numpy()


def test_labels_never_exceed_l_and_are_trajectory_costs():
    s = Drone2D()
    res = mpc.generate(s, small(), seed=0)
    l0 = s.boundary(torch.from_numpy(res["x"])).numpy()
    assert np.all(res["v"] <= l0 + 1e-6)
    np.testing.assert_allclose(res["v"], trajectory_cost(s, res), atol=1e-6)
    # initial times are on the dt grid, end at T, and the first batch has the full horizon
    steps = np.round((s.horizon - res["t"]) / 0.02)
    np.testing.assert_allclose(res["t"], s.horizon - steps * 0.02, atol=1e-5)
    assert np.all(steps[:30] == 60) and np.all(steps >= 1) and np.all(steps <= 66)
    np.testing.assert_array_equal(res["traj_x"][:, 0], res["x"])


def test_value_never_falls_over_iterations():
    s = Drone2D()
    g = torch.Generator().manual_seed(0)
    x0 = s.sample_states(50, g)
    steps = torch.full((50,), 60)
    history = []
    mpc.solve_batch(s, x0, steps, small(iterations=8), g, history=history)
    h = torch.stack(history)
    assert bool((h[1:] >= h[:-1]).all())
    assert bool((h[-1] <= s.boundary(x0) + 1e-6).all())
    # more iterations with the same seed never give a lower label (the first ones are the same)
    few = mpc.generate(s, small(iterations=2), seed=3)["v"]
    many = mpc.generate(s, small(iterations=6), seed=3)["v"]
    assert np.all(many >= few - 1e-6) and np.mean(many - few) > 0


def test_sample_zero_is_the_nominal():
    nominal = torch.rand(5, 3, 2)  # [H, B, m]
    cfg = small(samples=8)
    u = mpc.perturb(nominal.clone(), cfg, torch.tensor([0.3, 0.3]), torch.tensor([-1.0, -1.0]),
                    torch.tensor([1.0, 1.0]), mpc.NoiseSource(torch.Generator().manual_seed(0)))
    assert u.shape == (5, 3, 8, 2)
    torch.testing.assert_close(u[:, :, 0], nominal)
    assert bool((u.abs() <= 1).all()) and float(u[:, :, 1:].std()) > 0.1


@pytest.mark.parametrize("mode", ["avoid", "reach"])
def test_close_to_the_analytic_value(mode):
    """Labels are costs of real sequences: below V for avoid, above it for reach (up to Euler's O(dt))."""
    s = DoubleIntegrator(mode)

    def gap(iterations):
        cfg = small(num_states=200, batch_size=200, samples=64, iterations=iterations, noise_std=[1.0])
        res = mpc.generate(s, cfg, seed=1)
        v_true = s.analytic_value(torch.from_numpy(res["t"]).double(), torch.from_numpy(res["x"]).double())
        return s.sign * (v_true.numpy() - res["v"])  # >= 0 up to Euler's discretisation

    one, ten = gap(1), gap(10)
    assert ten.min() > -0.03
    assert ten.mean() < 0.7 * one.mean()


def test_options_uniform_and_weighted():
    s = Drone2D()
    for cfg in (small(perturbation="uniform"), small(update="weighted"), small(horizon_sampling="per_state")):
        res = mpc.generate(s, cfg, seed=0)
        np.testing.assert_allclose(res["v"], trajectory_cost(s, res), atol=1e-6)
        assert np.all(res["v"] <= s.boundary(torch.from_numpy(res["x"])).numpy() + 1e-6)


def test_shards_reproduce_the_full_run():
    s = Drone2D()
    cfg = small(num_states=90, batch_size=20)  # 5 batches, the last one short
    full = mpc.generate(s, cfg, seed=7)
    parts = [mpc.generate(s, cfg, seed=7, batches=mpc.shard_batches(cfg, (i, 3))) for i in range(3)]
    for key in ("t", "x", "v"):
        np.testing.assert_array_equal(np.concatenate([p[key] for p in parts]), full[key])
    assert len(full["t"]) == 90
    with pytest.raises(ReachError, match="only 5 MPC batches"):
        mpc.shard_batches(cfg, (0, 6))


def test_a_value_function_guides_the_nominal():
    """With the exact policy (brake) taking over at t_switch, the labels reach the optimum."""
    s = DoubleIntegrator("avoid")

    class Exact:
        def value(self, t, x):
            return s.analytic_value(t.double(), x.double()).float()

        def safe_control(self, t, x):
            return torch.ones(x.shape[0], 1, dtype=x.dtype)

    cfg = small(num_states=100, batch_size=100, samples=8, iterations=5, noise_std=[1.0], horizon_sampling="per_state")
    plain = mpc.generate(s, cfg, seed=2)
    guided = mpc.generate(s, cfg, seed=2, value_fn=Exact(), t_switch=0.5)
    v_true = s.analytic_value(torch.from_numpy(plain["t"]).double(), torch.from_numpy(plain["x"]).double()).numpy()
    np.testing.assert_array_equal(plain["x"], guided["x"])
    assert np.mean(v_true - guided["v"]) < 0.9 * np.mean(v_true - plain["v"])
    late = guided["t"] >= 0.5  # the whole nominal is the exact policy: optimal up to Euler's error
    assert late.sum() > 10 and np.abs(v_true - guided["v"])[late].max() < 0.03
    np.testing.assert_allclose(guided["v"], trajectory_cost(s, guided), atol=1e-6)


def test_bad_settings_are_named():
    s = Drone2D()
    with pytest.raises(ReachError, match="mpc.noise_std"):
        mpc.noise_std(s, small(noise_std=[1.0, 2.0, 3.0]))
    with pytest.raises(ReachError, match="config key 'mpc.perturbation' must be one of 'gaussian', 'uniform'"):
        load_config(None, None, ["mpc.perturbation=cauchy"], system="drone2d")
    assert mpc.noise_std(s, small()) == [pytest.approx(math.sqrt(2))]


def test_rk4_removes_eulers_bias_in_free_fall():
    s = Drone2D()
    x = torch.tensor([[1.5, 1.0, 0.0]])  # K = 0: free fall, z(T) = 1.5 + 1.2 - 4.9 * 1.44
    u = torch.zeros(1, 1)
    z_true = 1.5 + 1.2 - 4.9 * 1.2**2
    for method, tol in (("rk4", 1e-5), ("euler", 0.2)):
        xe = x
        for _ in range(60):
            xe = step(s, xe, u, 0.02, method)
        assert abs(float(xe[0, 0]) - z_true) < tol
    euler = x
    for _ in range(60):
        euler = step(s, euler, u, 0.02, "euler")
    assert float(euler[0, 0]) - z_true == pytest.approx(9.8 * 1.2 * 0.01, rel=1e-3)  # g T dt / 2 too high
