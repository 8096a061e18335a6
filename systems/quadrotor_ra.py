"""The reference's reach-avoid quadrotor: the 13-D quadrotor must reach a disc around the z axis between two
infinite vertical cylinders (spec 5.2, "a reach-avoid variant exists but is unused in the paper").

The spec: reach = ||(px, py)|| - 0.3; avoid = 0.3 min(distance to the cylinders at y = +-0.75); loss
"brat_hjivi". Read in the reference code (HJR ``dynamics.py``, class ``Quadrotor`` with ``set_mode
reach_avoid``), what the spec's words stand for:

* the target function is l(x) = ||(px, py)|| - 0.3 in metres (``reach_fn``, weight 1): negative inside the
  target, our ``boundary`` convention as it is;
* the avoid function is g(x) = 0.3 min_c d_c(x) (``avoid_fn``), where d_c is the quadrotor's own rotor-disc
  distance to a cylinder of radius ``collisionR`` (``dist_to_cylinder``: max(rho - w, 0) - R of spec 5.2, rho and
  w taken from (px - cx, py - cy)) with axes at c = (0, 0.75) and (0, -0.75). It is positive outside the
  cylinders: our ``obstacle`` convention (g negative inside the obstacle) as it is, no sign flip;
* the reference's terminal value is max(reach, -avoid), our :meth:`System.terminal_value`, and its trajectory
  cost min_k max(l_k, max_{j <= k} -g_j), our :meth:`System.path_cost`.

The cylinders' radius is the constructor's ``collisionR``, which the reference's run script passes only for
the avoid run (0.5); we keep the quadrotor's ``collision_radius`` = 0.5 [inferred]: it leaves a gap |py| < 0.25
between the cylinders at px = 0, the band the reference's ``sample_target_state`` of this class draws targets
from (px in [-1, 1], py in [-0.25, 0.25]). With it the target disc pokes into the cylinders: near px = 0 the
centre is inside one for |py| > 0.25 and the rotor disc touches one for |py| > 0.25 - w (0.08 m for a level disc);
those target states are in the obstacle, so outside the reach-avoid set. The three geometric constants are class
attributes, as the reference hard-codes them.

Everything else (dynamics, boxes, controls, the reference or exact disc distance of ``failure``, the nominal and
the MPC noise) is the quadrotor's: the same class with ``set_mode`` switched, as in the reference, whose box
(``state_range_``) does not depend on the mode. The MPC's fused rollout (the avoid ``min l``) does not apply.
"""

from __future__ import annotations

from typing import ClassVar

import torch

from systems.quadrotor import Quadrotor, _safe_sqrt, body_z


class QuadrotorReachAvoid(Quadrotor):
    """The quadrotor reaching ||(px, py)|| < 0.3 within T = 1 s without its rotor disc touching either of two
    infinite vertical cylinders (radius ``collision_radius``) with axes at (0, +-0.75); reach_avoid."""

    name = "quadrotor_ra"
    mode = "reach_avoid"
    description = "13-D quadrotor (rotor disc) reaching a disc between two infinite vertical cylinders"
    target_radius: ClassVar[float] = 0.3  # m, the reference's reach_fn
    cylinder_axes: ClassVar[tuple[tuple[float, float], ...]] = ((0.0, 0.75), (0.0, -0.75))  # (px, py) in m
    obstacle_weight: ClassVar[float] = 0.3  # the reference's avoid_fn_weight

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        """l(x) = ||(px, py)|| - 0.3: negative inside the target (a finite gradient on the axis)."""
        return _safe_sqrt(x[..., 0] ** 2 + x[..., 1] ** 2) - self.target_radius

    def obstacle(self, x: torch.Tensor) -> torch.Tensor:
        """g(x) = 0.3 min over the two cylinders of the rotor disc's distance to it: negative inside either."""
        n, p = body_z(x[..., 3:7]), x[..., :2]
        d = [self.cylinder_distance(p - p.new_tensor(c), n) for c in self.cylinder_axes]
        return self.obstacle_weight * torch.stack(d, -1).min(-1).values

    def mpc_fused_applies(self) -> bool:
        return False  # the fused rollout scores min l of the avoid problem, not the reach-avoid path cost


# ---- how pipelines/quadrotor_ra.yaml's case: section draws it --------------------------------------------------
def cylinders(system: QuadrotorReachAvoid, xdim: str, ydim: str) -> list[tuple[float, float, float]]:
    """case.plot.obstacles: the two cylinders on a px-py slice (either way round)."""
    if {xdim, ydim} != {"px", "py"}:
        return []
    return [(c if xdim == "px" else c[::-1]) + (system.collision_radius,) for c in system.cylinder_axes]
