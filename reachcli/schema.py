"""Typed plain data from YAML: dataclass fields with ``Literal`` choices and :class:`Range` bounds, built from a
mapping with one-line errors that name the key (``config key 'mpc.dt' must be > 0, got -1``)."""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Union

from reachcli.errors import ReachError


@dataclass(frozen=True)
class Range:
    """Bounds of a number: ``gt``/``ge`` below, ``lt``/``le`` above (None: unbounded)."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None

    def why(self, v: float) -> str | None:
        """None when v is inside, else what it must be."""
        if isinstance(v, float) and math.isnan(v):
            return "must be a number, not NaN"
        lo = (self.gt is None or v > self.gt) and (self.ge is None or v >= self.ge)
        hi = (self.lt is None or v < self.lt) and (self.le is None or v <= self.le)
        if lo and hi:
            return None
        def num(b: float) -> str:  # integers exactly (a seed's bound is 2^63 - 1, not 9.22337e+18)
            return f"{b:,}" if isinstance(b, int) else f"{b:g}"

        bounds = ((">", self.gt), (">=", self.ge), ("<", self.lt), ("<=", self.le))
        parts = [f"{op} {num(b)}" for op, b in bounds if b is not None]
        return "must be " + " and ".join(p for p in parts if p)


class ConfigError(ReachError):
    """A bad value at a config key; ``build`` adds the file and the section to the message."""

    def __init__(self, key: str, why: str) -> None:
        self.key, self.why = key, why
        super().__init__(f"config key '{key}' {why}")


_SCALARS = {
    bool: (lambda v: isinstance(v, bool), "true or false"),
    int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    float: (lambda v: isinstance(v, int | float) and not isinstance(v, bool), "a number"),
    str: (lambda v: isinstance(v, str), "a string"),
}


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """``value`` as type ``tp`` (ints become floats where a float is asked), or a ConfigError."""
    origin = typing.get_origin(tp)
    if origin is Annotated:
        base, *marks = typing.get_args(tp)
        value = _coerce(value, base, key)
        for mark in marks:
            why = mark.why(value) if isinstance(mark, Range) else None
            if why:
                raise ConfigError(key, f"{why}, got {value!r}")
        return value
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None and len(args) < len(typing.get_args(tp)):
            return None
        errors = []
        for arg in args:
            try:
                return _coerce(value, arg, key)
            except ConfigError as e:
                errors.append(e)
        raise errors[0]
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(key, f"must be a mapping, got {value!r}")
        return build(tp, value, prefix=key + ".")
    if origin is list:
        if not isinstance(value, list | tuple):
            raise ConfigError(key, f"must be a list, got {value!r}")
        (arg,) = typing.get_args(tp) or (Any,)
        return [_coerce(v, arg, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(key, f"must be a mapping, got {value!r}")
        kt, vt = typing.get_args(tp) or (Any, Any)
        return {str(k): _coerce(v, vt, f"{key}.{k}") for k, v in value.items()}
    if tp is Any:
        return value
    if tp in _SCALARS:
        if tp is float and isinstance(value, str):  # YAML 1.1 reads 1e5 or 1.0e5 as a string
            try:
                value = float(value)
            except ValueError:
                pass
        ok, what = _SCALARS[tp]
        if not ok(value):
            raise ConfigError(key, f"must be {what}, got {value!r}")
        return float(value) if tp is float else value
    raise ConfigError(key, f"has an unsupported type {tp}")


def build(cls: type, data: dict, prefix: str = "") -> Any:
    """A dataclass instance from a mapping; unknown keys, wrong types and values out of range raise."""
    hints = typing.get_type_hints(cls, include_extras=True)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            raise ConfigError(f"{prefix}{k}", "does not exist")
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in data.items()}
    obj = cls(**kwargs)
    if hasattr(obj, "check"):  # checks that span keys of one section
        obj.check(prefix)
    return obj
