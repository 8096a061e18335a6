"""The ``reach`` command: one subcommand per stage; flags -> config -> a stage function.

Flags are named here and nowhere else: a stage reports a bad argument by its parameter name
(:class:`ArgumentError`) and :func:`main` says which flag gave it. Every error a user can cause is a
:class:`ReachError`, printed as one line with exit code 2. Heavy modules (torch) are imported inside
the commands, so ``reach stamp`` and ``--help`` start fast.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from reachcli.config import Config, default_config_path, load_config, profiles_of
from reachcli.errors import ArgumentError, ReachError
from reachcli.pipeline import case_folder, output, write_stamps

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Learned Hamilton-Jacobi reachability with MPC guidance: safe sets of robots, stage by stage.",
)

FLAGS = {"shard": "--shard", "from_time": "--from-time", "to_time": "--to-time", "input": "--input",
         "time": "--time", "method": "--method", "x": "--x", "y": "--y", "slice": "--slice", "rollouts": "--rollouts",
         "variants": "--variant", "checkpoint": "--checkpoint", "device": "--device", "seed": "--seed",
         "system": "--system", "verify.epsilon": "--epsilon", "verify.beta": "--beta",
         "verify.method": "--method", "filter.episodes": "--episodes", "filter.filters": "--filters",
         "filters": "--filters", "episodes": "--episodes",
         "methods": "--method", "shards": "--shards", "gpus": "--gpus"}

SHARED_STAGES = ("pretrain", "curriculum", "finetune", "verify")  # the stages that share their work under torchrun

SystemOpt = Annotated[str | None, typer.Option("--system", help="System name, or package.module:ClassName.")]
ConfigOpt = Annotated[Path | None, typer.Option("--config", help="Pipeline YAML (default pipelines/<system>.yaml).")]
ProfileOpt = Annotated[str | None, typer.Option("--profile", help="Profile of the pipeline file: paper, cpu, smoke.")]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Override a config key: --set mpc.samples=50.")]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Random seed (default: the config's).")]
DeviceOpt = Annotated[str | None, typer.Option("--device", help="cpu or cuda (default: the config's).")]
OutOpt = Annotated[Path | None, typer.Option("--out", help="Output file (default artifacts/<case>/<profile>/...).")]
InputOpt = Annotated[Path | None, typer.Option("--input", help="Input artifact (default: the previous stage's).")]
CheckpointOpt = Annotated[Path | None, typer.Option("--checkpoint", help="Checkpoint to start from.")]
GroundTruthOpt = Annotated[Path | None, typer.Option("--ground-truth", help="Ground truth for MSE / FP / FN.")]


class Case:
    """The config the flags resolve to and the folder its artifacts default to."""

    def __init__(self, system, config, profile, sets, seed, device, flags: dict | None = None) -> None:
        if system is None and config is None:
            raise ReachError("give --system NAME or --config FILE (see 'reach systems')")
        self.cfg: Config = load_config(config, profile, sets or [], system=system, seed=seed, device=device,
                                       flags=flags)
        name = config.stem if config is not None else self.cfg.system.replace(":", "_").replace(".", "_")
        self.folder = case_folder(name, profile, seed)
        self.source = config if config is not None else default_config_path(self.cfg.system)
        self.profile = profile

    def start(self, stage: str, out: Path | str) -> None:
        """The first line of a stage's output: what runs, with which profile, where it writes (after the config and
        the system passed their checks, so that a bad one is the only line)."""
        from reachcli import distributed
        from reachcli.stages.common import build_system

        if stage not in SHARED_STAGES:
            distributed.refuse(stage)
        build_system(self.cfg)
        if not _main_rank():
            return
        if self.source is None:
            where = f"the defaults of {self.cfg.system} (no pipeline file)"
        elif self.profile is None:
            offered = ", ".join(profiles_of(self.source)) or "none"
            where = f"no profile: the top-level settings of {self.source} (its profiles: {offered}; see --profile)"
        else:
            where = f"profile {self.profile} of {self.source}"
        typer.echo(f"reach {stage}: {self.cfg.system}, {where}, seed {self.cfg.seed}, {self.cfg.device} -> {out}",
                   err=True)

    def path(self, stage: str, given: Path | None = None) -> Path:
        """``given``, or the stage's file in the case folder."""
        return given if given is not None else self.folder / output(stage)


def _main_rank() -> bool:
    """Outside torchrun, or its rank 0: the one that prints what a stage wrote."""
    return os.environ.get("RANK", "0") in ("", "0")


