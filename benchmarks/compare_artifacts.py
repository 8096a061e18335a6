"""Two artifact folders, file by file, bit for bit: the proof that a refactor changed no number.

    .venv/bin/python benchmarks/compare_artifacts.py BEFORE_DIR AFTER_DIR [--new-config-keys mpc.k,verify.k]

Every file under BEFORE_DIR must exist under AFTER_DIR (and the reverse) and hold the same numbers: HDF5 datasets and
attributes, torch checkpoints (tensors with ``torch.equal``, everything else by value), JSON reports and JSONL metrics
(by value), anything else byte for byte (plots: PNG bytes, only reported, since matplotlib embeds nothing volatile but
fonts may differ). Provenance that differs by construction is left out: wall times (``seconds``, ``*_per_s``,
``latency*``), ``created``, ``commit``, ``trained_commit``, paths of the run folder. With ``--new-config-keys``, a
change that adds config keys (at their defaults) is checked for numbers alone: those keys are dropped from every
stored ``config`` and the digests of configs (``*digest``) are left out. Exit 1 on any difference.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np
import torch

VOLATILE = {"seconds", "created", "commit", "trained_commit", "rollouts_per_s", "steps_s", "states_per_s",
            "latency_ms_median", "latency_ms_p99", "time_s", "wall_s", "package_version", "this_run_s"}
VOLATILE_SUFFIXES = ("_per_s", "_seconds")


def volatile(key: str) -> bool:
    return key in VOLATILE or key.endswith(VOLATILE_SUFFIXES) or key.startswith("latency")


NEW_KEYS: list[list[str]] = []  # --new-config-keys, as paths in a config


def _drop(config: dict) -> dict:
    """A dict without the keys a change added (``mpc.k`` wherever a dict holds an ``mpc`` section with ``k``)."""
    import copy

    config = copy.deepcopy(config)
    for path in NEW_KEYS:
        node = config
        for k in path[:-1]:
            node = node.get(k) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(path[-1], None)
    return config


def clean(obj, roots: tuple[str, str]):
    """A report without its volatile keys, its run folder written as ``<run>``."""
    if isinstance(obj, dict):
        if NEW_KEYS:  # a stored config, or its sections stored as attributes of their own (a label set's "mpc")
            obj = _drop({k: v for k, v in obj.items() if not str(k).endswith("digest")})
        return {k: clean(v, roots) for k, v in obj.items() if not volatile(str(k))}
    if isinstance(obj, (list, tuple)):
        return [clean(v, roots) for v in obj]
    if isinstance(obj, str):
        for r in roots:
            obj = obj.replace(r, "<run>")
        return obj
    if isinstance(obj, torch.Tensor):
        return ("tensor", str(obj.dtype), tuple(obj.shape), obj.detach().cpu().numpy().tobytes())
    if isinstance(obj, np.ndarray):
        return ("array", str(obj.dtype), obj.shape, obj.tobytes())
    if isinstance(obj, float) and obj != obj:
        return "nan"
    return obj


def h5_content(path: Path, roots) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, item):
            attrs = clean({k: _plain(v) for k, v in item.attrs.items()}, roots)
            if isinstance(item, h5py.Dataset):
                out[name] = (clean(item[()], roots) if item.shape != () else clean(_plain(item[()]), roots), attrs)
            else:
                out[name] = attrs
        out["/"] = clean({k: _plain(v) for k, v in f.attrs.items()}, roots)  # a stored config as in the other files
        f.visititems(visit)
    return out


def _plain(v):
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str) and v[:1] in "{[":
        try:
            return json.loads(v)
        except ValueError:
            return v
    if isinstance(v, np.ndarray):
        return v
    if isinstance(v, np.generic):
        return v.item()
    return v


def markdown_without_times(text: str) -> list[list[str]]:
    """A markdown table's rows without its wall-time columns (a header ending in " s", "seconds" or "time")."""
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in text.splitlines() if line.strip()]
    if not rows:
        return rows
    keep = [i for i, h in enumerate(rows[0]) if not (h.endswith(" s") or h.endswith("seconds") or h == "time")]
    return [[r[i] for i in keep if i < len(r)] for r in rows]


def content(path: Path, roots):
    suffix = path.suffix
    if suffix == ".h5":
        return h5_content(path, roots)
    if suffix in (".pt", ".partial"):
        return clean(torch.load(path, weights_only=True, map_location="cpu"), roots)
    if suffix == ".json":
        return clean(json.loads(path.read_text()), roots)
    if suffix == ".md":
        return markdown_without_times(path.read_text())
    if suffix == ".jsonl":
        return [clean(json.loads(line), roots) for line in path.read_text().splitlines() if line.strip()]
    return path.read_bytes()


MACHINERY = {".config", ".graph", "logs"}  # make's and the graph's stamps, job logs: how a run was driven, no number


def files_of(root: Path) -> set[Path]:
    """The artifact files under ``root`` (the stamps and logs of the machinery that ran them left out)."""
    return {p.relative_to(root) for p in root.rglob("*")
            if p.is_file() and not MACHINERY & set(p.relative_to(root).parts)}


def compare(before: Path, after: Path) -> list[str]:
    """The differences, one line each (empty: the same)."""
    roots = (str(before.resolve()), str(after.resolve()))
    names_a, names_b = files_of(before), files_of(after)
    diffs = [f"only before: {n}" for n in sorted(names_a - names_b)]
    diffs += [f"only after: {n}" for n in sorted(names_b - names_a)]
    for name in sorted(names_a & names_b):
        a, b = content(before / name, roots), content(after / name, roots)
        if a != b:
            if name.suffix == ".png":
                print(f"note: {name}: the plot's bytes differ (not counted)")
                continue
            diffs.append(f"differs: {name}{_where(a, b)}")
    return diffs


def _where(a, b, path: str = "") -> str:
    """The first key path where two decoded files differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if a.get(k, "<missing>") != b.get(k, "<missing>"):
                return _where(a.get(k, "<missing>"), b.get(k, "<missing>"), f"{path}/{k}")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if x != y:
                return _where(x, y, f"{path}[{i}]")
    return f" at {path or '/'}"


def main() -> int:
    args = sys.argv[1:]
    if "--new-config-keys" in args:
        i = args.index("--new-config-keys")
        NEW_KEYS.extend(k.split(".") for k in args[i + 1].split(",") if k)
        args = args[:i] + args[i + 2:]
    if len(args) != 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    before, after = Path(args[0]), Path(args[1])
    for d in (before, after):
        if not d.is_dir():
            print(f"compare_artifacts: {d}: no such folder", file=sys.stderr)
            return 2
    diffs = compare(before, after)
    for line in diffs:
        print(line)
    n = len(files_of(before))
    print(f"{n} files before; {'the same numbers' if not diffs else f'{len(diffs)} differences'}")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
