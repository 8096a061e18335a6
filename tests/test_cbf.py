"""The neural CBF baseline: its loss on a known barrier and a broken one, the closed-form max of the decrease
condition against a dense control grid, a short training on the double integrator, and the interface."""

import pytest
import torch
from toy_systems import DoubleIntegrator, Pendulum

from reachcli.config import ModelConfig
from reachcli.method.cbf import BarrierNetwork, CBFValueFunction, cbf_loss, decrease_margin, make_optimizer, train_cbf
from reachcli.method.rollout import rollout_costs
from reachcli.method.valuefn import autograd_value_and_gradient


def braking_barrier(x):
    """h = x1 - (x2^-)^2 / 2 with x2^- = min(x2, 0): the wall's distance less the full-braking distance.

    grad h = (1, -x2^-), so grad h . f = x2 - x2^- u and the max over |u| <= 1 is x2 + |x2^-| = max(x2, 0) >= 0
    (u = +1, braking). Hence max_u grad h . f + alpha h >= 0 wherever h >= 0 for every alpha >= 0, and on the
    whole box for alpha = 0. And h <= x1 = l, so h > 0 only where l > 0: a valid barrier of the avoid problem.
    """
    return x[..., 0] - torch.clamp(x[..., 1], max=0.0) ** 2 / 2


