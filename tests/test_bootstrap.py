"""Bootstrap (Remark 2): labels along hand-made trajectories; on real MPC output, costs of the remaining controls
that never exceed the exact drone2d value."""

import math

import numpy as np
import torch
from toy_systems import drone2d_exact, replay_controls

from reachcli.config import MPCConfig
from reachcli.method.labels import mpc
from reachcli.method.labels.bootstrap import bootstrap_labels
from systems import Drone2D

NAN = math.nan
# RK4 is exact for the drone's piecewise-constant controls: a label is l sampled every dt along a true path, and
# between samples z passes its extreme by at most (K + g) dt^2 / 8 (dt = 0.02), plus float32
SAMPLING = 21.8 * 0.02**2 / 8 + 1e-4


def traj(zs, h=6):
    z = list(zs) + [NAN] * (h - len(zs))
    return [[zi, 0.0 if not math.isnan(zi) else NAN, 6.0 if not math.isnan(zi) else NAN] for zi in z]


def test_hand_computed_trajectories():
    s = Drone2D()
    tx = np.array([
        traj([1.0, 0.8, 0.5, 0.3, 0.6, 0.9]),  # l = z: minimum 0.3 at step 3
        traj([0.2, 0.5, 1.0, 1.2]),  # minimum at step 0: nothing to add
        traj([2.0, 2.6, 3.1, 2.9]),  # ceiling: l = 1.0, 0.4, -0.1, 0.1; minimum at step 2
    ], dtype=np.float32)
    t0 = np.array([0.0, 0.5, 1.0], dtype=np.float32)
    t, x, v = bootstrap_labels(s, tx, t0, dt=0.1)
    np.testing.assert_allclose(t, [0.0, 0.1, 0.2, 1.0, 1.1], atol=1e-6)
    np.testing.assert_allclose(x[:, 0], [1.0, 0.8, 0.5, 2.0, 2.6], atol=1e-6)
    np.testing.assert_allclose(v, [0.3, 0.3, 0.3, -0.1, -0.1], atol=1e-6)
    # the paper's text keeps initial states whose minimum is at step 0 too
    t, x, v = bootstrap_labels(s, tx, t0, dt=0.1, keep_initial=True)
    assert len(t) == 6 and np.isclose(v[3], 0.2) and np.isclose(t[3], 0.5)


def test_states_outside_the_box_are_dropped():
    s = Drone2D()
    tx = np.array([traj([1.0, 0.5, -0.4, -0.6, -0.9])], dtype=np.float32)  # z below -0.5 - 0.01 leaves the box
    t, x, v = bootstrap_labels(s, tx, np.zeros(1, np.float32), dt=0.1)
    np.testing.assert_allclose(x[:, 0], [1.0, 0.5, -0.4], atol=1e-6)
    np.testing.assert_allclose(v, -0.9, atol=1e-6)


def test_on_real_mpc_output():
    """Every bootstrapped label is the cost of the rest of its trajectory's stored controls, re-integrated from its
    own state to T; so (with RK4) it never exceeds the exact drone2d value there. Each trajectory's first label is
    its MPC label."""
    s = Drone2D()
    cfg = MPCConfig(num_states=40, batch_size=20, samples=16, iterations=3, integrator="rk4")
    res = mpc.generate(s, cfg, seed=0)
    t, x, v = bootstrap_labels(s, res["traj_x"], res["traj_t0"], dt=cfg.dt)
    assert len(t) > 5 * 40
    lx = s.boundary(torch.from_numpy(x)).numpy()
    assert np.all(v <= lx + 1e-6)  # a label never exceeds l at its own state
    assert np.all((t >= res["t"].min() - 1e-6) & (t < s.horizon))
    # the trajectory and step of each label: its state is a stored one, its time that step's
    tx, tu, t0 = res["traj_x"], res["traj_u"], res["traj_t0"]
    stored = np.argwhere(np.isfinite(tx).all(-1))
    where = {tx[r, c].tobytes(): (r, c) for r, c in stored}
    assert len(where) == len(stored)  # no state is stored twice
    rows, cols = np.array([where[xi.tobytes()] for xi in x]).T
    np.testing.assert_allclose(t, t0[rows] + cols * cfg.dt, atol=1e-5)
    k = (~np.isnan(tu).any(-1)).sum(1)
    assert np.all(cols < k[rows])  # never the final state
    tails = np.full((len(t), tu.shape[1], tu.shape[2]), np.nan, np.float32)
    for i, (r, c) in enumerate(zip(rows, cols, strict=True)):
        tails[i, : k[r] - c] = tu[r, c : k[r]]
    _, cost = replay_controls(s, torch.from_numpy(x), torch.from_numpy(tails), cfg.dt, cfg.integrator)
    np.testing.assert_allclose(v, cost.numpy(), atol=1e-5, rtol=0)
    xd = torch.from_numpy(x).double()
    v_true = drone2d_exact(xd[:, 0], xd[:, 1], xd[:, 2], s.horizon - torch.from_numpy(t).double()).numpy()
    known = np.isfinite(v_true)
    assert known.sum() > 100
    assert np.max(v[known] - v_true[known]) <= SAMPLING
    # each trajectory's first label is its MPC label
    first = {(round(float(a), 5), tuple(np.round(b, 5))): c for a, b, c in zip(t, x, v, strict=True)}
    hits = [first.get((round(float(a), 5), tuple(np.round(b, 5)))) for a, b in zip(res["t"], res["x"], strict=True)]
    pairs = [(h, w) for h, w in zip(hits, res["v"], strict=True) if h is not None]
    assert len(pairs) > 10
    np.testing.assert_allclose([p[0] for p in pairs], [p[1] for p in pairs], atol=1e-6)
