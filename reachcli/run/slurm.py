"""A whole case study as a SLURM DAG: the Makefile's stages as sbatch jobs joined by ``afterok`` dependencies.

:func:`plan` lists the jobs (gen-mpc as an array + ``merge``, the curriculum cut at its refinement
steps into segments and ``refine`` jobs, which give the in-process run's weights bit for bit),
:func:`render` / :func:`write` make the scripts and a ``submit.sh``, and :func:`run_local` runs the
same DAG here as subprocesses (a dry run that proves the wiring before a cluster sees it).
"""

from __future__ import annotations

import dataclasses
import os
import re
import shlex
import subprocess
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from reachcli.config import Config
from reachcli.errors import ArgumentError, ReachError
from reachcli.run import graph
from reachcli.run.case import CaseSpec
from reachcli.run.graph import SHARED_STAGES, TRAINING, output

# ---- plain data: the resources per stage ----------------------------------------------------
# Time limit per job (HH:MM:SS) by profile and stage; a curriculum limit is per segment. Training jobs
# are requeued at their limit and resume from OUT.partial, so theirs bound one slice of the run, not all of
# it. No profile (the top-level settings: the reference run) and unknown profiles get the paper's.
TIMES: dict[str, dict[str, str]] = {
    "paper": {"gen-mpc": "04:00:00", "merge": "00:30:00", "bootstrap": "01:00:00", "ground-truth": "08:00:00",
              "pretrain": "12:00:00", "curriculum": "12:00:00", "refine": "04:00:00", "finetune": "12:00:00",
              "verify": "06:00:00", "plot": "01:00:00", "filter": "04:00:00"},
    "cpu": {"gen-mpc": "01:00:00", "merge": "00:10:00", "bootstrap": "00:20:00", "ground-truth": "02:00:00",
            "pretrain": "02:00:00", "curriculum": "02:00:00", "refine": "01:00:00", "finetune": "02:00:00",
            "verify": "02:00:00", "plot": "00:30:00", "filter": "02:00:00"},
    "smoke": {stage: "00:10:00" for stage in ("gen-mpc", "merge", "bootstrap", "ground-truth", "pretrain",
                                              "curriculum", "refine", "finetune", "verify", "plot", "filter")},
}
CPUS = {"gpu": 4, "cpu": 8, "light": 2}  # cores per job: beside a GPU, a CPU-only stage, merge/bootstrap/plot
GPU_STAGES = ("gen-mpc", "ground-truth", "pretrain", "curriculum", "refine", "finetune", "verify", "filter")
SIGNAL_LEAD_S = 120  # SIGTERM this long before the time limit: a training step finishes and checkpoints
MAX_REQUEUES = 20  # a training job that keeps hitting its limit is requeued at most this often
TASK = "${SLURM_ARRAY_TASK_ID}"  # in an array job's argv: the task's index (the shell expands it)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass
class Job:
    """One sbatch job: a reach command (``argv`` without the executable), its dependencies and resources."""

    name: str
    argv: list[str]
    after: list[str] = field(default_factory=list)  # names of the jobs whose outputs it reads
    array: int | None = None  # tasks of an array job (gen-mpc shards); TASK in argv is the task's index
    gpu: bool = False
    cpus: int = CPUS["light"]
    time: str = "01:00:00"
    requeue: bool = False  # a training stage: SIGTERM -> OUT.partial, exit 143 -> scontrol requeue
    outputs: list[str] = field(default_factory=list)
    ranks: int = 1  # > 1: a data-parallel stage under torchrun, one rank per GPU of the node


