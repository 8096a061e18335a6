"""Pure pursuit (Coulter 1992) around a closed centreline: a racing nominal controller for car-like states.

It is the controller a safety filter corrects (:mod:`reachcli.method.safety_filter`): it races, and at an
aggressive target speed it crashes. States are batched ``[B, n]`` in a layout with x, y, the steering
angle delta, the speed v and the yaw psi (``indices``, by default the first five states in that order).
"""

from __future__ import annotations

import math

import numpy as np
import torch


class PurePursuit:
    """``(t, x) -> u = [steering rate, acceleration]`` ``[B, 2]``, unclamped (the filter clamps to the box).

    The nearest centreline point (by projection onto its segment) gives the arc position s; the goal is the
    centreline point at arc length ``Ld = lookahead + lookahead_time |v|`` ahead, at angle alpha in the car's
    frame and distance d; then ``delta* = atan(2 L sin(alpha) / d)`` (clipped to ``max_steer`` if given),
    ``steering rate = steer_gain (delta* - delta)`` and ``acceleration = speed_gain (v_target - v)``.
    ``v_target`` is ``speed`` (an aggressive constant), or with ``lateral_accel`` the curvature profile
    ``min(speed, sqrt(lateral_accel / |kappa|))``, taken at its lowest over the next ``preview`` metres
    (default 2 Ld) so that the car brakes before a bend. The centreline is driven in its order, as a lap.
    """

    def __init__(self, centreline, wheelbase: float, lookahead: float, speed: float, *,
                 lateral_accel: float | None = None, lookahead_time: float = 0.0, preview: float | None = None,
                 steer_gain: float = 5.0, speed_gain: float = 2.0, max_steer: float | None = None,
                 indices: tuple[int, int, int, int, int] = (0, 1, 2, 3, 4)) -> None:
        pts = torch.as_tensor(np.asarray(centreline, dtype=np.float64))
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3 or not bool(torch.isfinite(pts).all()):
            raise ValueError(f"pure pursuit needs a finite centreline [K >= 3, 2], got {tuple(pts.shape)}")
        if not (wheelbase > 0 and lookahead > 0 and speed >= 0 and lookahead_time >= 0):
            raise ValueError("pure pursuit needs wheelbase > 0, lookahead > 0, speed >= 0 and lookahead_time >= 0")
        if lateral_accel is not None and not lateral_accel > 0:
            raise ValueError(f"pure pursuit: lateral_accel must be > 0, got {lateral_accel}")
        seg = torch.roll(pts, -1, 0) - pts
        length = seg.norm(dim=-1)
        keep = length > 1e-9  # repeated points (a closing duplicate) carry no direction
        pts, seg, length = pts[keep], seg[keep], length[keep]
        self.points, self.seg, self.length = pts, seg, length
        self.s = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(length, 0)[:-1]])
        self.lap = float(length.sum())
        self.wheelbase, self.lookahead, self.lookahead_time = float(wheelbase), float(lookahead), float(lookahead_time)
        self.speed, self.lateral_accel = float(speed), lateral_accel
        self.preview = preview
        self.steer_gain, self.speed_gain = float(steer_gain), float(speed_gain)
        self.max_steer = max_steer
        self.indices = tuple(indices)
        self.v_point = torch.full((pts.shape[0],), self.speed, dtype=torch.float64)
        if lateral_accel is not None:
            kappa = self.curvature(pts)
            self.v_point = torch.minimum(self.v_point, torch.sqrt(lateral_accel / kappa.abs().clamp_min(1e-9)))

    @staticmethod
    def curvature(pts: torch.Tensor) -> torch.Tensor:
        """The signed Menger curvature of each point of a closed polyline (its circle through the neighbours)."""
        a, b = torch.roll(pts, 1, 0) - pts, torch.roll(pts, -1, 0) - pts
        cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        c = torch.roll(pts, -1, 0) - torch.roll(pts, 1, 0)
        return -2.0 * cross / (a.norm(dim=-1) * b.norm(dim=-1) * c.norm(dim=-1)).clamp_min(1e-12)

    def _index(self, s: torch.Tensor) -> torch.Tensor:
        return (torch.searchsorted(self.s, torch.remainder(s, self.lap), right=True) - 1).clamp(0, len(self.s) - 1)

    def point_at(self, s: torch.Tensor) -> torch.Tensor:
        """The centreline point at arc length s (mod the lap), ``[..., 2]``."""
        i = self._index(s)
        frac = ((torch.remainder(s, self.lap) - self.s[i]) / self.length[i]).clamp(0, 1)
        return self.points[i] + frac.unsqueeze(-1) * self.seg[i]

    def progress(self, xy: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
        """Arc position s ``[B]`` of the nearest centreline point to each ``xy [B, 2]``."""
        out = []
        for c in range(0, xy.shape[0], chunk):
            p = xy[c:c + chunk]
            i = torch.cdist(p, self.points).argmin(-1)
            along = ((p - self.points[i]) * self.seg[i]).sum(-1) / self.length[i]
            out.append(self.s[i] + along.clamp(0, None).minimum(self.length[i]))
        return torch.cat(out) if out else xy.new_zeros(0)

    def target_speed(self, s: torch.Tensor) -> torch.Tensor:
        """The speed profile's lowest value over [s, s + preview], ``[B]`` (8 samples)."""
        if self.lateral_accel is None:
            return torch.full_like(s, self.speed)
        ahead = self.preview if self.preview is not None else 2.0 * self.lookahead
        q = s.unsqueeze(-1) + torch.linspace(0.0, ahead, 8, dtype=s.dtype)
        return self.v_point[self._index(q)].min(-1).values

    def __call__(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        ix, iy, idelta, iv, ipsi = self.indices
        xd = x.detach().to(torch.float64).cpu()
        xy, delta, v, psi = xd[:, [ix, iy]], xd[:, idelta], xd[:, iv], xd[:, ipsi]
        s = self.progress(xy)
        goal = self.point_at(s + self.lookahead + self.lookahead_time * v.abs())
        d = goal - xy
        alpha = torch.remainder(torch.atan2(d[:, 1], d[:, 0]) - psi + math.pi, 2 * math.pi) - math.pi
        steer = torch.atan(2.0 * self.wheelbase * torch.sin(alpha) / d.norm(dim=-1).clamp_min(1e-6))
        if self.max_steer is not None:
            steer = steer.clamp(-self.max_steer, self.max_steer)
        u = torch.stack([self.steer_gain * (steer - delta), self.speed_gain * (self.target_speed(s) - v)], -1)
        return u.to(device=x.device, dtype=x.dtype)
