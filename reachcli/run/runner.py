"""The one runner of the stage graph: what is stale, for every caller (``reach run``/``make``, ``reach compare``'s
baselines, ``reach ablation``'s variants).

A stage's output is up to date when its stamp ``<folder>/.graph/<stage>.json`` holds the key of this run: the hash
of the config sections the stage reads and of the contents of the files it reads. An edit to one section reruns
the stages that read it and those after them, and nothing else; a remade input with the same bytes reruns
nothing. An artifact made before stamps existed (or by hand) is adopted where its stored config gives the stage's
sections this run's values.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from reachcli.config import Config, digest_of
from reachcli.errors import ReachError
from reachcli.run.case import CaseSpec
from reachcli.run.files import write_bytes
from reachcli.run.graph import BY_NAME, Graph, StageCall, output, stage_digest


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _stamp_path(folder: Path, stage: str) -> Path:
    return folder / ".graph" / f"{stage}.json"


def _read_stamp(folder: Path, stage: str) -> dict | None:
    path = _stamp_path(folder, stage)
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _fingerprint(path: Path, stamp: dict | None) -> str:
    """A file's content hash, from the stamp of the stage that wrote it where the file is unchanged since."""
    st = path.stat()
    rec = (stamp or {}).get("output") or {}
    if rec.get("size") == st.st_size and rec.get("mtime_ns") == st.st_mtime_ns and rec.get("sha256"):
        return rec["sha256"]
    return _sha256(path)


def made_with(path: str | Path, config: Config, stage: str) -> bool:
    """Whether the artifact ``path`` (a checkpoint, label set, grid or report) was made with the values the
    config gives the sections ``stage`` reads: its stored config's digest of them equals this config's."""
    from reachcli.run.artifacts import read_attrs, read_json
    from reachcli.run.checkpoint import load_checkpoint

    path = Path(path)
    read = {".pt": lambda p: load_checkpoint(p), ".h5": read_attrs, ".json": read_json}.get(path.suffix)
    if not path.exists() or read is None:
        return False
    try:
        stored = read(path).get("config")
    except ReachError:  # unreadable (truncated, foreign): remade
        return False
    return isinstance(stored, dict) and digest_of(stored, BY_NAME[stage].sections) == stage_digest(config, stage)


def key_of(g: Graph, stage: str) -> dict:
    """What a stage's output depends on: its sections' digest and its inputs' content hashes."""
    inputs = {}
    for param, up in sorted(g.reads(stage).items()):
        p = g.path(up)
        if not p.exists():
            raise ReachError(f"{p}: missing, and the {stage} stage reads it (--{param.replace('_', '-')})")
        made = _read_stamp(p.parents[len(Path(output(up)).parts) - 1], up)  # the folder the stage wrote into
        inputs[param] = {"path": str(p), "sha256": _fingerprint(p, made)}
    return {"stage": stage, "digest": stage_digest(g.config, stage), "inputs": inputs}


def up_to_date(g: Graph, stage: str, key: dict, log: Callable[[str], None]) -> bool:
    """Whether the stage's output exists with this key (an unstamped one: adopted where its stored config matches)."""
    out = g.folder / output(stage)
    if not out.exists():
        return False
    old = _read_stamp(g.folder, stage)
    st, rec = out.stat(), (old or {}).get("output") or {}
    if (rec.get("size"), rec.get("mtime_ns")) != (st.st_size, st.st_mtime_ns):
        old = None  # the file is not the one stamped: written by hand since
    if old is None:  # made before stamps (or by hand): adopted where its stored config matches
        if made_with(out, g.config, stage):
            write_stamp(g, stage, key)
            log(f"{out}: made with this config's values of the {stage} stage's sections: kept")
            return True
        return False
    if old.get("key") == _key_hash(key):
        return True
    why = "its config sections changed" if old.get("digest") != key["digest"] else "an input changed"
    log(f"{out}: {why} since it was made: remaking it")
    return False


def write_stamp(g: Graph, stage: str, key: dict) -> None:
    """Record that the stage's output in ``g.folder`` was made under ``key`` (with the output's own hash)."""
    out = g.folder / output(stage)
    st = out.stat()
    rec = {"key": _key_hash(key), **key,
           "output": {"path": str(out), "sha256": _sha256(out), "size": st.st_size, "mtime_ns": st.st_mtime_ns}}
    write_bytes(_stamp_path(g.folder, stage), (json.dumps(rec, indent=1, sort_keys=True) + "\n").encode())


