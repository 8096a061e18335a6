"""On-disk artifacts: HDF5 label sets and ground-truth grids; schema checks, provenance, atomic writes.

Label set (``kind = labels``): datasets ``t [N]``, ``x [N, n]``, ``v [N]`` (float32, the paper's clock)
and optionally the optimal trajectories ``traj_x [M, H+1, n]``, ``traj_u [M, H, m]``, ``traj_t0 [M]``,
``traj_vterm [M]`` (NaN-padded past each trajectory's end). Ground truth (``kind = groundtruth``):
``axis_<i>`` grid coordinates, ``times [S]`` and ``values [S, n_0, ..., n_{d-1}]``.
Structured attributes are stored as JSON strings.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import functools
import json
import math
import subprocess
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from reachcli import __version__
from reachcli.errors import ReachError
from reachcli.method.labels import LabelSet, concat_padded
from reachcli.run.files import atomic_buffer, write_bytes

JSON_ATTRS = ("state_names", "control_names", "mpc", "config", "parents")


def _strict(obj):
    """JSON-safe: non-finite floats become None (null), tuples lists, numpy scalars Python numbers."""
    if isinstance(obj, dict):
        return {str(k): _strict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_strict(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: str | Path, obj) -> Path:
    """A report as strict JSON (no NaN or Infinity: what JavaScript, jq and dashboards parse), atomically."""
    return write_bytes(path, (json.dumps(_strict(obj), indent=2, allow_nan=False) + "\n").encode())


def read_json(path: str | Path) -> dict:
    """A report written by :func:`write_json`; a missing or corrupt file is a one-line ReachError."""
    try:
        return json.loads(Path(path).read_text())
    except OSError as e:
        raise ReachError(f"{path}: cannot read the report ({e.strerror})") from None
    except ValueError as e:
        raise ReachError(f"{path}: not a JSON report ({e})") from None


def runtime() -> dict:
    """The torch build and its CPU thread count (float sums, hence artifacts, repeat bit for bit only when both
    are the same, so a rerun that differs can be told apart from a bug), the code's commit and the date."""
    import torch

    return {"torch_version": str(torch.__version__), "torch_threads": torch.get_num_threads(),
            "commit": code_commit(), "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}


@functools.cache
def code_commit() -> str | None:
    """The commit of the code that runs (``<hash>-dirty`` with uncommitted edits), None outside a git checkout."""
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], cwd=Path(__file__).parent,
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def provenance(config, stage: str, parents: list[str | Path] | None = None, **extra) -> dict:
    """Attributes every artifact carries: what made it, from what, with which configuration."""
    return {
        "stage": stage,
        "system": config.system,
        "seed": int(config.seed),
        "config": config.to_dict(),
        "config_digest": config.digest(),
        "parents": [str(p) for p in (parents or [])],
        "package_version": __version__,
        **runtime(),
        **extra,
    }


def system_attrs(system) -> dict:
    """The attributes that tie an artifact to its system (checked by :func:`check_system` when read)."""
    return {
        "system_name": system.name,
        "system_params": system.params(),
        "state_names": list(system.state_names),
        "control_names": list(system.control_names),
        "horizon": float(system.horizon),
        "mode": system.mode,
    }


def stamped(labels: LabelSet, config, system, stage: str, parents: list[str | Path]) -> LabelSet:
    """``labels`` (as the method made them) with what every artifact carries ahead of their own attributes: the
    provenance and the system's attributes."""
    labels.attrs = {**provenance(config, stage, parents), **system_attrs(system), **labels.attrs}
    return labels


def _encode_attrs(attrs: dict) -> dict:
    out = {}
    for k, v in attrs.items():
        if isinstance(v, dict | list | tuple) or k in JSON_ATTRS:
            out[k] = json.dumps(v)
        elif v is None:
            out[k] = "null"
        else:
            out[k] = v
    return out


def _decode_attrs(raw) -> dict:
    out = {}
    for k, v in raw.items():
        if isinstance(v, bytes):
            v = v.decode()
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, str) and (k in JSON_ATTRS or v[:1] in "[{" or v == "null"):
            with contextlib.suppress(ValueError):
                v = json.loads(v)
        out[k] = v
    return out


