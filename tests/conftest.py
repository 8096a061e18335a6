"""Shared fixtures: fast, single-threaded, no progress bars; each case's smoke pipeline made once per run."""

import fcntl
import hashlib
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

os.environ.setdefault("REACH_NO_PROGRESS", "1")
sys.path.insert(0, str(Path(__file__).parent))
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ROOT / "pipelines" / "drone2d.yaml"


@pytest.fixture
def smoke_config():
    from reachcli.config import load_config

    return load_config(PIPELINE, "smoke")


# ---- one smoke pipeline per case, shared --------------------------------------------------------------
def _manifest(folder: Path) -> dict[str, list]:
    """Every file under ``folder`` (stamps included): its size, mtime and content hash."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            st = p.stat()
            out[str(p.relative_to(folder))] = [st.st_size, st.st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest()]
    return out


@dataclass(frozen=True)
class SmokeCase:
    """A case's whole smoke pipeline as ``reach run --config <case> --profile smoke`` (``make <case> PROFILE=smoke``)
    makes it: the folder ``artifacts/<case>/smoke``, the runner's stamps included. Shared by every test of the run:
    read it, or ``copy`` it first to change or extend it."""

    name: str
    folder: Path
    files: dict  # relative path -> [size, mtime_ns, sha256] when made

    def __truediv__(self, name: str) -> Path:
        return self.folder / name

    def copy(self, dst: str | Path) -> Path:
        """The folder copied to ``dst`` (made or merged into), modification times kept: the runner's stamps
        still hold, so a walk there remakes only what a test changes."""
        shutil.copytree(self.folder, dst, dirs_exist_ok=True)
        return Path(dst)

    def check(self) -> None:
        """That no test changed, added or removed a file of the shared folder."""
        now = _manifest(self.folder)
        changed = sorted(k for k in self.files.keys() | now.keys() if self.files.get(k) != now.get(k))
        assert not changed, f"a test changed the shared smoke pipeline {self.folder}: {changed} (copy it first)"


def _config_of(name: str) -> Path:
    for d in ("pipelines", "examples"):
        if (ROOT / d / f"{name}.yaml").is_file():
            return ROOT / d / f"{name}.yaml"
    raise LookupError(f"no pipelines/{name}.yaml or examples/{name}.yaml")


def _make(name: str, root: Path) -> dict:
    """The case's smoke pipeline in ``root/artifacts/<case>/smoke``, as ``reach run --config <case> --profile smoke``
    makes it (the CLI's run command is this walk of the runner), in this process: no interpreter to start."""
    from reachcli.config import load_config
    from reachcli.run import graph, runner
    from reachcli.run.case import read_case

    if root.exists():
        shutil.rmtree(root)  # what an interrupted or failed build left
    path, folder = _config_of(name), root / "artifacts" / name / "smoke"
    spec = read_case(path)
    runner.run(load_config(path, "smoke"), spec, folder, graph.pipeline_targets(spec), log=lambda m: None,
               show=lambda m: None, profile="smoke")
    return {"folder": str(folder), "files": _manifest(folder)}


class SmokeCases:
    """``smoke_case(name)``: the case's :class:`SmokeCase`, made on first use by whichever pytest-xdist worker asks
    first (the others wait for it, under a file lock) and read by all of them: once per run, not once per worker."""

    def __init__(self, root: Path) -> None:
        self.root, self.made = root, {}

    def __call__(self, name: str) -> SmokeCase:
        if name not in self.made:
            self.root.mkdir(parents=True, exist_ok=True)
            record = self.root / f"{name}.json"
            with open(self.root / f"{name}.lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or its process dies
                if not record.exists():
                    try:
                        made = _make(name, self.root / name)
                    except Exception as e:  # said once: the other tests of the case fail at once, not after a build
                        made = {"error": f"{type(e).__name__}: {e}"}
                    record.write_text(json.dumps(made))
                made = json.loads(record.read_text())
                if "error" in made:
                    pytest.fail(f"the shared {name} smoke pipeline could not be made: {made['error']}", pytrace=False)
                self.made[name] = SmokeCase(name, Path(made["folder"]), made["files"])
        self.made[name].check()
        return self.made[name]

    def check(self) -> None:
        for case in self.made.values():
            case.check()


@pytest.fixture(scope="session")
def smoke_case(tmp_path_factory):
    """``smoke_case("drone2d")``: that case's whole smoke pipeline, made once per run and shared read-only."""
    base = tmp_path_factory.getbasetemp()
    cases = SmokeCases((base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "smoke-pipelines")
    yield cases
    cases.check()


@pytest.fixture(autouse=True)
def _shared_smoke_pipelines_unchanged(request):
    """After each test that reads a shared smoke pipeline (itself or through a fixture): it changed nothing there."""
    cases = request.getfixturevalue("smoke_case") if "smoke_case" in request.fixturenames else None
    yield
    if cases is not None:
        cases.check()
