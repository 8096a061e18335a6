"""MPC labels (Alg. 1): costs of the stored controls, never above the exact drone2d value, the Remark 1 and 3
options (each must change the result, and do what it says), monotone improvement, sharding, refinement."""

import math

import numpy as np
import pytest
import torch
from toy_systems import DoubleIntegrator, drone2d_exact, replay_controls

from reachcli.config import MPCConfig, load_config
from reachcli.errors import ReachError
from reachcli.method.labels import mpc
from reachcli.method.rollout import step
from systems import Drone2D
from systems.quadrotor import Quadrotor

DT = 0.02
# RK4 integrates the drone's piecewise-constant accelerations exactly, so a label is l sampled every dt along
# a true path; between two samples z passes its extreme by at most (K + g) dt^2 / 8 <= 0.0011 (+ float32)
SAMPLING = 21.8 * DT**2 / 8 + 1e-4


def small(**kw) -> MPCConfig:
    base = dict(num_states=60, batch_size=30, samples=32, iterations=4, dt=DT)
    return MPCConfig(**{**base, **kw})


def horizons(res) -> np.ndarray:
    """Each label's horizon in steps: its number of stored (non-NaN) controls."""
    return (~np.isnan(res["traj_u"]).any(-1)).sum(1)


def exact_drone_path(x0: np.ndarray, controls: np.ndarray, dt: float, g: float = 9.8) -> np.ndarray:
    """(z, vz) of the drone under piecewise-constant controls, integrated in closed form (float64)."""
    z, vz, k = (x0[:, i].astype(np.float64) for i in range(3))
    out = [np.stack([z, vz], -1)]
    for h in range(controls.shape[1]):
        acc = k * np.clip(controls[:, h, 0].astype(np.float64), -1, 1) - g
        z, vz = z + vz * dt + 0.5 * acc * dt**2, vz + acc * dt
        out.append(np.stack([z, vz], -1))
    return np.stack(out, 1)


# ---- labels are the costs of the controls stored with them ------------------------------------
@pytest.mark.parametrize("opts", [{}, {"integrator": "rk4"}, {"perturbation": "uniform"}, {"update": "weighted"},
                                  {"horizon_sampling": "per_state"}],
                         ids=["default", "rk4", "uniform", "weighted", "per_state"])
def test_labels_are_costs_of_their_controls(opts):
    """Re-integrate the stored controls from the initial states: the stored states and the labels come back,
    and each horizon ends at T."""
    s = Drone2D()
    cfg = small(**opts)
    res = mpc.generate(s, cfg, seed=0)
    k = horizons(res)
    valid = ~np.isnan(res["traj_u"]).any(-1)
    np.testing.assert_array_equal(valid, np.arange(valid.shape[1])[None] < k[:, None])  # controls, then NaN
    assert np.all(np.abs(res["traj_u"][valid]) <= 1.0)
    np.testing.assert_allclose(res["t"], s.horizon - k * DT, atol=1e-5)  # t on the dt grid, ending at T
    np.testing.assert_array_equal(res["traj_t0"], res["t"])
    assert np.all((k >= 1) & (k <= 66))
    np.testing.assert_allclose(res["batch_horizons"], [k[:30].max() * DT, k[30:].max() * DT])
    xs, cost = replay_controls(s, torch.from_numpy(res["x"]), torch.from_numpy(res["traj_u"]), DT, cfg.integrator)
    assert res["traj_x"].shape == tuple(xs.shape)
    np.testing.assert_allclose(res["traj_x"], xs.numpy(), atol=1e-5, rtol=0)  # NaN exactly where the replay's are
    np.testing.assert_allclose(res["v"], cost.numpy(), atol=1e-5, rtol=0)
    assert np.all(res["v"] <= s.boundary(torch.from_numpy(res["x"])).numpy() + 1e-6)
    assert len(np.unique(res["traj_u"][valid])) > 100  # optimised sequences, not the constant nominal


