"""The paper's Table III: the pipeline with one training stage left out, each variant trained and verified.

A variant is a name and ``--set`` overrides. Every variant trains from the case's own ``boot.h5`` and is
verified against its ``groundtruth.h5`` where the case has one (both made first if missing; without a ground
truth, as for the quadrotor and the car, the MSE and FP columns are empty). A variant's stage whose config
sections and inputs are the full pipeline's is not retrained: its file is copied from the full
variant (training is deterministic for a seed), e.g. "no finetuning" verifies the full curriculum.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from reachcli.config import Config
from reachcli.errors import ArgumentError
from reachcli.method.certificate import table_fields
from reachcli.run import graph, runner
from reachcli.run.artifacts import write_json
from reachcli.run.case import CaseSpec
from reachcli.run.checkpoint import load_checkpoint
from reachcli.run.graph import output
from reachcli.run.stages import evaluate

VARIANTS = {
    "full": [],
    "no refinement": ["curriculum.refine=false"],
    "no pretraining": ["pretrain.steps=0"],
    "no finetuning": ["finetune.steps=0"],
    "no time curriculum": ["curriculum.time_curriculum=false"],
}
def ablation(make_config: Callable[[list[str]], Config], base: str | Path, variants: list[str] | None = None,
             log=print, case: CaseSpec | None = None) -> list[dict]:
    """Make and verify each variant under ``base/ablation/<variant>`` (a walk of the stage graph with the variant's
    overrides, from the case's own labels and truth); a row per variant, also written to
    ``base/ablation/table.json``."""
    base = Path(base)
    case = case or CaseSpec()
    names = list(variants or VARIANTS)
    for name in names:
        if name not in VARIANTS:
            raise ArgumentError("variants", f"{name!r}: expected some of {list(VARIANTS)}")
    full_cfg = make_config([])
    shared = ["bootstrap", *(["ground-truth"] if graph.has_truth(full_cfg, case) else [])]
    runner.run(full_cfg, case, base, shared, log=log)  # the case's labels and truth, which every variant reads
    full = base / "ablation" / "full"
    rows = []
    for name in names:
        cfg = make_config(VARIANTS[name])
        d = base / "ablation" / name.replace(" ", "_")
        d.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        # a variant's stage with the full variant's sections and inputs is copied from it (training is
        # deterministic for a seed), e.g. "no finetuning" verifies the full curriculum
        runner.run(cfg, case, d, ["verify"], shared={s: base / output(s) for s in shared},
                  reuse_from=[full] if name != "full" else [], log=log)
        report = evaluate.read_report(d / output("verify"))
        trained = sum(float(load_checkpoint(d / output(s)).get("seconds", 0.0))
                      for s in ("pretrain", "curriculum", "finetune") if (d / output(s)).exists())
        rows.append({"variant": name, **variant_fields(report),
                     "seconds": trained + float(report["seconds"]), "this_run_s": time.perf_counter() - t0})
    write_json(base / "ablation" / "table.json", rows)
    return rows


def variant_fields(report: dict) -> dict:
    """A variant's row as read from its verify report: a failed guarantee has no recovered volume, its reason
    instead (:func:`reachcli.method.certificate.table_fields`)."""
    f = table_fields(report)
    return {"recovered": f["recovered_volume"], "mse": (report.get("ground_truth") or {}).get("mse"),
            "fp": f["fp_rate"], "slice": f["slice_recovered"], "verified_set": f["verified_set"],
            "delta": f["delta"], "not_verified": f["not_verified"], "commit": f["commit"], "created": f["created"]}


def format_table(rows: list[dict], slice_name: str = "slice", paper: str | None = None) -> str:
    """The variants' recovered volume, first slice, MSE, FP rate, delta and time."""
    lines = [f"{'training configuration':<24} {'recovered %':>11} {slice_name + ' %':>9} {'MSE':>8} {'FP %':>6} "
             f"{'delta':>8} {'time s':>7}"]
    notes = []
    for r in rows:
        delta = r["verified_set"] if r["delta"] is None else f"{r['delta']:.4f}"
        sl = "-" if r["slice"] is None else f"{100 * r['slice']:.2f}"
        mse = "-" if r["mse"] is None else f"{r['mse']:.4f}"
        fp = "-" if r["fp"] is None else f"{100 * r['fp']:.3f}"
        rec = "-" if r["recovered"] is None else f"{100 * r['recovered']:.2f}"
        lines.append(f"{r['variant']:<24} {rec:>11} {sl:>9} {mse:>8} {fp:>6} {delta:>8} {r['seconds']:>7.0f}")
        if r.get("not_verified"):
            notes.append(f"  {r['variant']}: not verified: {r['not_verified']}")
    return "\n".join(lines + notes + ([paper] if paper else []))
