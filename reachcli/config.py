"""Configuration: ``pipelines/<case>.yaml`` + ``--profile`` + ``--set key=value`` -> plain dataclasses.

A pipeline file holds every stage's parameters at the top level and a ``profiles`` mapping whose
entries override them (``paper``, ``cpu``, ``smoke``). Unknown keys and values of the wrong type
are errors that name the key and the file.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import yaml

from reachcli.errors import ReachError
from reachcli.model import ModelConfig

REPO_ROOT = Path(__file__).resolve().parents[1]
PIPELINES_DIR = REPO_ROOT / "pipelines"


@dataclass
class MPCConfig:
    """Alg. 1: sampling-based MPC labels (names follow the paper: N samples, R iterations, dt)."""

    num_states: int = 300  # |D_MPC|, initial states
    batch_size: int = 100  # states solved together; one horizon each under per_batch sampling
    samples: int = 100  # N, perturbed control sequences per iteration
    iterations: int = 10  # R, sampling iterations
    dt: float = 0.02  # integration step
    integrator: str = "euler"  # euler (the paper's) | rk4 (no O(dt) bias in the labels)
    perturbation: str = "gaussian"  # gaussian | uniform (Remark 3)
    update: str = "best"  # best | weighted (Remark 3; weighted = MPPI-style softmax mean)
    temperature: float = 0.1  # softmax temperature of the weighted update
    noise_std: list[float] | None = None  # per control dimension; None = the system's default
    nominal: list[float] | None = None  # constant nominal control; None = the system's default
    horizon: float | None = None  # longest MPC horizon T_gen in seconds; None = the system's T
    time_margin: float = 0.1  # random horizons up to (1 + margin) * T_gen, as the reference
    horizon_sampling: str = "per_batch"  # per_batch (reference: first batch full) | per_state
    warm_start_fraction: float = 0.4  # share of R spent on the effective horizon with a terminal V
    chunk_states: int = 1000  # memory chunk of states within a batch


@dataclass
class BootstrapConfig:
    """Remark 2: labels along each optimal trajectory, up to its minimum of l."""

    keep_initial: bool = False  # also keep initial states whose minimum is at step 0 (paper's text)
    box_margin: float = 0.01  # drop labels whose state leaves the box by more than this


@dataclass
class GroundTruthConfig:
    """Grid level-set solver of the HJB-VI (WENO5 / Lax-Friedrichs / TVD-RK3)."""

    grid: list[int] = field(default_factory=lambda: [101, 101, 13])  # points per state dimension
    domain: list[list[float]] | None = None  # per-dimension [low, high]; None = the box of interest
    scheme: str = "weno5"  # weno5 | eno2 | upwind1
    dissipation: str = "global"  # global: max over the grid | local: per point (hj_reachability's "global")
    integrator: str = "tvd_rk3"  # tvd_rk3 | euler
    cfl: float = 0.75
    save_every: float = 0.1  # seconds between stored value slices
    dtype: str = "float32"  # float32 | float64
    store: str = "box"  # box: keep V only on the grid points covering the box of interest | full
    compile: bool = True  # torch.compile the solver step (about 10x faster on a CPU; eager on failure)
    method: str = "auto"  # auto: decomposition where the system has one, else grid | grid | decomposition


@dataclass
class TrainConfig:
    """Shared by the training phases: points per step, optimiser, checkpoints (Alg. 2)."""

    pde_points: int = 65000  # N_PDE collocation points per step
    data_points: int = 10000  # N_MPC labels per step
    lr: float = 2e-5  # Adam learning rate of pretrain and curriculum
    loss: str = "l1"  # data loss: l1 (reference) | l2
    time_margin: float = 0.1  # PDE times reach (1 + margin) x the window below T, as the reference
    micro_batches: int = 1  # split each step's points into this many chunks (gradient accumulation)
    checkpoint_every: int = 500  # steps between resumable checkpoints
    log_every: int = 50  # steps between metrics-log lines


@dataclass
class PretrainConfig:
    """Supervised fit of V_theta to the labels (Alg. 2 lines 1-4)."""

    steps: int = 20000


@dataclass
class CurriculumConfig:
    """Alg. 2 lines 5-16: the window [t, T] grows from [T, T] to [0, T] over ``steps``."""

    steps: int = 40000  # N_c
    time_curriculum: bool = True  # false: the full window [0, T] from the first step (ablation)
    use_data: bool = True  # false: residual only (vanilla DeepReach)
    refine: bool = True  # regenerate the labels every refine_every seconds of curriculum
    refine_every: float = 0.2  # H_R in seconds (the reference: 0.24 for the drones)
    lambda_init: float = 1.0
    lambda_cap: float = 1e5
    lambda_ema: float = 0.9
    lambda_every: int = 1  # steps between lambda updates (the reference: every step)
    importance: float = 1.0  # kappa, the MPC importance in lambda's rule


@dataclass
class FinetuneConfig:
    """Alg. 2 lines 17-18 at t = 0: false-positive-weighted data loss on learned-policy rollouts (spec 4)."""

    steps: int = 10000
    lr: float = 1e-6
    lr_decay: float = 0.9997  # ExponentialLR factor per step, as the reference
    lambda_fp: float = 100.0
    num_states: int = 1000  # initial states of the policy rollouts
    batch_size: int = 100
    dt: float = 0.005  # rollout step of the policy labels
    keep_fraction: float = 0.6667  # share kept of the labels with t > 0 (all t = 0 labels are kept)
    relabel_every: int = 20000  # steps between new policy labels
    pde_points: int = 0  # collocation points per finetune step (0: train.pde_points, as the reference)
    boundary_fraction: float = 0.0  # share of the t0 = 0 rollout starts near the learned boundary (0: the reference)
    boundary_band: float = 0.25  # "near": |V_theta(0, x)| < band, by rejection from uniform states
    # share of each data batch drawn from the false positives found so far: at every relabel, the labels
    # the network then calls safe that its rollouts call unsafe join a pool kept over relabels (0: the reference)
    failure_fraction: float = 0.0


@dataclass
class VerifyConfig:
    """Verification and metrics settings (defaults: the paper's eps = 1e-3, beta = 1e-16, M = 5)."""

    method: str = "scenario"  # scenario | conformal
    epsilon: float = 1e-3
    beta: float = 1e-16
    rounds: int = 5  # M
    dt: float = 0.0025  # rollout step of the learned policy (the reference's)
    integrator: str = "euler"  # euler (the reference's) | rk4
    recheck: bool = True  # re-check the final delta on fresh samples
    volume_samples: int = 1_000_000  # uniform states for the volumes
    candidate_batch: int = 100_000  # rejection sampling of states above delta
    max_candidates: int = 10_000_000
    conformal_samples: int = 300_000
    conformal_levels: int = 100
    chunk: int = 100_000  # states per rollout chunk
    slices: dict = field(default_factory=dict)  # name -> {state name: value}, e.g. {"K=12": {"K": 12.0}}


TRAINING_SECTIONS = ("system", "system_params", "seed", "mpc", "bootstrap", "model", "train", "pretrain",
                     "curriculum", "finetune")


@dataclass
class Config:
    """A whole pipeline: the system and every stage's parameters."""

    system: str = "drone2d"
    system_params: dict = field(default_factory=dict)
    seed: int = 0
    device: str = "cpu"
    mpc: MPCConfig = field(default_factory=MPCConfig)
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)
    ground_truth: GroundTruthConfig = field(default_factory=GroundTruthConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self, sections: tuple[str, ...] | None = None) -> str:
        """A short hash of the resolved configuration (or of some of its sections), recorded as provenance."""
        data = self.to_dict()
        if sections is not None:
            data = {k: data[k] for k in sections}
        blob = json.dumps(data, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def training_digest(self) -> str:
        """The hash of what a training stage's result depends on: a resumed run must match it (the device,
        ground-truth and verify settings may change in between)."""
        return self.digest(TRAINING_SECTIONS)


# ---- building dataclasses from plain data, with type checks -----------------------------------
def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


_SCALARS = {
    bool: (lambda v: isinstance(v, bool), "true or false"),
    int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    float: (lambda v: isinstance(v, int | float) and not isinstance(v, bool), "a number"),
    str: (lambda v: isinstance(v, str), "a string"),
}


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key, source)
            except ReachError as e:
                errors.append(e)
        raise errors[0]
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ReachError(f"{source}: config key '{key}' must be a mapping, got {value!r}")
        return build(tp, value, source, prefix=key + ".")
    if origin is list:
        if not isinstance(value, list | tuple):
            raise ReachError(f"{source}: config key '{key}' must be a list, got {value!r}")
        (arg,) = typing.get_args(tp) or (Any,)
        return [_coerce(v, arg, f"{key}[{i}]", source) for i, v in enumerate(value)]
    if tp is Any:
        return value
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise ReachError(f"{source}: config key '{key}' must be a mapping, got {value!r}")
        return dict(value)
    if tp in _SCALARS:
        if tp is float and isinstance(value, str):  # YAML 1.1 reads 1e5 or 1.0e5 as a string
            try:
                value = float(value)
            except ValueError:
                pass
        ok, what = _SCALARS[tp]
        if not ok(value):
            raise ReachError(f"{source}: config key '{key}' must be {what}, got {value!r}")
        return float(value) if tp is float else value
    raise ReachError(f"{source}: config key '{key}' has an unsupported type {_type_name(tp)}")


