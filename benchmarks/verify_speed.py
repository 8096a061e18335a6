"""Verification throughput: rollouts/s of the learned safe policy (quadrotor cpu profile by default), old vs new.

Verification rolls out the policy from 75,683 states (eps 1e-3, beta 1e-16) over [0, T] at the profile's
``verify.dt`` and ``verify.integrator``, in chunks of ``verify.chunk`` states (one chunk here), four rounds per run.
This times the last ``--steps`` steps of such a rollout (from t = T - steps dt: every step costs the same) of a
randomly initialised network of the profile's size, and reports whole rollouts per second (states x steps /
steps per rollout / seconds), wall and CPU time of the process. Each run is a fresh subprocess of the code
under test; ``--ab OLD_TREE`` times another checkout (``git archive HEAD | tar -x -C /tmp/old``) against this
one, interleaved ``--repeats`` times, and prints medians and ratios. ``new eager`` is this checkout with
``REACH_NO_COMPILE=1``; ``new`` compiles the policy step as verification does (its compile time, paid once per
process, is reported apart from the rate). Run:
    .venv/bin/python benchmarks/verify_speed.py --threads 1 --ab /tmp/old
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(a) -> dict:
    sys.path.insert(0, str(a.tree))  # the code under test
    import torch

    from reachcli.config import load_config, scenario_count
    from reachcli.method import valuefn
    from reachcli.method.model import build_model
    from reachcli.method.rollout import policy_rollout, steps_to_end
    from reachcli.method.valuefn import NetworkValueFunction
    from reachcli.run.stages import build_system

    torch.set_num_threads(a.threads)
    cfg = load_config(ROOT / "pipelines" / f"{a.system}.yaml", a.profile)
    s = build_system(cfg)
    torch.manual_seed(0)
    vf = NetworkValueFunction(build_model(s, cfg.model, "cpu"))
    vc = cfg.verify
    n = a.states or scenario_count(vc.epsilon, vc.beta)
    x0 = s.sample_states(n, torch.Generator().manual_seed(1), verify=True)
    big_t = float(s.horizon)
    total = steps_to_end(big_t, 0.0, vc.dt)
    k = min(a.steps, total)
    t0 = big_t - k * vc.dt
    policy_rollout(s, vf, x0[:1000], big_t - vc.dt, vc.dt, vc.integrator)  # warm-up
    compile_s = 0.0
    stepper = getattr(vf, "policy_stepper", None)
    fast = stepper(vc.dt, vc.integrator, n * total) if stepper is not None else None
    if fast is not None:  # compile outside the timing (verify compiles once for its rounds)
        valuefn.COMPILE_WORK = min(valuefn.COMPILE_WORK, n * k)  # the timed part stands for the whole rollout
        w = time.perf_counter()
        fast(0.0, x0[:vf.chunk])
        compile_s = time.perf_counter() - w
    w, c = time.perf_counter(), time.process_time()
    for i in range(0, n, vc.chunk):  # verify's chunks
        policy_rollout(s, vf, x0[i:i + vc.chunk], t0, vc.dt, vc.integrator)
    w, c = time.perf_counter() - w, time.process_time() - c
    return {"states": n, "steps": k, "of": total, "wall_rps": n * k / total / w, "cpu_rps": n * k / total / c,
            "width": cfg.model.width, "dt": vc.dt, "integrator": vc.integrator, "chunk": vc.chunk,
            "compile_s": compile_s, "compiled": fast is not None and not fast.failed}


def run_child(a, tree: Path, eager: bool = False) -> dict:
    env = {**os.environ, "REACH_NO_COMPILE": "1"} if eager else None
    cmd = [sys.executable, __file__, "--child", "--tree", str(tree), "--system", a.system, "--profile", a.profile,
           "--threads", str(a.threads), "--steps", str(a.steps), "--states", str(a.states)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="quadrotor")
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=10, help="time steps timed per rollout (of T / dt)")
    ap.add_argument("--states", type=int, default=0, help="rollouts (default: the scenario count, 75,683)")
    ap.add_argument("--ab", type=Path, help="another checkout to time against this one, interleaved")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tree", type=Path, default=ROOT, help=argparse.SUPPRESS)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a)))
        return
    trees = [("new eager", ROOT, True), ("new", ROOT, False)]
    if a.ab is not None:
        trees.insert(0, ("old", a.ab, False))
    res: dict = {name: [] for name, _, _ in trees}
    for rep in range(a.repeats):
        for name, tree, eager in trees if rep % 2 == 0 else trees[::-1]:
            r = run_child(a, tree, eager)
            res[name].append(r)
            print(f"  repeat {rep + 1}, {name}: {r['wall_rps']:,.0f} rollouts/s wall, {r['cpu_rps']:,.0f} cpu, "
                  f"compiled {r['compiled']} ({r['compile_s']:.1f} s)", file=sys.stderr, flush=True)
    r = res["new"][0]
    print(f"verify rollouts, {a.system} {a.profile} profile (width {r['width']}, dt {r['dt']}, {r['integrator']}, "
          f"chunk {r['chunk']:,}), {r['states']:,} states, {r['steps']} of {r['of']} steps timed, {a.threads} "
          f"thread(s); medians of {a.repeats} interleaved runs")
    med = {k: {m: statistics.median(x[m] for x in v) for m in ("wall_rps", "cpu_rps")} for k, v in res.items()}
    base = med.get("old")
    for name in res:
        m = med[name]
        ratio = (f"   {m['wall_rps'] / base['wall_rps']:.2f}x wall, {m['cpu_rps'] / base['cpu_rps']:.2f}x cpu vs old"
                 if base else "")
        comp = statistics.median(x["compile_s"] for x in res[name])
        print(f"{name:<9} {med[name]['wall_rps']:>7,.0f} rollouts/s wall {med[name]['cpu_rps']:>7,.0f} cpu"
              f"{ratio}" + (f"   (compile {comp:.0f} s, not in the rate)" if comp else ""))


if __name__ == "__main__":
    main()
