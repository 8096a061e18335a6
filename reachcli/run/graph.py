"""The stage graph, once: each stage's file, the config sections it reads, the files it reads, its command's help
and how it runs. The CLI's commands (reachcli/cli.py), the runner (reachcli/run/runner.py: ``make``, compare's
baselines, ablation's variants) and ``reach slurm``'s plan are all read from this table.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from reachcli.config import Config
from reachcli.errors import ReachError
from reachcli.run.case import NEED_NOMINAL, CaseSpec

SYSTEM = ("system", "system_params")
TRAINING = ("pretrain", "curriculum", "finetune")
SHARED_STAGES = ("pretrain", "curriculum", "finetune", "verify")  # the stages that share their work under torchrun
Reads = Callable[[Config, CaseSpec], dict[str, str]]


@dataclass(frozen=True)
class Stage:
    """One stage: its command name, output file in the case folder, config sections and the files it reads.

    ``reads(config, case)`` maps each of the stage's file parameters (its flag without ``--``) to the stage whose
    output it reads in a walk; ``files`` are every file parameter its command takes (``required`` ones it cannot
    run without); ``run(call)`` makes the output; ``summary(path)`` is the line after ``wrote PATH:``."""

    name: str
    output: str
    sections: tuple[str, ...]
    reads: Reads
    run: Callable[[StageCall], object]
    summary: Callable[[Path], str]
    help: str
    files: tuple[str, ...] = ()
    required: tuple[str, ...] = ()


@dataclass
class StageCall:
    """What a stage's run gets: the config, the case, its input files by parameter, its output, the stage's own
    arguments (``args``: a curriculum segment's window, a plot's axes) and where its messages go."""

    config: Config
    case: CaseSpec
    folder: Path
    inputs: dict[str, Path]
    out: Path
    log: Callable[[str], None]
    args: dict = field(default_factory=dict)
    show: Callable[[str], None] = print  # the tables a researcher reads (stdout); log: progress (stderr)
    profile: str | None = None


def model_stage(config: Config) -> str:
    """The training stage whose checkpoint the pipeline verifies: the finetune, or the curriculum where the finetune
    has no steps (a curriculum has at least one)."""
    return "finetune" if config.finetune.steps > 0 else "curriculum"


def has_truth(config: Config, case: CaseSpec) -> bool:
    """Whether the case is verified against a ground truth: a grid up to 4-D or the system's decomposition."""
    from reachcli.run.stages.data import has_ground_truth

    return case.truth == "auto" and has_ground_truth(config)


# ---- each stage: what it reads, how it runs, what it says -----------------------------------------
def _gen_mpc_line(path: Path) -> str:
    from reachcli.run.artifacts import read_attrs

    a = read_attrs(path)
    rate = a["num_states"] / max(a["seconds"], 1e-9)
    return (f"{a['num_labels']} labels from {a['num_states']} states in {a['seconds']:.2f} s "
            f"({rate:,.0f} states/s)")


def _bootstrap_line(path: Path) -> str:
    from reachcli.run.artifacts import read_attrs

    a = read_attrs(path)
    return f"{a['num_labels']} labels bootstrapped from {a['num_states']} trajectories"


def _refine_line(path: Path) -> str:
    from reachcli.run.artifacts import read_attrs

    a = read_attrs(path)
    return f"{a['num_labels']} labels (refinement {a['refinement']}, window from t = {a['t_switch']:.3f})"


def _truth_line(path: Path) -> str:
    from reachcli.run.artifacts import read_attrs

    s = read_attrs(path)["solver"]
    return f"grid {'x'.join(map(str, s['grid_shape']))}, {s['steps']} steps in {s['seconds']:.1f} s"


def _ckpt_line(path: Path) -> str:
    from reachcli.run.checkpoint import load_checkpoint

    ck = load_checkpoint(path)
    return f"{ck['phase']} step {ck['step']}, lambda {ck['lambda']:.4g}, {ck.get('refinements', 0)} refinements"