# ---- the plan ----------------------------------------------------------------------------------
def plan(config: Config, case: CaseSpec, config_path: Path | None, profile: str | None, seed: int | None,
         folder: Path, shards: int, device: str, *, ground_truth: bool | None = None, sets: Sequence[str] = (),
         gpus: int = 1) -> list[Job]:
    """The jobs of one case study's pipeline, the stages ``reach run`` makes (a walk of the stage graph), writing
    into ``folder``: gen-mpc as an array and a merge, the curriculum cut at its refinement steps.

    ``config`` is what the stages will resolve from ``config_path`` (``None``: ``--system config.system``),
    ``profile``, ``seed`` and ``sets`` (passed on as ``--set``); it decides the curriculum's segments and,
    with ``ground_truth`` None, whether the case has a ground truth (as the graph decides). With ``gpus`` > 1
    (CUDA), the stages that share their work under torchrun (training and verify) run as ``gpus`` ranks of one node.
    """
    from reachcli.method.labels.mpc import num_batches
    from reachcli.run.stages.common import build_system

    if shards < 1:
        raise ArgumentError("shards", f"{shards}: must be at least 1")
    if gpus < 1 or (gpus > 1 and not device.startswith("cuda")):
        raise ArgumentError("gpus", f"{gpus}: must be 1, or more with --device cuda (one rank per GPU)")
    batches = num_batches(config.mpc)
    if shards > batches:
        raise ArgumentError("shards", f"{shards}: only {batches} MPC batches to share (mpc.num_states / "
                                      "mpc.batch_size); lower it or mpc.batch_size")
    big_t = float(build_system(config).horizon)
    if ground_truth is not None:
        case = dataclasses.replace(case, truth="auto" if ground_truth else "none")
    g = graph.Graph(config, case, Path(folder), {})
    folder = Path(folder)
    cuda = device.startswith("cuda")
    limits = TIMES.get(profile or "paper", TIMES["paper"])
    run = ["--config", str(config_path)] if config_path is not None else ["--system", config.system]
    run += (["--profile", profile] if profile else []) + (["--seed", str(seed)] if seed is not None else [])
    for item in sets:
        run += ["--set", item]

    def f(name: str) -> str:
        return str(folder / name)

    def out(stage: str) -> str:  # a stage's file in the folder, as the graph names it
        return f(output(stage))

    jobs: list[Job] = []

    def add(name: str, stage: str, args: list[str], after: list[str], outputs: list[str],
            array: int | None = None) -> None:
        gpu = cuda and stage in GPU_STAGES
        cpus = CPUS["gpu"] if gpu else CPUS["cpu"] if stage in GPU_STAGES else CPUS["light"]
        argv = [stage, *run, "--device", device if gpu else "cpu", *args] if stage != "merge" else [stage, *args]
        ranks = gpus if gpu and stage in SHARED_STAGES else 1
        jobs.append(Job(name, argv, list(dict.fromkeys(after)), array, gpu, cpus * ranks, limits[stage],
                        stage in TRAINING, outputs, ranks))

    made_by: dict[str, str] = {}  # stage -> the job that writes its file

    def reads(stage: str) -> tuple[list[str], list[str]]:  # the stage's file flags and the jobs that make them
        r = g.reads(stage)
        flags = [a for p, up in r.items() for a in (f"--{p.replace('_', '-')}", out(up))]
        return flags, [made_by[u] for u in r.values()]

    for stage in g.order(graph.pipeline_targets(case)):
        made_by[stage] = stage
        if stage == "gen-mpc" and shards > 1:
            parts = [f(f"mpc.shard{i}of{shards}.h5") for i in range(shards)]
            shard_out = f(f"mpc.shard{TASK}of{shards}.h5")
            add("gen-mpc", "gen-mpc", ["--shard", f"{TASK}/{shards}", "--out", shard_out], [], parts, array=shards)
            add("merge", "merge", [*parts, "--out", out("gen-mpc")], ["gen-mpc"], [out("gen-mpc")])
            made_by[stage] = "merge"
        elif stage == "curriculum":
            _curriculum(config, g, big_t, add, f, out, made_by)
        else:
            args, after = reads(stage)
            extra = _plot_args(case) if stage == "plot" else []
            target = str(Path(out(stage)).parent) if stage == "plot" else out(stage)
            add(stage, stage, [*args, *extra, "--out", target], after, [out(stage)])
    return jobs


def _plot_args(case: CaseSpec) -> list[str]:
    """The plot stage's flags from the case's ``case.plot``."""
    p = case.plot
    args = [*(["--x", p.x] if p.x else []), *(["--y", p.y] if p.y else [])]
    args += [a for k, v in graph.plot_fix(case).items() for a in ("--fix", f"{k}={v:g}" if isinstance(v, float)
                                                                     else f"{k}={v}")]
    args += [a for name in p.slices for a in ("--slice", name)]
    return args + (["--rollouts", str(p.rollouts)] if p.rollouts else [])


