"""The options every ``reach`` command shares, named once, and the case they resolve to (:class:`Case`).

The CLI (reachcli/cli.py) builds each stage's command from the stage graph with these: the six common options,
the stage's files (:data:`FILES`), ``--out`` and the stage's own flags (:data:`OWN`).
"""

from __future__ import annotations

import inspect
import os
from pathlib import Path
from typing import Annotated, Any

import typer

from reachcli.config import default_config_path, load_config, profiles_of
from reachcli.errors import ReachError
from reachcli.run import graph
from reachcli.run.case import case_name, read_case

# a stage's own flags that set a config key (the rest are its arguments), and each parameter's flag
CONFIG_FLAGS = {"method": "verify.method", "epsilon": "verify.epsilon", "beta": "verify.beta",
                "episodes": "filter.episodes", "filters": "filter.filters"}
FLAGS = {"slice": "--slice", "variants": "--variant", "methods": "--method", "from_time": "--from-time",
         "to_time": "--to-time", "ground_truth": "--ground-truth", **{k: f"--{k}" for k in (
             "shard", "input", "time", "x", "y", "rollouts", "checkpoint", "device", "seed", "system", "shards",
             "gpus", "episodes", "filters", "method", "verify", "labels")},
         **{key: f"--{name}" for name, key in CONFIG_FLAGS.items()}}


def opt(name: str, tp: Any, help: str, default: Any = None, flag: str | None = None) -> inspect.Parameter:
    """A keyword option ``--name`` of a generated command."""
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default,
                             annotation=Annotated[tp, typer.Option(flag or FLAGS.get(name, "--" + name.replace(
                                 "_", "-").rstrip("-")), help=help)])


# the options every case command takes: which case, which settings, which device
COMMON = [opt("system", str | None, "System name, or package.module:ClassName."),
          opt("config", Path | None, "Pipeline YAML (default pipelines/<system>.yaml)."),
          opt("profile", str | None, "Profile of the pipeline file: paper, cpu, smoke."),
          opt("set_", list[str] | None, "Override a config key: --set mpc.samples=50.", flag="--set"),
          opt("seed", int | None, "Random seed (default: the config's)."),
          opt("device", str | None, "cpu or cuda (default: the config's).")]
FILES = {"input": "Input label set (default: the previous stage's file in the case folder).",
         "checkpoint": "Checkpoint to start from or to judge (default: the case folder's).",
         "ground_truth": "Ground truth for MSE / FP / FN (default: the case folder's, where it has one).",
         "verify": "verify.json: its delta and its set (default: the case folder's report of this checkpoint).",
         "labels": "Label set: its points near the slice (default: boot.h5 where the case's plot draws it)."}
OWN = {  # each stage's flags beyond its files and --out
    "gen-mpc": [opt("shard", str | None, "Make shard i of n (i/n); defaults from SLURM_ARRAY_TASK_ID / _COUNT.")],
    "curriculum": [opt("from_time", float | None, "Window start this segment begins at."),
                   opt("to_time", float | None, "Stop once the window is below this t.")],
    "refine": [opt("time", float | None, "Window start (default: the checkpoint's).")],
    "verify": [opt("method", str | None, "scenario (the paper's) or conformal."),
               opt("epsilon", float | None, "Violation rate to certify (verify.epsilon)."),
               opt("beta", float | None, "Confidence 1 - beta (verify.beta).")],
    "filter": [opt("episodes", int | None, "Episodes per filter (filter.episodes)."),
               opt("filters", str | None, "Comma-separated: none,switch,blend,lookahead,mpc.")],
    "plot": [opt("x", str | None, "State on the horizontal axis (default: the case's)."),
             opt("y", str | None, "State on the vertical axis."),
             opt("fix", list[str] | None, "Set a state: --fix K=12, or tie it: --fix x2..x39=x1 (repeatable)."),
             opt("slice", list[str] | None, "A named slice of verify.slices (repeatable; 'all' for every one)."),
             opt("rollouts", int | None, "Draw this many safe-policy rollouts."),
             opt("time", float | None, "Time of the slice (paper clock).")],
}


def main_rank() -> bool:
    """Outside torchrun, or its rank 0: the one that prints what a stage wrote."""
    return os.environ.get("RANK", "0") in ("", "0")


def say(m: str) -> None:
    """A progress or status line (stderr)."""
    typer.echo(m, err=True)


def show(m: str) -> None:
    """What a researcher reads: tables and the wrote lines (stdout, rank 0)."""
    if main_rank():
        typer.echo(m)


class Case:
    """What the common options resolve to: the config, the case's declaration, the folder its artifacts go to
    (resolved on first use, so that a command may first take them from elsewhere: ``reach run FILE``)."""

    def __init__(self, system, config, profile, set_, seed, device, flags: dict | None = None) -> None:
        self.args = [system, config, profile, list(set_ or []), seed, device]
        self.flags, self._cfg = flags, None

    def resolve(self) -> Case:
        if self._cfg is None:
            system, config, profile, sets, seed, device = self.args
            if system is None and config is None:
                raise ReachError("give --system NAME or --config FILE (see 'reach systems')")
            self._cfg = load_config(config, profile, sets, system=system, seed=seed, device=device, flags=self.flags)
            self.name = case_name(config, self._cfg.system)
            self.folder = graph.case_folder(self.name, profile, seed)
            self.source = config if config is not None else default_config_path(self._cfg.system)
            self.spec, self.profile = read_case(self.source), profile
        return self

    @property
    def cfg(self):
        return self.resolve()._cfg

    def __getattr__(self, name: str):  # the resolved attributes, on first read
        if name in ("name", "folder", "source", "spec", "profile") and self.__dict__.get("_cfg") is None:
            return getattr(self.resolve(), name)
        raise AttributeError(name)

    def config_with(self, extra: list[str]):
        """This case's config with more ``--set`` items (a baseline's or a variant's)."""
        system, config, profile, sets, seed, device = self.args
        return Case(system, config, profile, [*sets, *extra], seed, device).cfg

    def start(self, stage: str, out: Path | str) -> None:
        """A stage's first line: what runs, with which profile, where it writes (after the config and the system
        passed their checks, so that a bad one is the only line)."""
        from reachcli.run import distributed
        from reachcli.run.stages.common import build_system

        if stage not in graph.SHARED_STAGES:
            distributed.refuse(stage)
        build_system(self.cfg)
        if not main_rank():
            return
        if self.source is None:
            where = f"the defaults of {self.cfg.system} (no pipeline file)"
        elif self.profile is None:
            offered = ", ".join(profiles_of(self.source)) or "none"
            where = f"no profile: the top-level settings of {self.source} (its profiles: {offered}; see --profile)"
        else:
            where = f"profile {self.profile} of {self.source}"
        say(f"reach {stage}: {self.cfg.system}, {where}, seed {self.cfg.seed}, {self.cfg.device} -> {out}")