def _done(path: Path, summary: str) -> None:
    if _main_rank():
        typer.echo(f"wrote {path}: {summary}")


def _ckpt_summary(path: Path) -> str:
    from reachcli.checkpoint import load_checkpoint

    ck = load_checkpoint(path)
    return f"{ck['phase']} step {ck['step']}, lambda {ck['lambda']:.4g}, {ck.get('refinements', 0)} refinements"


@app.command("gen-mpc")
def gen_mpc_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None,
    shard: Annotated[str | None, typer.Option(
        "--shard", help="Make shard i of n (i/n); defaults from SLURM_ARRAY_TASK_ID / _COUNT.")] = None,
) -> None:
    """Alg. 1: sampling-based MPC labels (t, x, V) with their optimal trajectories."""
    from reachcli import stages
    from reachcli.artifacts import read_attrs

    case = Case(system, config, profile, set_, seed, device)
    if shard is None and "SLURM_ARRAY_TASK_ID" in os.environ and "SLURM_ARRAY_TASK_COUNT" in os.environ:
        shard = f"{os.environ['SLURM_ARRAY_TASK_ID']}/{os.environ['SLURM_ARRAY_TASK_COUNT']}"
    sh = stages.parse_shard(shard)
    default = case.folder / f"mpc.shard{sh[0]}of{sh[1]}.h5" if sh else case.path("gen-mpc")
    case.start("gen-mpc", out or default)
    path = stages.gen_mpc(case.cfg, out or default, sh)
    a = read_attrs(path)
    rate = a["num_states"] / max(a["seconds"], 1e-9)
    _done(path, f"{a['num_labels']} labels from {a['num_states']} states in {a['seconds']:.2f} s "
                f"({rate:,.0f} states/s)")


@app.command("bootstrap")
def bootstrap_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, input: InputOpt = None,
) -> None:
    """Remark 2: more labels along each optimal trajectory of a gen-mpc label set."""
    from reachcli import stages
    from reachcli.artifacts import read_attrs

    case = Case(system, config, profile, set_, seed, device)
    src = case.path("gen-mpc", input)
    case.start("bootstrap", case.path("bootstrap", out))
    path = stages.bootstrap(case.cfg, src, case.path("bootstrap", out))
    a = read_attrs(path)
    _done(path, f"{a['num_labels']} labels bootstrapped from {a['num_states']} trajectories of {src}")


@app.command("ground-truth")
def ground_truth_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None,
) -> None:
    """Grid solution of the HJB-VI (WENO5, Lax-Friedrichs, TVD-RK3) up to 4-D, or exact by decomposition."""
    from reachcli import stages
    from reachcli.artifacts import read_attrs

    case = Case(system, config, profile, set_, seed, device)
    case.start("ground-truth", case.path("ground-truth", out))
    path = stages.ground_truth(case.cfg, case.path("ground-truth", out))
    s = read_attrs(path)["solver"]
    _done(path, f"grid {'x'.join(map(str, s['grid_shape']))}, {s['steps']} steps in {s['seconds']:.1f} s")


@app.command("pretrain")
def pretrain_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, input: InputOpt = None,
) -> None:
    """Supervised fit of V = l(x) + (T - t) NN(x, t) to a label set (resumes an interrupted run)."""
    from reachcli import stages

    case = Case(system, config, profile, set_, seed, device)
    case.start("pretrain", case.path("pretrain", out))
    path = stages.pretrain(case.cfg, case.path("bootstrap", input), case.path("pretrain", out))
    _done(path, _ckpt_summary(path))


@app.command("curriculum")
def curriculum_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, input: InputOpt = None,
    checkpoint: CheckpointOpt = None,
    from_time: Annotated[float | None, typer.Option("--from-time", help="Window start this segment begins at.")] = None,
    to_time: Annotated[float | None, typer.Option("--to-time", help="Stop once the window is below this t.")] = None,
) -> None:
    """HJB-VI residual + lambda x data loss over a window growing from [T, T] to [0, T], with refinement."""
    from reachcli import stages

    case = Case(system, config, profile, set_, seed, device)
    init = case.path("pretrain", checkpoint)
    init = init if init.exists() or checkpoint is not None else None
    if input is None and init is None:
        input = case.path("bootstrap")
    case.start("curriculum", case.path("curriculum", out))
    path = stages.curriculum(case.cfg, input, init, case.path("curriculum", out), from_time, to_time)
    _done(path, _ckpt_summary(path))