def box_states(system, n, seed=0):
    return system.sample_states(n, torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_loss_is_zero_on_a_valid_barrier():
    s = DoubleIntegrator()
    x = box_states(s, 4000)
    h = braking_barrier(x)
    zero = dict(eps_safe=0.0, eps_unsafe=0.0, eps_dec=0.0)
    for alpha, x_dec in ((1.0, x[h >= 0]), (5.0, x[h >= 0]), (0.0, x)):
        total, parts = cbf_loss(braking_barrier, s, x[h > 0], x[h < 0], x_dec, alpha=alpha, **zero)
        assert float(total.detach()) == 0.0 and all(float(v.detach()) == 0.0 for v in parts.values()), (alpha, parts)
    # with alpha > 0 on the whole box the condition fails where h < 0 and braking no longer helps (x2 >= 0)
    _, parts = cbf_loss(braking_barrier, s, x[h > 0], x[h < 0], x, alpha=1.0, **zero)
    assert float(parts["decrease"].detach()) > 0


def test_loss_is_positive_on_broken_barriers():
    """h = x1 ignores the velocity: at x2 = -1.5 near the wall grad h . f = x2 < -alpha h, whatever u."""
    s = DoubleIntegrator()
    x = box_states(s, 2000)
    x_dec = torch.stack([torch.linspace(0.01, 0.5, 50), torch.full((50,), -1.5)], -1).double()
    for h_fn in (lambda z: z[..., 0], lambda z: z[..., 0] - 0.1):
        h = h_fn(x)
        total, parts = cbf_loss(h_fn, s, x[h > 0], x[h < 0], x_dec, eps_safe=0.0, eps_unsafe=0.0)
        assert float(parts["safe"]) == 0.0 and float(parts["unsafe"]) == 0.0
        dec = float(parts["decrease"].detach())
        assert dec > 0.5 and float(total.detach()) == pytest.approx(dec)
    # and the default margins make a barrier that is 0 on the wall pay on both sides of it
    _, parts = cbf_loss(lambda z: z[..., 0], s, x[x[:, 0] > 0], x[x[:, 0] <= 0], x_dec)
    assert float(parts["safe"]) > 0 and float(parts["unsafe"]) > 0


@pytest.mark.parametrize("system", [DoubleIntegrator(), Pendulum()], ids=lambda s: s.name)
def test_decrease_condition_is_the_max_over_a_dense_control_grid(system):
    torch.manual_seed(0)
    m = BarrierNetwork(system, ModelConfig(width=16, hidden_layers=1, omega=5.0)).double()
    x = box_states(system, 300, seed=1)
    alpha = 0.7
    h, g = autograd_value_and_gradient(m, x)
    lo, hi = system.control_bounds[0]
    us = torch.linspace(float(lo), float(hi), 401, dtype=torch.float64)  # includes both ends
    f = torch.stack([system.dynamics(x, u.expand(x.shape[0], 1)) for u in us], 1)  # [B, U, n]
    brute = (f * g[:, None, :]).sum(-1).max(1).values + alpha * h
    torch.testing.assert_close(decrease_margin(m, system, x, alpha), brute, atol=1e-10, rtol=1e-10)
    _, parts = cbf_loss(m, system, x[:0], x[:0], x, alpha=alpha, eps_dec=0.05)
    torch.testing.assert_close(parts["decrease"].detach(), torch.relu(0.05 - brute).mean(), atol=1e-10, rtol=1e-10)


def test_features_normalise_without_time_and_encode_angles():
    p = BarrierNetwork(Pendulum(), ModelConfig(width=8, hidden_layers=1))
    f = p.features(torch.tensor([[0.5, 2.0]]))
    torch.testing.assert_close(f, torch.tensor([[0.5, 0.479425538604203, 0.8775825618903728]]))


def test_interface_shapes_and_time_independence():
    s = Pendulum()
    m = BarrierNetwork(s, ModelConfig(width=16, hidden_layers=1))
    vf = CBFValueFunction(m, chunk=7)
    x = s.sample_states(30, torch.Generator().manual_seed(2))
    t = torch.rand(30)
    v, grad = vf.value(t, x), vf.gradient(t, x)
    assert v.shape == (30,) and grad.shape == (30, 2) and vf.attrs == {} and vf.device == torch.device("cpu")
    torch.testing.assert_close(v, vf.value(torch.zeros(30), x))
    torch.testing.assert_close(v, m(x).detach())
    v2, g2 = vf.value_and_gradient(t, x)
    torch.testing.assert_close(v2, v)
    torch.testing.assert_close(g2, grad)
    u = vf.safe_control(t, x)
    assert u.shape == (30, 1)
    torch.testing.assert_close(u, s.optimal_control(x, grad))
    with pytest.raises(ValueError, match="avoid"):
        CBFValueFunction(BarrierNetwork(DoubleIntegrator("reach"), ModelConfig(width=8, hidden_layers=1)))


def test_training_learns_a_mostly_sound_barrier():
    """Safe samples from the exact finite-horizon safe set {V > 0}; a CBF's {h > 0} is forward invariant, so it
    should mostly lie inside it (not exactly: {V > 0} also holds states that are only safe for T, and the
    hinges have margins of 1e-2), and the CBF's own controller should keep most of its starts safe over T."""
    s = DoubleIntegrator()
    g = torch.Generator().manual_seed(0)
    x = s.sample_states(4000, g)
    x_safe = x[s.analytic_value(torch.zeros(4000), x) > 0]
    torch.manual_seed(0)
    m = train_cbf(s, BarrierNetwork(s, ModelConfig(width=32, hidden_layers=2, omega=10.0, output_scale=1.0)),
                  x_safe, steps=300, batch=256, generator=g)
    vf = CBFValueFunction(m)
    xt = s.sample_states(4000, torch.Generator().manual_seed(1))
    inside = vf.value(torch.zeros(4000), xt) > 0
    truly_safe = s.analytic_value(torch.zeros(4000), xt) > 0
    assert float((inside & ~truly_safe).sum() / inside.sum()) < 0.15  # measured 0.03-0.07 over 4 seeds
    assert float((inside & truly_safe).sum() / truly_safe.sum()) > 0.9  # and it is not trivially small
    starts = xt[inside][:500]
    safe = ~s.is_violation(rollout_costs(s, vf, starts, dt=0.01))
    assert float(safe.float().mean()) > 0.8  # measured 0.88-0.96


def test_an_interrupted_training_resumes_bit_for_bit():
    """A SIGTERM held at step 7 of 20 checkpoints and stops; the resumed run ends with the parameters of an
    uninterrupted one (optimizer moments and the generator come back too: without them the runs differ)."""
    import copy
    import signal

    from reachcli.method.train import TrainState
    from reachcli.run import signals
    from reachcli.run.stages.common import run_context

    s = DoubleIntegrator()
    x_safe = box_states(s, 500)[:200].float()
    cfg = ModelConfig(width=16, hidden_layers=1, omega=10.0, output_scale=1.0)

    def fresh():
        torch.manual_seed(0)
        return BarrierNetwork(s, cfg)

    whole = train_cbf(s, fresh(), x_safe, steps=20, batch=32, generator=torch.Generator().manual_seed(3))
    saved = []

    def stop_at_7(k, total, parts):
        if k == 6:
            signals._held.append(int(signal.SIGTERM))  # as the handler does inside signals.deferred()

    def save(model, opt, sched, state, gen):  # what a checkpoint keeps of the run
        saved.append({"model": copy.deepcopy(model.state_dict()), "optimizer": copy.deepcopy(opt.state_dict()),
                      "rng": gen.get_state(), "state": copy.deepcopy(state)})

    g = torch.Generator().manual_seed(3)
    with pytest.raises(signals.Interrupted) as stop:
        train_cbf(s, fresh(), x_safe, steps=20, batch=32, generator=g, log=stop_at_7, log_every=1,
                  ctx=run_context(50, save, lambda where: f"kept it {where}"))
    assert stop.value.exit_code == 128 + signal.SIGTERM and "step 7 of 20" in stop.value.kept
    assert [st["state"].step for st in saved] == [7]

    def resume(part: dict):
        other = fresh()  # another network and generator: the checkpoint alone must carry the run on
        other.load_state_dict(part["model"])
        opt = make_optimizer(other)
        opt.load_state_dict(part["optimizer"])
        gen = torch.Generator()
        gen.set_state(part["rng"])
        return train_cbf(s, other, x_safe, steps=20, batch=32, generator=gen, opt=opt,
                         state=TrainState(**vars(part["state"])))

    resumed = resume(saved[0])
    for a, b in zip(whole.parameters(), resumed.parameters(), strict=True):
        assert torch.equal(a, b)
    part = dict(saved[0])
    part["optimizer"] = torch.optim.Adam(fresh().parameters()).state_dict()  # moments lost: a different run
    lost = resume(part)
    assert not all(torch.equal(a, b) for a, b in zip(whole.parameters(), lost.parameters(), strict=True))
