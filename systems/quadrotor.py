"""The paper's 13-D quadrotor (Sec. IV-B, appendix; spec 5.2): a rotor disc avoiding an infinite cylinder.

State (px, py, pz, qw, qx, qy, qz, vx, vy, vz, wx, wy, wz), control (F, ax, ay, az). The unit
quaternion is renormalised after sampling and after every integration step (``wrap_state``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from systems.base import ControlAffineSystem

TINY = 1e-12


def body_z(q: torch.Tensor) -> torch.Tensor:
    """The body z-axis in the world frame, c = q e3 q*, for quaternions ``[..., 4]`` (w, x, y, z)."""
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack([2 * (qw * qy + qx * qz), 2 * (qy * qz - qw * qx), 1 - 2 * qx**2 - 2 * qy**2], -1)


def _safe_sqrt(a: torch.Tensor) -> torch.Tensor:
    """sqrt with a finite gradient at 0 (0 there), so autograd through l never produces NaN."""
    pos = a > TINY
    return torch.where(pos, torch.sqrt(torch.where(pos, a, torch.ones_like(a))), torch.zeros_like(a))


def disc_extent_reference(p_xy: torch.Tensor, n: torch.Tensor, arm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The reference's (rho, w): w = arm |nz| rho / sqrt((p.n)^2 + nz^2 rho^2), without its NaN at rho = 0.

    Where the formula is 0/0 (rho = 0, or a vertical disc edge-on to the axis direction), w = arm, the
    limit along p.n = 0; at rho = 0 the value of l does not depend on w.
    """
    px, py = p_xy.unbind(-1)
    nx, ny, nz = n.unbind(-1)
    rho2 = px**2 + py**2
    rho = _safe_sqrt(rho2)
    den = (px * nx + py * ny) ** 2 + nz**2 * rho2
    ok = den > TINY
    w = arm * nz.abs() * rho / torch.sqrt(torch.where(ok, den, torch.ones_like(den)))
    return rho, torch.where(ok, w, torch.full_like(w, arm))


def disc_axis_distance(p_xy: torch.Tensor, n: torch.Tensor, arm: float, iterations: int = 60) -> torch.Tensor:
    """Exact horizontal distance from the z axis to a disc (centre p, unit normal n, radius arm); 0 if it crosses.

    The disc projects onto the ground plane as a filled ellipse with semi-axes arm (across n) and
    arm |nz| (along n's horizontal part); the closest boundary point is found by bisection on the
    Lagrange multiplier (Eberly), detached, and the distance is re-evaluated at that point so that
    autograd gives the envelope-theorem gradient.
    """
    dtype = p_xy.dtype
    work = torch.float64 if dtype != torch.float64 and p_xy.device.type == "cpu" else dtype
    p, nn_ = p_xy.to(work), n.to(work)
    nx, ny, nz = nn_.unbind(-1)
    nxy2 = nx**2 + ny**2
    flat = nxy2 <= TINY
    nxy = torch.sqrt(torch.where(flat, torch.ones_like(nxy2), nxy2))
    # ellipse frame: u1 across n (semi-axis a = arm), u2 along n's horizontal part (semi-axis b)
    u1x = torch.where(flat, torch.ones_like(nx), -ny / nxy)
    u1y = torch.where(flat, torch.zeros_like(nx), nx / nxy)
    a = torch.full_like(nz, arm)
    b = (arm * nz.abs()).clamp_min(1e-9 * arm)
    q1 = -(p[..., 0] * u1x + p[..., 1] * u1y)  # the axis (origin) in the ellipse frame
    q2 = -(p[..., 0] * -u1y + p[..., 1] * u1x)
    inside = (q1 / a) ** 2 + (q2 / b) ** 2 <= 1.0
    with torch.no_grad():
        y1, y2 = q1.abs(), q2.abs()
        lo = torch.zeros_like(y1)
        hi = torch.sqrt((a * y1) ** 2 + (b * y2) ** 2) + 1e-30
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            f = (a * y1 / (mid + a**2)) ** 2 + (b * y2 / (mid + b**2)) ** 2 - 1.0
            lo, hi = torch.where(f > 0, mid, lo), torch.where(f > 0, hi, mid)
        t = 0.5 * (lo + hi)
        c = a * y1 / (t + a**2)  # cos(theta*) and sin(theta*) of the closest point (a c, b s)
        s = b * y2 / (t + b**2)
        norm = torch.sqrt(c**2 + s**2).clamp_min(TINY)
        c, s = c / norm, s / norm
    d = torch.sqrt((a * c - q1.abs()) ** 2 + (b * s - q2.abs()) ** 2 + 1e-30)
    return torch.where(inside, torch.zeros_like(d), d).to(dtype)


