"""Systems: the System base and the case studies; ``get_system`` resolves a name or ``pkg.mod:Class``."""

from __future__ import annotations

import importlib
import os
import sys

from systems.air3d import Air3D
from systems.base import ControlAffineSystem, System
from systems.drone2d import Drone2D
from systems.f1tenth import F1Tenth
from systems.pubsub import PubSub, PubSubPair
from systems.quadrotor import Quadrotor
from systems.quadrotor_ra import QuadrotorReachAvoid

REGISTRY: dict[str, type[System]] = {c.name: c for c in (Drone2D, F1Tenth, Quadrotor, QuadrotorReachAvoid, PubSub,
                                                           PubSubPair, Air3D)}

__all__ = [
    "REGISTRY", "Air3D", "ControlAffineSystem", "Drone2D", "F1Tenth", "PubSub", "PubSubPair", "Quadrotor",
    "QuadrotorReachAvoid", "System", "get_system", "import_here", "system_class",
]


def system_class(spec: str) -> type[System]:
    """The class named by a registry name or by ``package.module:ClassName``.

    A module is looked for in the current folder first (as ``python -m`` does), so a user's own
    ``examples/my_system.py`` works from the project root with the installed ``reach`` command.
    """
    if spec in REGISTRY:
        return REGISTRY[spec]
    if ":" not in spec:
        known = ", ".join(sorted(REGISTRY))
        raise ValueError(f"unknown system {spec!r} (known: {known}; or give package.module:ClassName)")
    module_name, _, attr = spec.partition(":")
    try:
        module = import_here(module_name)
    except ImportError as e:
        raise ValueError(f"system {spec!r}: cannot import module {module_name!r} ({e})") from e
    cls = getattr(module, attr, None)
    if not (isinstance(cls, type) and issubclass(cls, System)):
        raise ValueError(f"system {spec!r}: {attr!r} in {module_name!r} is not a System subclass")
    return cls


def import_here(module_name: str):
    """A module by name, looked for in the current folder first (as ``python -m`` does)."""
    cwd = os.getcwd()
    if cwd not in sys.path:
        sys.path.insert(0, cwd)
    return importlib.import_module(module_name)


def get_system(spec: str, params: dict | None = None) -> System:
    """Build a system from its name (or ``pkg.mod:Class``) and constructor parameters."""
    cls = system_class(spec)
    try:
        return cls(**(params or {}))
    except TypeError as e:
        raise ValueError(f"system {spec!r}: bad system_params ({e})") from e
