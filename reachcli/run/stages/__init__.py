"""Stages: ``(config, input paths, output path) -> output path``; each validates, writes atomically.

One function per command; the CLI is a thin layer over them and tests call them directly.
"""

from reachcli.run.report import summary
from reachcli.run.stages.ablation import ablation
from reachcli.run.stages.common import build_system, resolve_device
from reachcli.run.stages.data import bootstrap, gen_mpc, ground_truth, merge, parse_shard
from reachcli.run.stages.evaluate import plot, read_report, verify
from reachcli.run.stages.filter import run_filter
from reachcli.run.stages.training import curriculum, finetune, pretrain, refine

__all__ = ["ablation", "bootstrap", "build_system", "curriculum", "finetune", "gen_mpc", "ground_truth", "merge",
           "parse_shard", "plot", "pretrain", "read_report", "refine", "resolve_device", "run_filter", "summary",
           "verify"]