def test_drone2d_labels_never_exceed_the_exact_value():
    """Labels are costs of feasible control sequences: with RK4 no label exceeds the true V (for an avoid problem),
    up to l's sampling every dt; the stored states are the drone's exact paths."""
    s = Drone2D()
    res = mpc.generate(s, small(num_states=200, batch_size=50, integrator="rk4"), seed=0)
    x = torch.from_numpy(res["x"]).double()
    v_true = drone2d_exact(x[:, 0], x[:, 1], x[:, 2], s.horizon - torch.from_numpy(res["t"]).double()).numpy()
    known = np.isfinite(v_true)
    assert known.sum() > 80  # vz <= 0, K >= g or K = 0: about half of the box
    assert np.max(res["v"][known] - v_true[known]) <= SAMPLING
    path = exact_drone_path(res["x"], np.nan_to_num(res["traj_u"]), DT)
    valid = ~np.isnan(res["traj_x"]).any(-1)
    np.testing.assert_allclose(res["traj_x"][..., :2][valid], path[valid], atol=2e-4, rtol=0)


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_free_fall_labels_are_the_exact_value(integrator):
    """K = 0: the control has no effect, so every label is V itself (up to l's sampling) with RK4; Euler's path
    falls g tau dt / 2 too little, so its labels exceed V: the check above needs the integrator to be honoured.
    The hover state (1.5, 0, 12) keeps l = 1.5 all along, with either."""
    s = Drone2D()
    z, vz = torch.meshgrid(torch.linspace(-0.4, 3.4, 9), torch.linspace(-4.0, 4.0, 9), indexing="ij")
    x0 = torch.stack([z.reshape(-1), vz.reshape(-1), torch.zeros(81)], -1)
    x0 = torch.cat([x0, torch.tensor([[1.5, 0.0, 12.0]])])
    steps = torch.cat([torch.arange(81) % 66 + 1, torch.tensor([60])])
    res = mpc.solve_batch(s, x0, steps, small(integrator=integrator), torch.Generator().manual_seed(0))
    tau = steps.double() * DT
    v_true = drone2d_exact(x0[:, 0], x0[:, 1], x0[:, 2], tau)
    gap = (res.v.double() - v_true).numpy()
    assert abs(gap[-1]) < 1e-4  # hovering: V = l = 1.5
    if integrator == "rk4":
        assert gap.min() > -1e-4 and gap.max() < SAMPLING
    else:
        euler_bias = (9.8 * tau * DT / 2).numpy()
        assert gap.max() > 0.1 and np.all(gap < euler_bias + SAMPLING)


# ---- Remark 1 and 3 options: each changes the result, and does what it says --------------------
@pytest.mark.parametrize("option", [{"perturbation": "uniform"}, {"update": "weighted"}], ids=["uniform", "weighted"])
def test_options_change_the_labels(option):
    """Same seed, same states: the other perturbation or update rule gives other controls and labels."""
    s = Drone2D()
    a, b = mpc.generate(s, small(), seed=0), mpc.generate(s, small(**option), seed=0)
    np.testing.assert_array_equal(a["x"], b["x"])
    np.testing.assert_array_equal(a["t"], b["t"])
    changed = (np.nan_to_num(a["traj_u"]) != np.nan_to_num(b["traj_u"])).any((1, 2))
    assert changed.sum() >= 5
    assert np.sum(np.abs(a["v"] - b["v"]) > 1e-4) >= 5