@contextlib.contextmanager
def open_h5(path: str | Path) -> Iterator[h5py.File]:
    """Open an HDF5 file for reading; a missing, truncated or foreign file is a one-line ReachError."""
    path = Path(path)
    if not path.is_file():
        raise ReachError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ReachError(f"{path}: not a readable HDF5 file (truncated or corrupt?): {e}") from e
    try:
        yield f
    except (OSError, KeyError) as e:
        raise ReachError(f"{path}: cannot read the file's contents ({e})") from e
    finally:
        f.close()


def read_attrs(path: str | Path) -> dict:
    with open_h5(path) as f:
        return _decode_attrs(f.attrs)


# ---- label sets -------------------------------------------------------------------------------
def write_labels(path: str | Path, labels: LabelSet) -> Path:
    """Write a label set atomically (uncompressed: h5py reads it back at GB/s)."""
    n = labels.x.shape[1] if labels.x.ndim == 2 else len(labels.attrs.get("state_names", []))
    if not (labels.t.shape == labels.v.shape == (len(labels),) and labels.x.shape == (len(labels), n)):
        raise ValueError(f"label arrays disagree: t {labels.t.shape}, x {labels.x.shape}, v {labels.v.shape}")
    attrs = {"kind": "labels", "num_labels": len(labels), **labels.attrs}
    with atomic_buffer(path) as buf:
        with h5py.File(buf, "w") as f:
            f.create_dataset("t", data=labels.t.astype(np.float32))
            f.create_dataset("x", data=labels.x.astype(np.float32))
            f.create_dataset("v", data=labels.v.astype(np.float32))
            for name in LabelSet.TRAJ:
                arr = getattr(labels, name)
                if arr is not None:
                    f.create_dataset(name, data=arr.astype(np.float32))
            f.attrs.update(_encode_attrs(attrs))
    return Path(path)


def read_labels(path: str | Path, system=None) -> LabelSet:
    """Read and validate a label set; with ``system``, check it was made for that system."""
    with open_h5(path) as f:
        attrs = _decode_attrs(f.attrs)
        if attrs.get("kind") != "labels":
            raise ReachError(f"{path}: not a label set (kind={attrs.get('kind')!r})")
        for name in ("t", "x", "v"):
            if name not in f:
                raise ReachError(f"{path}: label set has no dataset '{name}'")
        t, x, v = f["t"][()], f["x"][()], f["v"][()]
        traj = {name: f[name][()] for name in LabelSet.TRAJ if name in f}
    names = attrs.get("state_names") or []
    if x.ndim != 2 or t.shape != (x.shape[0],) or v.shape != (x.shape[0],):
        raise ReachError(f"{path}: inconsistent shapes t {t.shape}, x {x.shape}, v {v.shape}")
    if len(names) != x.shape[1]:
        raise ReachError(f"{path}: x has {x.shape[1]} columns but the file names {len(names)} states")
    labels = LabelSet(t=t, x=x, v=v, attrs=attrs, **traj)
    if system is not None:
        check_system(path, attrs, system)
    return labels


def check_system(path, attrs: dict, system) -> None:
    """An artifact's system name, state names and horizon must match the configured system."""
    name = attrs.get("system_name")
    if name != system.name:
        raise ReachError(f"{path}: made for system {name!r}, but the config's system is {system.name!r}")
    names = list(attrs.get("state_names") or [])
    if names != list(system.state_names):
        raise ReachError(
            f"{path}: state names {names} (dimension {len(names)}) differ from {system.name}'s "
            f"{list(system.state_names)} (dimension {system.state_dim})"
        )
    horizon = attrs.get("horizon")
    if horizon is None or abs(float(horizon) - float(system.horizon)) > 1e-9:
        raise ReachError(f"{path}: horizon {horizon} differs from the system's T = {system.horizon}")


