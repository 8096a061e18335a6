"""Value labels in one place: sampling-based MPC (Alg. 1), bootstrapping along its trajectories (Remark 2),
and the labels a learned value function guides (refinement, the finetune's policy labels).

A :class:`LabelSet` is what they make: arrays and the attributes of how they were made (the stage layer adds the
provenance and the system's attributes and writes it, :mod:`reachcli.run.artifacts`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class LabelSet:
    """Value labels ``(t, x, v)`` and, optionally, the optimal trajectories they came from."""

    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    attrs: dict = field(default_factory=dict)
    traj_x: np.ndarray | None = None
    traj_u: np.ndarray | None = None
    traj_t0: np.ndarray | None = None
    traj_vterm: np.ndarray | None = None

    TRAJ = ("traj_x", "traj_u", "traj_t0", "traj_vterm")

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def has_trajectories(self) -> bool:
        return self.traj_x is not None


def concat_padded(arrays: list[np.ndarray]) -> np.ndarray:
    """Concatenate along axis 0; trajectories ``[M, H, k]`` are NaN-padded to the longest horizon first."""
    if arrays and arrays[0].ndim == 3:
        h = max(a.shape[1] for a in arrays)
        arrays = [np.pad(a, ((0, 0), (0, h - a.shape[1]), (0, 0)), constant_values=np.nan) for a in arrays]
    return np.concatenate(arrays)
