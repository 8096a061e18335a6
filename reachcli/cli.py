"""The ``reach`` command: a subcommand per stage of the graph (reachcli/run/graph.py), and the walks over it.

Flags are named here and nowhere else: a stage reports a bad argument by its parameter name
(:class:`ArgumentError`) and :func:`main` says which flag gave it. Every error a user can cause is a
:class:`ReachError`, printed as one line with exit code 2. Heavy modules (torch) are imported inside
the commands, so ``--help`` starts fast.
"""

from __future__ import annotations

import inspect
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

from reachcli.errors import ArgumentError, ReachError
from reachcli.run import graph, runner
from reachcli.run.case import find_config
from reachcli.run.options import COMMON, CONFIG_FLAGS, FILES, FLAGS, OWN, Case, main_rank, opt, say, show

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Learned Hamilton-Jacobi reachability with MPC guidance: safe sets of robots, stage by stage.")
def case_command(name: str, help: str, own: list[inspect.Parameter]) -> Callable:
    """Register ``fn(case, **own)`` as ``reach <name>`` with the common options and ``own``; the options named in
    :data:`CONFIG_FLAGS` become config keys of the case."""
    def wrap(fn: Callable) -> Callable:
        def command(**kw):
            common = [kw.pop(p.name) for p in COMMON]
            flags = {key: kw.pop(n) for n, key in CONFIG_FLAGS.items() if n in kw}
            if isinstance(flags.get("filter.filters"), str):
                flags["filter.filters"] = flags["filter.filters"].split(",")
            return fn(Case(*common, flags=flags), **kw)  # the case resolves when fn first reads it

        params = [*COMMON, *own]
        command.__signature__ = inspect.Signature(params)
        command.__annotations__ = {p.name: p.annotation for p in params}
        command.__doc__, command.__name__ = help, fn.__name__
        app.command(name)(command)
        return fn
    return wrap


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


def _stage_command(st: graph.Stage) -> None:
    """``reach <stage>``: the stage on the given files, or on its case folder's; its output where --out says."""
    out_help = "Folder for the PNGs (default .../plots)." if st.name == "plot" else \
        "Output file (default artifacts/<case>/<profile>/...)."
    files = [opt(p, Path | None, FILES[p]) for p in st.files]

    def run(case: Case, out: Path | None = None, **kw) -> None:
        from reachcli.run.stages.data import parse_shard

        case.resolve()
        given = {p: kw.pop(p) for p in st.files}
        args = {**kw, "fix": _parse_fix(kw.get("fix")), "slices": kw.pop("slice", None)} if st.name == "plot" else kw
        if st.name == "gen-mpc":
            args["shard"] = sh = parse_shard(kw["shard"], os.environ)
            out = out or (case.folder / f"mpc.shard{sh[0]}of{sh[1]}.h5" if sh else None)
        path = (out or case.folder / "plots") / "training.png" if st.name == "plot" else out or \
            case.folder / st.output
        case.start(st.name, path.parent if st.name == "plot" else path)  # resolves the case first (folder)
        runner.run_one(case.cfg, case.spec, case.folder, st.name, given, path, args, log=say, show=show,
                      profile=case.profile)

    run.__name__ = st.name.replace("-", "_")
    case_command(st.name, st.help, [*files, opt("out", Path | None, out_help), *OWN.get(st.name, [])])(run)


for _st in graph.STAGES:
    _stage_command(_st)


@case_command("run", "Make a case's pipeline, or some of its stages or files, remaking only what is missing or stale "
              "(what make runs).", [inspect.Parameter("targets", inspect.Parameter.KEYWORD_ONLY, default=None,
                                                      annotation=Annotated[list[str] | None, typer.Argument(
                                                          help="Stage names, or files artifacts/<case>/<profile>"
                                                               "[-seed<N>]/<file>; default: the case's pipeline.")])])
