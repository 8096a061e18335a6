"""Losses: the residual vanishes on exact solutions, lambda's rule, the false-positive weighting."""

import pytest
import torch
from toy_systems import DoubleIntegrator

from reachcli.method import losses


def analytic_di(t, x, big_t=1.0):
    """The double integrator's avoid value in torch (differentiable): brake until stopped or the horizon."""
    s = big_t - t
    stop = -x[:, 1]
    v_stop = x[:, 0] - x[:, 1] ** 2 / 2
    v_end = x[:, 0] + x[:, 1] * s + s**2 / 2
    return torch.where(x[:, 1] >= 0, x[:, 0], torch.where(stop <= s, v_stop, v_end))


def test_residual_vanishes_on_the_exact_solution():
    s = DoubleIntegrator("avoid")
    g = torch.Generator().manual_seed(0)
    x = s.sample_states(2000, g, dtype=torch.float64).requires_grad_(True)
    t = (torch.rand(2000, generator=g, dtype=torch.float64) * s.horizon).requires_grad_(True)
    v = analytic_di(t, x)
    dvdt, dvdx = torch.autograd.grad(v.sum(), (t, x))
    r = losses.pde_residual(s, x, v, dvdt, dvdx)
    assert float(r.detach().abs().max()) < 1e-9
    # and it does not vanish on a wrong one (V = l everywhere violates the PDE where x2 < 0)
    grad_l = torch.tensor([1.0, 0.0], dtype=torch.float64).expand(2000, 2)
    wrong = losses.pde_residual(s, x, s.boundary(x), torch.zeros_like(t), grad_l)
    assert float(wrong.detach().abs().mean()) > 0.1


def test_lambda_rule_on_hand_made_losses():
    theta = torch.tensor([1.0, 2.0], requires_grad=True)
    l_pde, l_data = 3 * theta[0], theta[1] * 2 - theta[0]  # gradients (3, 0) and (-1, 2)
    g_pde = float(losses.grad_mean_abs(l_pde, [theta]))
    g_data = float(losses.grad_mean_abs(l_data, [theta]))
    assert (g_pde, g_data) == (1.5, 1.5)
    assert losses.update_lambda(1.0, 3.0, 1.0) == pytest.approx(1.2)
    assert losses.update_lambda(1.0, 3.0, 1.0, importance=2.0) == pytest.approx(1.5)
    assert losses.update_lambda(1e5, 1e9, 1.0) == 1e5  # capped


def test_mean_losses_make_lambda_independent_of_batch_size():
    theta = torch.tensor([0.5, -1.0], requires_grad=True)
    x = torch.linspace(-1, 1, 10)
    y = torch.sin(3 * x)

    def grads(rep):
        v = theta[0] * x.repeat(rep) + theta[1]
        return float(losses.grad_mean_abs(losses.data_loss(v, y.repeat(rep)), [theta]))

    assert abs(grads(1) - grads(7)) < 1e-6


def test_finetune_loss_weights_exactly_the_false_positives():
    s = DoubleIntegrator("avoid")
    v = torch.tensor([0.5, 0.2, -0.3, 0.4, -0.1])
    y = torch.tensor([-0.1, 0.3, -0.2, 0.0, 0.2])  # FP only at index 0 (label < 0, network >= 0)
    fp = s.false_positive(v, y)
    assert fp.tolist() == [True, False, False, False, False]
    err = (v - y).abs()
    want = (err.sum() + 100 * err[0] * v[0].abs()) / 5
    torch.testing.assert_close(losses.finetune_loss(s, v, y, lambda_fp=100), want)
    reach = DoubleIntegrator("reach")  # reach: the label says unreachable (> 0), the network reachable (<= 0)
    assert reach.false_positive(v, y).tolist() == [False, False, False, False, True]
