"""The stages of a case study, once: the file each writes, the files it reads, the config sections it
depends on, and the folder a case's artifacts go to.

The CLI's defaults, the summary, the ablation and the Makefile's stamps all read this table. A
stage's *stamp* (``<folder>/.config/<stage>``) holds the digest of its sections and is rewritten only
when that digest changes, so ``make`` reruns only the stages whose sections an edit touched.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from reachcli.config import Config, digest_of
from reachcli.files import write_bytes

SYSTEM = ("system", "system_params")


@dataclass(frozen=True)
class Stage:
    """One stage: its command, its output file in the case folder, the files it reads, its config sections."""

    name: str
    output: str
    inputs: tuple[str, ...]
    sections: tuple[str, ...]


STAGES = (
    Stage("gen-mpc", "mpc.h5", (), SYSTEM + ("seed", "mpc")),
    Stage("bootstrap", "boot.h5", ("mpc.h5",), SYSTEM + ("bootstrap",)),
    Stage("pretrain", "pretrain.pt", ("boot.h5",), SYSTEM + ("seed", "model", "train", "pretrain")),
    # a curriculum refines its labels (mpc, bootstrap); a finetune rolls out its policy labels (mpc.integrator)
    Stage("curriculum", "curriculum.pt", ("pretrain.pt", "boot.h5"),
          SYSTEM + ("seed", "model", "train", "curriculum", "mpc", "bootstrap")),
    Stage("refine", "refine.h5", ("curriculum.pt",), SYSTEM + ("seed", "mpc", "bootstrap", "curriculum")),
    Stage("finetune", "finetune.pt", ("curriculum.pt",), SYSTEM + ("seed", "model", "train", "finetune", "mpc",
                                                                   "bootstrap")),
    Stage("ground-truth", "groundtruth.h5", (), SYSTEM + ("ground_truth",)),
    Stage("verify", "verify.json", ("finetune.pt", "groundtruth.h5"), SYSTEM + ("seed", "verify")),
    Stage("plot", "plots/training.png", ("verify.json", "finetune.pt"), SYSTEM + ("verify",)),
    Stage("filter", "filter.json", ("finetune.pt", "verify.json"), SYSTEM + ("seed", "filter", "mpc")),
    Stage("compare", "compare.json", ("finetune.pt", "verify.json", "boot.h5"),
          SYSTEM + ("seed", "compare", "mpc", "bootstrap", "model", "train", "pretrain", "curriculum", "finetune",
                    "verify")),
)
BY_NAME = {s.name: s for s in STAGES}
TRAINING = ("pretrain", "curriculum", "finetune")


def output(stage: str) -> str:
    """The file name a stage writes in a case folder."""
    return BY_NAME[stage].output


def stage_digest(config: Config, stage: str) -> str:
    """The hash of the config sections a stage reads: its artifact is stale when this changes."""
    return config.digest(BY_NAME[stage].sections)


def made_with(path: str | Path, config: Config, stage: str) -> bool:
    """Whether the artifact ``path`` (a checkpoint, label set, grid or report) was made with the values the
    config gives the sections ``stage`` reads: its stored config's digest of them equals this config's."""
    path = Path(path)
    if not path.exists():
        return False
    if path.suffix == ".pt":
        from reachcli.checkpoint import load_checkpoint

        stored = load_checkpoint(path).get("config")
    elif path.suffix == ".h5":
        from reachcli.artifacts import read_attrs

        stored = read_attrs(path).get("config")
    else:
        from reachcli.artifacts import read_json

        stored = read_json(path).get("config")
    return isinstance(stored, dict) and digest_of(stored, BY_NAME[stage].sections) == stage_digest(config, stage)


def reusable(path: str | Path, config: Config, stage: str, log=print) -> bool:
    """An existing ``path`` may stand for ``stage``'s output under ``config`` only when :func:`made_with` says so;
    a file made with other settings is logged and remade (a table's row then names the config that trained it)."""
    if not Path(path).exists():
        return False
    if made_with(path, config, stage):
        return True
    log(f"{path}: made with other values of the {stage} stage's config sections than this run's: remaking it")
    return False


def case_folder(case: str, profile: str | None, seed: int | None = None, root: str | Path = "artifacts") -> Path:
    """``artifacts/<case>/<profile>[-seed<N>]``: the Makefile's layout (``default`` without a profile)."""
    name = (profile or "default") + (f"-seed{seed}" if seed is not None else "")
    return Path(root) / case / name


def write_stamps(config: Config, folder: str | Path) -> list[str]:
    """Rewrite ``<folder>/.config/<stage>`` where the stage's digest changed; the stages whose stamp changed."""
    d = Path(folder) / ".config"
    d.mkdir(parents=True, exist_ok=True)
    data = config.to_dict()
    changed = []
    for st in STAGES:
        text = json.dumps({"digest": stage_digest(config, st.name),
                           "sections": {k: data[k] for k in st.sections}}, sort_keys=True, indent=1) + "\n"
        path = d / st.name
        if path.exists() and path.read_text() == text:
            continue
        write_bytes(path, text.encode())
        changed.append(st.name)
    return changed