@app.command("refine")
def refine_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, checkpoint: CheckpointOpt = None,
    time_: Annotated[float | None, typer.Option("--time", help="Window start (default: the checkpoint's).")] = None,
) -> None:
    """New MPC labels with a learned V as terminal cost and policy (checkpoint + window -> label set)."""
    from reachcli import stages
    from reachcli.artifacts import read_attrs

    case = Case(system, config, profile, set_, seed, device)
    if checkpoint is None:
        raise ReachError("refine: give the learned value function with --checkpoint")
    case.start("refine", case.path("refine", out))
    path = stages.refine(case.cfg, checkpoint, case.path("refine", out), time_)
    a = read_attrs(path)
    _done(path, f"{a['num_labels']} labels (refinement {a['refinement']}, window from t = {a['t_switch']:.3f})")


@app.command("finetune")
def finetune_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, checkpoint: CheckpointOpt = None,
) -> None:
    """False-positive-weighted data loss at t = 0 on labels from the learned safe policy."""
    from reachcli import stages

    case = Case(system, config, profile, set_, seed, device)
    case.start("finetune", case.path("finetune", out))
    path = stages.finetune(case.cfg, case.path("curriculum", checkpoint), case.path("finetune", out))
    _done(path, _ckpt_summary(path))


@app.command("verify")
def verify_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, checkpoint: CheckpointOpt = None,
    method: Annotated[str | None, typer.Option("--method", help="scenario (the paper's) or conformal.")] = None,
    epsilon: Annotated[float | None, typer.Option("--epsilon", help="Violation rate to certify (verify.epsilon).")]
    = None,
    beta: Annotated[float | None, typer.Option("--beta", help="Confidence 1 - beta (verify.beta).")] = None,
    ground_truth: GroundTruthOpt = None,
) -> None:
    """Scenario / conformal correction delta, verified safe set, recovered volume (and metrics vs a truth)."""
    from reachcli import stages
    from reachcli.report import format_report, verify_line

    case = Case(system, config, profile, set_, seed, device,
                {"verify.epsilon": epsilon, "verify.beta": beta, "verify.method": method})
    path = case.path("verify", out)
    case.start("verify", path)
    r = stages.verify(case.cfg, case.path("finetune", checkpoint), path, None, ground_truth,
                      log=lambda m: typer.echo(m, err=True))
    if _main_rank():
        typer.echo(format_report(r))
    if r["verified_set"] == "empty" and case.profile == "smoke" and _main_rank():
        typer.echo("  (an empty verified set is expected at smoke size: the smoke profile trains for seconds to test "
                   "that the chain runs; --profile cpu trains a real one)")
    _done(path, verify_line(r))


@app.command("filter")
def filter_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, checkpoint: CheckpointOpt = None,
    verify_json: Annotated[Path | None, typer.Option("--verify", help="verify.json: start inside its set.")] = None,
    episodes: Annotated[int | None, typer.Option("--episodes", help="Episodes per filter (filter.episodes).")] = None,
    filters: Annotated[str | None, typer.Option(
        "--filters", help="Comma-separated: none,switch,blend,lookahead,mpc.")] = None,
) -> None:
    """The learned value as a safety filter: a racing nominal controller, unfiltered and filtered, over episodes."""
    from reachcli.report import format_filter
    from reachcli.stages import filter as flt

    chosen = filters.split(",") if filters is not None else None
    case = Case(system, config, profile, set_, seed, device, {"filter.episodes": episodes, "filter.filters": chosen})
    path = case.path("filter", out)
    model = case.path(case.cfg.filter.model, checkpoint)
    own_report = checkpoint is None and case.cfg.filter.model == "finetune"  # the pipeline's report is finetune.pt's
    if verify_json is None and own_report and case.path("verify").exists():
        verify_json = case.path("verify")
    case.start("filter", path)
    fc = case.cfg.filter
    r = flt.run_filter(case.cfg, model, path, fc.episodes, fc.filters, fc.horizon, fc.dt,
                       log=lambda m: typer.echo(m, err=True), verify_json=verify_json, gamma=fc.gamma,
                       threshold=fc.threshold, margin=fc.margin, latency_samples=fc.latency_samples)
    typer.echo(format_filter(r))
    _done(path, f"{len(r['filters'])} filters x {r['episodes']} episodes of {r['horizon_s']:g} s")


