"""The reference's reach-avoid quadrotor (systems/quadrotor_ra.py): its target l and obstacle g at hand-computed
states, finite gradients where the distances are not smooth, and MPC labels that are reach-avoid path costs."""

from __future__ import annotations

import math

import numpy as np
import torch
from toy_systems import replay_controls

from reachcli.config import MPCConfig
from reachcli.method.labels import mpc
from systems import Quadrotor, get_system
from systems.quadrotor_ra import cylinders

ARM, R = 0.17, 0.5


def _level(*xy: tuple[float, float], roll: float = 0.0) -> torch.Tensor:
    """States at rest at the positions ``xy``, the disc rolled by ``roll`` about the x axis: n = (0, -sin, cos)."""
    x = torch.zeros(len(xy), 13, dtype=torch.float64)
    x[:, :2] = torch.tensor(xy, dtype=torch.float64)
    x[:, 3], x[:, 4] = math.cos(roll / 2), math.sin(roll / 2)
    return x


def test_target_and_obstacle_at_hand_computed_states():
    """l = ||(px, py)|| - 0.3; g = 0.3 min over the cylinders at (0, +-0.75) of max(rho - w, 0) - 0.5, with
    w = arm for a level disc and arm |cos(roll)| when it rolls towards both axes (spec 5.2); V(., T) = max(l, -g)."""
    s = get_system("quadrotor_ra")
    assert s.mode == "reach_avoid" and s.params() == Quadrotor().params()
    x = _level((0.0, 0.0), (0.2, 0.0), (1.0, 0.0), (0.0, 0.75 - ARM - R), (0.0, 0.1), (0.0, 1.5), (0.0, -1.5),
               (0.0, -0.75), (2.0, 0.75))
    lx, gx = s.boundary(x), s.obstacle(x)
    want_l = [-0.3, -0.1, 0.7, 0.08 - 0.3, -0.2, 1.2, 1.2, 0.45, math.hypot(2.0, 0.75) - 0.3]
    want_g = [0.3 * (0.75 - ARM - R),  # the centre of the target, between the cylinders
              0.3 * (math.hypot(0.2, 0.75) - ARM - R),
              0.3 * (math.hypot(1.0, 0.75) - ARM - R),
              0.0,  # the rotor disc touches the upper cylinder
              0.3 * (0.65 - ARM - R),  # and crosses it: inside the target and inside the obstacle
              0.3 * (0.75 - ARM - R),  # the nearer cylinder (y = +0.75), not the one 2.25 away
              0.3 * (0.75 - ARM - R),  # the nearer cylinder (y = -0.75)
              -0.3 * R,  # on an axis
              0.3 * (2.0 - ARM - R)]  # beside the upper cylinder
    torch.testing.assert_close(lx, torch.tensor(want_l, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(gx, torch.tensor(want_g, dtype=torch.float64), atol=1e-12, rtol=0)
    v_end = s.terminal_value(x)
    assert bool(v_end[0] < 0) and bool(v_end[1] < 0)  # in the target, clear of both cylinders
    assert bool(v_end[4] > 0)  # in the target but inside the obstacle
    # a disc rolled by 60 degrees shrinks its horizontal extent towards both axes to arm cos(60) = 0.085: at
    # (0, -0.15) the level disc is inside the lower cylinder, the rolled one clear of it
    tilted = _level((0.0, -0.15), (0.0, -0.15), roll=math.pi / 3)
    tilted[0, 3:7] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(s.obstacle(tilted), torch.tensor([0.3 * (0.6 - ARM - R), 0.3 * (0.6 - ARM / 2 - R)],
                                                                dtype=torch.float64), atol=1e-12, rtol=0)
    assert cylinders(s, "px", "py") == [(0.0, 0.75, R), (0.0, -0.75, R)]  # what its case's plots draw
    assert cylinders(s, "py", "px") == [(0.75, 0.0, R), (-0.75, 0.0, R)] and cylinders(s, "px", "pz") == []


def test_gradients_are_finite_at_the_target_centre_and_on_the_axes():
    """The network's grad V includes grad l and grad g by autograd: no NaN where a distance is 0 (the target's
    centre, a cylinder's axis; the reference's formulas are 0 / 0 there), for both disc distances."""
    for failure in ("reference", "exact"):
        s = get_system("quadrotor_ra", {"failure": failure})
        x = _level((0.0, 0.0), (0.0, 0.75), (0.0, -0.75)).requires_grad_(True)
        (grad,) = torch.autograd.grad((s.boundary(x) + s.obstacle(x)).sum(), x)
        assert bool(torch.isfinite(grad).all()), failure


def test_mpc_labels_are_reach_avoid_path_costs_of_their_controls():
    """The quadrotor's fused MPC rollout (which scores the avoid min l) does not pick the samples; each label is
    the path cost min_k max(l_k, max_{j <= k} -g_j) of its stored controls replayed, so -g(x_0) <= label <=
    max(l, -g)(x_0)."""
    s = get_system("quadrotor_ra")
    assert mpc._fused_rollout(s, MPCConfig(), None) is None
    cfg = MPCConfig(num_states=24, batch_size=12, samples=16, iterations=3, horizon_sampling="per_state")
    res = mpc.generate(s, cfg, seed=0)
    x0 = torch.from_numpy(res["x"]).double()
    path, _ = replay_controls(s, x0, torch.from_numpy(res["traj_u"]), cfg.dt, "euler")
    cost = [float(s.path_cost(p[~torch.isnan(p).any(-1)])) for p in path]
    np.testing.assert_allclose(res["v"], cost, atol=1e-5, rtol=0)
    v = torch.from_numpy(res["v"]).double()
    assert bool((v >= -s.obstacle(x0) - 1e-6).all()) and bool((v <= s.terminal_value(x0) + 1e-6).all())