def test_uniform_perturbations_stay_within_sqrt3_std():
    """Both kinds have the configured std; uniform noise is flat on mean +- sqrt(3) std, Gaussian noise is not
    bounded there. Sample 0 is the nominal and every sample is clipped to the control box."""
    h, b, n = 40, 25, 64
    nominal = torch.zeros(h, b, 1)
    nominal[:, :5] = 0.9  # near the box's edge: clipped
    cfg_u, cfg_g = small(samples=n, perturbation="uniform"), small(samples=n)
    std, lo, hi = torch.tensor([0.3]), torch.tensor([-1.0]), torch.tensor([1.0])
    uni = mpc.perturb(nominal.clone(), cfg_u, std, lo, hi, mpc.NoiseSource(torch.Generator().manual_seed(0))).clone()
    gau = mpc.perturb(nominal.clone(), cfg_g, std, lo, hi, mpc.NoiseSource(torch.Generator().manual_seed(0)))
    for u in (uni, gau):
        torch.testing.assert_close(u[:, :, 0], nominal)
        assert bool((u.abs() <= 1).all())
    assert bool((uni[:, :5] <= 1.0).all()) and float(uni[:, :5].max()) == 1.0  # clipped, not shifted
    du, dg = (uni - nominal[:, :, None])[:, 5:, 1:], (gau - nominal[:, :, None])[:, 5:, 1:]
    bound = math.sqrt(3) * 0.3
    assert float(du.abs().max()) <= bound + 1e-6 and float(du.abs().max()) > 0.99 * bound
    assert float(du.std()) == pytest.approx(0.3, rel=0.02) and float(dg.std()) == pytest.approx(0.3, rel=0.02)
    assert float((du.abs() < bound / 2).float().mean()) == pytest.approx(0.5, abs=0.02)  # flat
    assert float((dg.abs() > bound).float().mean()) == pytest.approx(0.0833, abs=0.01)  # P(|N(0, 1)| > sqrt(3))
    assert not torch.allclose(uni, gau)


def record_iterations(monkeypatch) -> list:
    """(nominal [H, B, m], samples [H, B, N, m]) of every MPC iteration, copied (the sample buffer is reused):
    from perturb (the generic iteration) or from the fused rollout's sampler (drone2d, quadrotor)."""
    calls = []
    real, real_fused = mpc.perturb, mpc._FusedSampler.iteration

    def spy(nominal, cfg, std, lo, hi, noise):
        u = real(nominal, cfg, std, lo, hi, noise)
        calls.append((nominal.clone(), u.clone()))
        return u

    def spy_fused(self, fused, system, x0, steps, k_min, nom, it):
        u, j = real_fused(self, fused, system, x0, steps, k_min, nom, it)
        calls.append((nom.clone(), u.clone()))
        return u, j

    monkeypatch.setattr(mpc, "perturb", spy)
    monkeypatch.setattr(mpc._FusedSampler, "iteration", spy_fused)
    return calls


def sample_costs(system, x0, steps, u, cfg) -> torch.Tensor:
    """Costs ``[B, N]`` of sampled sequences ``[H, B, N, m]``, each re-integrated over its state's horizon."""
    h, b, n, m = u.shape
    seq = u.permute(1, 2, 0, 3).reshape(b * n, h, m).clone()
    ks = steps.repeat_interleave(n)
    seq[torch.arange(h)[None, :] >= ks[:, None]] = math.nan
    _, cost = replay_controls(system, x0.repeat_interleave(n, 0), seq, cfg.dt, cfg.integrator)
    return cost.reshape(b, n)


