"""Stages: ``(config, input paths, output path) -> output path``; each validates, writes atomically.

One function per command; the CLI is a thin layer over them and tests call them directly.
"""

from reachcli.report import summary
from reachcli.stages.ablation import ablation
from reachcli.stages.common import build_system, resolve_device
from reachcli.stages.data import bootstrap, gen_mpc, ground_truth, merge, parse_shard
from reachcli.stages.evaluate import plot, read_report, verify
from reachcli.stages.filter import run_filter
from reachcli.stages.training import curriculum, finetune, pretrain, refine

__all__ = ["ablation", "bootstrap", "build_system", "curriculum", "finetune", "gen_mpc", "ground_truth", "merge",
           "parse_shard", "plot", "pretrain", "read_report", "refine", "resolve_device", "run_filter", "summary",
           "verify"]
