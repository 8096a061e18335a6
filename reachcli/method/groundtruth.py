"""Grid level-set solver of the HJB-VI in torch (CPU or GPU), for systems of up to 4 dimensions.

The solver marches the time-to-go s = T - t from V(x, T) = l(x): dV/ds = H_LF(x, p-, p+), then
V <- min(V, l) after every step (the VI's obstacle term; the same for avoid and reach, only H's
direction differs). A reach_avoid problem starts from max(l, -g) and takes V <- max(min(V, l), -g) after
every step (target and obstacle both enforced, as ``hj_reachability`` does). H is the game's Hamiltonian
where the system has a disturbance (the control optimises, the disturbance opposes). H_LF is the
Lax-Friedrichs numerical Hamiltonian
H(x, (p- + p+)/2) + sum_i alpha_i (p+_i - p-_i) / 2 with alpha_i >= max_{u,d} |f_i(x, u, d)|, the one-sided
derivatives p-/p+ come from an upwind WENO5 (or ENO2 / first-order) scheme, the time steps are
CFL-limited and integrated by the third-order TVD Runge-Kutta scheme. Pure functions, as in
``hj_reachability``; boundaries are linear extrapolation "away from zero" (its default too), except
along the system's angles, whose axes are periodic: [-pi, pi) without the duplicate end point.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from reachcli.config import GroundTruthConfig
from reachcli.errors import ReachError
from systems.base import ControlAffineSystem, System

WENO_EPS = 1e-6


# ---- grids -------------------------------------------------------------------------------------
@dataclass
class Grid:
    """A tensor grid: per-dimension coordinate vectors (periodic ones wrap); states as ``[*shape, d]`` on demand."""

    axes: list[torch.Tensor]
    periodic: tuple[bool, ...] = ()

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(a) for a in self.axes)

    @property
    def spacings(self) -> list[float]:
        return [float(a[-1] - a[0]) / (len(a) - 1) if len(a) > 1 else 1.0 for a in self.axes]

    def states(self) -> torch.Tensor:
        return torch.stack(torch.meshgrid(*self.axes, indexing="ij"), -1)


def make_grid(system: System, cfg: GroundTruthConfig, device, dtype) -> Grid:
    """Uniform grid over ``cfg.domain`` (default: the system's box), ``cfg.grid`` points per dimension; an angle's
    axis is always the periodic [-pi, pi)."""
    n = system.state_dim
    if n > 4:
        raise ReachError(f"ground-truth: {system.name} has {n} dimensions; the grid solver handles up to 4")
    if len(cfg.grid) != n:
        raise ReachError(f"config key 'ground_truth.grid' needs {n} entries for {system.name}, got {len(cfg.grid)}")
    domain = cfg.domain if cfg.domain is not None else system.state_bounds.tolist()
    if len(domain) != n or any(len(d) != 2 or d[1] <= d[0] for d in domain):
        raise ReachError(f"config key 'ground_truth.domain' needs {n} [low, high] pairs with low < high")
    if any(k < 2 for k in cfg.grid):
        raise ReachError("config key 'ground_truth.grid' needs at least 2 points per dimension")
    periodic = tuple(i in system.angle_dims for i in range(n))
    axes = [torch.linspace(-math.pi, math.pi, k + 1, dtype=dtype, device=device)[:-1] if per else
            torch.linspace(lo, hi, k, dtype=dtype, device=device)
            for (lo, hi), k, per in zip(domain, cfg.grid, periodic, strict=True)]
    return Grid(axes, periodic)


# ---- upwind first derivatives ------------------------------------------------------------------
def pad_periodic(v: torch.Tensor, axis: int, width: int) -> torch.Tensor:
    """Ghost cells of a periodic axis: the other end's values."""
    n = v.shape[axis]
    return torch.cat([v.narrow(axis, n - width, width), v, v.narrow(axis, 0, width)], axis)


def pad_extrapolate(v: torch.Tensor, axis: int, width: int) -> torch.Tensor:
    """Ghost cells by linear extrapolation whose slope points away from zero (keeps the boundary sign)."""
    n = v.shape[axis]
    first, second = v.narrow(axis, 0, 1), v.narrow(axis, 1, 1)
    last, prev = v.narrow(axis, n - 1, 1), v.narrow(axis, n - 2, 1)
    k = torch.arange(1, width + 1, dtype=v.dtype, device=v.device)
    shape = [1] * v.ndim
    shape[axis] = width
    k = k.reshape(shape)
    lo_slope = torch.sign(first) * (first - second).abs()
    hi_slope = torch.sign(last) * (last - prev).abs()
    lo = first + lo_slope * k.flip(axis)
    hi = last + hi_slope * k
    return torch.cat([lo, v, hi], axis)


def upwind_derivatives(v: torch.Tensor, axis: int, dx: float, scheme: str,
                       periodic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Left- and right-biased first derivatives of ``v`` along ``axis``."""
    width = {"upwind1": 1, "eno2": 2, "weno5": 3}[scheme]
    p = (pad_periodic if periodic else pad_extrapolate)(v, axis, width)
    n = v.shape[axis]
    d = (p.narrow(axis, 1, p.shape[axis] - 1) - p.narrow(axis, 0, p.shape[axis] - 1)) / dx  # len n + 2w - 1

    def sl(start: int) -> torch.Tensor:
        return d.narrow(axis, start, n)

    if scheme == "upwind1":
        return sl(0), sl(1)
    if scheme == "eno2":
        dd = d.narrow(axis, 1, d.shape[axis] - 1) - d.narrow(axis, 0, d.shape[axis] - 1)  # len n + 2
        def ddsl(start: int) -> torch.Tensor:
            return dd.narrow(axis, start, n)
        # left: base D-_i = d[i+1]; curvature choice between dd[i] and dd[i+1]
        left = sl(1) + 0.5 * torch.where(ddsl(0).abs() < ddsl(1).abs(), ddsl(0), ddsl(1))
        right = sl(2) - 0.5 * torch.where(ddsl(1).abs() < ddsl(2).abs(), ddsl(1), ddsl(2))
        return left, right
    return _weno5(sl(0), sl(1), sl(2), sl(3), sl(4)), _weno5(sl(5), sl(4), sl(3), sl(2), sl(1))


def _weno5(v1, v2, v3, v4, v5) -> torch.Tensor:
    """Jiang-Shu WENO5 combination of the five one-sided differences (Osher & Fedkiw, Sec. 3.4)."""
    p1 = v1 / 3 - 7 * v2 / 6 + 11 * v3 / 6
    p2 = -v2 / 6 + 5 * v3 / 6 + v4 / 3
    p3 = v3 / 3 + 5 * v4 / 6 - v5 / 6
    s1 = 13 / 12 * (v1 - 2 * v2 + v3) ** 2 + 0.25 * (v1 - 4 * v2 + 3 * v3) ** 2
    s2 = 13 / 12 * (v2 - 2 * v3 + v4) ** 2 + 0.25 * (v2 - v4) ** 2
    s3 = 13 / 12 * (v3 - 2 * v4 + v5) ** 2 + 0.25 * (3 * v3 - 4 * v4 + v5) ** 2
    a1 = 0.1 / (s1 + WENO_EPS) ** 2
    a2 = 0.6 / (s2 + WENO_EPS) ** 2
    a3 = 0.3 / (s3 + WENO_EPS) ** 2
    return (a1 * p1 + a2 * p2 + a3 * p3) / (a1 + a2 + a3)


# ---- the scheme --------------------------------------------------------------------------------
def dissipation(system: System, states: torch.Tensor, mode: str) -> torch.Tensor:
    """Lax-Friedrichs coefficients alpha_i: per grid point (local) or their max over the grid (global)."""
    alpha = system.max_abs_dynamics(states)
    if mode == "global":
        alpha = alpha.reshape(-1, alpha.shape[-1]).amax(0)
    return alpha


def hamiltonian_rate(
    system: System, states: torch.Tensor, v: torch.Tensor, spacings: list[float], alpha: torch.Tensor,
    scheme: str, active: list[int], periodic: tuple[bool, ...] = (),
) -> torch.Tensor:
    """dV/ds = H(x, (p- + p+)/2) + sum_i alpha_i (p+_i - p-_i)/2 (s = time-to-go).

    The costate is stacked from its columns, not written into a zeros buffer: under ``torch.compile`` (2.13,
    inductor, CPU) the in-place column writes ``p[..., i] = ...`` followed by the derived Hamiltonian's
    ``(p * f0).sum(-1)`` miscompiled in the second stage of the RK3 step (drone2d's truth off by up to 24).
    """
    zero = torch.zeros_like(v)
    cols = [zero] * states.shape[-1]
    diss = zero
    for i in active:
        left, right = upwind_derivatives(v, i, spacings[i], scheme, bool(periodic and periodic[i]))
        cols[i] = 0.5 * (left + right)
        diss = diss + 0.5 * alpha[..., i] * (right - left)
    return system.hamiltonian(states, torch.stack(cols, -1)) + diss


@dataclass
class AffineTerms:
    """A control-affine system's f0 and G on the grid, one tensor per nonzero entry (the solver's fast path).

    The states do not move, so f0(x), G(x) and the control box are evaluated once; a step then needs no
    ``[..., n]`` costate at all: H = sum_i p_i f0_i + sum_j g_j u*_j with g_j = sum_i p_i G_ij, which the
    compiler fuses with the WENO derivatives (1.6-2x faster than stacking p for the generic Hamiltonian).
    """

    f0: list[tuple[int, torch.Tensor]]  # (i, f0_i) for the columns that are not zero everywhere
    gains: list[list[tuple[int, torch.Tensor]]]  # per control j: (i, G_ij) for the entries not zero everywhere
    lo: list[torch.Tensor]
    hi: list[torch.Tensor]
    sign: float  # +1: the control maximises (avoid), -1: it minimises (reach); a disturbance does the opposite
    dgains: list[list[tuple[int, torch.Tensor]]] = field(default_factory=list)  # per disturbance: (i, G_d,ij)
    dlo: list[torch.Tensor] = field(default_factory=list)
    dhi: list[torch.Tensor] = field(default_factory=list)

    def hamiltonian(self, cols: list[torch.Tensor | None]) -> torch.Tensor:
        """ControlAffineSystem.hamiltonian from the costate's columns (None: a zero column)."""
        hf = _sum(cols[i] * f for i, f in self.f0 if cols[i] is not None)
        hu = self._extremes(cols, self.gains, self.lo, self.hi, self.sign)
        hd = self._extremes(cols, self.dgains, self.dlo, self.dhi, -self.sign)
        h = _sum([hf, hu, hd])
        return h if h is not None else torch.zeros_like(next(c for c in cols if c is not None))

    @staticmethod
    def _extremes(cols, gains, lo, hi, sign: float) -> torch.Tensor | None:
        """sum_j g_j e_j with g_j = sum_i p_i G_ij and e_j the box's extreme point on the side of sign * g_j."""
        total = None
        for terms, low, high in zip(gains, lo, hi, strict=True):
            g = _sum(cols[i] * gij for i, gij in terms if cols[i] is not None)
            if g is not None:
                total = _sum([total, g * torch.where(sign * g >= 0, high, low)])
        return total


def _sum(terms) -> torch.Tensor | None:
    """The terms added left to right, the Nones skipped (None for none): the order the generic sums take."""
    total = None
    for term in terms:
        if term is not None:
            total = term if total is None else total + term
    return total


def affine_terms(system: System, states: torch.Tensor) -> AffineTerms | None:
    """The fast path's precomputed terms, or None where it does not apply (a Hamiltonian of the system's own)."""
    cls = type(system)
    if not isinstance(system, ControlAffineSystem) or cls.hamiltonian is not ControlAffineSystem.hamiltonian:
        return None
    f0 = system.open_loop_dynamics(states)
    jac = system.control_jacobian(states)
    lo, hi = system.control_box(states)

    def nonzero(t: torch.Tensor) -> bool:
        return bool((t != 0).any())

    def entries(g: torch.Tensor) -> list[list[tuple[int, torch.Tensor]]]:
        return [[(i, g[..., i, j].contiguous()) for i in range(g.shape[-2]) if nonzero(g[..., i, j])]
                for j in range(g.shape[-1])]

    n, m = f0.shape[-1], jac.shape[-1]
    terms = AffineTerms(
        f0=[(i, f0[..., i].contiguous()) for i in range(n) if nonzero(f0[..., i])],
        gains=entries(jac),
        lo=[lo[..., j].contiguous() for j in range(m)],
        hi=[hi[..., j].contiguous() for j in range(m)],
        sign=float(system.sign),
    )
    if system.disturbance_dim:
        dlo, dhi = system.disturbance_box(states)
        terms.dgains = entries(system.disturbance_jacobian(states))
        terms.dlo = [dlo[..., j].contiguous() for j in range(system.disturbance_dim)]
        terms.dhi = [dhi[..., j].contiguous() for j in range(system.disturbance_dim)]
    return terms


def affine_rate(
    terms: AffineTerms, v: torch.Tensor, spacings: list[float], alpha_cols: list[torch.Tensor], scheme: str,
    active: list[int], periodic: tuple[bool, ...] = (),
) -> torch.Tensor:
    """:func:`hamiltonian_rate` for a control-affine system, from :class:`AffineTerms` (the same numbers up to
    the order of the sums; tests hold it to the generic path)."""
    cols: list[torch.Tensor | None] = [None] * len(spacings)
    diss = None
    for i in active:
        left, right = upwind_derivatives(v, i, spacings[i], scheme, bool(periodic and periodic[i]))
        cols[i] = 0.5 * (left + right)
        diss = _sum([diss, 0.5 * alpha_cols[i] * (right - left)])
    if diss is None:
        return torch.zeros_like(v)
    return terms.hamiltonian(cols) + diss


def max_step(alpha: torch.Tensor, spacings: list[float], cfl: float) -> float:
    """The CFL-limited time step: cfl / max_x sum_i alpha_i / dx_i."""
    inv = torch.tensor([1.0 / s for s in spacings], dtype=alpha.dtype, device=alpha.device)
    rate = (alpha * inv).sum(-1).max()
    return cfl / float(rate) if float(rate) > 0 else math.inf


def crop_to_box(system: System, axes: list[np.ndarray], values: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Keep the grid points that cover the box (one extra point each side, where there is one); angles whole."""
    sb = system.state_bounds.numpy()
    slices, new_axes = [slice(None)], []
    for i, a in enumerate(axes):
        if i in system.angle_dims:
            slices.append(slice(None))
            new_axes.append(a)
            continue
        lo = max(int(np.searchsorted(a, sb[i, 0], side="right")) - 2, 0)
        hi = min(int(np.searchsorted(a, sb[i, 1], side="left")) + 2, len(a))
        slices.append(slice(lo, hi))
        new_axes.append(a[lo:hi])
    return new_axes, values[tuple(slices)]


def compiled(fn: Callable) -> Callable:
    """``torch.compile`` of a solver step (about 10x faster on a CPU), falling back to eager on failure."""
    try:
        cfn = torch.compile(fn, dynamic=False)
    except Exception:  # noqa: BLE001 - no compiler backend here: run eager
        return fn
    state = {"ok": True}

    def run(*args):
        if state["ok"]:
            try:
                return cfn(*args)
            except Exception as e:  # noqa: BLE001
                state["ok"] = False
                print(f"torch.compile failed ({type(e).__name__}); running eager", file=sys.stderr, flush=True)
        return fn(*args)

    run.compiled = lambda: state["ok"]  # whether the steps so far ran compiled (the solver's stats say so)
    return run


def solve(
    system: System,
    grid: Grid,
    cfg: GroundTruthConfig,
    on_step: Callable[[float, int], None] | None = None,
    obstacle: bool = True,
    fast: bool = True,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """V on the grid at the stored times (paper clock, descending from T to 0) and solver statistics.

    ``obstacle=False`` drops the min with l: the value of the terminal cost alone (used by
    decompositions that need the value of reaching the target exactly at a time). ``fast=False`` takes the
    generic Hamiltonian for a control-affine system too (the plain path the fast one is tested against).
    A reach_avoid system's obstacle g is enforced every step, V <- max(V, -g), and at T: V(x, T) = max(l, -g).
    """
    states = grid.states()
    target = system.boundary(states)
    blocked = -system.obstacle(states) if system.mode == "reach_avoid" else None
    alpha = dissipation(system, states, cfg.dissipation)
    spacings = grid.spacings
    active = [i for i in range(system.state_dim) if float(alpha[..., i].max()) > 0]
    if cfg.dissipation == "local":
        alpha_cfl = alpha
    else:
        alpha_cfl = alpha.reshape(1, -1)
    dt_max = max_step(alpha_cfl, spacings, cfg.cfl)
    big_t = float(system.horizon)
    n_save = max(1, int(round(big_t / cfg.save_every)))
    save_s = np.linspace(0.0, big_t, n_save + 1)  # time-to-go of stored slices

    terms = affine_terms(system, states) if fast else None
    if terms is not None:
        alpha_cols = [alpha[..., i].contiguous() for i in range(system.state_dim)]

        def rate(v: torch.Tensor) -> torch.Tensor:
            return affine_rate(terms, v, spacings, alpha_cols, cfg.scheme, active, grid.periodic)
    else:
        def rate(v: torch.Tensor) -> torch.Tensor:
            return hamiltonian_rate(system, states, v, spacings, alpha, cfg.scheme, active, grid.periodic)

    def step(v: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
        if cfg.integrator == "euler":
            v_new = v + dt * rate(v)
        else:
            v1 = v + dt * rate(v)
            v2 = 0.75 * v + 0.25 * (v1 + dt * rate(v1))
            v_new = v / 3 + 2 / 3 * (v2 + dt * rate(v2))
        v_new = torch.minimum(v_new, target) if obstacle else v_new
        return v_new if blocked is None else torch.maximum(v_new, blocked)

    step_fn = compiled(step) if cfg.compile else step
    v = target.clone() if blocked is None else torch.maximum(target, blocked)
    out = [v.cpu().numpy().copy()]
    s, steps = 0.0, 0
    start = time.perf_counter()
    for s_next in save_s[1:]:
        while s < s_next - 1e-12:
            dt = min(dt_max, s_next - s)
            v = step_fn(v, torch.tensor(dt, dtype=v.dtype, device=v.device))
            if steps % 50 == 0 and not bool(torch.isfinite(v).all()):
                raise ReachError(f"ground-truth: the solution became non-finite at time-to-go {s:.4f}")
            s += dt
            steps += 1
            if on_step is not None:
                on_step(s, steps)
        if not bool(torch.isfinite(v).all()):
            raise ReachError(f"ground-truth: the solution became non-finite by time-to-go {s:.4f}")
        out.append(v.cpu().numpy().copy())
    stats = {"steps": steps, "max_dt": dt_max, "seconds": time.perf_counter() - start,
             "grid_shape": list(grid.shape), "path": "affine" if terms is not None else "generic",
             "compiled": bool(cfg.compile and getattr(step_fn, "compiled", lambda: False)())}
    times = big_t - save_s  # paper clock: T, ..., 0
    return times, np.stack(out), stats