class Quadrotor(ControlAffineSystem):
    """dp = v, dq = q (x) (0, w) / 2, dv = (C_T / m) F c + (0, 0, Gz), dw = alpha + gyroscopic terms; T = 1 s."""

    name = "quadrotor"
    state_names = ("px", "py", "pz", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "wx", "wy", "wz")
    control_names = ("F", "ax", "ay", "az")
    mode = "avoid"
    description = "13-D quadrotor (rotor disc) avoiding an infinite vertical cylinder"
    units = {"px": "m", "py": "m", "pz": "m", "vx": "m/s", "vy": "m/s", "vz": "m/s", "wx": "rad/s", "wy": "rad/s",
             "wz": "rad/s"}

    def __init__(
        self,
        collision_radius: float = 0.5,
        arm: float = 0.17,
        thrust_max: float = 20.0,
        alpha_max: tuple[float, float, float] = (8.0, 8.0, 4.0),
        mass: float = 1.0,
        thrust_coef: float = 1.0,
        gravity: float = -9.8,
        horizon: float = 1.0,
        position_range: float = 3.0,
        velocity_range: float = 5.0,
        rate_range: float = 5.0,
        training_rate_range: list[float] | None = None,
        failure: str = "reference",
        nominal: str = "reference",
    ) -> None:
        if failure not in ("reference", "exact"):
            raise ValueError(f"quadrotor: failure must be 'reference' or 'exact', got {failure!r}")
        if nominal not in ("reference", "hover"):
            raise ValueError(f"quadrotor: nominal must be 'reference' or 'hover', got {nominal!r}")
        if len(alpha_max) != 3:
            raise ValueError("quadrotor: alpha_max needs 3 values")
        positive = {"collision_radius": collision_radius, "arm": arm, "thrust_max": thrust_max, "mass": mass,
                    "thrust_coef": thrust_coef, "position_range": position_range, "velocity_range": velocity_range,
                    "rate_range": rate_range, **{f"alpha_max[{i}]": a for i, a in enumerate(alpha_max)}}
        bad = [k for k, v in positive.items() if not float(v) > 0]
        if bad:
            raise ValueError(f"quadrotor: {', '.join(bad)} must be > 0")
        self.collision_radius, self.arm = float(collision_radius), float(arm)
        self.thrust_max, self.alpha_max = float(thrust_max), tuple(float(a) for a in alpha_max)
        self.mass, self.thrust_coef, self.gravity = float(mass), float(thrust_coef), float(gravity)
        self.horizon = float(horizon)
        self.position_range, self.velocity_range, self.rate_range = map(
            float, (position_range, velocity_range, rate_range))
        rates = [self.rate_range] * 3 if training_rate_range is None else [float(r) for r in training_rate_range]
        if len(rates) != 3 or min(rates) < self.rate_range:
            raise ValueError(f"quadrotor: training_rate_range needs 3 values >= rate_range ({self.rate_range})")
        self.training_rate_range = rates
        self.failure, self.nominal = failure, nominal
        super().__init__()

    def _box(self, rates: list[float]) -> torch.Tensor:
        p, v = self.position_range, self.velocity_range
        return torch.tensor([[-p, p]] * 3 + [[-1.0, 1.0]] * 4 + [[-v, v]] * 3 + [[-w, w] for w in rates],
                            dtype=torch.float64)

    @property
    def state_bounds(self) -> torch.Tensor:
        """The training box: the box of interest with the body rates widened to ``training_rate_range``."""
        return self._box(self.training_rate_range)

    @property
    def verify_bounds(self) -> torch.Tensor:
        """The reference's box: positions +-3, velocities +-5, body rates +-5."""
        return self._box([self.rate_range] * 3)

    @property
    def control_bounds(self) -> torch.Tensor:
        f, (ax, ay, az) = self.thrust_max, self.alpha_max
        return torch.tensor([[-f, f], [-ax, ax], [-ay, ay], [-az, az]], dtype=torch.float64)

    def wrap_state(self, x: torch.Tensor) -> torch.Tensor:
        """Renormalise the quaternion (the reference does it after sampling and every step)."""
        q = x[..., 3:7]
        q = q / q.norm(dim=-1, keepdim=True).clamp_min(TINY)
        return torch.cat([x[..., :3], q, x[..., 7:]], -1)

    # ---- dynamics -------------------------------------------------------------------------
    def _quat_rate(self, x: torch.Tensor) -> torch.Tensor:
        qw, qx, qy, qz = x[..., 3:7].unbind(-1)
        wx, wy, wz = x[..., 10:13].unbind(-1)
        return 0.5 * torch.stack([-(wx * qx + wy * qy + wz * qz), wx * qw + wz * qy - wy * qz,
                                  wy * qw - wz * qx + wx * qz, wz * qw + wy * qx - wx * qy], -1)

    def _gyro(self, x: torch.Tensor) -> torch.Tensor:
        wx, wy, wz = x[..., 10:13].unbind(-1)
        k = 5.0 / 9.0
        return torch.stack([-k * wy * wz, k * wx * wz, torch.zeros_like(wz)], -1)

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        v = x[..., 7:10]
        zero = torch.zeros_like(x[..., 0])
        acc = torch.stack([zero, zero, zero + self.gravity], -1)
        return torch.cat([v, self._quat_rate(x), acc, self._gyro(x)], -1)

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        g = torch.zeros((*x.shape[:-1], 13, 4), dtype=x.dtype, device=x.device)
        g[..., 7:10, 0] = self.thrust_coef / self.mass * body_z(x[..., 3:7])
        g[..., 10, 1] = g[..., 11, 2] = g[..., 12, 3] = 1.0
        return g

    def dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Closed form: the MPC's hot loop (100K states: 6.9 ms against 53 ms as f0 + G u, one thread)."""
        acc = self.thrust_coef / self.mass * u[..., :1] * body_z(x[..., 3:7])
        acc = torch.cat([acc[..., :2], acc[..., 2:] + self.gravity], -1)  # no new tensor per step
        return torch.cat([x[..., 7:10], self._quat_rate(x), acc, self._gyro(x) + u[..., 1:4]], -1)

    def control_gains(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """G(x)^T p without forming G (8K states: 0.30 ms against 0.93 ms from G, one thread)."""
        pv = (p[..., 7:10] * body_z(x[..., 3:7])).sum(-1, keepdim=True) * (self.thrust_coef / self.mass)
        return torch.cat([pv, p[..., 10:13]], -1)

    # ---- failure function -----------------------------------------------------------------
    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance from the rotor disc to the cylinder: max(rho - w, 0) - R (reference), or exact."""
        return self.cylinder_distance(x[..., :2], body_z(x[..., 3:7]))

    def cylinder_distance(self, p_xy: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """The rotor disc (centre ``p_xy`` relative to a cylinder's axis, normal ``n``) to a cylinder of radius R:
        the reference's max(rho - w, 0) - R, or the exact distance (``failure``); negative inside."""
        if self.failure == "exact":
            return disc_axis_distance(p_xy, n, self.arm) - self.collision_radius
        rho, w = disc_extent_reference(p_xy, n, self.arm)
        return (rho - w).clamp_min(0.0) - self.collision_radius

    # ---- MPC defaults ---------------------------------------------------------------------
    def mpc_nominal_control(self, x: torch.Tensor) -> torch.Tensor:
        """The reference's zero thrust (free fall), or hover: F = m |Gz| / C_T, which holds a level quadrotor."""
        u = torch.zeros((*x.shape[:-1], 4), dtype=x.dtype, device=x.device)
        if self.nominal == "hover":
            u[..., 0] = min(self.mass * abs(self.gravity) / self.thrust_coef, self.thrust_max)
        return u

    def mpc_noise_std(self) -> list[float]:
        """The reference's eps_var = [20, 8, 8, 4] used as variances."""
        return [math.sqrt(self.thrust_max), *(math.sqrt(a) for a in self.alpha_max)]

    # ---- the MPC's fused rollout (Euler, the reference's l) -----------------------------------------
    def mpc_fused_applies(self) -> bool:
        return self.failure == "reference"

    def mpc_fused_costs(self, x0: torch.Tensor, u: torch.Tensor, steps: torch.Tensor, k_min: int,
                         dt: float, perturb_step: Callable[[int], None]) -> torch.Tensor:
        """Costs ``[B, N]`` of ``u [H, 4, B, N]``: Euler with the renormalised quaternion, the reference's l.

        pz and vz are skipped: nothing else (neither l nor another component) reads them.
        """
        h_max, _, b, n = u.shape

        def comp(i: int) -> torch.Tensor:
            return x0[:, i:i + 1].expand(b, n).contiguous()

        px, py, qw, qx, qy, qz, vx, vy, wx, wy, wz = (comp(i) for i in (0, 1, 3, 4, 5, 6, 7, 8, 10, 11, 12))
        q2 = [torch.empty_like(px) for _ in range(4)]
        nxh, nyh, nz, rho, pn, a, den, t = (torch.empty_like(px) for _ in range(8))
        arm, big_r = self.arm, self.collision_radius
        acc = 2.0 * dt * self.thrust_coef / self.mass  # the factor 2 of body_z's c_x, c_y
        hdt, kdt = 0.5 * dt, dt * 5.0 / 9.0

        def rho_minus_w() -> torch.Tensor:
            """rho - w of the current state into ``a``; keeps n/2 (x, y) and n_z for the next step."""
            torch.mul(qw, qy, out=nxh).addcmul_(qx, qz)  # c_x / 2
            torch.mul(qy, qz, out=nyh).addcmul_(qw, qx, value=-1.0)  # c_y / 2
            torch.mul(qx, qx, out=nz).addcmul_(qy, qy).mul_(-2.0).add_(1.0)
            torch.mul(px, px, out=rho).addcmul_(py, py).sqrt_()
            torch.mul(px, nxh, out=pn).addcmul_(py, nyh)  # (p . n) / 2
            torch.mul(nz, rho, out=a).abs_()  # |n_z| rho
            torch.mul(a, a, out=den).addcmul_(pn, pn, value=4.0).clamp_min_(TINY).sqrt_()
            a.div_(den)  # w / arm
            return torch.add(rho, a, alpha=-arm, out=a)

        dmin = rho_minus_w().clone()
        for h in range(h_max):
            perturb_step(h)
            f, ax, ay, az = u[h].unbind(0)
            px.add_(vx, alpha=dt)
            py.add_(vy, alpha=dt)
            vx.addcmul_(f, nxh, value=acc)
            vy.addcmul_(f, nyh, value=acc)
            # q + dt q (x) (0, w) / 2 from the old q and w
            torch.addcmul(qw, wx, qx, value=-hdt, out=q2[0]).addcmul_(wy, qy, value=-hdt).addcmul_(wz, qz, value=-hdt)
            torch.addcmul(qx, wx, qw, value=hdt, out=q2[1]).addcmul_(wz, qy, value=hdt).addcmul_(wy, qz, value=-hdt)
            torch.addcmul(qy, wy, qw, value=hdt, out=q2[2]).addcmul_(wz, qx, value=-hdt).addcmul_(wx, qz, value=hdt)
            torch.addcmul(qz, wz, qw, value=hdt, out=q2[3]).addcmul_(wy, qx, value=hdt).addcmul_(wx, qy, value=-hdt)
            # w + dt (gyroscopic terms + alpha) from the old w
            torch.mul(wy, wz, out=t)
            wy.addcmul_(wx, wz, value=kdt).add_(ay, alpha=dt)
            wx.add_(t, alpha=-kdt).add_(ax, alpha=dt)
            wz.add_(az, alpha=dt)
            # renormalise the quaternion
            torch.mul(q2[0], q2[0], out=t).addcmul_(q2[1], q2[1]).addcmul_(q2[2], q2[2]).addcmul_(q2[3], q2[3])
            t.sqrt_().clamp_min_(TINY)
            for qi in q2:
                qi.div_(t)
            (qw, qx, qy, qz), q2 = q2, [qw, qx, qy, qz]
            d = rho_minus_w()
            if h < k_min:
                torch.minimum(dmin, d, out=dmin)
            else:
                dmin = torch.where((steps > h).unsqueeze(1), torch.minimum(dmin, d), dmin)
        return dmin.clamp_min_(0.0).sub_(big_r)


# ---- how pipelines/quadrotor.yaml's case: section draws it -----------------------------------------------------
def cylinder(system: Quadrotor, xdim: str, ydim: str) -> list[tuple[float, float, float]]:
    """case.plot.obstacles: the cylinder on a px-py slice (inside the rotor disc's collision set, so drawn too)."""
    return [(0.0, 0.0, system.collision_radius)] if {xdim, ydim} == {"px", "py"} else []