def run_cmd(case: Case, targets: list[str] | None = None) -> None:
    from reachcli.run import distributed, stages

    distributed.refuse("run")
    files = [graph.parse_folder(t) for t in targets or [] if "/" in t]
    if files:  # artifacts/<case>/<profile>[-seed<N>]/<file>: the case, profile and seed are the folder's
        if len({f[:3] for f in files}) > 1 or len(files) < len(targets):
            raise ReachError("reach run: give files of one case folder, or stage names, not both")
        name, profile, seed, _ = files[0]
        case.args[1] = case.args[1] or find_config(name)
        case.args[2], case.args[4] = profile, seed
        if case.resolve().name != name:
            raise ReachError(f"{targets[0]}: the folder of case {name!r}, not of {case.args[1]}")
    names = [graph.stage_of(f[3]) for f in files] or list(targets or [])
    ran = runner.run(case.cfg, case.spec, case.folder, names or graph.pipeline_targets(case.spec), log=say,
                    show=show, announce=case.start, profile=case.profile)
    if not names:
        typer.echo(stages.summary(case.folder))
    elif not ran:
        typer.echo(f"{case.folder}: {', '.join(names)} up to date")


@case_command("ablation", "The paper's Table III: each training stage left out in turn, trained and verified in "
              "<case>/ablation/.", [opt("variants", list[str] | None, "A variant to run (default: all).",
                                        flag="--variant")])
def ablation_cmd(case: Case, variants: list[str] | None = None) -> None:
    import importlib

    abl = importlib.import_module("reachcli.run.stages.ablation")  # the module: stages.ablation is its function

    case.start("ablation", case.folder / "ablation")
    rows = abl.ablation(case.config_with, case.folder, variants, log=say, case=case.spec)
    typer.echo(abl.format_table(rows, next(iter(case.cfg.verify.slices), "slice"), case.spec.paper.ablation))


@case_command("compare", "The paper's Table II: vanilla DeepReach, MPC distillation and a neural CBF beside the "
              "case's pipeline.", [opt("methods", list[str] | None, "A method to run (default: all).",
                                       flag="--method"),
                                   opt("all_", bool, "Gather every case's compare.json of the profile.", False,
                                       flag="--all")])
def compare_cmd(case: Case, methods: list[str] | None = None, all_: bool = False) -> None:
    from reachcli.run.stages import compare as cmp

    if all_:
        typer.echo(cmp.gather("artifacts", case.args[2] or "cpu"))
        return
    case.start("compare", case.folder / "compare.json")
    table = cmp.compare(case.config_with, case.folder, methods, log=say, case=case.spec)
    typer.echo(cmp.format_table(table))
    show(f"wrote {case.folder / 'compare.json'}: {len(table['rows'])} methods at {table['budget_steps']:,} "
          "training steps")


@case_command("slurm", "A whole case study as SLURM jobs chained by afterok (gen-mpc array, merge, the curriculum "
              "in segments with refine jobs, ...), training jobs requeued on preemption.", [
                  opt("out", Path | None, "Folder for the scripts (default <case folder>/slurm)."),
                  opt("shards", int, "gen-mpc array tasks (1: one job, no merge).", 4),
                  opt("gpus", int, "GPUs (torchrun ranks) per training and verify job.", 1),
                  opt("dry_run", bool, "Run the DAG's commands here in dependency order.", False)])
def slurm_cmd(case: Case, out: Path | None = None, shards: int = 4, gpus: int = 1, dry_run: bool = False) -> None:
    from reachcli.run import slurm

    _, _, profile, sets, seed, _ = case.args
    jobs = slurm.plan(case.cfg, case.spec, case.source, profile, seed, case.folder, shards, case.cfg.device,
                      sets=sets, gpus=gpus)
    reach = [sys.executable, "-m", "reachcli.cli"]
    if dry_run:
        case.start("slurm --dry-run", case.folder)
        slurm.run_local(jobs, reach, log=say)
        typer.echo(f"ran the {len(jobs)} jobs of {case.folder} here in dependency order")
        return
    scripts = out or case.folder / "slurm"
    case.start("slurm", scripts)
    paths = slurm.write(jobs, case.folder, scripts, Path.cwd(), reach=reach, prefix=f"reach-{case.name}",
                        torchrun=[sys.executable, "-m", "torch.distributed.run"])
    show(f"wrote {scripts}: {len(paths) - 1} job scripts; submit them with bash {paths[-1]}")


@case_command("config", "Print the effective config (the defaults, the pipeline file, its profile, --set and flags) "
              "as YAML.", [])
def config_cmd(case: Case) -> None:
    import yaml

    case.start("config", "stdout")
    typer.echo(f"# digest {case.cfg.digest()}; artifacts in {case.folder}")
    typer.echo(yaml.safe_dump(case.cfg.to_dict(), sort_keys=False, default_flow_style=None, width=100).rstrip())