def _parse_fix(items: list[str] | None) -> dict:
    fixed: dict = {}
    for item in items or []:
        k, sep, v = item.partition("=")
        if not sep:
            raise ReachError(f"--fix {item!r}: expected NAME=VALUE (or NAME=OTHER_STATE)")
        try:
            fixed[k] = float(v)
        except ValueError:
            fixed[k] = v
    return fixed


@app.command("plot")
def plot_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, checkpoint: CheckpointOpt = None,
    out: Annotated[Path | None, typer.Option("--out", help="Folder for the PNGs (default .../plots).")] = None,
    verify_json: Annotated[Path | None, typer.Option("--verify", help="verify.json: draw its delta.")] = None,
    ground_truth: Annotated[Path | None, typer.Option("--ground-truth", help="Draw the true boundary.")] = None,
    labels: Annotated[Path | None, typer.Option("--labels", help="Label set: its points near the slice.")] = None,
    x: Annotated[str | None, typer.Option("--x", help="State on the horizontal axis.")] = None,
    y: Annotated[str | None, typer.Option("--y", help="State on the vertical axis.")] = None,
    fix: Annotated[list[str] | None, typer.Option(
        "--fix", help="Set a state: --fix K=12, or tie it: --fix x2..x39=x1 (repeatable).")] = None,
    slice_: Annotated[list[str] | None, typer.Option(
        "--slice", help="A named slice of verify.slices (repeatable; 'all' for every one).")] = None,
    rollouts: Annotated[int, typer.Option("--rollouts", help="Draw this many safe-policy rollouts.")] = 0,
    time_: Annotated[float, typer.Option("--time", help="Time of the slice (paper clock).")] = 0.0,
) -> None:
    """The paper's Fig. 3 style: a value slice with learned, verified and true contours; training curves."""
    from reachcli import stages

    case = Case(system, config, profile, set_, seed, device)
    folder = out if out is not None else case.folder / "plots"
    case.start("plot", folder)
    for path in stages.plot(case.cfg, case.path("finetune", checkpoint), folder, x, y, _parse_fix(fix), slice_,
                            verify_json, ground_truth, labels, rollouts, time_):
        _done(path, "training curves" if path.name == "training.png" else "value slice")


@app.command("summary")
def summary_cmd(folder: Annotated[Path, typer.Argument(help="A case's artifact folder, e.g. artifacts/drone2d/cpu.")]):
    """The table a pipeline ends with: volumes, delta, MSE, FP rate, true safe volume, time per stage."""
    from reachcli import stages

    typer.echo(stages.summary(folder))


@app.command("results")
def results_cmd(
    profile: Annotated[str | None, typer.Option("--profile", help="Only this profile's runs (default: all).")] = None,
    root: Annotated[Path, typer.Option("--root", help="The artifacts folder.")] = Path("artifacts"),
) -> None:
    """Every case's pipeline run (its verify.json) as one markdown table, with date, commit and threads."""
    from reachcli.report import results

    typer.echo(results(root, profile))


@app.command("ablation")
def ablation_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None,
    variant: Annotated[list[str] | None, typer.Option("--variant", help="A variant to run (default: all).")] = None,
) -> None:
    """The paper's Table III: each training stage left out in turn, trained and verified in <case>/ablation/."""
    abl = importlib.import_module("reachcli.stages.ablation")  # the module: reachcli.stages.ablation is its function

    case = Case(system, config, profile, set_, seed, device)
    case.start("ablation", case.folder / "ablation")
    rows = abl.ablation(lambda extra: Case(system, config, profile, [*(set_ or []), *extra], seed, device).cfg,
                        case.folder, variant, log=lambda m: typer.echo(m, err=True))
    typer.echo(abl.format_table(rows, next(iter(case.cfg.verify.slices), "slice"), case.cfg.system))


@app.command("compare")
def compare_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None,
    method: Annotated[list[str] | None, typer.Option("--method", help="A method to run (default: all).")] = None,
    all_: Annotated[bool, typer.Option("--all", help="Gather every case's compare.json of the profile.")] = False,
) -> None:
    """The paper's Table II: vanilla DeepReach, MPC distillation and a neural CBF beside the case's pipeline."""
    from reachcli.stages import compare as cmp

    if all_:
        typer.echo(cmp.gather("artifacts", profile or "cpu"))
        return
    case = Case(system, config, profile, set_, seed, device)
    case.start("compare", case.folder / "compare.json")
    table = cmp.compare(lambda extra: Case(system, config, profile, [*(set_ or []), *extra], seed, device).cfg,
                        case.folder, method, log=lambda m: typer.echo(m, err=True))
    typer.echo(cmp.format_table(table))
    _done(case.folder / "compare.json", f"{len(table['rows'])} methods at {table['budget_steps']:,} training steps")