@pytest.mark.parametrize("update", ["best", "weighted"])
def test_the_update_rule_makes_the_next_nominal(update, monkeypatch):
    """best: the next nominal is a sample of the highest cost; weighted: it is the softmax(cost / temperature)
    mean of the samples (a convex combination, the same weights at every step, no sample itself). Either way
    the result is the best sequence seen, and its cost."""
    s = Drone2D()
    g = torch.Generator().manual_seed(0)
    x0 = s.sample_states(20, g)
    steps = torch.randint(20, 61, (20,), generator=g)
    cfg = small(samples=16, iterations=4, update=update, noise_std=[0.5])
    calls = record_iterations(monkeypatch)
    nominal = mpc.nominal_controls(s, cfg, x0, int(steps.max()))
    best_u, best_j = mpc.optimize(s, x0, steps, nominal, cfg, cfg.iterations, g)
    assert len(calls) == cfg.iterations
    torch.testing.assert_close(calls[0][0], nominal.transpose(0, 1))
    best_seen = torch.full((20,), -math.inf)
    for i, ((_, u), (nxt, _)) in enumerate(zip(calls, [*calls[1:], (None, None)], strict=True)):
        j = sample_costs(s, x0, steps, u, cfg)
        if update == "best" and i > 0:  # the nominal (sample 0) is the best sequence so far
            torch.testing.assert_close(j[:, 0], best_seen, atol=1e-5, rtol=0)
        best_seen = torch.maximum(best_seen, j.max(1).values)
        if nxt is None:
            break
        is_sample = (u == nxt[:, :, None]).all(0).all(-1)  # [B, N]: sample n is the next nominal
        if update == "best":
            assert bool(is_sample.any(1).all())
            top = torch.where(is_sample, j, -math.inf).max(1).values
            torch.testing.assert_close(top, j.max(1).values, atol=1e-5, rtol=0)
        else:
            w = torch.softmax((j - j.max(1, keepdim=True).values) / cfg.temperature, 1)
            torch.testing.assert_close(nxt, (w[None, :, :, None] * u).sum(2), atol=1e-4, rtol=0)
            assert bool((nxt >= u.min(2).values - 1e-6).all() & (nxt <= u.max(2).values + 1e-6).all())
            assert int(is_sample.any(1).sum()) <= 2  # a mean, not one of the samples (unless a weight is ~1)
    torch.testing.assert_close(best_j, best_seen, atol=1e-5, rtol=0)
    valid = torch.arange(best_u.shape[1])[None] < steps[:, None]
    _, cost = replay_controls(s, x0, torch.where(valid[..., None], best_u, math.nan), cfg.dt, cfg.integrator)
    torch.testing.assert_close(cost, best_j, atol=1e-5, rtol=0)


def test_horizon_sampling_per_batch_and_per_state():
    """per_batch (the reference's): batch 0 has the full horizon T / dt, every later batch one horizon drawn in
    1..(1 + margin) T / dt; per_state: a horizon per state. Same seed, same states, other horizons."""
    s = Drone2D()
    cfg_b, cfg_s = small(), small(horizon_sampling="per_state")
    per_batch = [mpc.horizon_steps(s, cfg_b, b, 30, torch.Generator().manual_seed(b)) for b in range(20)]
    assert all(int(h.unique().numel()) == 1 for h in per_batch)
    assert bool((per_batch[0] == 60).all())
    drawn = torch.stack([h[0] for h in per_batch[1:]])
    assert int(drawn.min()) >= 1 and int(drawn.max()) <= 66 and int(drawn.unique().numel()) >= 8
    per_state = mpc.horizon_steps(s, cfg_s, 0, 300, torch.Generator().manual_seed(0))
    assert int(per_state.unique().numel()) > 50 and int(per_state.min()) == 1 and int(per_state.max()) == 66
    half = mpc.horizon_steps(s, cfg_b, 0, 5, torch.Generator().manual_seed(0), horizon=0.6)
    assert bool((half == 30).all())
    a, b = mpc.generate(s, cfg_b, seed=0), mpc.generate(s, cfg_s, seed=0)
    np.testing.assert_array_equal(a["x"], b["x"])
    ka, kb = horizons(a), horizons(b)
    assert bool(np.all(ka[:30] == 60)) and len(set(ka[30:])) == 1
    assert len(set(kb[:30])) > 10 and len(set(kb[30:])) > 10
    np.testing.assert_allclose(a["batch_horizons"], [1.2, ka[30] * DT])
    np.testing.assert_allclose(b["batch_horizons"], [kb[:30].max() * DT, kb[30:].max() * DT])


# ---- monotone improvement, Remark 1, quality on the double integrator ---------------------------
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


# ---- sharding, refinement, settings, integrators ----------------------------------------------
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
    # the guided labels are still costs of their own stored controls
    _, cost = replay_controls(s, torch.from_numpy(guided["x"]), torch.from_numpy(guided["traj_u"]), cfg.dt, "euler")
    np.testing.assert_allclose(guided["v"], cost.numpy(), atol=1e-5, rtol=0)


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


