"""What a slice plot shows: the problem's sets from the system's own l and g (checked against closed-form discs on
the slice grid), the mode's words in the legend and title, a case's obstacle circle drawn once, and the Air3D case's
two psi slices (DeepReach's x-y slices) at one scale."""

import math

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from matplotlib.contour import ContourSet
from matplotlib.patches import Circle

from reachcli.run import plots
from systems import get_system, import_here
from systems.air3d import capture_disc

obstacle_disc = import_here("examples.dubins_reach_avoid").obstacle_disc  # a user's file: found from the checkout

DUBINS_RA = "examples.dubins_reach_avoid:DubinsReachAvoid"


class Shifted:
    """A stand-in value function: V(x, t) = V(x, T) shifted 0.1 into the good set (so V = 0 lies beside l = 0)."""

    def __init__(self, system):
        self.system = system

    def value(self, t, x):
        return self.system.terminal_value(x.double()).to(x.dtype) - 0.1 * self.system.sign


def _grid(system, spec, n=41):
    i, j = system.state_names.index("x"), system.state_names.index("y")
    xs, ys, states = plots.slice_grid(system, i, j, spec, n)
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    return xs, ys, states, X.ravel(), Y.ravel()


def _figure(system, spec, x="x", y="y", n=41, **kw):
    """The slice's figure, its legend's labels, its title and its axes (closed by the caller via plt.close)."""
    fig = plots.slice_figure(system, Shifted(system), x, y, spec, n=n, **kw)
    return fig, [t.get_text() for t in fig.legends[0].get_texts()], fig.axes[0].get_title(), fig.axes[0]


@pytest.mark.parametrize("theta", [0.0, math.pi / 2])
def test_reach_avoid_masks_are_the_closed_form_target_and_obstacle_discs(theta):
    s = get_system(DUBINS_RA)
    xs, ys, states, x, y = _grid(s, {"theta": theta})
    assert torch.allclose(states[:, 2], torch.tensor(theta, dtype=states.dtype))  # the slice's own heading
    masks = plots.set_masks(s, states)
    assert set(masks) == {"target", "obstacle"}
    for name, (cx, cy, r) in {"target": (0.6, 0.0, 0.25), "obstacle": (0.0, 0.0, 0.2)}.items():
        dist = np.hypot(x - cx, y - cy)
        away = np.abs(dist - r) > 1e-5  # grid points on the circle itself: float32 decides them either way
        assert masks[name].shape == x.shape and masks[name].sum() > 30
        assert np.array_equal(masks[name][away], (dist < r)[away]), name


def test_an_avoid_problems_failure_mask_is_l_below_zero():
    s = get_system("air3d")
    xs, ys, states, x, y = _grid(s, {"psi": 1.5708})
    masks = plots.set_masks(s, states)
    assert set(masks) == {"failure"}
    away = np.abs(np.hypot(x, y) - 0.25) > 1e-5
    assert np.array_equal(masks["failure"][away], (np.hypot(x, y) < 0.25)[away])
    di = get_system("toy_systems:DoubleIntegrator")
    st = plots.slice_grid(di, 0, 1, {}, 21)[2]
    assert np.array_equal(plots.set_masks(di, st)["failure"], (st[:, 0] < 0).numpy())


def test_the_filled_target_and_obstacle_are_drawn_on_their_discs():
    """The drawn regions (the filled contours' vertices) lie on the closed-form circles, within a grid spacing;
    the case's obstacle circle is that same set, so it is not drawn a second time."""
    s = get_system(DUBINS_RA)
    fig, labels, title, ax = _figure(s, {"theta": 0.0}, obstacles=obstacle_disc(s, "x", "y"))
    try:
        filled = [c for c in ax.collections if isinstance(c, ContourSet) and c.filled]
        assert len(filled) == 2
        h = 2.0 / 40
        for cs, (cx, cy, r) in zip(filled, [(0.6, 0.0, 0.25), (0.0, 0.0, 0.2)], strict=True):
            v = np.concatenate([p.vertices for p in cs.get_paths()])
            assert np.abs(np.hypot(v[:, 0] - cx, v[:, 1] - cy) - r).max() < h
        assert not [p for p in ax.patches if isinstance(p, Circle)]
        assert labels.count("obstacle (g < 0)") == 1 and "obstacle" not in labels
    finally:
        plt.close(fig)


