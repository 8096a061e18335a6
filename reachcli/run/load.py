"""Open any value-function artifact: a ground truth (grid or decomposition) or a checkpoint."""

from __future__ import annotations

from pathlib import Path

from reachcli.errors import ReachError
from reachcli.method.valuefn import GridValueFunction, NetworkValueFunction, ValueFunction
from reachcli.run.artifacts import read_attrs, read_groundtruth
from systems import get_system


def load_value_function(path: str | Path, device="cpu") -> ValueFunction:
    """A :class:`ValueFunction` from a ``.pt`` checkpoint or a ground-truth HDF5 file; the system is rebuilt
    from the recorded name and parameters (a ``pkg.mod:Class`` system is imported from the current folder)."""
    from reachcli.run import checkpoint

    path = Path(path)
    if path.suffix == ".pt" or path.name.endswith(".pt.partial"):
        ck = checkpoint.load_checkpoint(path)
        attrs = {k: v for k, v in ck.items() if k not in ("model", "optimizer", "scheduler", "rng")}
        return NetworkValueFunction(checkpoint.network(ck, device), attrs=attrs)
    attrs = read_attrs(path)
    if attrs.get("kind") != "groundtruth":
        raise ReachError(f"{path}: not a value function (kind={attrs.get('kind')!r}; expected a ground-truth "
                         "file or a .pt checkpoint)")
    axes, times, values, attrs = read_groundtruth(path)
    try:
        system = get_system(attrs["system"], attrs.get("system_params") or {})
    except ValueError as e:
        raise ReachError(f"{path}: {e}") from None
    if attrs.get("method") == "decomposition":
        from reachcli.method.decomposition import DecomposedValueFunction

        return DecomposedValueFunction(system, axes, times, values, attrs, device=device)
    return GridValueFunction(system, axes, times, values, attrs, device=device)
