r"""Are verify's deep violators artefacts of its time step? Re-roll them at finer and coarser steps.

Draws uniform states, keeps those with sign * V(x, 0) above --depth, rolls the learned safe policy out
with the pipeline's verify settings, and rolls each violator out again at other (integrator, dt) pairs:
if they still violate at a fine step, the control hold of the verify's dt is not what sets delta. Run:
    .venv/bin/python benchmarks/diagnostics/violator_dt.py quadrotor cpu-seed1 \
        --checkpoint finetune-pool4r.pt --depth 0.2
"""

from __future__ import annotations

import time

from runs import deep_state_parser, deep_violators, open_run

from reachcli.method.rollout import rollout_costs
from reachcli.run.load import load_value_function

OTHERS = [("rk4", 0.005), ("rk4", 0.0025), ("euler", 0.005), ("euler", 0.0025), ("rk4", 0.02)]


def main() -> None:
    a = deep_state_parser(__doc__, depth=0.2, seed=777).parse_args()
    d, cfg, s = open_run(a.case, a.profile)
    vf = load_value_function(d / a.checkpoint)
    vc = cfg.verify
    start = time.perf_counter()
    x, v, _, bad = deep_violators(s, vf, cfg, a.draw, a.depth, a.seed)
    print(f"{a.case}/{a.profile}/{a.checkpoint}: {x.shape[0]:,} of {a.draw:,} states with sign*V > {a.depth}; "
          f"{int(bad.sum())} violate at {vc.integrator} dt {vc.dt} ({time.perf_counter() - start:.0f} s)")
    if not bad.any():
        return
    xb = x[bad]
    print("their V:", " ".join(f"{float(u):.3f}" for u in v[bad]))
    for method, dt in OTHERS:
        cost = rollout_costs(s, vf, xb, dt, vc.chunk, method)
        still = s.is_violation(cost)
        print(f"  {method} dt {dt}: {int(still.sum())} of {xb.shape[0]} still violate; trajectory costs "
              + " ".join(f"{float(c):+.3f}" for c in cost))


if __name__ == "__main__":
    main()