def _curriculum(config: Config, g: graph.Graph, big_t: float, add, f, out, made_by: dict[str, str]) -> None:
    """The curriculum in segments: segment i stops after refinement step s_i (--to-time: the window start one
    step before it, the last one not yet below its T - k H_R; `reach curriculum` stops once the window is below
    it), `reach refine` makes its labels at the checkpoint's window, and segment i + 1 starts there (--from-time:
    that window start, which the stage checks). A refinement due at the last step only marks the result pending,
    in process as here, so it starts no segment."""
    from reachcli.method import train

    r = g.reads("curriculum")
    ckpt, ckpt_job = (out(r["checkpoint"]), made_by[r["checkpoint"]]) if "checkpoint" in r else (None, None)
    labels, labels_job = (out(r["input"]), made_by[r["input"]]) if "input" in r else (None, None)
    start: list[str] = []
    cut = [s for s in train.refine_steps(config, big_t) if s < config.curriculum.steps]

    def files(c, lab) -> list[str]:
        return [*(["--checkpoint", c] if c else []), *(["--input", lab] if lab else [])]

    def jobs_of(*names) -> list[str]:
        return [n for n in names if n]

    for i, step in enumerate(cut, 1):
        stop = train.window_start(config, "curriculum", step - 1, big_t)
        seg, new = f(f"curriculum.seg{i}.pt"), f(f"curriculum.refine-{i}.h5")
        add(f"curriculum-{i}", "curriculum", [*files(ckpt, labels), *start, "--to-time", repr(stop), "--out", seg],
            jobs_of(ckpt_job, labels_job), [seg])
        add(f"refine-{i}", "refine", ["--checkpoint", seg, "--out", new], [f"curriculum-{i}"], [new])
        ckpt, ckpt_job, labels, labels_job = seg, f"curriculum-{i}", new, f"refine-{i}"
        start = ["--from-time", repr(train.window_start(config, "curriculum", step, big_t))]
    add("curriculum", "curriculum", [*files(ckpt, labels), *start, "--out", out("curriculum")],
        jobs_of(ckpt_job, labels_job), [out("curriculum")])


def order(jobs: Sequence[Job]) -> list[Job]:
    """The jobs in dependency order (ties in list order); refuses repeated names, unknown ones and cycles."""
    by_name: dict[str, Job] = {}
    for job in jobs:
        if not _NAME.match(job.name):
            raise ReachError(f"job name {job.name!r}: use letters, digits, '.', '_' and '-'")
        if job.name in by_name:
            raise ReachError(f"two jobs are named {job.name!r}")
        by_name[job.name] = job
    for job in jobs:
        missing = [d for d in job.after if d not in by_name]
        if missing:
            raise ReachError(f"job {job.name!r} runs after {', '.join(map(repr, missing))}, which no job is named")
    done: list[Job] = []
    seen: set[str] = set()
    left = list(jobs)
    while left:
        ready = [j for j in left if all(d in seen for d in j.after)]
        if not ready:
            raise ReachError(f"the jobs' dependencies form a cycle: {' after '.join(_cycle(left))}")
        for j in ready:
            done.append(j)
            seen.add(j.name)
        left = [j for j in left if j.name not in seen]
    return done


def _cycle(left: Sequence[Job]) -> list[str]:
    """One cycle among jobs none of which can start (each waits on another of them): its names, first repeated."""
    by_name = {j.name: j for j in left}
    path = [left[0].name]
    while True:
        nxt = next(d for d in by_name[path[-1]].after if d in by_name)
        if nxt in path:
            return [*path[path.index(nxt):], nxt]
        path.append(nxt)


# ---- sbatch scripts ----------------------------------------------------------------------------
def _quote(arg: str) -> str:
    """Shell quoting of one argument, leaving TASK for the shell to expand."""
    if TASK not in arg:
        return shlex.quote(arg)
    return f'"{TASK}"'.join(shlex.quote(p) if p else "" for p in arg.split(TASK))


def _command(reach: str | Sequence[str], argv: Sequence[str]) -> str:
    """The job's command line: the executable (or argv prefix) and the stage's arguments, shell-quoted."""
    prefix = [reach] if isinstance(reach, str) else list(reach)
    if not any(TASK in a for a in argv):
        return shlex.join([*prefix, *argv])
    return " ".join([shlex.join(prefix), *(_quote(a) for a in argv)])


