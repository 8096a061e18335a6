"""The value network: exact boundary condition, input normalisation, gradients against finite differences."""

import pytest
import torch
from conftest import ROOT
from toy_systems import Pendulum

from reachcli.method.model import ModelConfig, ValueNetwork
from reachcli.method.valuefn import NetworkValueFunction
from systems import Drone2D


def net(system, width=32, layers=2):
    torch.manual_seed(0)
    return ValueNetwork(system, ModelConfig(width=width, hidden_layers=layers, output_scale=2.0)).double()


def test_boundary_condition_is_exact():
    s = Drone2D()
    m = net(s)
    x = s.sample_states(100, torch.Generator().manual_seed(0), dtype=torch.float64)
    t = torch.full((100,), s.horizon, dtype=torch.float64)
    torch.testing.assert_close(m(t, x), s.boundary(x), atol=0, rtol=0)
    assert float((m(t * 0, x) - s.boundary(x)).detach().abs().max()) > 1e-4  # and it learns something elsewhere


def test_features_normalise_and_encode_angles():
    s = Drone2D()
    m = net(s)
    x = s.state_bounds.T.double()  # the box's two corners
    f = m.features(torch.tensor([0.0, 1.2], dtype=torch.float64), x)
    torch.testing.assert_close(f, torch.tensor([[1.2, -1, -1, -1], [0.0, 1, 1, 1]], dtype=torch.float64))
    p = net(Pendulum())
    fp = p.features(torch.zeros(1, dtype=torch.float64), torch.tensor([[0.5, 2.0]], dtype=torch.float64))
    torch.testing.assert_close(fp[0, 1:], torch.tensor([0.5, 0.479425538604203, 0.8775825618903728],
                                                       dtype=torch.float64))


def test_siren_initialisation_bounds():
    m = ValueNetwork(Drone2D(), ModelConfig(width=64, hidden_layers=3))
    first, second = m.net[0].linear.weight.detach(), m.net[1].linear.weight.detach()
    assert float(first.abs().max()) <= 1 / 4 and float(first.abs().max()) > 0.2  # U(-1/fan_in, 1/fan_in), fan_in 4
    bound = (6 / 64) ** 0.5 / 30
    assert float(second.abs().max()) <= bound and float(second.abs().max()) > 0.9 * bound
    assert len(m.net) == 5  # first layer, 3 hidden sine layers, the linear output


def test_gradients_match_finite_differences():
    s = Drone2D()
    m = net(s)
    g = torch.Generator().manual_seed(1)
    x = s.sample_states(20, g, dtype=torch.float64)
    x[:, 0] = x[:, 0].clamp(-0.4, 1.4)  # stay off l's kink at z = 1.5
    t = torch.rand(20, generator=g, dtype=torch.float64) * s.horizon
    v, dvdt, dvdx = m.value_and_grads(t, x, create_graph=False)
    h = 1e-6
    torch.testing.assert_close(dvdt, (m(t + h, x) - m(t - h, x)) / (2 * h), atol=1e-5, rtol=1e-5)
    for i in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[i] = h
        torch.testing.assert_close(dvdx[:, i], (m(t, x + e) - m(t, x - e)) / (2 * h), atol=1e-5, rtol=1e-5)


def test_network_value_function_interface():
    s = Drone2D()
    m = ValueNetwork(s, ModelConfig(width=16, hidden_layers=1))
    vf = NetworkValueFunction(m, chunk=7)
    x = s.sample_states(30, torch.Generator().manual_seed(2))
    t = torch.rand(30)
    assert vf.value(t, x).shape == (30,)
    assert vf.gradient(t, x).shape == (30, 3)
    u = vf.safe_control(t, x)
    assert u.shape == (30, 1) and bool((u.abs() == 1).all())
    torch.testing.assert_close(vf.value(t, x), m(t, x).detach())


