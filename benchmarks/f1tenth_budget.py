"""F1TENTH's budget curve (issue 31, item 4): learned and recovered volume and the filters' collision rates against
the curriculum's steps, from each run's verify.json and filter report; a markdown table and one plot.

    .venv/bin/python benchmarks/f1tenth_budget.py --run 10000=artifacts/f1tenth/cpu \\
        --run 20000=artifacts/f1tenth/cpu-curr2x [--filter-report filter.json] --out benchmarks/f1tenth_budget.png

Each run folder holds verify.json and, where the filters were run on it, a filter report (``--filter-report``,
relative to the folder; default filter.json). A run without one shows no collision rates.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from reachcli.method.certificate import certificate


def read_run(folder: Path, report: str) -> dict:
    verify = json.loads((folder / "verify.json").read_text())
    cert = certificate(verify)  # a failed guarantee shows no recovered volume; an empty set is 0
    row = {"learned": 100 * verify["learned_volume"], "verified": cert.kind,
           "recovered": 0.0 if cert.kind == "empty" else (100 * verify["recovered_volume"] if cert.verified else None)}
    path = folder / report
    if path.exists():
        filters = json.loads(path.read_text())["filters"]
        row.update({f"{name} collisions": 100 * f["collision_rate"] for name, f in filters.items()})
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="STEPS=FOLDER, once per budget")
    ap.add_argument("--filter-report", default="filter.json")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/f1tenth_budget.png"))
    args = ap.parse_args()
    runs = {}
    for item in args.run:
        steps, _, folder = item.partition("=")
        if not steps.isdigit() or not Path(folder, "verify.json").exists():
            print(f"f1tenth_budget: --run {item}: needs STEPS=FOLDER with a verify.json", file=sys.stderr)
            return 2
        runs[int(steps)] = read_run(Path(folder), args.filter_report)
    keys = ["learned", "recovered"] + sorted({k for r in runs.values() for k in r if k.endswith("collisions")})
    print("| curriculum steps | " + " | ".join(f"{k} %" for k in keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for steps in sorted(runs):
        r = runs[steps]
        cells = ["-" if r.get(k) is None else f"{r[k]:.2f}" for k in keys]
        print(f"| {steps} | " + " | ".join(cells) + " |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    xs = sorted(runs)
    for k in ("learned", "recovered"):
        a.plot(xs, [runs[s].get(k) if runs[s].get(k) is not None else float("nan") for s in xs], "o-", label=k)
    a.set(xlabel="curriculum steps", ylabel="% of the on-track box", title="volumes")
    for k in keys[2:]:
        b.plot(xs, [runs[s].get(k, float("nan")) for s in xs], "o-", label=k.replace(" collisions", ""))
    b.set(xlabel="curriculum steps", ylabel="% of episodes", title="collisions", ylim=(-5, 105))
    for ax in (a, b):
        ax.set_xscale("log", base=2)
        ax.legend()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