def test_the_legend_and_title_say_what_the_set_is_in_each_mode():
    cases = {"avoid": get_system("toy_systems:DoubleIntegrator"),
             "reach": get_system("toy_systems:DoubleIntegrator", {"mode": "reach"}),
             "reach_avoid": get_system(DUBINS_RA)}
    for mode, s in cases.items():
        axes = {"x": "x", "y": "y"} if mode == "reach_avoid" else {"x": "x1", "y": "x2"}  # the double integrator's
        spec = {"theta": 0.0} if mode == "reach_avoid" else {}
        fig, labels, title, _ = _figure(s, spec, **axes, n=21, delta=0.05 * s.sign, truth=Shifted(s))
        plt.close(fig)
        if mode == "avoid":
            assert labels[:3] == ["learned BRT boundary (V = 0)", "verified safe set (V = delta = 0.05)",
                                  "ground-truth BRT boundary"]
            assert "failure set (l < 0)" in labels and "safe set V > 0" in title and "target (l < 0)" not in labels
        elif mode == "reach":
            assert labels[:3] == ["learned BRT boundary of the target (V = 0)",
                                  "verified reachable set (V = delta = -0.05)",
                                  "ground-truth BRT boundary of the target"]
            assert "target (l < 0)" in labels and "BRT of the target V < 0" in title
            assert not any("failure" in t or "obstacle" in t for t in labels)
        else:
            assert labels[:3] == ["learned reach-avoid set boundary (V = 0)",
                                  "verified reach-avoid set (V = delta = -0.05)",
                                  "ground-truth reach-avoid set boundary"]
            assert {"target (l < 0)", "obstacle (g < 0)"} <= set(labels) and "reach-avoid: V < 0" in title
        assert "game" not in title


def test_a_game_says_the_disturbance_opposes_the_control_and_draws_its_collision_disc_once():
    s = get_system("air3d")
    fig, labels, title, ax = _figure(s, {"psi": 0.0}, obstacles=capture_disc(s, "x", "y"))
    try:
        assert "game: d opposes u" in title and "avoid: safe set V > 0" in title
        assert "collision set (l < 0)" in labels and "obstacle" not in labels
        assert not [p for p in ax.patches if isinstance(p, Circle)]  # the disc is l < 0 itself, filled once
        assert ax.get_aspect() == 1.0 and ax.get_xlim() == (-1.0, 1.0) and ax.get_ylim() == (-1.0, 1.0)
    finally:
        plt.close(fig)


def test_a_system_circle_that_is_not_one_of_the_sets_is_drawn_too():
    """A case's circle that differs from l < 0 (the quadrotor's cylinder inside its rotor-disc collision set) is
    drawn as well, labelled "obstacle"."""
    fig, labels, title, ax = _figure(get_system("air3d"), {"psi": 0.0}, obstacles=[(0.0, 0.0, 0.1)])
    try:
        assert [p.get_radius() for p in ax.patches if isinstance(p, Circle)] == [0.1]
        assert "obstacle" in labels and "collision set (l < 0)" in labels
    finally:
        plt.close(fig)


def test_the_air3d_case_plots_the_psi_0_and_pi_2_slices_like_deepreach(tmp_path, monkeypatch):
    """`case: plot: {x: x, y: y, slices: [all]}` of pipelines/air3d.yaml gives the verify slices psi = 0 and
    psi = pi/2 over x, y in [-1, 1] at one scale, each with the collision disc (a grid value function stands in
    for the trained model)."""
    from conftest import ROOT

    from reachcli.config import load_config
    from reachcli.run.artifacts import system_attrs, write_groundtruth
    from reachcli.run.case import read_case
    from reachcli.run.graph import plot_fix
    from reachcli.run.stages import evaluate

    path = ROOT / "pipelines" / "air3d.yaml"
    case, cfg = read_case(path), load_config(path, "smoke")
    s = get_system("air3d")
    axes = [np.linspace(-1, 1, 21), np.linspace(-1, 1, 21), np.linspace(-math.pi, math.pi, 9)]
    r = np.hypot(*np.meshgrid(axes[0], axes[1], indexing="ij"))[..., None].repeat(9, -1)
    ck = write_groundtruth(tmp_path / "v.h5", axes, np.array([0.0, 1.0]), np.stack([r - 0.4, r - 0.25]),
                           {"system": "air3d", **system_attrs(s)})
    seen = []

    def record(fig, out):  # what each slice's figure shows, without writing it (PNGs are tested elsewhere)
        ax = fig.axes[0]
        seen.append((out.name, ax.get_title(), ax.get_aspect(), ax.get_xlim(), ax.get_ylim(),
                     [t.get_text() for t in fig.legends[0].get_texts()]))
        plt.close(fig)
        return out

    monkeypatch.setattr(plots, "_save", record)
    monkeypatch.setattr(plots, "plot_training", lambda logs, out: out)
    p = case.plot
    written = evaluate.plot(cfg, ck, tmp_path / "plots", p.x, p.y, plot_fix(case), p.slices, case=case)
    assert [w.name for w in written[:2]] == ["slice_x_y_psi-0.png", "slice_x_y_psi-pi_2.png"]
    assert [w[0] for w in seen] == ["slice_x_y_psi-0.png", "slice_x_y_psi-pi_2.png"]
    for (_, title, aspect, xlim, ylim, labels), psi in zip(seen, ["psi = 0", "psi = 1.5708"], strict=True):
        assert psi in title and "game: d opposes u" in title
        assert aspect == 1.0 and xlim == ylim == (-1.0, 1.0)
        assert "collision set (l < 0)" in labels and "learned BRT boundary (V = 0)" in labels