def copy_equal(g: Graph, stage: str, key: dict, sources: Sequence[Path], log: Callable[[str], None]) -> bool:
    """Copy the stage's output from a folder whose stamp has the same key (same sections, same input bytes):
    training is deterministic for a seed, so the copy is the file this run would make."""
    from reachcli.run.checkpoint import metrics_path

    for src_folder in sources:
        old = _read_stamp(Path(src_folder), stage)
        src = Path(src_folder) / output(stage)
        if old is None or old.get("key") != _key_hash(key) or not src.exists():
            continue
        if _sha256(src) != old["output"]["sha256"]:
            continue
        dst = g.folder / output(stage)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)
        if metrics_path(src).exists():
            shutil.copy2(metrics_path(src), metrics_path(dst))
        write_stamp(g, stage, key)
        log(f"{dst}: the same as {src} (same config sections and inputs): copied")
        return True
    return False


def _key_hash(key: dict) -> str:
    """The key of a stage's output: its sections' digest and its inputs' bytes (not where they lie, so that a
    variant's stage equal to another folder's has that one's key)."""
    contents = {param: rec["sha256"] for param, rec in key["inputs"].items()}
    return hashlib.sha256(json.dumps([key["stage"], key["digest"], contents], sort_keys=True).encode()).hexdigest()[:16]


def run(config: Config, case: CaseSpec, folder: str | Path, targets: Sequence[str], *,
        shared: Mapping[str, Path] | None = None, model: str | None = None, reuse_from: Sequence[Path] = (),
        log: Callable[[str], None] = print, show: Callable[[str], None] | None = None,
        announce: Callable[[str, Path], None] | None = None, profile: str | None = None) -> list[str]:
    """Make ``targets`` (stage names) in ``folder`` and whatever they need that is missing or stale, in order;
    the names of the stages that ran. ``shared`` files stand for their stages (made elsewhere, never run here);
    ``reuse_from`` folders are searched for an equal stage output to copy instead of running it."""
    g = Graph(config, case, Path(folder), dict(shared or {}), model)
    ran = []
    for stage in g.order(targets):
        k = key_of(g, stage)
        if up_to_date(g, stage, k, log):
            log(f"{g.folder / output(stage)}: up to date")
            continue
        if copy_equal(g, stage, k, reuse_from, log):
            continue
        out = g.folder / output(stage)
        if announce is not None:
            announce(stage, out)
        inputs = {param: g.path(up) for param, up in g.reads(stage).items()}
        BY_NAME[stage].run(StageCall(config, case, g.folder, inputs, out, log, {}, show or log, profile))
        write_stamp(g, stage, k)
        (show or log)(f"wrote {out}: {BY_NAME[stage].summary(out)}")
        ran.append(stage)
    return ran


def run_one(config: Config, case: CaseSpec, folder: str | Path, stage: str, given: Mapping[str, Path | None],
            out: Path, args: Mapping | None = None, *, log: Callable[[str], None] = print,
            show: Callable[[str], None] = print, profile: str | None = None) -> Path:
    """One stage's command: run it now on the files ``given`` (its flags) and, for those not given, its walk's files
    in ``folder`` that exist (a required one even when missing, for the stage to name it), except that a given file
    is not joined by the folder's report (``verify``) or labels (``input``): they may be of another checkpoint. It
    stamps nothing, so the next walk remakes a hand-run stage's output unless its stored config matches."""
    st = BY_NAME[stage]
    inputs = {k: Path(v) for k, v in given.items() if v is not None}
    chosen = bool(inputs)
    for param, up in st.reads(config, case).items():
        if param in inputs or (chosen and param in ("verify", "input")):
            continue  # a given file's own report and labels are not the folder's
        path = Path(folder) / output(up)
        if path.exists() or param in st.required:
            inputs[param] = path
    st.run(StageCall(config, case, Path(folder), inputs, Path(out), log, dict(args or {}), show, profile))
    show(f"wrote {out}: {st.summary(Path(out))}")
    return Path(out)