@app.command("summary")
def summary_cmd(folder: Annotated[Path, typer.Argument(help="A case's artifact folder, e.g. artifacts/drone2d/cpu.")]):
    """The table a pipeline ends with: volumes, delta, MSE, FP rate, true safe volume, time per stage."""
    from reachcli.run import stages

    typer.echo(stages.summary(folder))


@app.command("results")
def results_cmd(
    profile: Annotated[str | None, typer.Option("--profile", help="Only this profile's runs (default: all).")] = None,
    root: Annotated[Path, typer.Option("--root", help="The artifacts folder.")] = Path("artifacts"),
) -> None:
    """Every case's pipeline run (its verify.json) as one markdown table, with date, commit and threads."""
    from reachcli.run.report import results

    typer.echo(results(root, profile))


@app.command("systems")
def systems_cmd() -> None:
    """List the built-in systems with their dimension, horizon and problem type."""
    from systems import REGISTRY

    typer.echo(f"{'name':<12} {'dim':>4} {'controls':>8} {'T':>6}  {'mode':<11} description")
    for name, cls in sorted(REGISTRY.items()):
        s = cls()
        typer.echo(f"{name:<12} {s.state_dim:>4} {s.control_dim:>8} {s.horizon:>6g}  {s.mode:<11} {s.description}")


@app.command("merge")
def merge_cmd(files: Annotated[list[Path], typer.Argument(help="The shard files of one gen-mpc run.")],
              out: Annotated[Path, typer.Option("--out", help="The merged label set.")]) -> None:
    """Join the label-set shards i/n of one gen-mpc run into the set the unsharded run makes."""
    from reachcli.run import stages
    from reachcli.run.artifacts import read_attrs

    path = stages.merge(files, out)
    show(f"wrote {path}: {read_attrs(path)['num_labels']} labels from {len(files)} shards")


@app.command("export")
def export_cmd(
    checkpoint: Annotated[Path, typer.Argument(help="A trained checkpoint (finetune.pt).")],
    out: Annotated[Path, typer.Option("--out", help="The program (.pt2), loadable with torch alone.")],
    verify_json: Annotated[Path | None, typer.Option(
        "--verify", help="The verify report whose certificate the program carries (default: verify.json beside "
                         "the checkpoint, where there is one).")] = None,
) -> None:
    """The learned value as a self-contained program: ``V, dVdx = program(t, x)`` (torch.export, CPU, float32)."""
    from reachcli.run.export import export_program

    path = export_program(checkpoint, out, verify_json=verify_json)
    show(f"wrote {path}: program(t [B], x [B, n]) -> (V [B], grad V [B, n]), {path.stat().st_size / 1e6:.2f} MB; "
          "load it with torch.export.load(path).module()")


@app.command("info")
def info_cmd(file: Annotated[Path, typer.Argument(help="An artifact: label set, ground truth or checkpoint.")]) -> None:
    """Print an artifact's attributes and the shapes and sizes of its datasets (a checkpoint's phase and step)."""
    from reachcli.run.report import info

    typer.echo(info(file))


def _say_interrupted(signum: int, kept: str | None) -> None:
    import signal

    kept = kept or "nothing was written (outputs are written whole or not at all)"
    if main_rank():
        say(f"reach: interrupted by {signal.Signals(signum).name}; {kept}")
    sys.exit(128 + signum)


def main() -> None:
    """Console entry point: user errors become one line on stderr and exit code 2; SIGINT and SIGTERM one line
    and 128 + the signal's number (a training stage checkpoints first)."""
    from reachcli.run import signals

    signals.install()
    try:
        app(standalone_mode=False)
    except signals.Interrupted as e:
        _say_interrupted(e.signum, e.kept)
    except ArgumentError as e:
        say(f"reach: error: {FLAGS.get(e.arg, e.arg)} {e.message}")
        sys.exit(2)
    except ReachError as e:
        say(f"reach: error: {e}")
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
        from reachcli.run.memory import out_of_memory_message

        if (why := out_of_memory_message(e)) is not None:
            say(f"reach: error: {why}")
            sys.exit(2)
        raise


if __name__ == "__main__":
    main()