def build(cls: type, data: dict, source: str, prefix: str = "") -> Any:
    """A dataclass instance from a mapping; unknown keys and wrong types raise ReachError."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            raise ReachError(f"{source}: config key '{prefix}{k}' does not exist")
    kwargs = {k: _coerce(v, hints[k], prefix + k, source) for k, v in data.items()}
    return cls(**kwargs)


# ---- files, profiles and overrides ------------------------------------------------------------
def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def parse_set(items: list[str]) -> dict:
    """``['mpc.samples=50', ...]`` -> nested dict; values are parsed as YAML scalars or lists."""
    out: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ReachError(f"--set {item!r}: expected key=value (e.g. --set mpc.samples=50)")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as e:
            raise ReachError(f"--set {item!r}: cannot parse the value ({e.__class__.__name__})") from e
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ReachError(f"--set {item!r}: '{p}' is set both as a value and as a section")
        node[parts[-1]] = value
    return out


def default_config_path(system: str) -> Path | None:
    """``pipelines/<system>.yaml`` when it exists (registry names only)."""
    path = PIPELINES_DIR / f"{system}.yaml"
    return path if path.is_file() else None


def read_yaml(path: Path) -> dict:
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ReachError(f"{path}: cannot read the config ({e.strerror})") from e
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as e:
        raise ReachError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from e
    if not isinstance(data, dict):
        raise ReachError(f"{path}: the config must be a mapping at the top level")
    return data


def load_config(
    path: str | Path | None = None,
    profile: str | None = None,
    overrides: list[str] | None = None,
    *,
    system: str | None = None,
    seed: int | None = None,
    device: str | None = None,
) -> Config:
    """Resolve a Config from a pipeline file, one of its profiles, ``--set`` items and flags."""
    if path is None and system is not None:
        path = default_config_path(system)
    data: dict = {}
    source = str(path) if path is not None else "defaults"
    if path is not None:
        data = read_yaml(Path(path))
    profiles = data.pop("profiles", {}) or {}
    if not isinstance(profiles, dict):
        raise ReachError(f"{source}: 'profiles' must be a mapping of profile name to overrides")
    if profile is not None:
        if profile not in profiles:
            known = ", ".join(sorted(profiles)) or "none"
            raise ReachError(f"{source}: no profile {profile!r} (profiles: {known})")
        if not isinstance(profiles[profile], dict):
            raise ReachError(f"{source}: profile {profile!r} must be a mapping")
        data = _deep_merge(data, profiles[profile])
    if overrides:
        data = _deep_merge(data, parse_set(overrides))
        source = f"{source} (with --set)"
    if system is not None:
        data["system"] = system
    if seed is not None:
        data["seed"] = seed
    if device is not None:
        data["device"] = device
    return build(Config, data, source)