# ---- the fused rollouts of drone2d and the quadrotor, and the noise they reuse ------------------------------
def fused_costs(system, x0, u, steps, dt=DT):
    """The fused rollout's costs ``[B, N]`` of samples ``u [H, B, N, m]`` (no perturbation: u as given)."""
    ut = u.permute(0, 3, 1, 2).contiguous()
    fused = mpc._fused_rollout(system, MPCConfig(dt=dt), None)
    return fused(system, x0, ut, steps, int(steps.min()), dt, lambda k: None)


@pytest.mark.parametrize("system", [Drone2D(), Quadrotor()], ids=["drone2d", "quadrotor"])
def test_fused_rollouts_are_the_generic_costs(system):
    """The fused Euler rollouts give rollout_cost's numbers (float32 rounding apart) for random controls in the box,
    horizons that differ per state included; other integrators, a terminal cost, a subclass or the exact quadrotor l
    use the generic iteration."""
    g = torch.Generator().manual_seed(0)
    b, n, h = 12, 16, 50
    x0 = system.sample_states(b, g)
    cb = system.control_bounds.float()
    u = cb[:, 0] + torch.rand(h, b, n, system.control_dim, generator=g) * (cb[:, 1] - cb[:, 0])
    for steps in (torch.full((b,), h), torch.randint(1, h + 1, (b,), generator=g)):
        ref = mpc.rollout_cost(system, x0.unsqueeze(1).expand(b, n, -1), u, steps.unsqueeze(1).expand(b, n), DT)
        torch.testing.assert_close(fused_costs(system, x0, u, steps), ref, atol=2e-5, rtol=1e-5)
    assert mpc._fused_rollout(system, MPCConfig(integrator="rk4"), None) is None
    assert mpc._fused_rollout(system, MPCConfig(), lambda x: x[..., 0]) is None
    assert mpc._fused_rollout(type("Sub", (type(system),), {"dynamics": lambda self, x, u: 0 * x})(), MPCConfig(),
                              None) is None  # a subclass with other dynamics and no fused rollout of its own
    assert mpc._fused_rollout(Quadrotor(failure="exact"), MPCConfig(), None) is None


def test_a_system_changed_without_its_fused_rollout_falls_back(monkeypatch):
    """The first iteration checks the fused costs against the system's own dynamics and l: a mismatch warns and
    runs the generic iteration, whose labels are the costs of their controls."""
    monkeypatch.setattr(mpc, "_FUSED_BROKEN", set())
    monkeypatch.setattr(Drone2D, "boundary", lambda self, x: 1.0 - (x[..., 0] - 1.0).abs())
    s = Drone2D()
    with pytest.warns(RuntimeWarning, match="fused rollout of Drone2D disagrees"):
        res = mpc.generate(s, small(), seed=0)
    assert Drone2D in mpc._FUSED_BROKEN
    _, cost = replay_controls(s, torch.from_numpy(res["x"]), torch.from_numpy(res["traj_u"]), DT, "euler")
    np.testing.assert_allclose(res["v"], cost.numpy(), atol=1e-5, rtol=0)


def test_quadrotor_labels_are_costs_of_their_controls():
    s = Quadrotor()
    cfg = MPCConfig(num_states=24, batch_size=12, samples=16, iterations=3, horizon_sampling="per_state")
    res = mpc.generate(s, cfg, seed=0)
    _, cost = replay_controls(s, torch.from_numpy(res["x"]), torch.from_numpy(res["traj_u"]), cfg.dt, "euler")
    np.testing.assert_allclose(res["v"], cost.numpy(), atol=1e-5, rtol=0)
    assert np.all(res["v"] <= s.boundary(torch.from_numpy(res["x"])).numpy() + 1e-6)


@pytest.mark.parametrize("system", [Drone2D(), Quadrotor()], ids=["drone2d", "quadrotor"])
def test_labels_do_not_depend_on_the_thread_count(system):
    """Two threads split the fused rollout's elementwise ops (OpenMP) and fill the noise streams side by side:
    the same numbers as one thread. The same seed gives the same labels."""
    cfg = MPCConfig(num_states=700, batch_size=700, samples=100, iterations=2, horizon=0.3)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = mpc.generate(system, cfg, seed=5)
        again = mpc.generate(system, cfg, seed=5)
        torch.set_num_threads(2)
        two = mpc.generate(system, cfg, seed=5)
    finally:
        torch.set_num_threads(threads)
    for key in ("x", "v", "traj_u"):
        np.testing.assert_array_equal(one[key], again[key])
        np.testing.assert_array_equal(one[key], two[key])


