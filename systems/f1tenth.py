"""The 7-D F1TENTH race car on a track (paper Sec. IV-D, spec 5.3): the single-track model, avoid the walls.

State (x, y, delta, v, psi, psidot, beta): position, steering angle, speed, yaw (wrapped), yaw rate, slip
angle; controls (steering rate, acceleration) with state-dependent caps. Kinematic single-track model below
|v| < 0.5, dynamic above (f1tenth_gym's parameters). Both are affine in the controls, so the Hamiltonian
and the optimal control come from :class:`ControlAffineSystem`. l(x) is the signed distance to the track's
walls (a ROS map, :mod:`systems.trackmap`); the x-y box is the corridor's extent plus a margin.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from systems.base import ControlAffineSystem
from systems.trackmap import Track

TRACKS = Path(__file__).resolve().parent / "tracks"


def track_path(name: str) -> Path:
    """A shipped track by name (``circuit``: systems/tracks/circuit.yaml) or a map YAML's path."""
    return TRACKS / f"{name}.yaml" if "/" not in name and not name.endswith((".yaml", ".yml")) else Path(name)


class F1Tenth(ControlAffineSystem):
    """Single-track car, kinematic below ``kinematic_below`` m/s and dynamic above; T = 1 s; avoid the walls."""

    name = "f1tenth"
    state_names = ("x", "y", "delta", "v", "psi", "psidot", "beta")
    control_names = ("steer_rate", "accel")
    mode = "avoid"
    angle_dims = (4,)
    state_dependent_controls = True
    description = "F1TENTH car (single-track model) on a race track, avoiding its walls"
    units = {"x": "m", "y": "m", "delta": "rad", "v": "m/s", "psi": "rad", "psidot": "rad/s", "beta": "rad"}

    def __init__(self, map: str = "circuit", start: tuple[float, float] | None = None, margin: float = 1.0,
                 horizon: float = 1.0, mu: float = 1.0489, c_sf: float = 4.718, c_sr: float = 5.4562,
                 lf: float = 0.15875, lr: float = 0.17145, h: float = 0.074, mass: float = 3.74,
                 inertia: float = 0.04712, gravity: float = 9.81, steer_max: float = 0.4189,
                 steer_rate_max: float = 3.2, a_max: float = 9.51, v_switch: float = 7.319,
                 kinematic_below: float = 0.5, v_range: tuple[float, float] = (0.1, 10.0), psidot_max: float = 6.0,
                 beta_max: float = 1.0, verify_v: tuple[float, float] = (0.1, 8.0), verify_psidot: float = 4.5,
                 verify_beta: float = 0.8, brake_band: float = 0.5, train_l_min: float = -1.0) -> None:
        positive = {"mu": mu, "c_sf": c_sf, "c_sr": c_sr, "lf": lf, "lr": lr, "mass": mass, "inertia": inertia,
                    "gravity": gravity, "steer_max": steer_max, "steer_rate_max": steer_rate_max, "a_max": a_max,
                    "v_switch": v_switch, "brake_band": brake_band, "margin": margin}
        bad = [k for k, v in positive.items() if not float(v) > 0]
        if bad or h < 0:
            raise ValueError(f"f1tenth: {', '.join(bad) or 'h'} must be > 0 (h >= 0)")
        if not 0 < v_range[0] < v_range[1] or not v_range[0] <= verify_v[0] < verify_v[1] <= v_range[1]:
            raise ValueError(f"f1tenth: need 0 < v_range[0] < v_range[1] and verify_v inside it (got {v_range}, "
                             f"{verify_v}): the dynamic model divides by v")
        self.map, self.margin, self.horizon = str(map), float(margin), float(horizon)
        self.mu, self.c_sf, self.c_sr, self.lf, self.lr, self.h = mu, c_sf, c_sr, lf, lr, h
        self.mass, self.inertia, self.gravity = mass, inertia, gravity
        self.steer_max, self.steer_rate_max, self.a_max, self.v_switch = steer_max, steer_rate_max, a_max, v_switch
        self.kinematic_below, self.brake_band, self.train_l_min = kinematic_below, brake_band, train_l_min
        self.v_range, self.verify_v = tuple(map_float(v_range)), tuple(map_float(verify_v))
        self.psidot_max, self.beta_max = float(psidot_max), float(beta_max)
        self.verify_psidot, self.verify_beta = float(verify_psidot), float(verify_beta)
        path = track_path(self.map)
        self.track = Track.from_map(path, start=start)
        self.start = tuple(map_float(start if start is not None else self.track.start))
        super().__init__()

    # ---- boxes ----------------------------------------------------------------------------------
    def _xy_box(self) -> list[tuple[float, float]]:
        x0, x1, y0, y1 = self.track.extent
        return [(x0 - self.margin, x1 + self.margin), (y0 - self.margin, y1 + self.margin)]

    @property
    def state_bounds(self) -> torch.Tensor:
        s = self.steer_max
        return torch.tensor([*self._xy_box(), (-s, s), self.v_range, (-math.pi, math.pi),
                             (-self.psidot_max, self.psidot_max), (-self.beta_max, self.beta_max)], dtype=torch.float64)

    @property
    def verify_bounds(self) -> torch.Tensor:
        s = self.steer_max
        return torch.tensor([*self._xy_box(), (-s, s), self.verify_v, (-math.pi, math.pi),
                             (-self.verify_psidot, self.verify_psidot), (-self.verify_beta, self.verify_beta)],
                            dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-self.steer_rate_max, self.steer_rate_max], [-self.a_max, self.a_max]],
                            dtype=torch.float64)

    def control_box(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The spec's caps: no steering further at the steering limit; above v_switch, a <= a_max v_switch / v.

        And a guard of ours: braking fades out over ``brake_band`` above the box's lowest speed, so full
        braking never takes v below it (the dynamic model divides by v and v^2). Euler at dt <= brake_band /
        a_max (0.05 s) cannot overshoot it either.
        """
        delta, v = x[..., 2], x[..., 3]
        s = self.steer_max - 0.01
        r = torch.full_like(delta, self.steer_rate_max)
        zero = torch.zeros_like(delta)
        steer_hi = torch.where(delta > s, zero, r)
        steer_lo = torch.where(delta < -s, zero, -r)
        vs = torch.clamp(v, min=self.v_switch)
        acc_hi = torch.where(v > self.v_switch, self.a_max * self.v_switch / vs, torch.full_like(v, self.a_max))
        acc_lo = -self.a_max * torch.clamp((v - self.v_range[0]) / self.brake_band, 0.0, 1.0)
        return torch.stack([steer_lo, acc_lo], -1), torch.stack([steer_hi, acc_hi], -1)

    # ---- dynamics --------------------------------------------------------------------------------
    def _dynamic_yaw_slip(self, x: torch.Tensor, a: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
        """The dynamic model's (psi'', beta') at acceleration a, as published (spec 5.3, the paper's appendix)."""
        delta, psidot, beta = x[..., 2], x[..., 5], x[..., 6]
        v = x[..., 3]
        v = torch.where(v.abs() < self.kinematic_below, torch.full_like(v, self.kinematic_below), v)  # unused rows
        mu, m, inertia, g, h, lf, lr = self.mu, self.mass, self.inertia, self.gravity, self.h, self.lf, self.lr
        big_l = lf + lr
        front = self.c_sf * (g * lr - a * h)
        rear = self.c_sr * (g * lf + a * h)
        psiddot = (-mu * m / (v * inertia * big_l) * (lf**2 * front + lr**2 * rear) * psidot
                   + mu * m / (inertia * big_l) * (lr * rear - lf * front) * beta
                   + mu * m / (inertia * big_l) * lf * front * delta)
        betadot = ((mu / (v**2 * big_l) * (rear * lr - front * lf) - 1.0) * psidot
                   - mu / (v * big_l) * (rear + front) * beta
                   + mu / (v * big_l) * front * delta)
        return psiddot, betadot

    def _kinematic(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., 3].abs() < self.kinematic_below

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        delta, v, psi, psidot, beta = x[..., 2], x[..., 3], x[..., 4], x[..., 5], x[..., 6]
        big_l = self.lf + self.lr
        kin = self._kinematic(x)
        zero = torch.zeros_like(v)
        psiddot, betadot = self._dynamic_yaw_slip(x, 0.0)
        heading = torch.where(kin, psi, psi + beta)
        return torch.stack([
            v * torch.cos(heading), v * torch.sin(heading), zero, zero,
            torch.where(kin, v / big_l * torch.tan(delta), psidot),
            torch.where(kin, zero, psiddot), torch.where(kin, zero, betadot)], -1)

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        delta, v = x[..., 2], x[..., 3]
        big_l = self.lf + self.lr
        kin = self._kinematic(x)
        zero, one = torch.zeros_like(v), torch.ones_like(v)
        p0, b0 = self._dynamic_yaw_slip(x, 0.0)
        p1, b1 = self._dynamic_yaw_slip(x, 1.0)  # affine in a: the column of a is f(a = 1) - f(a = 0)
        steer = torch.stack([zero, zero, one, zero, zero,
                             torch.where(kin, v / (big_l * torch.cos(delta) ** 2), zero), zero], -1)
        accel = torch.stack([zero, zero, zero, one, zero,
                             torch.where(kin, torch.tan(delta) / big_l, p1 - p0), torch.where(kin, zero, b1 - b0)], -1)
        return torch.stack([steer, accel], -1)

    def dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Closed form, f0 + G u with one yaw / slip evaluation at the commanded acceleration (f0 and G take three):
        the rollouts' hot loop (MPC labels, verification, the filters). Tests hold it to f0 + G u."""
        delta, v, psi, psidot, beta = x[..., 2], x[..., 3], x[..., 4], x[..., 5], x[..., 6]
        steer, acc = u[..., 0], u[..., 1]
        big_l = self.lf + self.lr
        kin = self._kinematic(x)
        psiddot, betadot = self._dynamic_yaw_slip(x, acc)
        heading = torch.where(kin, psi, psi + beta)
        tan = torch.tan(delta)
        return torch.stack([
            v * torch.cos(heading), v * torch.sin(heading), steer, acc,
            torch.where(kin, v / big_l * tan, psidot),
            torch.where(kin, v / (big_l * torch.cos(delta) ** 2) * steer + tan / big_l * acc, psiddot),
            torch.where(kin, torch.zeros_like(v), betadot)], -1)

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        return self.track.distance(x[..., :2])

    # ---- states: on or near the track ---------------------------------------------------------------
    def sample_states(self, n: int, generator: torch.Generator | None = None, *, device=None,
                      dtype=torch.float32, verify: bool = False) -> torch.Tensor:
        """Uniform in the box, kept where l >= train_l_min (training, MPC) or on the track, l >= 0 (verify)."""
        l_min = 0.0 if verify else self.train_l_min
        got, count = [], 0
        while count < n:
            x = super().sample_states(max(4 * (n - count), 1024), generator, device=device, dtype=dtype,
                                      verify=verify)
            keep = x[self.boundary(x) >= l_min]
            got.append(keep)
            count += keep.shape[0]
        return torch.cat(got)[:n]

    def mpc_noise_std(self) -> list[float]:
        """The reference's eps_var = bound^2 used as a variance: the std is the full bound."""
        return [self.steer_rate_max, self.a_max]


# ---- how pipelines/f1tenth.yaml's case: section draws and drives it ----------------------------------------------
def track_map(system: F1Tenth, xdim: str, ydim: str):
    """case.plot.background: the track's map under an x-y plot, ``(image, extent)``."""
    return system.track.image() if (xdim, ydim) == ("x", "y") else None


def pure_pursuit(system: F1Tenth):
    """case.filter.nominal: pure pursuit on the centreline at an aggressive speed profile (the standard F1TENTH
    racer): it takes corners at twice the lateral acceleration the tyres hold (mu g), so it crashes. A map without a
    centreline CSV drives the line midway between its walls, counter-clockwise."""
    from reachcli.method.pursuit import PurePursuit

    return PurePursuit(system.track.derive_centreline(), system.lf + system.lr, lookahead=1.5, speed=9.0,
                       lateral_accel=2.0 * system.mu * system.gravity, lookahead_time=0.15,
                       max_steer=system.steer_max)


def racing_poses(system: F1Tenth, n: int, generator: torch.Generator | None, device=None) -> torch.Tensor:
    """case.filter.start_states: racing poses, on the centreline (up to 0.5 m off it), heading along the lap, at
    2-6 m/s."""
    c = torch.as_tensor(system.track.derive_centreline(), dtype=torch.float32, device=device)
    i = torch.randint(0, c.shape[0], (n,), generator=generator, device=device)
    ahead = c[(i + 1) % c.shape[0]] - c[i]
    heading = torch.atan2(ahead[:, 1], ahead[:, 0])
    r = torch.rand((n, 2), generator=generator, device=device)
    normal = torch.stack([-torch.sin(heading), torch.cos(heading)], -1)
    xy = c[i] + (r[:, :1] - 0.5) * normal
    zero = torch.zeros(n, device=device)
    x = torch.stack([xy[:, 0], xy[:, 1], zero, 2.0 + 4.0 * r[:, 1], heading, zero, zero], -1)
    return system.wrap_state(x)


def map_float(values) -> list[float]:
    return [float(v) for v in values]