def _verify_line(path: Path) -> str:
    from reachcli.run.report import verify_line
    from reachcli.run.stages.evaluate import read_report

    return verify_line(read_report(path))


def _filter_line(path: Path) -> str:
    from reachcli.run.artifacts import read_json

    r = read_json(path)
    return f"{len(r['filters'])} filters x {r['episodes']} episodes of {r['horizon_s']:g} s"


def _run_gen_mpc(c: StageCall) -> None:
    from reachcli.run.stages import data

    data.gen_mpc(c.config, c.out, c.args.get("shard"))


def _run_bootstrap(c: StageCall) -> None:
    from reachcli.run.stages import data

    data.bootstrap(c.config, c.inputs["input"], c.out)


def _run_pretrain(c: StageCall) -> None:
    from reachcli.run.stages import training

    training.pretrain(c.config, c.inputs["input"], c.out)


def _curriculum_reads(cfg: Config, case: CaseSpec) -> dict[str, str]:
    cc = cfg.curriculum
    return {**({"checkpoint": "pretrain"} if cfg.pretrain.steps > 0 else {}),
            **({"input": "bootstrap"} if cc.use_data or cc.refine else {})}


def _run_curriculum(c: StageCall) -> None:
    from reachcli.run.stages import training

    training.curriculum(c.config, c.inputs.get("input"), c.inputs.get("checkpoint"), c.out, c.args.get("from_time"),
                        c.args.get("to_time"))


def _run_refine(c: StageCall) -> None:
    from reachcli.run.stages import training

    training.refine(c.config, c.inputs["checkpoint"], c.out, c.args.get("time"))


def _run_finetune(c: StageCall) -> None:
    from reachcli.run.stages import training

    training.finetune(c.config, c.inputs["checkpoint"], c.out)


def _run_ground_truth(c: StageCall) -> None:
    from reachcli.run.stages import data

    data.ground_truth(c.config, c.out)


def _verify_reads(cfg: Config, case: CaseSpec) -> dict[str, str]:
    return {"checkpoint": model_stage(cfg), **({"ground_truth": "ground-truth"} if has_truth(cfg, case) else {})}


def _run_verify(c: StageCall) -> None:
    from reachcli.run.report import format_report
    from reachcli.run.stages import evaluate

    r = evaluate.verify(c.config, c.inputs["checkpoint"], c.out, None, c.inputs.get("ground_truth"), log=c.log)
    c.show(format_report(r))
    if r["verified_set"] == "empty" and c.profile == "smoke":
        c.show("  (an empty verified set is expected at smoke size: the smoke profile trains for seconds to test "
               "that the chain runs; --profile cpu trains a real one)")


def _plot_reads(cfg: Config, case: CaseSpec) -> dict[str, str]:
    return {"checkpoint": model_stage(cfg), "verify": "verify",
            **({"ground_truth": "ground-truth"} if has_truth(cfg, case) else {}),
            **({"labels": "bootstrap"} if case.plot.labels else {})}


def plot_fix(case: CaseSpec) -> dict:
    """The case's fixed states as the plot stage takes them (numbers as floats, ties as names)."""
    return {k: v if isinstance(v, str) else float(v) for k, v in case.plot.fix.items()}


def _run_plot(c: StageCall) -> None:
    from reachcli.run.stages import evaluate

    p, a = c.case.plot, c.args  # the command's flags over the case's plot section
    evaluate.plot(c.config, c.inputs["checkpoint"], c.out.parent, a.get("x") or p.x, a.get("y") or p.y,
                  {**plot_fix(c.case), **(a.get("fix") or {})}, a.get("slices") or p.slices or None,
                  c.inputs.get("verify"), c.inputs.get("ground_truth"), c.inputs.get("labels"),
                  p.rollouts if a.get("rollouts") is None else a["rollouts"], a.get("time") or 0.0, case=c.case)


