"""A case declared once: the ``case:`` section of its pipeline YAML (which truth, plot slices, filter, the paper's
numbers) and where a case's file is found by name.

The section describes how a case is run and shown, not a number it computes: it is not part of the
:class:`~reachcli.config.Config` (so no artifact's config or digest holds it) and profiles cannot change it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from reachcli.config import REPO_ROOT, read_yaml
from reachcli.errors import ReachError
from reachcli.schema import ConfigError, build

CASE_DIRS = ("pipelines", "examples")  # where `make <case>` and `reach run` look for <case>.yaml


@dataclass
class PlotSpec:
    """The plot stage's arguments for this case (``reach plot``'s flags)."""

    x: str | None = None  # state on the horizontal axis (default: the first)
    y: str | None = None  # on the vertical axis (default: the second)
    fix: dict[str, Any] = field(default_factory=dict)  # states set (K: 12) or tied (x2..x39: x1)
    slices: list[str] = field(default_factory=list)  # named slices of verify.slices; ["all"] for every one
    rollouts: int = 0  # safe-policy rollouts drawn on each slice
    labels: bool = False  # draw the case's label set (boot.h5) near the slice


@dataclass
class PaperSpec:
    """The paper's numbers printed beside ours: Table II by method, Table III as one line."""

    compare: dict[str, str] = field(default_factory=dict)
    ablation: str | None = None


@dataclass
class CaseSpec:
    """How a case is run and shown: its truth, its plot, whether the pipeline ends with the safety filter."""

    truth: Literal["auto", "none"] = "auto"  # auto: a grid up to 4-D or the system's decomposition; none: no truth
    plot: PlotSpec = field(default_factory=PlotSpec)
    filter: bool = False  # the pipeline also runs `reach filter` (the system needs a nominal controller)
    paper: PaperSpec = field(default_factory=PaperSpec)


def read_case(path: str | Path | None) -> CaseSpec:
    """The ``case:`` section of a pipeline file (defaults without a file or a section)."""
    if path is None:
        return CaseSpec()
    data = read_yaml(Path(path))
    for name, prof in (data.get("profiles") or {}).items():
        if isinstance(prof, dict) and "case" in prof:
            raise ReachError(f"{path}: profile {name!r} sets 'case', which describes the case for every profile; "
                             "move it to the top level")
    try:
        return build(CaseSpec, data.get("case") or {}, "case.")
    except ConfigError as e:
        raise ReachError(f"{path}: {e}") from None


def find_config(case: str) -> Path:
    """``pipelines/<case>.yaml`` or ``examples/<case>.yaml`` (the first that exists), relative to the checkout
    where it lies there; a clear error naming both places otherwise."""
    for d in CASE_DIRS:
        for root in (Path.cwd(), REPO_ROOT):
            path = root / d / f"{case}.yaml"
            if path.is_file():
                return path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path
    raise ReachError(f"case {case!r}: no {' or '.join(f'{d}/{case}.yaml' for d in CASE_DIRS)}")


def case_name(config_path: str | Path | None, system: str) -> str:
    """A case's name: its pipeline file's stem, else the system's name made a folder name."""
    return Path(config_path).stem if config_path is not None else system.replace(":", "_").replace(".", "_")


def all_cases() -> list[str]:
    """Every case with a file under pipelines/ or examples/ of the checkout."""
    return sorted({p.stem for d in CASE_DIRS for p in (REPO_ROOT / d).glob("*.yaml")})