def _logs(folder: Path, workdir: Path) -> Path:
    """The log folder, absolute: SLURM opens --output before the script's cd."""
    logs = Path(folder) / "logs"
    return logs if logs.is_absolute() else Path(workdir) / logs


def _no_space(path: Path) -> str:
    """A path for an #SBATCH line, which SLURM does not unquote."""
    if any(c.isspace() for c in str(path)):
        raise ReachError(f"{path}: #SBATCH lines cannot hold a path with spaces; use another folder")
    return str(path)


def render(jobs: Sequence[Job], folder: Path, workdir: Path, reach: str | Sequence[str] = "reach",
           prefix: str = "reach", torchrun: Sequence[str] = ("torchrun",)) -> dict[str, str]:
    """The text of each job's script (``<name>.sbatch``) and of ``submit.sh``, by file name.

    ``workdir`` is where the jobs run (relative paths in the argv are from it); ``reach`` the executable
    (or an argv prefix) on the nodes; job names are ``<prefix>-<name>``; logs go to ``folder/logs``.
    """
    ordered = order(jobs)
    workdir = Path(workdir)
    logs = _logs(folder, workdir)
    texts: dict[str, str] = {}
    for job in ordered:
        log = logs / (f"{job.name}-%A_%a.out" if job.array else f"{job.name}-%j.out")
        head = [
            "#!/bin/bash",
            f"# reach slurm: job {job.name} of {folder}" + (f", after {', '.join(job.after)}" if job.after else ""),
            f"#SBATCH --job-name={prefix}-{job.name}",
            f"#SBATCH --chdir={_no_space(workdir)}",
            f"#SBATCH --cpus-per-task={job.cpus}",
            f"#SBATCH --time={job.time}",
            f"#SBATCH --output={_no_space(log)}",
        ]
        if job.gpu:
            head.append(f"#SBATCH --gres=gpu:{job.ranks}")
        if job.array:
            head.append(f"#SBATCH --array=0-{job.array - 1}")
        if job.requeue:  # SIGTERM to this shell ahead of the limit; a requeued run appends to the same log
            head += [f"#SBATCH --signal=B:TERM@{SIGNAL_LEAD_S}", "#SBATCH --requeue", "#SBATCH --open-mode=append"]
        body = ["set -euo pipefail", f"cd {shlex.quote(str(workdir))}",
                f'export OMP_NUM_THREADS="$(( ${{SLURM_CPUS_PER_TASK:-{job.cpus}}} / {job.ranks} ))"' if job.ranks > 1
                else f'export OMP_NUM_THREADS="${{SLURM_CPUS_PER_TASK:-{job.cpus}}}"']
        launcher = ([*torchrun, "--standalone", f"--nproc_per_node={job.ranks}", "-m", "reachcli.cli"]
                    if job.ranks > 1 else reach)
        cmd = _command(launcher, job.argv)
        if not job.requeue:
            body.append(f"exec {cmd}")
        else:
            body += [
                "# SIGTERM goes on to reach, which finishes its step, writes OUT.partial and exits 143; the",
                "# same command resumes from it, so the job requeues itself",
                "# (torchrun passes it to every rank; it exits non-zero of its own, hence the flag)",
                "child=",
                "termed=0",
                "trap 'termed=1; if [ -n \"$child\" ]; then kill -TERM \"$child\" 2>/dev/null || true; fi' TERM",
                f"{cmd} &",
                "child=$!",
                "rc=0",
                'wait "$child" || rc=$?',
                'while kill -0 "$child" 2>/dev/null; do rc=0; wait "$child" || rc=$?; done  # after the trap',
                f'if {{ [ "$rc" -eq 143 ] || {{ [ "$termed" -eq 1 ] && [ "$rc" -ne 0 ]; }}; }} '
                f'&& [ "${{SLURM_RESTART_COUNT:-0}}" -lt {MAX_REQUEUES} ]; then',
                f'  echo "reach slurm: {job.name} kept its .partial checkpoint; requeueing job $SLURM_JOB_ID" >&2',
                '  scontrol requeue "$SLURM_JOB_ID"',
                "fi",
                'exit "$rc"',
            ]
        texts[f"{job.name}.sbatch"] = "\n".join(head + body) + "\n"
    texts["submit.sh"] = _submit(ordered, folder, logs)
    return texts


