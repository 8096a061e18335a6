"""Named slices of the state space: some states fixed to numbers, others tied to another state.

A slice is a mapping ``{key: value}``. A key is a state name or a range ``"a..b"`` of consecutive
states (by their order in the system); a value is a number (the state is fixed) or a state name (the
state equals that one: ``{"x2..x39": "x1"}`` is the symmetric plane x1 = ... = x39 of pubsub).
"""

from __future__ import annotations

import torch

from reachcli.errors import ReachError
from systems.base import System


def resolve(system: System, spec: dict, where: str = "config key 'verify.slices'") -> list[tuple]:
    """``(state index, value or source index, is_tie)`` for every state the slice sets."""
    names = list(system.state_names)

    def index(name: str) -> int:
        if name not in names:
            raise ReachError(f"{where}: {system.name} has no state {name!r}")
        return names.index(name)

    out = []
    for key, value in spec.items():
        key = str(key)
        if ".." in key:
            a, _, b = key.partition("..")
            ia, ib = index(a), index(b)
            if ib < ia:
                raise ReachError(f"{where}: range {key!r} runs backwards")
            targets = range(ia, ib + 1)
        else:
            targets = [index(key)]
        if isinstance(value, str):
            src = index(value)
            out += [(i, src, True) for i in targets if i != src]
        else:
            try:
                out += [(i, float(value), False) for i in targets]
            except (TypeError, ValueError):
                raise ReachError(f"{where}: {key!r} needs a number or a state name, got {value!r}") from None
    return out


def apply(system: System, x: torch.Tensor, spec: dict, keep: tuple[int, ...] = ()) -> torch.Tensor:
    """A copy of states ``[B, n]`` with the slice's fixed values and ties applied (fixed first).

    ``keep``: state indices left as they are (a plot's two axes)."""
    x = x.clone()
    entries = [e for e in resolve(system, spec) if e[0] not in keep]
    for i, v, tie in entries:
        if not tie:
            x[:, i] = v
    for i, src, tie in entries:
        if tie:
            x[:, i] = x[:, src]
    return system.wrap_state(x)


def fixed_values(system: System, spec: dict) -> dict[str, float]:
    """The states the slice fixes to numbers (ties left out)."""
    return {system.state_names[i]: v for i, v, tie in resolve(system, spec) if not tie}


def tied(system: System, spec: dict) -> set[int]:
    """Indices of the states tied to another state."""
    return {i for i, _, tie in resolve(system, spec) if tie}


def describe(spec: dict) -> str:
    """Short text of a slice for titles: ``K = 12, x2..x39 = x1``."""
    return ", ".join(f"{k} = {v:g}" if not isinstance(v, str) else f"{k} = {v}" for k, v in spec.items())