def test_reused_noise_is_what_alg1_draws(monkeypatch):
    """The fused iteration draws one noise tensor per optimize call and gives state b row (b + i) mod P at
    iteration i (mpc._FusedSampler). What Alg. 1 needs of the perturbations still holds, measured on the samples
    themselves (a small std and a zero nominal: nothing is clipped, so (u - nominal) / std is the noise): zero
    mean and unit std; no correlation between samples, between time steps, between states of one iteration, nor
    between the iterations of one state (whose rows are distinct: fresh draws for it). The only reuse is the
    documented one, across two different states at two different iterations."""
    s = Drone2D()
    b, n, iters, sd = 40, 64, 5, 0.05
    cfg = small(samples=n, iterations=iters, noise_std=[sd], nominal=[0.0])
    g = torch.Generator().manual_seed(0)
    x0 = s.sample_states(b, g)
    steps = torch.full((b,), 60)
    calls = record_iterations(monkeypatch)
    mpc.optimize(s, x0, steps, mpc.nominal_controls(s, cfg, x0, 60), cfg, iters, g)
    assert len(calls) == iters
    eps = torch.stack([(u - nom[:, :, None]) / sd for nom, u in calls])[..., 0]  # [R, H, B, N]
    assert float(eps[..., 0].abs().max()) == 0.0  # sample 0 is the nominal
    assert float(calls[-1][1].abs().max()) < 0.9  # nothing clipped
    e = eps[..., 1:]
    assert abs(float(e.mean())) < 0.01 and float(e.std()) == pytest.approx(1.0, abs=0.01)

    def corr(a, c):
        a, c = a.flatten().double(), c.flatten().double()
        return float(torch.corrcoef(torch.stack([a, c]))[0, 1])

    lim = 4 / math.sqrt(e[0, :, :, 1:].numel())  # 4 standard errors of a correlation of independent draws
    assert abs(corr(e[:, :, :, 1:], e[:, :, :, :-1])) < lim  # samples
    assert abs(corr(e[:, 1:], e[:, :-1])) < lim  # time steps
    assert abs(corr(e[:, :, 1:], e[:, :, :-1])) < lim  # states, one iteration
    for i in range(iters):
        for k in range(i):
            assert abs(corr(e[i], e[k])) < lim  # the iterations of each state: fresh
            assert not bool((e[i] == e[k]).all(-1).any())  # no sequence reused by the same state
    torch.testing.assert_close(e[1:, :, :-1], e[:-1, :, 1:], atol=2e-4, rtol=0)  # state b at i: b + 1 at i - 1


def test_reused_noise_keeps_the_label_distribution(monkeypatch):
    """drone2d, 400 states at the full horizon, the same states: labels with the reused noise, with a fresh draw
    every iteration (the old draws, number for number for m = 1) and from the generic iteration agree within
    sampling error: a two-sample KS test, the paired mean difference within 4 standard errors, the quartiles."""
    ks_2samp = pytest.importorskip("scipy.stats").ks_2samp
    s = Drone2D()
    cfg = small(num_states=400, batch_size=400, samples=32, iterations=6)

    def labels(**flags):
        for k, v in flags.items():
            monkeypatch.setattr(mpc, k, v)
        return mpc.generate(s, cfg, seed=11)["v"]

    new = labels(_REUSE=True, _FUSED=True)
    for old in (labels(_REUSE=False, _FUSED=True), labels(_FUSED=False)):
        assert ks_2samp(new, old).pvalue > 0.01
        d = new - old
        assert abs(d.mean()) < 4 * d.std() / math.sqrt(len(d)) + 1e-6
        np.testing.assert_allclose(np.quantile(new, [0.25, 0.5, 0.75]), np.quantile(old, [0.25, 0.5, 0.75]),
                                   atol=0.05)