def _filter_reads(cfg: Config, case: CaseSpec) -> dict[str, str]:
    case.function("filter.nominal", need=NEED_NOMINAL)  # a walk to the filter refuses a case without one, first
    model = cfg.filter.model  # finetune: with the pipeline's verify report, which is of that checkpoint
    return {"checkpoint": model, **({"verify": "verify"} if model == model_stage(cfg) else {})}


def _run_filter(c: StageCall) -> None:
    from reachcli.run.report import format_filter
    from reachcli.run.stages.filter import run_filter

    fc = c.config.filter
    r = run_filter(c.config, c.inputs["checkpoint"], c.out, fc.episodes, fc.filters, fc.horizon, fc.dt, log=c.log,
                   verify_json=c.inputs.get("verify"), gamma=fc.gamma, threshold=fc.threshold, margin=fc.margin,
                   latency_samples=fc.latency_samples, case=c.case)
    c.show(format_filter(r))


def _none(cfg: Config, case: CaseSpec) -> dict[str, str]:
    return {}


STAGES = (
    Stage("gen-mpc", "mpc.h5", SYSTEM + ("seed", "mpc"), _none, _run_gen_mpc, _gen_mpc_line,
          "Alg. 1: sampling-based MPC labels (t, x, V) with their optimal trajectories."),
    Stage("bootstrap", "boot.h5", SYSTEM + ("bootstrap",), lambda c, k: {"input": "gen-mpc"}, _run_bootstrap,
          _bootstrap_line, "Remark 2: more labels along each optimal trajectory of a gen-mpc label set.",
          ("input",), ("input",)),
    Stage("pretrain", "pretrain.pt", SYSTEM + ("seed", "model", "train", "pretrain"),
          lambda c, k: {"input": "bootstrap"}, _run_pretrain, _ckpt_line,
          "Supervised fit of V = l(x) + (T - t) NN(x, t) to a label set (resumes an interrupted run).",
          ("input",), ("input",)),
    # a curriculum refines its labels (mpc, bootstrap); a finetune rolls out its policy labels (mpc.integrator)
    Stage("curriculum", "curriculum.pt", SYSTEM + ("seed", "model", "train", "curriculum", "mpc", "bootstrap"),
          _curriculum_reads, _run_curriculum, _ckpt_line,
          "HJB-VI residual + lambda x data loss over a window growing from [T, T] to [0, T], with refinement.",
          ("checkpoint", "input")),
    Stage("refine", "refine.h5", SYSTEM + ("seed", "mpc", "bootstrap", "curriculum"),
          lambda c, k: {"checkpoint": "curriculum"}, _run_refine, _refine_line,
          "New MPC labels with a learned V as terminal cost and policy (checkpoint + window -> label set).",
          ("checkpoint",), ("checkpoint",)),
    Stage("finetune", "finetune.pt", SYSTEM + ("seed", "model", "train", "finetune", "mpc", "bootstrap"),
          lambda c, k: {"checkpoint": "curriculum"}, _run_finetune, _ckpt_line,
          "False-positive-weighted data loss at t = 0 on labels from the learned safe policy.",
          ("checkpoint",), ("checkpoint",)),
    Stage("ground-truth", "groundtruth.h5", SYSTEM + ("ground_truth",), _none, _run_ground_truth, _truth_line,
          "Grid solution of the HJB-VI (WENO5, Lax-Friedrichs, TVD-RK3) up to 4-D, or exact by decomposition."),
    Stage("verify", "verify.json", SYSTEM + ("seed", "verify"), _verify_reads, _run_verify, _verify_line,
          "Scenario / conformal correction delta, verified safe set, recovered volume (and metrics vs a truth).",
          ("checkpoint", "ground_truth"), ("checkpoint",)),
    Stage("plot", "plots/training.png", SYSTEM + ("verify",), _plot_reads, _run_plot,
          lambda p: f"training curves and the value slices in {p.parent}",
          "The paper's Fig. 3 style: a value slice with learned, verified and true contours; training curves.",
          ("checkpoint", "verify", "ground_truth", "labels"), ("checkpoint",)),
    Stage("filter", "filter.json", SYSTEM + ("seed", "filter", "mpc"), _filter_reads, _run_filter, _filter_line,
          "The learned value as a safety filter: a nominal controller, unfiltered and filtered, over episodes.",
          ("checkpoint", "verify"), ("checkpoint",)),
)
BY_NAME = {s.name: s for s in STAGES}
# what `make <case>` and `reach run` make: the verified value and its plots, and the filter where the case has one
PIPELINE = ("verify", "plot")