@app.command("slurm")
def slurm_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None,
    out: Annotated[Path | None, typer.Option("--out", help="Folder for the scripts (default <case folder>/slurm).")]
    = None,
    shards: Annotated[int, typer.Option("--shards", help="gen-mpc array tasks (1: one job, no merge).")] = 4,
    gpus: Annotated[int, typer.Option("--gpus", help="GPUs (torchrun ranks) per training and verify job.")] = 1,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Run the DAG's commands here in dependency order.")]
    = False,
) -> None:
    """A whole case study as SLURM jobs chained by afterok (gen-mpc array, merge, bootstrap, pretrain, curriculum
    segments with refine jobs, finetune, ground truth, verify, plot), training jobs requeued on preemption."""
    from reachcli import slurm

    case = Case(system, config, profile, set_, seed, device)
    name = config.stem if config is not None else case.cfg.system.replace(":", "_").replace(".", "_")
    jobs = slurm.plan(case.cfg, name, case.source, profile, seed, case.folder, shards, case.cfg.device,
                      sets=set_ or [], gpus=gpus)
    reach = [sys.executable, "-m", "reachcli.cli"]
    if dry_run:
        case.start("slurm --dry-run", case.folder)
        slurm.run_local(jobs, reach, log=lambda m: typer.echo(m, err=True))
        typer.echo(f"ran the {len(jobs)} jobs of {case.folder} here in dependency order")
        return
    scripts = out or case.folder / "slurm"
    case.start("slurm", scripts)
    paths = slurm.write(jobs, case.folder, scripts, Path.cwd(), reach=reach, prefix=f"reach-{name}",
                        torchrun=[sys.executable, "-m", "torch.distributed.run"])
    _done(scripts, f"{len(paths) - 1} job scripts; submit them with bash {paths[-1]}")


@app.command("stamp")
def stamp_cmd(
    folder: Annotated[Path, typer.Argument(help="A case's artifact folder.")],
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None,
) -> None:
    """Rewrite FOLDER/.config/<stage> where the config sections a stage reads changed (the Makefile's stamps)."""
    case = Case(system, config, profile, set_, seed, device)
    changed = write_stamps(case.cfg, folder)
    if changed:
        typer.echo(f"{folder}: config changed for {', '.join(changed)}", err=True)


@app.command("config")
def config_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None,
) -> None:
    """Print the effective config (the defaults, the pipeline file, its profile, --set and flags) as YAML."""
    import yaml

    case = Case(system, config, profile, set_, seed, device)
    case.start("config", "stdout")
    typer.echo(f"# digest {case.cfg.digest()}; artifacts in {case.folder}")
    typer.echo(yaml.safe_dump(case.cfg.to_dict(), sort_keys=False, default_flow_style=None, width=100).rstrip())


@app.command("systems")
def systems_cmd() -> None:
    """List the built-in systems with their dimension, horizon and problem type."""
    from systems import REGISTRY

    typer.echo(f"{'name':<12} {'dim':>4} {'controls':>8} {'T':>6}  {'mode':<6} description")
    for name, cls in sorted(REGISTRY.items()):
        s = cls()
        typer.echo(f"{name:<12} {s.state_dim:>4} {s.control_dim:>8} {s.horizon:>6g}  {s.mode:<6} {s.description}")


@app.command("merge")
def merge_cmd(
    files: Annotated[list[Path], typer.Argument(help="The shard files of one gen-mpc run.")],
    out: Annotated[Path, typer.Option("--out", help="The merged label set.")],
) -> None:
    """Join the label-set shards i/n of one gen-mpc run into the set the unsharded run makes."""
    from reachcli import stages
    from reachcli.artifacts import read_attrs

    path = stages.merge(files, out)
    _done(path, f"{read_attrs(path)['num_labels']} labels from {len(files)} shards")


