"""The paper's Table III: the pipeline with one training stage left out, each variant trained and verified.

A variant is a name and ``--set`` overrides. Every variant trains from the case's own ``boot.h5`` and is
verified against its ``groundtruth.h5`` where the case has one (both made first if missing; without a ground
truth, as for the quadrotor and the car, the MSE and FP columns are empty). A variant's stage whose config
sections and inputs are the full pipeline's is not retrained: its file is copied from the full
variant (training is deterministic for a seed), e.g. "no finetuning" verifies the full curriculum.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path

from reachcli.artifacts import write_json
from reachcli.certificate import table_fields
from reachcli.checkpoint import load_checkpoint, metrics_path
from reachcli.config import Config
from reachcli.errors import ArgumentError
from reachcli.pipeline import output, reusable, stage_digest
from reachcli.stages import data, evaluate, training

VARIANTS = {
    "full": [],
    "no refinement": ["curriculum.refine=false"],
    "no pretraining": ["pretrain.steps=0"],
    "no finetuning": ["finetune.steps=0"],
    "no time curriculum": ["curriculum.time_curriculum=false"],
}
PAPER = {  # the paper's Table III (recovered volume); the drone's "no refinement" from its Sec. IV-A
    "drone2d": "paper (vertical drone): full 24.62%, no finetuning 24.37%, no pretraining 24.00%, no time curriculum "
               "23.50%; no refinement 20.04% (MSE 0.2285)",
    "quadrotor": "paper (quadrotor): full 93.69%, no finetuning 93.18%, no pretraining 93.87%, no time curriculum "
                 "0.00%",
    "f1tenth": "paper (F1Tenth): full 76.08%, no finetuning 66.53%, no pretraining 65.61%, no time curriculum 0.00%",
}


def _reuse(cfg: Config, full_cfg: Config, d: Path, full: Path) -> None:
    """Copy the full variant's training files that this variant would make the same (same sections and inputs)."""
    same = True
    for stage in ("pretrain", "curriculum", "finetune"):
        same = same and stage_digest(cfg, stage) == stage_digest(full_cfg, stage)
        src, dst = full / output(stage), d / output(stage)
        if same and src.exists() and not dst.exists():
            shutil.copy2(src, dst)
            if metrics_path(src).exists():
                shutil.copy2(metrics_path(src), metrics_path(dst))


def _train_and_verify(cfg: Config, base: Path, d: Path, gt: Path | None, log) -> dict:
    """The variant's training stages and its verify report, each reused only where it was made with this
    variant's values of its stage's sections and nothing before it was remade (else remade, and logged)."""
    boot = base / output("bootstrap")
    init, remade = None, False
    if cfg.pretrain.steps > 0:
        init = d / output("pretrain")
        if not reusable(init, cfg, "pretrain", log):
            training.pretrain(cfg, boot, init)
            remade = True
    cur = d / output("curriculum")
    if remade or not reusable(cur, cfg, "curriculum", log):
        training.curriculum(cfg, boot, init, cur)
        remade = True
    model = cur
    if cfg.finetune.steps > 0:
        model = d / output("finetune")
        if remade or not reusable(model, cfg, "finetune", log):
            training.finetune(cfg, cur, model)
            remade = True
    vj = d / output("verify")
    if not remade and vj.exists() and vj.stat().st_mtime > model.stat().st_mtime:
        old = evaluate.read_report(vj)  # a rerun verifies only what changed
        same_truth = (old.get("ground_truth") or {}).get("file") == (str(gt) if gt is not None else None)
        if old.get("config_digest") == cfg.digest() and same_truth:
            return old
    return evaluate.verify(cfg, model, vj, None, gt, log=log)


def ablation(make_config: Callable[[list[str]], Config], base: str | Path, variants: list[str] | None = None,
             log=print) -> list[dict]:
    """Train and verify each variant under ``base/ablation/<variant>``; a row per variant, also written to
    ``base/ablation/table.json``."""
    base = Path(base)
    names = list(variants or VARIANTS)
    for name in names:
        if name not in VARIANTS:
            raise ArgumentError("variants", f"{name!r}: expected some of {list(VARIANTS)}")
    full_cfg = make_config([])
    if not (base / output("bootstrap")).exists():
        data.gen_mpc(full_cfg, base / output("gen-mpc"))
        data.bootstrap(full_cfg, base / output("gen-mpc"), base / output("bootstrap"))
    gt = base / output("ground-truth")
    if not gt.exists() and data.has_ground_truth(full_cfg):
        data.ground_truth(full_cfg, gt)
    gt = gt if gt.exists() else None
    full = base / "ablation" / "full"
    rows = []
    for name in names:
        cfg = make_config(VARIANTS[name])
        d = base / "ablation" / name.replace(" ", "_")
        d.mkdir(parents=True, exist_ok=True)
        if name != "full":
            _reuse(cfg, full_cfg, d, full)
        t0 = time.perf_counter()
        report = _train_and_verify(cfg, base, d, gt, log)
        trained = sum(float(load_checkpoint(d / output(s)).get("seconds", 0.0))
                      for s in ("pretrain", "curriculum", "finetune") if (d / output(s)).exists())
        rows.append({"variant": name, **variant_fields(report),
                     "seconds": trained + float(report["seconds"]), "this_run_s": time.perf_counter() - t0})
    write_json(base / "ablation" / "table.json", rows)
    return rows


def variant_fields(report: dict) -> dict:
    """A variant's row as read from its verify report: a failed guarantee has no recovered volume, its reason
    instead (:func:`reachcli.certificate.table_fields`)."""
    f = table_fields(report)
    return {"recovered": f["recovered_volume"], "mse": (report.get("ground_truth") or {}).get("mse"),
            "fp": f["fp_rate"], "slice": f["slice_recovered"], "verified_set": f["verified_set"],
            "delta": f["delta"], "not_verified": f["not_verified"], "commit": f["commit"], "created": f["created"]}


def format_table(rows: list[dict], slice_name: str = "slice", system: str = "drone2d") -> str:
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
    return "\n".join(lines + notes + ([PAPER[system]] if system in PAPER else []))
