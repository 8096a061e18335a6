"""The JAX reference side of ``hj_compare.sh``: drone2d solved by ``hj_reachability`` (0.7.0) on our grid.

Measures the wall time of ``hj.solve`` (first call, which includes the JIT compile, and a second call) and
stores V at every stored time (every 0.1 s of time-to-go, 0 .. 1.2 s) in an ``.npz`` that
``benchmarks/hj_compare.py`` compares with our torch solver. Same scheme as ``reachcli.method.groundtruth``: WENO5
(eps 1e-6), Lax-Friedrichs, TVD-RK3, CFL 0.75, ghost cells extrapolated away from zero, V <- min(V, l) after
each full RK step (the ``value_postprocessor``), float32 (``--dtype float64`` turns on JAX's x64 mode: a check that
the two schemes agree to rounding, free of float32 round-off).

Two dissipation variants are solved (``--dissipation``):

* ``gridmax``: alpha_i = max over the whole grid of max_u |f_i(x, u)|, i.e. our ``dissipation: global``.
  hj's own ``global_lax_friedrichs`` is called and its per-point output replaced by its grid maximum.
* ``stock``: hj's default ``global_lax_friedrichs``. For control-affine dynamics it is *per grid point*
  (alpha_i(x) = |f0_i(x)| + |G_i(x)| u_max; "global" refers to the costate box only), i.e. our
  ``dissipation: local``.

Run it with the throwaway venv (``benchmarks/hj_compare.sh`` sets it up)::

    benchmarks/.venv-hj/bin/python benchmarks/hj_compare_jax.py --grid 41 49 3 --out /tmp/hj_drone2d.npz
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "float64" in sys.argv:  # must precede the first jax import
    os.environ["JAX_ENABLE_X64"] = "1"

import hj_reachability as hj  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

DOMAIN = [[-1.0, 4.0], [-12.0, 12.0], [0.0, 12.0]]  # (z, vz, K), as pipelines/drone2d.yaml
HORIZON, SAVE_EVERY = 1.2, 0.1
K_MAX, GRAVITY, U_MAX = 12.0, 9.8, 1.0


class Drone2D(hj.ControlAndDisturbanceAffineDynamics):
    """dz = vz, dvz = K u - g, dK = 0, |u| <= u_max; the control maximises the value (avoid), no disturbance."""

    def __init__(self, gravity: float = GRAVITY, u_max: float = U_MAX) -> None:
        self.gravity = gravity
        control_space = hj.sets.Box(jnp.array([-u_max]), jnp.array([u_max]))
        disturbance_space = hj.sets.Box(jnp.zeros(1), jnp.zeros(1))
        super().__init__("max", "min", control_space, disturbance_space)

    def open_loop_dynamics(self, state, time):
        return jnp.array([state[1], -self.gravity, 0.0])

    def control_jacobian(self, state, time):
        return jnp.array([[0.0], [state[2]], [0.0]])

    def disturbance_jacobian(self, state, time):
        return jnp.zeros((3, 1))


def gridmax_lax_friedrichs(partial_max_magnitudes, states, time, values, left_grad_values, right_grad_values):
    """hj's global Lax-Friedrichs coefficients, maximised over the grid (our ``dissipation: global``)."""
    alpha = hj.artificial_dissipation.global_lax_friedrichs(
        partial_max_magnitudes, states, time, values, left_grad_values, right_grad_values)
    return jnp.broadcast_to(jnp.max(alpha, axis=tuple(range(values.ndim))), alpha.shape)


DISSIPATION = {"gridmax": gridmax_lax_friedrichs, "stock": hj.artificial_dissipation.global_lax_friedrichs}


def timed_solve(settings, dynamics, grid, times, v0) -> tuple[np.ndarray, float]:
    start = time.perf_counter()
    values = hj.solve(settings, dynamics, grid, times, v0, progress_bar=False)
    values = jax.block_until_ready(values)
    return np.asarray(values), time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, nargs=3, default=[101, 161, 13], metavar=("NZ", "NVZ", "NK"))
    parser.add_argument("--out", default="/tmp/hj_drone2d.npz", help="output .npz (default: %(default)s)")
    parser.add_argument("--dissipation", nargs="+", choices=sorted(DISSIPATION), default=["gridmax", "stock"])
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    args = parser.parse_args()

    lo, hi = np.array(DOMAIN).T
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(hj.sets.Box(lo, hi), tuple(args.grid))
    # extrapolate_away_from_zero and endpoint=True on every (non-periodic) axis: the points are linspace(lo, hi, n).
    assert all(bc is hj.boundary_conditions.extrapolate_away_from_zero for bc in grid.boundary_conditions)
    target = 1.5 - jnp.abs(grid.states[..., 0] - 1.5)
    if target.dtype != jnp.dtype(args.dtype):
        raise SystemExit(f"hj: the grid is {target.dtype}, not {args.dtype}")
    n_save = int(round(HORIZON / SAVE_EVERY))
    times = jnp.linspace(0.0, -HORIZON, n_save + 1)  # hj marches backward in (negative) time
    dynamics = Drone2D()

    out = {f"axis_{i}": np.asarray(c) for i, c in enumerate(grid.coordinate_vectors)}
    out["spacings"] = np.array([float(s) for s in grid.spacings])
    out["hj_times"] = np.asarray(times)
    out["dtype"] = np.array(args.dtype)
    out["versions"] = np.array([f"hj_reachability {getattr(hj, '__version__', '?')}", f"jax {jax.__version__}",
                                f"device {jax.devices()[0].device_kind}"])
    for name in args.dissipation:
        # value_postprocessor(t, v) is applied to the result of each full TVD-RK3 step (time_integration.py).
        settings = hj.SolverSettings.with_accuracy(
            "very_high", artificial_dissipation_scheme=DISSIPATION[name],
            value_postprocessor=lambda t, v: jnp.minimum(v, target))
        values, t_first = timed_solve(settings, dynamics, grid, times, target)
        values2, t_second = timed_solve(settings, dynamics, grid, times, target)
        if not np.array_equal(values, values2):
            raise SystemExit(f"hj: two {name} solves differ")
        if not np.isfinite(values).all():
            raise SystemExit(f"hj: the {name} solution is not finite")
        out[f"values_{name}"] = values
        out[f"seconds_{name}"] = np.array([t_first, t_second])
        print(f"hj {name}: first call {t_first:.2f} s (with JIT), second call {t_second:.2f} s", flush=True)
    np.savez(args.out, **out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