def _var(name: str) -> str:
    """submit.sh's variable holding a job's id."""
    return "job_" + re.sub(r"\W", "_", name)


def _submit(ordered: Sequence[Job], folder: Path, logs: Path) -> str:
    """submit.sh: sbatch each script in dependency order, each with afterok on the ids of its dependencies."""
    lines = [
        "#!/bin/bash",
        f"# reach slurm: submits the {len(ordered)} jobs of {folder} in dependency order and prints their ids.",
        "# A job whose dependency fails is cancelled (--kill-on-invalid-dep), not left pending.",
        "set -euo pipefail",
        'here=$(cd "$(dirname "$0")" && pwd)',
        f"mkdir -p {shlex.quote(str(logs))}",
        'submit() { local id; id=$(sbatch --parsable "$@"); echo "${id%%;*}"; }',
    ]
    if len({_var(j.name) for j in ordered}) != len(ordered):
        raise ReachError("job names that differ only in '.', '_' or '-' give one shell variable; rename them")
    for job in ordered:
        dep = (f" --kill-on-invalid-dep=yes --dependency=afterok:{':'.join('$' + _var(d) for d in job.after)}"
               if job.after else "")
        lines.append(f'{_var(job.name)}=$(submit{dep} "$here"/{shlex.quote(job.name + ".sbatch")})')
        lines.append(f'echo "{job.name} ${_var(job.name)}"')
    return "\n".join(lines) + "\n"


def write(jobs: Sequence[Job], folder: Path, scripts_dir: Path, workdir: Path | None = None,
          reach: str | Sequence[str] = "reach", prefix: str = "reach",
          torchrun: Sequence[str] = ("torchrun",)) -> list[Path]:
    """Write each job's script and submit.sh into ``scripts_dir`` (atomically, executable) and make the log
    folder (SLURM does not create it); returns the paths, submit.sh last."""
    from reachcli.run import files

    workdir = Path(workdir) if workdir is not None else Path.cwd()
    texts = render(jobs, folder, workdir, reach, prefix, torchrun)
    files.prepare(scripts_dir, folder=True)
    files.prepare(_logs(folder, workdir), folder=True)
    written = []
    for name, text in texts.items():
        path = files.write_bytes(Path(scripts_dir) / name, text.encode())
        try:
            path.chmod(0o755)
        except OSError as e:
            raise ReachError(f"{path}: cannot make it executable ({e.strerror})") from None
        written.append(path)
    return written


# ---- a dry run here ------------------------------------------------------------------------------
def run_local(jobs: Sequence[Job], reach_argv_prefix: list[str], env: Mapping[str, str] | None = None,
              log: Callable[[str], None] | None = None) -> None:
    """Run the DAG here, one command at a time in dependency order (an array job's tasks with
    SLURM_ARRAY_TASK_ID / _COUNT set, as SLURM sets them); the first that fails stops it with a ReachError."""
    base = dict(os.environ if env is None else env)
    for key in ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", "SLURM_ARRAY_JOB_ID"):
        base.pop(key, None)  # an allocation's own would shard a plain gen-mpc
    for job in order(jobs):
        for task in range(job.array) if job.array else [None]:
            job_env, argv, what = dict(base), list(job.argv), f"job {job.name}"
            if task is not None:
                job_env.update(SLURM_ARRAY_TASK_ID=str(task), SLURM_ARRAY_TASK_COUNT=str(job.array))
                argv = [a.replace(TASK, str(task)) for a in argv]
                what = f"job {job.name} task {task}"
            if log is not None:
                log(f"{what}: reach {shlex.join(argv)}")
            try:
                rc = subprocess.run([*reach_argv_prefix, *argv], env=job_env).returncode
            except OSError as e:
                raise ReachError(f"{what}: cannot start {reach_argv_prefix[0]!r} ({e.strerror})") from None
            if rc != 0:
                raise ReachError(f"{what} failed (exit {rc}): reach {shlex.join(argv)}")
