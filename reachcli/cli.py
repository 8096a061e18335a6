"""The ``reach`` command: one subcommand per stage; flags -> config -> a stage function.

Every error a user can cause is a :class:`ReachError`, printed as one line with exit code 2.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from reachcli import stages
from reachcli.artifacts import describe_file, merge_labels, read_attrs, write_labels
from reachcli.config import Config, load_config
from reachcli.errors import ReachError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Learned Hamilton-Jacobi reachability with MPC guidance: safe sets of robots, stage by stage.",
)

SystemOpt = Annotated[str | None, typer.Option("--system", help="System name, or package.module:ClassName.")]
ConfigOpt = Annotated[Path | None, typer.Option("--config", help="Pipeline YAML (default pipelines/<system>.yaml).")]
ProfileOpt = Annotated[str | None, typer.Option("--profile", help="Profile of the pipeline file: paper, cpu, smoke.")]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Override a config key: --set mpc.samples=50.")]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Random seed (default: the config's).")]
DeviceOpt = Annotated[str | None, typer.Option("--device", help="cpu or cuda (default: the config's).")]
OutOpt = Annotated[Path | None, typer.Option("--out", help="Output file (default artifacts/<case>/<profile>/...).")]
InputOpt = Annotated[Path | None, typer.Option("--input", help="Input artifact (default: the previous stage's).")]


def _config(system, config, profile, sets, seed, device) -> Config:
    if system is None and config is None:
        raise ReachError("give --system NAME or --config FILE (see 'reach systems')")
    return load_config(config, profile, sets or [], system=system, seed=seed, device=device)


def _case(config_path: Path | None, cfg: Config) -> str:
    return config_path.stem if config_path is not None else cfg.system.replace(":", "_").replace(".", "_")


def _default(config_path, cfg: Config, profile, name: str, given: Path | None) -> Path:
    if given is not None:
        return given
    return Path("artifacts") / _case(config_path, cfg) / (profile or "default") / name


def _done(path: Path, summary: str) -> None:
    typer.echo(f"wrote {path}: {summary}")


@app.command("gen-mpc")
def gen_mpc_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None,
    shard: Annotated[str | None, typer.Option(
        "--shard", help="Make shard i of n (i/n); defaults from SLURM_ARRAY_TASK_ID / _COUNT.")] = None,
) -> None:
    """Alg. 1: sampling-based MPC labels (t, x, V) with their optimal trajectories."""
    cfg = _config(system, config, profile, set_, seed, device)
    if shard is None and "SLURM_ARRAY_TASK_ID" in os.environ and "SLURM_ARRAY_TASK_COUNT" in os.environ:
        shard = f"{os.environ['SLURM_ARRAY_TASK_ID']}/{os.environ['SLURM_ARRAY_TASK_COUNT']}"
    sh = stages.parse_shard(shard)
    name = f"mpc.shard{sh[0]}of{sh[1]}.h5" if sh else "mpc.h5"
    path = stages.gen_mpc(cfg, _default(config, cfg, profile, name, out), sh)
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
    cfg = _config(system, config, profile, set_, seed, device)
    src = _default(config, cfg, profile, "mpc.h5", input)
    path = stages.bootstrap(cfg, src, _default(config, cfg, profile, "boot.h5", out))
    a = read_attrs(path)
    _done(path, f"{a['num_labels']} labels bootstrapped from {a['num_states']} trajectories of {src}")


@app.command("ground-truth")
def ground_truth_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None,
) -> None:
    """Grid solution of the HJB-VI (WENO5, Lax-Friedrichs, TVD-RK3) for systems of up to 4 dimensions."""
    cfg = _config(system, config, profile, set_, seed, device)
    path = stages.ground_truth(cfg, _default(config, cfg, profile, "groundtruth.h5", out))
    s = read_attrs(path)["solver"]
    _done(path, f"grid {'x'.join(map(str, s['grid_shape']))}, {s['steps']} steps in {s['seconds']:.1f} s")


CheckpointOpt = Annotated[Path | None, typer.Option("--checkpoint", help="Checkpoint to start from.")]


@app.command("verify")
def verify_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, checkpoint: CheckpointOpt = None,
    method: Annotated[str | None, typer.Option("--method", help="scenario (the paper's) or conformal.")] = None,
    ground_truth: Annotated[Path | None, typer.Option("--ground-truth", help="Ground truth for MSE / FP / FN.")] = None,
) -> None:
    """Scenario / conformal correction delta, verified safe set, recovered volume (and metrics vs a truth)."""
    cfg = _config(system, config, profile, set_, seed, device)
    model = checkpoint if checkpoint is not None else _default(config, cfg, profile, "finetune.pt", None)
    path = _default(config, cfg, profile, "verify.json", out)
    r = stages.verify(cfg, model, path, method, ground_truth, log=lambda m: typer.echo(m, err=True))
    typer.echo(format_report(r))
    _done(path, f"delta {r['delta']}, recovered volume {100 * r['recovered_volume']:.2f}%")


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
    from reachcli import plots
    from reachcli import slices as sl
    from reachcli.artifacts import read_labels
    from reachcli.valuefn import load_value_function

    cfg = _config(system, config, profile, set_, seed, device)
    sysm = stages.build_system(cfg)
    model = checkpoint if checkpoint is not None else _default(config, cfg, profile, "finetune.pt", None)
    folder = out if out is not None else _default(config, cfg, profile, "plots", None)
    vf = load_value_function(model, device=stages.resolve_device(cfg.device))
    x = x or sysm.state_names[0]
    y = y or sysm.state_names[1]
    for name in (x, y):
        if name not in sysm.state_names:
            raise ReachError(f"--x/--y {name!r}: {sysm.name}'s states are {list(sysm.state_names)}")
    fixed: dict = {}
    for item in fix or []:
        k, sep, v = item.partition("=")
        if not sep:
            raise ReachError(f"--fix {item!r}: expected NAME=VALUE (or NAME=OTHER_STATE)")
        try:
            fixed[k] = float(v)
        except ValueError:
            fixed[k] = v
    sl.resolve(sysm, fixed, "--fix")
    named = cfg.verify.slices
    chosen = list(named) if slice_ == ["all"] else list(slice_ or [])
    for name in chosen:
        if name not in named:
            raise ReachError(f"--slice {name!r}: the config's verify.slices are {list(named)}")
    jobs = [(name, {**named[name], **fixed}) for name in chosen]
    if not jobs:
        if not fixed and named:
            first = next(iter(named))
            jobs = [(first, dict(named[first]))]
        else:
            jobs = [("_".join(f"{k}{v:g}" if not isinstance(v, str) else f"{k}-{v}" for k, v in fixed.items()),
                     fixed)]
    delta = None
    if verify_json is not None:
        try:
            delta = json.loads(verify_json.read_text())["delta"]
        except (OSError, ValueError, KeyError) as e:
            raise ReachError(f"{verify_json}: not a verify.json ({e})") from e
    truth = load_value_function(ground_truth) if ground_truth is not None else None
    lab = read_labels(labels, sysm) if labels is not None else None
    for name, spec in jobs:
        safe = "".join(c if c.isalnum() or c in "-." else "_" for c in name.replace("=", ""))
        tag = "_".join(filter(None, [x, y, safe]))
        path = plots.plot_slice(sysm, vf, folder / f"slice_{tag}.png", x, y, spec, delta, truth, lab, t=time_,
                                rollouts=rollouts, title=f"{sysm.name}: V at t = {time_:g}, slice {name}"
                                if name and len(spec) > 4 else "")
        _done(path, "value slice")
    logs = [model.with_name(f"{phase}.metrics.jsonl") for phase in ("pretrain", "curriculum", "finetune")]
    p2 = plots.plot_training(logs, folder / "training.png")
    _done(p2, "training curves")


@app.command("summary")
def summary_cmd(folder: Annotated[Path, typer.Argument(help="A case's artifact folder, e.g. artifacts/drone2d/cpu.")]):
    """The table a pipeline ends with: volumes, delta, MSE, FP rate, true safe volume, time per stage."""
    from reachcli.train import load_checkpoint

    if not folder.is_dir():
        raise ReachError(f"{folder}: no such folder")
    rows, total = [], 0.0
    for name, what in (("mpc.h5", "gen-mpc"), ("boot.h5", "bootstrap"), ("pretrain.pt", "pretrain"),
                       ("curriculum.pt", "curriculum"), ("finetune.pt", "finetune"),
                       ("groundtruth.h5", "ground-truth"),
                       ("verify.json", "verify")):
        path = folder / name
        if not path.exists():
            continue
        if name.endswith(".h5"):
            a = read_attrs(path)
            sec = float(a.get("seconds") or (a.get("solver") or {}).get("seconds") or 0.0)
            extra = f"{a['num_labels']:,} labels" if "num_labels" in a else \
                f"grid {'x'.join(map(str, a['solver']['grid_shape']))}" + \
                (f" per pair, {len(a['pairs'])} pairs" if a.get("method") == "decomposition" else "")
        elif name.endswith(".pt"):
            ck = load_checkpoint(path)
            sec = float(ck.get("seconds", 0.0))
            extra = f"{ck['step']:,} steps, lambda {ck['lambda']:.3g}"
        else:
            r = json.loads(path.read_text())
            sec = float(r["seconds"])
            extra = f"{r['method']}, delta {r['delta']}"
        total += sec
        rows.append((what, sec, extra))
    typer.echo(f"{'stage':<14} {'seconds':>9}  detail")
    for what, sec, extra in rows:
        typer.echo(f"{what:<14} {sec:>9.1f}  {extra}")
    typer.echo(f"{'total':<14} {total:>9.1f}  ({total / 60:.1f} min)")
    vj = folder / "verify.json"
    if vj.exists():
        r = json.loads(vj.read_text())
        typer.echo("")
        typer.echo(format_report(r))


def format_report(r: dict) -> str:
    """The printed table of verify.json."""
    rows = [("method", r["method"]), ("epsilon / beta", f"{r['epsilon']:g} / {r['beta']:g}"),
            ("delta", "empty set" if r["delta"] is None else f"{r['delta']:.5f}"),
            ("guarantee holds", r.get("guarantee_holds")),
            *([("rounds converged", "no: the last round still had violations; delta moved to their worst, "
                                    "which only the re-check tested")] if r.get("converged") is False else []),
            ("learned volume", f"{100 * r['learned_volume']:.2f}%"),
            ("recovered volume", f"{100 * r['recovered_volume']:.2f}%")]
    for rd in r.get("rounds", []):
        if rd["violations"] is None:
            rows.append((f"round {rd['round']}", f"delta {rd['delta']:.4g}: no states above delta "
                                                f"in {rd['drawn']:,} draws: the verified set is empty"))
        else:
            rows.append((f"round {rd['round']}", f"delta {rd['delta']:.4g}: {rd['violations']} violations / "
                                                f"{rd['samples']:,} rollouts"))
    rc = r.get("recheck")
    if rc and rc.get("violations") is not None:
        rows.append(("re-check", f"{rc['violations']} violations / {rc['samples']:,} fresh rollouts: "
                                 f"eps <= {rc['epsilon_bound']:.2e} at confidence 1 - beta"))
    gt = r.get("ground_truth")
    good = "reachable" if r.get("mode") == "reach" else "safe"
    if gt:
        rows += [("MSE vs truth", f"{gt['mse']:.4f}"), (f"true {good} volume", f"{100 * gt['true_volume']:.2f}%"),
                 (f"recovered of true {good}", f"{100 * gt['recovered_of_true']:.2f}%"),
                 ("FP rate", f"{100 * gt['fp_rate']:.3f}% of the verified set"),
                 ("FN rate", f"{100 * gt['fn_rate']:.2f}% of the truly {good} states")]
    for name, sl in r.get("slices", {}).items():
        txt = f"recovered {100 * sl['recovered_volume']:.2f}%, learned {100 * sl['learned_volume']:.2f}%"
        if "ground_truth" in sl:
            g = sl["ground_truth"]
            txt += f", true {100 * g['true_volume']:.2f}%, MSE {g['mse']:.4f}, FP {100 * g['fp_rate']:.3f}%"
        rows.append((f"slice {name}", txt))
    rows.append(("time", f"{r['seconds']:.1f} s"))
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{w}}  {v}" for k, v in rows)



def _ckpt_summary(path: Path) -> str:
    from reachcli.train import load_checkpoint

    ck = load_checkpoint(path)
    return f"{ck['phase']} step {ck['step']}, lambda {ck['lambda']:.4g}, {ck.get('refinements', 0)} refinements"


@app.command("pretrain")
def pretrain_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, input: InputOpt = None,
) -> None:
    """Supervised fit of V = l(x) + (T - t) NN(x, t) to a label set (resumes an interrupted run)."""
    cfg = _config(system, config, profile, set_, seed, device)
    src = _default(config, cfg, profile, "boot.h5", input)
    path = stages.pretrain(cfg, src, _default(config, cfg, profile, "pretrain.pt", out))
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
    cfg = _config(system, config, profile, set_, seed, device)
    init = checkpoint if checkpoint is not None else _default(config, cfg, profile, "pretrain.pt", None)
    init = init if init.exists() or checkpoint is not None else None
    if input is None and init is None:
        input = _default(config, cfg, profile, "boot.h5", None)
    path = stages.curriculum(cfg, input, init, _default(config, cfg, profile, "curriculum.pt", out), from_time, to_time)
    _done(path, _ckpt_summary(path))


@app.command("refine")
def refine_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, checkpoint: CheckpointOpt = None,
    time_: Annotated[float | None, typer.Option("--time", help="Window start (default: the checkpoint's).")] = None,
) -> None:
    """New MPC labels with a learned V as terminal cost and policy (checkpoint + window -> label set)."""
    cfg = _config(system, config, profile, set_, seed, device)
    if checkpoint is None:
        raise ReachError("refine: give the learned value function with --checkpoint")
    path = stages.refine(cfg, checkpoint, _default(config, cfg, profile, "refine.h5", out), time_)
    a = read_attrs(path)
    _done(path, f"{a['num_labels']} labels (refinement {a['refinement']}, window from t = {a['t_switch']:.3f})")


@app.command("finetune")
def finetune_cmd(
    system: SystemOpt = None, config: ConfigOpt = None, profile: ProfileOpt = None, set_: SetOpt = None,
    seed: SeedOpt = None, device: DeviceOpt = None, out: OutOpt = None, checkpoint: CheckpointOpt = None,
) -> None:
    """False-positive-weighted data loss at t = 0 on labels from the learned safe policy."""
    cfg = _config(system, config, profile, set_, seed, device)
    init = checkpoint if checkpoint is not None else _default(config, cfg, profile, "curriculum.pt", None)
    path = stages.finetune(cfg, init, _default(config, cfg, profile, "finetune.pt", out))
    _done(path, _ckpt_summary(path))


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
    merged = merge_labels(files)
    path = write_labels(out, merged)
    _done(path, f"{len(merged)} labels from {len(files)} shards")


@app.command("info")
def info_cmd(file: Annotated[Path, typer.Argument(help="An artifact: label set, ground truth or checkpoint.")]) -> None:
    """Print an artifact's attributes and the shapes and sizes of its datasets (a checkpoint's phase and step)."""
    if file.suffix == ".pt" or file.name.endswith(".partial"):
        from reachcli.train import load_checkpoint

        ck = load_checkpoint(file)
        typer.echo(f"{file}  (checkpoint, {file.stat().st_size / 1e6:.2f} MB)")
        for k in ("phase", "step", "lambda", "refinements", "pending_refine", "labels_path", "history", "parents",
                  "seconds", "system",
                  "system_name", "state_names", "horizon", "mode", "seed", "config_digest", "model_config",
                  "torch_version", "torch_threads"):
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


def main() -> None:
    """Console entry point: user errors become one line on stderr and exit code 2."""
    try:
        app(standalone_mode=False)
    except ReachError as e:
        typer.echo(f"reach: error: {e}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("reach: interrupted; no partial output was left", err=True)
        sys.exit(130)
    except SystemExit:
        raise
    except Exception as e:  # usage errors of the (vendored) click parser, without importing it
        if hasattr(e, "show") and hasattr(e, "exit_code"):
            e.show()
            sys.exit(e.exit_code)
        if type(e).__name__ == "Abort":
            sys.exit(1)
        raise


if __name__ == "__main__":
    main()