def pipeline_targets(case: CaseSpec) -> tuple[str, ...]:
    """The stages a case's pipeline ends with."""
    return PIPELINE + (("filter",) if case.filter.pipeline else ())


def output(stage: str) -> str:
    """The file name a stage writes in a case folder."""
    return BY_NAME[stage].output


def stage_of(file: str) -> str:
    """The stage that writes ``file`` (a name in a case folder, e.g. ``boot.h5`` or ``plots/training.png``)."""
    for s in STAGES:
        if s.output == file:
            return s.name
    known = ", ".join(s.output for s in STAGES)
    raise ReachError(f"{file}: no stage writes it (a case folder holds {known})")


def stage_digest(config: Config, stage: str) -> str:
    """The hash of the config sections a stage reads: its artifact is stale when this changes."""
    return config.digest(BY_NAME[stage].sections)


def case_folder(case: str, profile: str | None, seed: int | None = None, root: str | Path = "artifacts") -> Path:
    """``artifacts/<case>/<profile>[-seed<N>]`` (``default`` without a profile)."""
    name = (profile or "default") + (f"-seed{seed}" if seed is not None else "")
    return Path(root) / case / name


def parse_folder(path: str | Path) -> tuple[str, str, int | None, str]:
    """``artifacts/<case>/<profile>[-seed<N>]/<file>`` -> (case, profile, seed, file): the layout :func:`case_folder`
    writes, read back for ``make artifacts/...`` and ``reach run FILE``."""
    parts = Path(path).parts
    if len(parts) < 4 or parts[0] != "artifacts":
        raise ReachError(f"{path}: expected artifacts/<case>/<profile>[-seed<N>]/<file>")
    case, folder, file = parts[1], parts[2], "/".join(parts[3:])
    profile, sep, seed = folder.partition("-seed")
    if sep and not seed.isdigit():
        raise ReachError(f"{path}: the folder {folder!r} is <profile>-seed<N> with a whole N")
    return case, profile, int(seed) if sep else None, file


# ---- a walk's view of the graph ---------------------------------------------------------------------
@dataclass
class Graph:
    """One walk's view of the graph: a config and case, the folder its outputs go to, and the files it takes as
    made elsewhere (``shared``: stage -> path, e.g. a variant's labels from its case's folder)."""

    config: Config
    case: CaseSpec
    folder: Path
    shared: Mapping[str, Path]
    model: str | None = None  # the checkpoint verify and plot read (None: :func:`model_stage`)

    def reads(self, stage: str) -> dict[str, str]:
        r = BY_NAME[stage].reads(self.config, self.case)
        if self.model is not None and stage in ("verify", "plot"):
            r["checkpoint"] = self.model
        return r

    def path(self, stage: str) -> Path:
        return Path(self.shared[stage]) if stage in self.shared else self.folder / output(stage)

    def order(self, targets: Sequence[str]) -> list[str]:
        """The stages ``targets`` need, each after the ones it reads, in the graph's order; shared ones left out."""
        for t in targets:
            if t not in BY_NAME:
                raise ReachError(f"no stage {t!r} (stages: {', '.join(BY_NAME)})")
        need: set[str] = set()

        def visit(s: str) -> None:
            if s in need or s in self.shared:
                return
            need.add(s)
            for up in self.reads(s).values():
                visit(up)

        for t in targets:
            visit(t)
        return [s.name for s in STAGES if s.name in need]