def test_written_out_gradients_equal_autograd():
    for s in (Drone2D(), Pendulum()):
        m = net(s, width=24, layers=3)
        g = torch.Generator().manual_seed(3)
        x = s.sample_states(50, g, dtype=torch.float64)
        t = torch.rand(50, generator=g, dtype=torch.float64)
        fast = m.value_and_grads(t, x)
        slow = m.value_and_grads_autograd(t, x)
        for a, b in zip(fast, slow, strict=True):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9)
        # and their parameter gradients through a PDE-like loss agree too
        p = list(m.parameters())
        ga = torch.autograd.grad((fast[1] ** 2).sum() + (fast[2] ** 2).sum(), p)
        gb = torch.autograd.grad((slow[1] ** 2).sum() + (slow[2] ** 2).sum(), p)
        for a, b in zip(ga, gb, strict=True):
            torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-7)


def test_dropped_inputs_leave_only_the_failure_functions_gradient():
    from systems import get_system

    s = get_system("quadrotor")
    torch.manual_seed(0)
    m = ValueNetwork(s, ModelConfig(width=24, hidden_layers=2, output_scale=2.0, drop_inputs=["pz", "vz"])).double()
    assert m.features(torch.zeros(1), s.sample_states(1)).shape[-1] == 1 + 13 - 2
    g = torch.Generator().manual_seed(5)
    x = s.sample_states(40, g, dtype=torch.float64)
    t = torch.rand(40, generator=g, dtype=torch.float64)
    v, _, dvdx = m.value_and_grads(t, x)
    moved = x.clone()
    moved[:, 2] += 1.3
    moved[:, 9] -= 2.0
    torch.testing.assert_close(m(t, moved), v)  # l ignores pz, vz too: V does
    dvdx = dvdx.detach()
    assert float(dvdx[:, [2, 9]].abs().max()) == 0.0 and float(dvdx[:, [0, 1, 10]].abs().min()) > 0.0
    for a, b in zip(m.value_and_grads(t, x), m.value_and_grads_autograd(t, x), strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9)
    with pytest.raises(ValueError, match=r"model.drop_inputs: \['zz'\] are not states of quadrotor"):
        ValueNetwork(s, ModelConfig(drop_inputs=["zz"]))


# ---- the fast paths (training's written-out backward, inference without autograd) against the reference ----
def _quadrotor_net(width=48, dtype=torch.float32):
    from systems import get_system

    s = get_system("quadrotor")
    torch.manual_seed(4)
    cfg = ModelConfig(width=width, hidden_layers=3, omega=5.0, output_scale=10.0, drop_inputs=["pz", "vz"])
    return s, ValueNetwork(s, cfg).to(dtype)


def test_written_out_backward_passes_gradcheck():
    from reachcli.method.model import _omega, _sine_params, _SineInputGrad, sine_mlp

    for layers in (0, 2):
        torch.manual_seed(layers)
        mlp = sine_mlp(5, ModelConfig(width=7, hidden_layers=layers, omega=3.0)).double()
        f = torch.randn(6, 5, dtype=torch.float64, requires_grad=True)
        omega = _omega(mlp)
        assert torch.autograd.gradcheck(lambda f, *p, w=omega: _SineInputGrad.apply(f, w, *p),
                                        (f, *_sine_params(mlp)))


def test_inference_paths_equal_the_reference():
    """value_and_grads(create_graph=False), input_gradient and the no-grad forward run without autograd, in
    fewer passes (fused omega and bias, cosines in place, the output weight folded in): autograd's numbers."""
    for s, m in ((Drone2D(), net(Drone2D(), width=24, layers=3)), _quadrotor_net(dtype=torch.float64)):
        g = torch.Generator().manual_seed(7)
        x = s.sample_states(64, g, dtype=torch.float64)
        t = torch.rand(64, generator=g, dtype=torch.float64) * s.horizon
        ref = m.value_and_grads_autograd(t, x, create_graph=False)
        fast = m.value_and_grads(t, x, create_graph=False)
        for a, b in zip(fast, ref, strict=True):
            assert not a.requires_grad
            torch.testing.assert_close(a, b.detach(), atol=1e-10, rtol=1e-9)
        torch.testing.assert_close(m.input_gradient(t, x), ref[2].detach(), atol=1e-10, rtol=1e-9)
        with torch.no_grad():
            nograd = m(t, x)
        torch.testing.assert_close(nograd, m(t, x).detach(), atol=1e-12, rtol=1e-12)


