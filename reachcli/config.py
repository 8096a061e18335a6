"""Configuration: ``pipelines/<case>.yaml`` + ``--profile`` + ``--set key=value`` -> validated dataclasses.

A pipeline file holds what differs from the defaults below at the top level and a ``profiles``
mapping whose entries override it (``paper``, ``cpu``, ``smoke``). Every key is typed here, once:
choices are ``Literal``s and counts, rates and fractions carry a :class:`Range`, so an unknown key,
a value of the wrong type, an unknown choice or a value out of range is refused when the config is
built, in one line that names the key and the file. Checks that need the system (a time step that
divides T, state names) are in :func:`check_for_system`.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml

from reachcli.errors import ArgumentError, ReachError
from reachcli.schema import ConfigError, Range, build

REPO_ROOT = Path(__file__).resolve().parents[1]
PIPELINES_DIR = REPO_ROOT / "pipelines"


PosInt = Annotated[int, Range(ge=1)]
Count = Annotated[int, Range(ge=0)]
PosFloat = Annotated[float, Range(gt=0)]
NonNeg = Annotated[float, Range(ge=0)]
Fraction = Annotated[float, Range(ge=0, le=1)]
Probability = Annotated[float, Range(gt=0, lt=1)]
Integrator = Literal["euler", "rk4"]


# ---- the sections --------------------------------------------------------------------------------
@dataclass
class MPCConfig:
    """Alg. 1: sampling-based MPC labels (names follow the paper: N samples, R iterations, dt)."""

    num_states: PosInt = 300  # |D_MPC|, initial states
    batch_size: PosInt = 100  # states solved together; one horizon each under per_batch sampling
    samples: PosInt = 100  # N, perturbed control sequences per iteration
    iterations: PosInt = 10  # R, sampling iterations
    dt: PosFloat = 0.02  # integration step; horizons are ceil(T_b / dt) steps (the reference's)
    integrator: Integrator = "euler"  # euler (the paper's) | rk4 (no O(dt) bias in the labels)
    perturbation: Literal["gaussian", "uniform"] = "gaussian"  # Remark 3
    update: Literal["best", "weighted"] = "best"  # Remark 3; weighted = MPPI-style softmax mean
    temperature: PosFloat = 0.1  # softmax temperature of the weighted update
    noise_std: list[NonNeg] | None = None  # per control dimension; None = the system's default
    nominal: list[float] | None = None  # constant nominal control; None = the system's default
    horizon: PosFloat | None = None  # longest MPC horizon T_gen in seconds; None = the system's T
    time_margin: NonNeg = 0.1  # random horizons up to (1 + margin) * T_gen, as the reference
    horizon_sampling: Literal["per_batch", "per_state"] = "per_batch"  # per_batch: the reference's (first batch full)
    warm_start_fraction: Fraction = 0.4  # share of R spent on the effective horizon with a terminal V
    chunk_states: PosInt = 1000  # memory chunk of states within a batch
    # games only (a system with a disturbance), before a value exists: each control sample is scored by its worst
    # cost over this many random disturbance sequences per state (box corners, switching on 4 blocks); refinement
    # plays the learned value's d* instead. Costs K times the rollouts of a one-player MPC.
    disturbance_samples: PosInt = 4
    # a game's refinement: "learned" plays the learned value's d* (MADR's opponent: a network gradient for each of
    # the B x N samples at every MPC step, minutes per refinement on a CPU core); "sampled" the worst of the K
    # sampled sequences again, with the value as the warm start's terminal cost
    refine_opponent: Literal["learned", "sampled"] = "learned"


@dataclass
class BootstrapConfig:
    """Remark 2: labels along each optimal trajectory, up to its minimum of l."""

    keep_initial: bool = False  # also keep initial states whose minimum is at step 0 (paper's text)
    box_margin: NonNeg = 0.01  # drop labels whose state leaves the box by more than this


@dataclass
class GroundTruthConfig:
    """Grid level-set solver of the HJB-VI (WENO5 / Lax-Friedrichs / TVD-RK3)."""

    grid: list[Annotated[int, Range(ge=2)]] = field(default_factory=lambda: [101, 101, 13])  # points per dimension
    domain: list[list[float]] | None = None  # per-dimension [low, high]; None = the box (angles: always [-pi, pi))
    scheme: Literal["weno5", "eno2", "upwind1"] = "weno5"
    dissipation: Literal["global", "local"] = "global"  # global: max over the grid | local: per point
    integrator: Literal["tvd_rk3", "euler"] = "tvd_rk3"
    cfl: Annotated[float, Range(gt=0, le=1)] = 0.75
    save_every: PosFloat = 0.1  # seconds between stored value slices
    dtype: Literal["float32", "float64"] = "float32"
    store: Literal["box", "full"] = "box"  # box: keep V only on the grid points covering the box of interest
    compile: bool = True  # torch.compile the solver step (about 10x faster on a CPU; eager on failure)
    method: Literal["auto", "grid", "decomposition"] = "auto"  # auto: decomposition where the system has one

    def check(self, prefix: str) -> None:
        if self.domain is not None and any(len(d) != 2 or not d[0] < d[1] for d in self.domain):
            raise ConfigError(f"{prefix}domain", f"needs [low, high] pairs with low < high, got {self.domain}")


@dataclass
class ModelConfig:
    """Network shape and scaling (paper: 3 hidden layers of 512; 128 for the drones)."""

    width: PosInt = 128
    hidden_layers: Count = 3  # H -> H sine layers after the first in -> H layer (the reference's num_hl)
    omega: PosFloat = 30.0  # sin(omega * (W x + b))
    output_scale: PosFloat = 50.0  # s; the reference's value_var / 0.02
    # states the network does not see, so dV/dx there is l's alone: only for states the exact value
    # provably ignores (the quadrotor's pz and vz: the cylinder is infinite and nothing else reads them)
    drop_inputs: list[str] = field(default_factory=list)


@dataclass
class TrainConfig:
    """Shared by the training phases: points per step, optimiser, checkpoints (Alg. 2)."""

    pde_points: PosInt = 65000  # N_PDE collocation points per step
    data_points: PosInt = 10000  # N_MPC labels per step
    lr: PosFloat = 2e-5  # Adam learning rate of pretrain and curriculum
    loss: Literal["l1", "l2"] = "l1"  # data loss: l1 (reference) | l2
    time_margin: NonNeg = 0.1  # PDE times reach (1 + margin) x the window below T, as the reference
    # split each step's points into this many chunks (gradient accumulation); auto: as many as keep each
    # chunk's [points, width] activations under 2M elements (8 MB: past that a step slows by up to 2x)
    micro_batches: PosInt | Literal["auto"] = "auto"
    checkpoint_every: PosInt = 500  # steps between resumable checkpoints
    log_every: PosInt = 50  # steps between metrics-log lines


@dataclass
class PretrainConfig:
    """Supervised fit of V_theta to the labels (Alg. 2 lines 1-4)."""

    steps: Count = 20000


@dataclass
class CurriculumConfig:
    """Alg. 2 lines 5-16: the window [t, T] grows from [T, T] to [0, T] over ``steps``."""

    steps: PosInt = 40000  # N_c
    time_curriculum: bool = True  # false: the full window [0, T] from the first step (ablation)
    use_data: bool = True  # false: residual only (vanilla DeepReach)
    refine: bool = True  # regenerate the labels every refine_every seconds of curriculum
    refine_every: NonNeg = 0.2  # H_R in seconds (the reference: 0.24 for the drones); 0: never
    lambda_init: NonNeg = 1.0
    lambda_cap: PosFloat = 1e5
    lambda_ema: Fraction = 0.9
    lambda_every: PosInt = 1  # steps between lambda updates (the reference: every step)
    importance: NonNeg = 1.0  # kappa, the MPC importance in lambda's rule


@dataclass
class FinetuneConfig:
    """Alg. 2 lines 17-18 at t = 0: false-positive-weighted data loss on learned-policy rollouts (spec 4)."""

    steps: Count = 10000
    lr: PosFloat = 1e-6
    lr_decay: Annotated[float, Range(gt=0, le=1)] = 0.9997  # ExponentialLR factor per step, as the reference
    lambda_fp: NonNeg = 100.0
    lambda_cap: PosFloat = 1e5  # lambda's rule goes on from the curriculum's lambda, with these keys
    lambda_ema: Fraction = 0.9
    lambda_every: PosInt = 1
    importance: NonNeg = 1.0
    num_states: PosInt = 1000  # initial states of the policy rollouts
    batch_size: PosInt = 100
    dt: PosFloat = 0.005  # rollout step of the policy labels; must divide T
    keep_fraction: Fraction = 0.6667  # share kept of the labels with t > 0 (all t = 0 labels are kept)
    relabel_every: PosInt = 20000  # steps between new policy labels
    pde_points: Count = 0  # collocation points per finetune step (0: train.pde_points, as the reference)
    boundary_fraction: Fraction = 0.0  # share of the t0 = 0 rollout starts near the learned boundary
    boundary_band: PosFloat = 0.25  # "near": |V_theta(0, x)| < band, by rejection from uniform states
    # share of each data batch drawn from the false positives found so far (kept over relabels)
    failure_fraction: Annotated[float, Range(ge=0, lt=1)] = 0.0


@dataclass
class VerifyConfig:
    """Verification and metrics settings (defaults: the paper's eps = 1e-3, beta = 1e-16, M = 5)."""

    method: Literal["scenario", "conformal"] = "scenario"
    epsilon: Probability = 1e-3
    beta: Probability = 1e-16
    rounds: PosInt = 5  # M
    dt: PosFloat = 0.0025  # rollout step of the learned policy (the reference's); must divide T
    integrator: Integrator = "euler"  # euler (the reference's) | rk4
    recheck: bool = True  # re-check the final delta on fresh samples
    start: Literal["box", "learned"] = "box"  # round 1's set: the whole box (the paper's) or the learned set
    volume_samples: PosInt = 1_000_000  # uniform states for the volumes
    candidate_batch: PosInt = 100_000  # rejection sampling of states above delta
    max_candidates: PosInt = 10_000_000
    conformal_samples: PosInt = 300_000
    conformal_levels: PosInt = 100
    chunk: PosInt = 100_000  # states per rollout chunk
    # games only: besides the learned value's d*, each sampled state is also rolled out against this many random
    # disturbance sequences (box corners, switching on 4 blocks); a violation if any opponent breaks it; 0: d* only
    disturbance_samples: Annotated[int, Range(ge=0)] = 4
    slices: dict[str, dict[str, float | str]] = field(default_factory=dict)  # name -> {state: value or state}

    def check(self, prefix: str) -> None:
        check_feasible(self, self.method, prefix)


def scenario_count(epsilon: float, beta: float) -> int:
    """N = ceil((2 / eps) (ln(1 / beta) + 1)): 75,683 for eps = 1e-3, beta = 1e-16."""
    return int(math.ceil((2.0 / epsilon) * (math.log(1.0 / beta) + 1.0)))


def check_feasible(vc: VerifyConfig, method: str, prefix: str = "verify.") -> None:
    """Refuse, before any rollout, an eps and beta the config's sample counts cannot certify."""
    eps, beta = vc.epsilon, vc.beta
    if method == "scenario":
        n = scenario_count(eps, beta)
        if n > vc.max_candidates:
            raise ConfigError(f"{prefix}epsilon", f"= {eps:g} with beta = {beta:g} needs {n:,} rollouts per round, "
                                                  f"more than {prefix}max_candidates = {vc.max_candidates:,} draws "
                                                  "can give: raise epsilon or max_candidates")
    else:  # the smallest eps one batch can show: no violation among all its samples, at beta / (levels + 1)
        b = beta / (vc.conformal_levels + 1)
        best = -math.expm1(math.log(b) / vc.conformal_samples)
        if best > eps:
            raise ConfigError(f"{prefix}epsilon", f"= {eps:g} is below what {vc.conformal_samples:,} conformal samples "
                                                  f"can show at beta = {beta:g} ({best:.3g} with no violation at all): "
                                                  "raise epsilon or verify.conformal_samples")


@dataclass
class FilterConfig:
    """The safety-filter evaluation (paper Sec. IV-D): episodes of a nominal controller, filtered and not."""

    episodes: PosInt = 30  # the paper's 30 trajectories
    horizon: PosFloat = 25.0  # seconds per episode (the paper's 25 s)
    dt: PosFloat = 0.01  # control and integration step
    integrator: Integrator = "rk4"
    filters: list[Literal["none", "switch", "blend", "lookahead", "mpc"]] = field(
        default_factory=lambda: ["none", "switch", "blend", "lookahead", "mpc"])
    gamma: PosFloat = 1.0  # the blending filter's grad V . f >= -gamma V (the paper's gamma = 1)
    threshold: float | None = None  # the level the filters keep V above; None: the verified delta + margin
    margin: float = 0.0  # added to the verified delta (or to 0, the learned set's level) when threshold is None
    latency_samples: PosInt = 100  # single states timed per filter (median and 99th percentile)
    lookahead_steps: PosInt = 10  # the lookahead's horizon, in steps of filter.dt
    lookahead_samples: Annotated[int, Range(ge=2)] = 32  # held controls it scores: nominal, safe, perturbations
    lookahead_noise: Annotated[float, Range(ge=0)] = 0.3  # their Gaussian spread, in half-widths of the box
    lookahead_dt: PosFloat | None = None  # the lookahead's own step; None: filter.dt
    lookahead_integrator: Integrator | None = None  # its model of the car; None: filter.integrator
    lookahead_policy: bool = True  # the safe control's row follows grad V's policy step by step (a gradient per step)
    lookahead_lattice: bool = True  # the control box's {low, centre, high}^m among the candidates (where they fit)
    # where the nominal fails: the candidate closest to it that clears the level (least restrictive), or the best
    lookahead_select: Literal["closest", "best"] = "closest"
    lookahead_hysteresis: Annotated[float, Range(ge=0)] = 0.02  # closest: a replacement clears level + this (V's units)
    model: Literal["finetune", "curriculum"] = "finetune"  # the pipeline's checkpoint the filter reads by default
    certify_samples: Annotated[int, Range(ge=0)] = 2000  # closed loops from the start set per certified filter; 0: off
    certify: list[Literal["none", "switch", "blend", "lookahead", "mpc"]] = field(
        default_factory=lambda: ["none", "switch", "blend", "lookahead"])  # mpc: 2,000 online MPC loops (slow)
    # a game's episodes (and certified loops): the disturbance plays the learned value's d* (the worst case the
    # value knows), random corners of its box switched every T ("sampled"), or d = 0 ("none")
    opponent: Literal["learned", "sampled", "none"] = "learned"


def digest_of(data: dict, sections: tuple[str, ...] | None = None) -> str:
    """:meth:`Config.digest` of a config as plain data (an artifact's stored ``config``); a missing section hashes
    as null, so a config written before the section existed differs."""
    if sections is not None:
        data = {k: data.get(k) for k in sections}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class CompareConfig:
    """The paper's comparison (Table II): what the baselines need beyond the case's own settings."""

    distill_states: PosInt = 50000  # MPC initial states of the distillation's denser label set
    rollout_samples: PosInt = 75683  # uniform states of each method's learned set rolled out under its controller
    cbf_lr: PosFloat = 1e-3  # the neural CBF's Adam rate (neural_clbf's primal_learning_rate)
    cbf_alpha: PosFloat = 1.0  # its decrease condition max_u grad h . f + alpha h >= 0 (neural_clbf's cbf_lambda)
    cbf_omega: PosFloat | None = None  # the barrier's SIREN omega; None = the case's model.omega (the same network)


@dataclass
class Config:
    """A whole pipeline: the system and every stage's parameters."""

    system: str = "drone2d"
    system_params: dict[str, Any] = field(default_factory=dict)
    seed: Annotated[int, Range(ge=0, le=2**63 - 1)] = 0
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
    filter: FilterConfig = field(default_factory=FilterConfig)
    compare: CompareConfig = field(default_factory=CompareConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self, sections: tuple[str, ...] | None = None) -> str:
        """A short hash of the resolved configuration (or of some of its sections), recorded as provenance."""
        return digest_of(self.to_dict(), sections)

    def check(self, prefix: str) -> None:
        dev = self.device
        if not (dev == "cpu" or dev == "cuda" or (dev.startswith("cuda:") and dev[5:].isdigit())):
            raise ConfigError("device", f"must be cpu, cuda or cuda:N, got {dev!r}")


def check_for_system(config: Config, system) -> None:
    """The checks that need the system: rollout steps that divide T, the state names slices and drops use."""
    big_t = float(system.horizon)
    for key, dt in (("verify.dt", config.verify.dt), ("finetune.dt", config.finetune.dt)):
        steps = big_t / dt
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ConfigError(key, f"= {dt:g} does not divide the horizon T = {big_t:g} ({steps:.4g} steps): "
                                   "its rollouts must cover exactly [0, T]")
    names = set(system.state_names)
    for state in config.model.drop_inputs:
        if state not in names:
            raise ConfigError("model.drop_inputs", f"names {state!r}, not a state of {system.name} "
                                                   f"{list(system.state_names)}")
    from reachcli import slices

    for name, spec in config.verify.slices.items():
        slices.resolve(system, spec, f"config key 'verify.slices.{name}'")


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


def profiles_of(path: str | Path | None) -> list[str]:
    """The profile names a pipeline file offers (none without a file)."""
    if path is None:
        return []
    profiles = read_yaml(Path(path)).get("profiles") or {}
    return sorted(profiles) if isinstance(profiles, dict) else []


def load_config(
    path: str | Path | None = None,
    profile: str | None = None,
    overrides: list[str] | None = None,
    *,
    system: str | None = None,
    seed: int | None = None,
    device: str | None = None,
    flags: dict[str, Any] | None = None,
) -> Config:
    """Resolve a Config from a pipeline file, one of its profiles, ``--set`` items and flags (``flags``: dotted
    config keys given by a stage's own flags, e.g. ``{"verify.epsilon": 1e-4}``)."""
    if path is None and system is not None:
        path = default_config_path(system)
    data: dict = {}
    source = str(path) if path is not None else f"the defaults of system {system!r}"
    if path is not None:
        data = read_yaml(Path(path))
    profiles = data.pop("profiles", {}) or {}
    data.pop("case", None)  # how the case is run and shown (reachcli/run/case.py), not a number of the config
    if not isinstance(profiles, dict):
        raise ReachError(f"{source}: 'profiles' must be a mapping of profile name to overrides")
    if profile is not None:
        if path is None:
            raise ReachError(f"system {system!r} has no pipeline file (pipelines/<name>.yaml), so no profile "
                             f"{profile!r}: give --config FILE with a 'profiles' mapping (e.g. examples/dubins3d.yaml)")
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
    flags = {k: v for k, v in (flags or {}).items() if v is not None}
    if flags:
        data = _deep_merge(data, parse_set([f"{k}={v!r}" for k, v in flags.items()]))
    try:
        return build(Config, data)
    except ConfigError as e:
        given = {"system": system, "seed": seed, "device": device, **flags}
        if given.get(e.key) is not None:  # the bad value is an argument, not the file's
            value = given[e.key]
            why = e.why.split(", got")[0].removeprefix(f"= {value:g} " if isinstance(value, float) else "")
            raise ArgumentError(e.key, f"{value!r}: {why}") from None
        raise ReachError(f"{source}: {e}") from None
