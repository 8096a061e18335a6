"""A case declared once: the ``case:`` section of its pipeline YAML (which truth, plot slices and what they draw, the
safety filter's nominal controller and start states, the paper's numbers) and where a case's file is found by name.

The section describes how a case is run and shown, not a number it computes: it is not part of the
:class:`~reachcli.config.Config` (so no artifact's config or digest holds it) and profiles cannot change it.
What a case draws and drives beyond its system is named as ``module:function``: plain functions that take the
system, kept in the system's own module (``systems.f1tenth:pure_pursuit``); each is imported once, when the
section is read, and a name that does not import is refused in one line naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from reachcli.config import REPO_ROOT, read_yaml
from reachcli.errors import ReachError
from reachcli.schema import ConfigError, build
from systems import import_here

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
    # module:function (system, x, y) -> (image [H, W], extent (left, right, bottom, top)) or None: a map under a slice
    background: str | None = None
    obstacles: str | None = None  # module:function (system, x, y) -> [(centre x, centre y, radius)]: circles drawn

    def check(self, prefix: str) -> None:
        for key in ("background", "obstacles"):
            load_function(getattr(self, key), prefix + key)


@dataclass
class FilterSpec:
    """The safety-filter stage (``reach filter``): the controller it filters, where its episodes start, and whether
    the case's pipeline ends with it."""

    nominal: str | None = None  # module:function (system) -> controller (t [B], x [B, n]) -> u [B, m]
    # module:function (system, n, generator, device) -> [n, state_dim] candidate starts (default: uniform in the box)
    start_states: str | None = None
    pipeline: bool = False  # the pipeline (make <case>, reach run) ends with `reach filter`

    def check(self, prefix: str) -> None:
        for key in ("nominal", "start_states"):
            load_function(getattr(self, key), prefix + key)
        if self.pipeline and self.nominal is None:
            raise ConfigError(prefix + "nominal", f"is missing: the pipeline ends with the filter ({prefix}pipeline), "
                                                  f"which needs a nominal controller ({NOMINAL})")


@dataclass
class PaperSpec:
    """The paper's numbers printed beside ours: Table II by method, Table III as one line."""

    compare: dict[str, str] = field(default_factory=dict)
    ablation: str | None = None


@dataclass
class CaseSpec:
    """How a case is run and shown: its truth, its plot, its safety filter, the paper's numbers."""

    truth: Literal["auto", "none"] = "auto"  # auto: a grid up to 4-D or the system's decomposition; none: no truth
    plot: PlotSpec = field(default_factory=PlotSpec)
    filter: FilterSpec = field(default_factory=FilterSpec)
    paper: PaperSpec = field(default_factory=PaperSpec)
    source: str | None = None  # the file it was read from, for errors (read_case sets it; not a key of the section)

    def function(self, key: str, need: str | None = None) -> Callable | None:
        """The function ``case.<key>`` names (``filter.nominal``, ``plot.background``, ...), None where it names none;
        with ``need`` (what needs it), a one-line error naming the file and the key instead of None."""
        section, name = key.split(".")
        path = getattr(getattr(self, section), name)
        where = self.source or "no pipeline file"
        if path is None and need is not None:
            raise ReachError(f"{where}: config key 'case.{key}' is missing: {need}")
        try:
            return load_function(path, f"case.{key}")
        except ConfigError as e:
            raise ReachError(f"{where}: {e}") from None

    def scenery(self, system, xdim: str, ydim: str) -> tuple[Any, list[tuple[float, float, float]]]:
        """What the case's plots draw on an x-y slice beside the problem's sets: ``(background, circles)``, the map
        under it (``plot.background``: an image and its extent, or None) and the circles on it (``plot.obstacles``)."""
        under, circles = self.function("plot.background"), self.function("plot.obstacles")
        return (under(system, xdim, ydim) if under else None), (list(circles(system, xdim, ydim)) if circles else [])


NOMINAL = "module:function, a function (system) -> controller (t, x) -> u"
NEED_NOMINAL = f"no nominal controller for the safety filter (name one: {NOMINAL})"


@functools.cache
def _load(path: str) -> Callable:
    module, sep, name = path.partition(":")
    if not (sep and module and name):
        raise LookupError(f"must be module:function, got {path!r}")
    try:
        fn = getattr(import_here(module), name, None)
    except Exception as e:  # noqa: BLE001 - a module that does not import, for whatever reason, is one line
        raise LookupError(f"names {path!r}, whose module does not import ({type(e).__name__}: {e})") from None
    if not callable(fn):
        raise LookupError(f"names {path!r}: {module} has no function {name!r}")
    return fn


def load_function(path: str | None, key: str) -> Callable | None:
    """The function ``module:name`` names (None for None), imported once (the module from the current folder first,
    as a system's is); a :class:`ConfigError` naming ``key`` where it does not import."""
    if path is None:
        return None
    try:
        return _load(path)
    except LookupError as e:
        raise ConfigError(key, str(e)) from None


def read_case(path: str | Path | None) -> CaseSpec:
    """The ``case:`` section of a pipeline file (defaults without a file or a section), its functions imported."""
    if path is None:
        return CaseSpec()
    data = read_yaml(Path(path))
    for name, prof in (data.get("profiles") or {}).items():
        if isinstance(prof, dict) and "case" in prof:
            raise ReachError(f"{path}: profile {name!r} sets 'case', which describes the case for every profile; "
                             "move it to the top level")
    section = data.get("case") or {}
    try:
        if not isinstance(section, dict):
            raise ConfigError("case", f"must be a mapping, got {section!r}")
        if "source" in section:
            raise ConfigError("case.source", "does not exist")
        return dataclasses.replace(build(CaseSpec, section, "case."), source=str(path))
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
