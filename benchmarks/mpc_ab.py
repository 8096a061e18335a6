"""gen-mpc A/B: another version of reachcli/method/labels/mpc.py against the working tree's, in one process,
interleaved.

The other version (default: ``git show HEAD:reachcli/method/labels/mpc.py``) is loaded as a module of its own that
imports the rest of reachcli as it is. Each round runs A then B (alternating which goes first) on the same
settings: ``--states`` states in one batch, every state at the full horizon (as ``mpc_speed.py --sizes
-1000``), the top-level settings of ``pipelines/<system>.yaml``. Prints every time, the medians in states/s
and the ratio B / A. The machine is shared: compare only the ratios of one run. Run:
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/mpc_ab.py --system drone2d --threads 1 --repeats 3
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def load_version(rev: str | None, path: str | None):
    """The module of ``path``, or of ``git show REV:reachcli/method/labels/mpc.py``, as ``mpc_ab_other``."""
    if path is None:
        src = subprocess.run(["git", "show", f"{rev}:reachcli/method/labels/mpc.py"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout
        tmp = tempfile.NamedTemporaryFile("w", suffix="_mpc_other.py", delete=False)
        tmp.write(src)
        tmp.close()
        path = tmp.name
    spec = importlib.util.spec_from_file_location("mpc_ab_other", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="drone2d")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--states", type=int, default=1000)
    ap.add_argument("--rev", default="HEAD", help="git revision of version A")
    ap.add_argument("--old", help="a file to use as version A instead of --rev")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--b-set", action="append", default=[], metavar="NAME=0|1",
                    help="switch a private flag of version B (_FUSED, _REUSE), e.g. --b-set _REUSE=0 (repeatable)")
    ap.add_argument("--json", help="also write the times here")
    a = ap.parse_args()

    import torch

    from reachcli.config import load_config
    from reachcli.method.labels import mpc as new
    from reachcli.run.stages import build_system

    torch.set_num_threads(a.threads)
    for item in a.b_set:
        name, value = item.split("=")
        if not hasattr(new, name):
            raise SystemExit(f"version B has no flag {name}")
        setattr(new, name, bool(int(value)))
    old = load_version(a.rev, a.old)
    cfg = load_config(ROOT / "pipelines" / f"{a.system}.yaml", None,
                      [f"mpc.num_states={a.states}", f"mpc.batch_size={a.states}"], device=a.device)
    s = build_system(cfg)
    warm = cfg.mpc.__class__(**{**cfg.mpc.__dict__, "num_states": 20, "batch_size": 20})
    versions = {"A": old, "B": new}
    for mod in versions.values():
        mod.generate(s, warm, 0, a.device)
    times: dict[str, list[float]] = {"A": [], "B": []}
    labels = {}
    for r in range(a.repeats):
        for name in ("AB" if r % 2 == 0 else "BA"):
            t0 = time.perf_counter()
            res = versions[name].generate(s, cfg.mpc, cfg.seed, a.device)
            times[name].append(time.perf_counter() - t0)
            labels[name] = res["v"]
            print(f"round {r} {name}: {times[name][-1]:.3f} s", flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"gen-mpc {a.system}, {a.states} states at the full T, {a.threads} thread(s), {a.repeats} rounds")
    b_label = "B (working tree" + "".join(f", {x}" for x in a.b_set) + ")"
    for k, label in (("A", f"A ({a.old or a.rev})"), ("B", b_label)):
        print(f"  {label:<40} median {med[k]:.3f} s  {a.states / med[k]:>8,.0f} states/s")
    print(f"  B / A speed: {med['A'] / med['B']:.2f}x;  mean label A {labels['A'].mean():.4f}, "
          f"B {labels['B'].mean():.4f}")
    if a.json:
        Path(a.json).write_text(json.dumps({"system": a.system, "threads": a.threads, "states": a.states,
                                            "times": times, "median": med}))


if __name__ == "__main__":
    main()