def merge_labels(paths: list[str | Path]) -> LabelSet:
    """Join the shards ``i/n`` of one gen-mpc run, in shard order: the result equals the unsharded run."""
    if not paths:
        raise ReachError("merge: give the shard files to join")
    sets = [read_labels(p) for p in paths]
    shards = []
    for p, s in zip(paths, sets, strict=True):
        sh = s.attrs.get("shard") or ""
        try:
            i, n = (int(a) for a in str(sh).split("/"))
        except ValueError:
            raise ReachError(f"{p}: not a shard (no 'shard' attribute of the form i/n)") from None
        shards.append((i, n, p, s))
    counts = {n for _, n, _, _ in shards}
    if len(counts) != 1:
        raise ReachError(f"merge: the files come from different shard counts {sorted(counts)}")
    (n,) = counts
    found = sorted(i for i, _, _, _ in shards)
    if found != list(range(n)):
        missing = sorted(set(range(n)) - set(found))
        dup = sorted({i for i in found if found.count(i) > 1})
        raise ReachError(f"merge: need shards 0..{n - 1} once each (missing {missing}, repeated {dup})")
    shards.sort(key=lambda s: s[0])
    ref = shards[0][3].attrs
    for _, _, p, s in shards[1:]:
        for key in ("system_name", "state_names", "horizon", "mode", "config_digest", "seed"):
            if s.attrs.get(key) != ref.get(key):
                raise ReachError(f"merge: {p} differs from {shards[0][2]} in '{key}'")
    have_traj = {s.has_trajectories for _, _, _, s in shards}
    if len(have_traj) != 1:
        raise ReachError("merge: some shards carry trajectories and some do not")

    def cat(name: str) -> np.ndarray | None:
        arrs = [getattr(s, name) for _, _, _, s in shards]
        if arrs[0] is None:
            return None
        return concat_padded(arrs)

    attrs = {k: v for k, v in ref.items() if k not in ("shard", "num_labels", "num_states", "created")}
    attrs["num_states"] = int(sum(int(s.attrs.get("num_states", 0)) for _, _, _, s in shards))
    attrs["parents"] = [str(p) for _, _, p, _ in shards]
    attrs["stage"] = "merge"
    attrs["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    attrs["shard"] = ""
    return LabelSet(t=cat("t"), x=cat("x"), v=cat("v"), attrs=attrs,
                    **{k: cat(k) for k in LabelSet.TRAJ})


# ---- ground-truth grids -----------------------------------------------------------------------
def write_groundtruth(path: str | Path, axes: list[np.ndarray], times: np.ndarray, values: np.ndarray,
                      attrs: dict) -> Path:
    """Write a grid solution: ``values[s]`` is V at ``times[s]`` on the tensor grid of ``axes``."""
    if values.shape != (len(times), *(len(a) for a in axes)):
        raise ValueError(f"values {values.shape} do not match times {len(times)} and axes")
    with atomic_buffer(path) as buf:
        with h5py.File(buf, "w") as f:
            for i, a in enumerate(axes):
                f.create_dataset(f"axis_{i}", data=np.asarray(a, dtype=np.float64))
            f.create_dataset("times", data=np.asarray(times, dtype=np.float64))
            f.create_dataset("values", data=values.astype(np.float32))
            f.attrs.update(_encode_attrs({"kind": "groundtruth", **attrs}))
    return Path(path)


def read_groundtruth(path: str | Path) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, dict]:
    with open_h5(path) as f:
        attrs = _decode_attrs(f.attrs)
        if attrs.get("kind") != "groundtruth":
            raise ReachError(f"{path}: not a ground-truth file (kind={attrs.get('kind')!r})")
        d = len(attrs.get("grid_state_names") or attrs.get("state_names") or [])
        axes = [f[f"axis_{i}"][()] for i in range(d)]
        times, values = f["times"][()], f["values"][()]
    if values.shape != (len(times), *(len(a) for a in axes)):
        raise ReachError(f"{path}: values {values.shape} do not match the grid and times")
    return axes, times, values, attrs


def describe_file(path: str | Path) -> tuple[dict, list[tuple[str, tuple, str, int]]]:
    """Attributes and ``(name, shape, dtype, bytes)`` of each dataset of an HDF5 artifact."""
    with open_h5(path) as f:
        attrs = _decode_attrs(f.attrs)
        rows = []
        f.visititems(lambda name, obj: rows.append((name, obj.shape, str(obj.dtype), obj.nbytes))
                     if isinstance(obj, h5py.Dataset) else None)
    return attrs, rows