@app.command("export")
def export_cmd(
    checkpoint: Annotated[Path, typer.Argument(help="A trained checkpoint (finetune.pt).")],
    out: Annotated[Path, typer.Option("--out", help="The program (.pt2), loadable with torch alone.")],
    verify_json: Annotated[Path | None, typer.Option(
        "--verify", help="The verify report whose certificate the program carries (default: verify.json beside "
                         "the checkpoint, where there is one).")] = None,
) -> None:
    """The learned value as a self-contained program: ``V, dVdx = program(t, x)`` (torch.export, CPU, float32)."""
    from reachcli.export import export_program

    if verify_json is None and (checkpoint.parent / "verify.json").exists():
        verify_json = checkpoint.parent / "verify.json"
    if verify_json is not None and not verify_json.is_file():
        raise ArgumentError("verify", f"{verify_json}: no such verify report")
    path = export_program(checkpoint, out, verify_json=verify_json)
    _done(path, f"program(t [B], x [B, n]) -> (V [B], grad V [B, n]), {path.stat().st_size / 1e6:.2f} MB; "
                "load it with torch.export.load(path).module()")


@app.command("info")
def info_cmd(file: Annotated[Path, typer.Argument(help="An artifact: label set, ground truth or checkpoint.")]) -> None:
    """Print an artifact's attributes and the shapes and sizes of its datasets (a checkpoint's phase and step)."""
    from reachcli.artifacts import describe_file

    if file.suffix == ".json":
        from reachcli.report import format_report
        from reachcli.stages import read_report

        r = read_report(file)
        typer.echo(f"{file}  (verify report of {r.get('system')}, {r.get('model')})")
        typer.echo(format_report(r))
        return

    if file.suffix == ".pt" or file.name.endswith(".partial"):
        from reachcli.checkpoint import load_checkpoint

        ck = load_checkpoint(file)
        typer.echo(f"{file}  (checkpoint, {file.stat().st_size / 1e6:.2f} MB)")
        for k in ("phase", "step", "lambda", "refinements", "pending_refine", "labels_path", "history", "parents",
                  "seconds", "system", "system_name", "state_names", "horizon", "mode", "seed", "config_digest",
                  "stage_digest", "model_config", "torch_version", "torch_threads"):
            typer.echo(f"  {k:<22} {ck.get(k)}")
        n = sum(v.numel() for v in ck["model"].values())
        typer.echo(f"  {'parameters':<22} {n:,}")
        typer.echo(f"  {'config':<22} {json.dumps(ck['config'], sort_keys=True)[:400]}")
        return
    attrs, rows = describe_file(file)
    typer.echo(f"{file}  ({attrs.get('kind', '?')}, {file.stat().st_size / 1e6:.2f} MB)")
    for k in sorted(attrs):
        v = attrs[k]
        if k == "config":
            v = json.dumps(v, sort_keys=True)
            v = v if len(v) < 200 else v[:197] + "..."
        typer.echo(f"  {k:<22} {v}")
    for name, shape, dtype, nbytes in rows:
        typer.echo(f"  [{name}] {list(shape)} {dtype} {nbytes / 1e6:.2f} MB")


def _say_interrupted(signum: int, kept: str | None) -> None:
    import signal

    name = signal.Signals(signum).name
    kept = kept or "nothing was written (outputs are written whole or not at all)"
    if _main_rank():
        typer.echo(f"reach: interrupted by {name}; {kept}", err=True)
    sys.exit(128 + signum)


def main() -> None:
    """Console entry point: user errors become one line on stderr and exit code 2; SIGINT and SIGTERM one line
    and 128 + the signal's number (a training stage checkpoints first)."""
    from reachcli import signals

    signals.install()
    try:
        app(standalone_mode=False)
    except signals.Interrupted as e:
        _say_interrupted(e.signum, e.kept)
    except ArgumentError as e:
        typer.echo(f"reach: error: {FLAGS.get(e.arg, e.arg)} {e.message}", err=True)
        sys.exit(2)
    except ReachError as e:
        typer.echo(f"reach: error: {e}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        _say_interrupted(2, None)
    except SystemExit:
        raise
    except Exception as e:  # usage errors of the (vendored) click parser, without importing it
        if hasattr(e, "show") and hasattr(e, "exit_code"):
            e.show()
            sys.exit(e.exit_code)
        if type(e).__name__ == "Abort":
            _say_interrupted(2, None)
        from reachcli.memory import is_out_of_memory

        if is_out_of_memory(e):
            why = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
            typer.echo(f"reach: error: out of memory ({why}); lower the config's batch, chunk or sample counts",
                       err=True)
            sys.exit(2)
        raise


if __name__ == "__main__":
    main()
