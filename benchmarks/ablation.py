"""Ablation of the training stages (the paper's Table III) on drone2d: recovered volume and MSE.

Variants: the full pipeline, without refinement, without pretraining, without finetuning, without
the time curriculum; each trains from the pipeline's own boot.h5 and is verified against its
groundtruth.h5 (both made first if missing). A stage that a variant's overrides cannot change is
copied from the full variant (e.g. "no finetuning" verifies the full run's curriculum checkpoint).
Artifacts go to artifacts/drone2d/<profile>/ablation/.
Run:  make drone2d-ablation   or   .venv/bin/python benchmarks/ablation.py --profile cpu [--variants full ...]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from reachcli import stages
from reachcli.config import load_config

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "full": [],
    "no refinement": ["curriculum.refine=false"],
    "no pretraining": ["pretrain.steps=0"],
    "no finetuning": ["finetune.steps=0"],
    "no time curriculum": ["curriculum.time_curriculum=false"],
}


# the config sections each stage's output depends on beyond the labels (a variant whose overrides
# touch none of them reuses the full pipeline's file: training is deterministic for a seed)
STAGE_SECTIONS = {"pretrain.pt": ("pretrain.",), "curriculum.pt": ("pretrain.", "curriculum."),
                  "finetune.pt": ("pretrain.", "curriculum.", "finetune.")}


def reuse_from_full(name: str, d: Path, base: Path) -> None:
    """Copy the full variant's stage files that this variant's overrides cannot change."""
    full = base / "ablation" / "full"
    for fname, sections in STAGE_SECTIONS.items():
        src = full / fname
        if name == "full" or not src.exists() or (d / fname).exists():
            continue
        if any(o.startswith(sections) for o in VARIANTS[name]):
            continue
        shutil.copy2(src, d / fname)
        log = src.with_name(src.stem + ".metrics.jsonl")
        if log.exists():
            shutil.copy2(log, d / log.name)


def stage_seconds(d: Path) -> float:
    """Training time recorded in the variant's checkpoints (copied ones included)."""
    from reachcli.train import load_checkpoint

    return sum(float(load_checkpoint(d / f).get("seconds", 0.0)) for f in STAGE_SECTIONS if (d / f).exists())


def run_variant(name: str, profile: str, base: Path, seed: int) -> dict:
    overrides = VARIANTS[name]
    cfg = load_config(ROOT / "pipelines" / "drone2d.yaml", profile, overrides, seed=seed)
    d = base / "ablation" / name.replace(" ", "_")
    d.mkdir(parents=True, exist_ok=True)
    reuse_from_full(name, d, base)
    log = d / "log.txt"
    t0 = time.perf_counter()
    boot = base / "boot.h5"
    init = None
    if cfg.pretrain.steps > 0:
        init = d / "pretrain.pt"
        if not init.exists():
            stages.pretrain(cfg, boot, init)
    cur = d / "curriculum.pt"
    if not cur.exists():
        stages.curriculum(cfg, boot, init, cur)
    model = cur
    if cfg.finetune.steps > 0:
        model = d / "finetune.pt"
        if not model.exists():
            stages.finetune(cfg, cur, model)
    vj = d / "verify.json"
    if vj.exists() and vj.stat().st_mtime > model.stat().st_mtime:  # a rerun verifies only what changed
        report = json.loads(vj.read_text())
    else:
        with log.open("w") as f:
            report = stages.verify(cfg, model, vj, None, base / "groundtruth.h5", log=lambda m: print(m, file=f))
    gt = report["ground_truth"]
    k12 = report["slices"].get("K=12", {})
    return {"variant": name, "recovered": report["recovered_volume"], "mse": gt["mse"], "fp": gt["fp_rate"],
            "k12": k12.get("recovered_volume"), "delta": report["delta"],
            "seconds": stage_seconds(d) + float(report["seconds"]), "this_run_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    a = ap.parse_args()
    base = ROOT / "artifacts" / "drone2d" / a.profile
    cfg = load_config(ROOT / "pipelines" / "drone2d.yaml", a.profile, seed=a.seed)
    if not (base / "boot.h5").exists():
        stages.gen_mpc(cfg, base / "mpc.h5")
        stages.bootstrap(cfg, base / "mpc.h5", base / "boot.h5")
    if not (base / "groundtruth.h5").exists():
        stages.ground_truth(cfg, base / "groundtruth.h5")
    rows = [run_variant(v, a.profile, base, a.seed) for v in a.variants]
    (base / "ablation" / "table.json").write_text(json.dumps(rows, indent=2))
    print(f"drone2d ablation, profile {a.profile}, seed {a.seed} (paper Table III: full 24.62%, no finetuning "
          "24.37%, no pretraining 24.00%, no time curriculum 23.50%; no refinement: 20.04%, MSE 0.2285)")
    print(f"{'training configuration':<24} {'recovered %':>11} {'K=12 %':>7} {'MSE':>8} {'FP %':>6} {'delta':>8} "
          f"{'time s':>7}")  # training + verify
    for r in rows:
        delta = "empty" if r["delta"] is None else f"{r['delta']:.4f}"
        k12 = "-" if r["k12"] is None else f"{100 * r['k12']:.2f}"
        print(f"{r['variant']:<24} {100 * r['recovered']:>11.2f} {k12:>7} {r['mse']:>8.4f} {100 * r['fp']:>6.3f} "
              f"{delta:>8} {r['seconds']:>7.0f}")


if __name__ == "__main__":
    main()