def test_network_safe_control_and_rollout_costs_equal_the_reference_path():
    """The network value function's chunked, autograd-free policy gives the reference's (autograd's gradient
    through the base class's Eq. 6) controls and short-rollout costs, float32 as verification runs it."""
    from reachcli.method.rollout import policy_rollout, rollout_costs
    from reachcli.method.valuefn import ValueFunction

    class Reference(ValueFunction):
        def __init__(self, model):
            self.model, self.system, self.device = model, model.system, model.x_mid.device

        def gradient(self, t, x):
            return self.model.value_and_grads_autograd(t.float(), x.float(), create_graph=False)[2].detach()

    s, m = _quadrotor_net()
    fast, ref = NetworkValueFunction(m, chunk=50), Reference(m)
    assert NetworkValueFunction(m).chunk == 2**19 // 48
    g = torch.Generator().manual_seed(8)
    x = s.sample_states(300, g, verify=True)
    t = torch.rand(300, generator=g)
    torch.testing.assert_close(fast.gradient(t, x), ref.gradient(t, x), atol=1e-4, rtol=1e-4)
    v, dv = fast.value_and_gradient(t, x)
    torch.testing.assert_close(v, m(t, x).detach(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(dv, ref.gradient(t, x), atol=1e-4, rtol=1e-4)
    gains = s.control_gains(x, ref.gradient(t, x))
    clear = gains.abs() > 1e-3  # off the switching surface, where a rounding cannot flip the bang-bang control
    assert bool(clear.float().mean() > 0.95)
    torch.testing.assert_close(fast.safe_control(t, x)[clear], ref.safe_control(t, x)[clear], atol=0, rtol=0)
    for method in ("euler", "rk4"):
        a, _ = policy_rollout(s, fast, x, 0.9, 0.02, method)
        b, _ = policy_rollout(s, ref, x, 0.9, 0.02, method)
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(rollout_costs(s, fast, x, 0.25, chunk=128, method="rk4"),
                               rollout_costs(s, ref, x, 0.25, chunk=300, method="rk4"), atol=1e-4, rtol=1e-4)


@pytest.mark.slow
def test_compiled_policy_step_equals_the_eager_one(monkeypatch):
    """Big rollouts compile the network's policy step (chunk by chunk, the last one padded): at the settings
    users run (the quadrotor's cpu network, the default chunk, verify's dt and integrator) the eager step's states
    within float rounding; small ones stay eager; REACH_NO_COMPILE=1 turns it off."""
    from reachcli.config import load_config
    from reachcli.method import valuefn
    from reachcli.method.rollout import policy_rollout, policy_step

    cfg = load_config(ROOT / "pipelines" / "quadrotor.yaml", "cpu")
    dt, method = cfg.verify.dt, cfg.verify.integrator
    s, m = _quadrotor_net(width=cfg.model.width)
    vf = NetworkValueFunction(m)  # the default chunk, as verify builds it
    assert vf.policy_stepper(dt, method, valuefn.COMPILE_WORK - 1) is None
    monkeypatch.setenv("REACH_NO_COMPILE", "1")
    assert vf.policy_stepper(dt, method, valuefn.COMPILE_WORK) is None
    monkeypatch.delenv("REACH_NO_COMPILE")
    fast = vf.policy_stepper(dt, method, valuefn.COMPILE_WORK)
    x = s.sample_states(vf.chunk + 300, torch.Generator().manual_seed(9), verify=True)  # a full chunk and a padded one
    for t in (0.0, 0.5):
        torch.testing.assert_close(fast(t, x), policy_step(s, vf, t, x, dt, method), atol=1e-5, rtol=1e-5)
    assert not fast.failed and vf.policy_stepper(dt, method, valuefn.COMPILE_WORK) is fast  # compiled once
    monkeypatch.setattr(valuefn, "COMPILE_WORK", 0)
    a, _ = policy_rollout(s, vf, x[:300], 0.3, dt, method)
    monkeypatch.setenv("REACH_NO_COMPILE", "1")
    b, _ = policy_rollout(s, vf, x[:300], 0.3, dt, method)
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
