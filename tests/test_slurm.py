"""reach slurm: a case study's DAG (the Makefile's stages, the curriculum in segments), its sbatch scripts, and a
local run of it that equals the Makefile's chain bit for bit."""

import json
import os
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import PIPELINE, ROOT

from reachcli.config import load_config
from reachcli.errors import ArgumentError, ReachError
from reachcli.method import train
from reachcli.run import graph, slurm, stages
from reachcli.run.case import CaseSpec, all_cases, find_config, read_case

BIG_T = 1.2  # drone2d's horizon


def smoke(*sets):
    return load_config(PIPELINE, "smoke", list(sets))


def smoke_plan(folder, shards=2, device="cpu", sets=(), **kw):
    cfg = smoke(*sets)
    return cfg, slurm.plan(cfg, read_case(PIPELINE), PIPELINE, "smoke", None, Path(folder), shards, device, sets=sets,
                           **kw)


def flag(job, name):
    return job.argv[job.argv.index(name) + 1] if name in job.argv else None


def test_the_plan_is_the_makefiles_chain_with_the_curriculum_in_segments(tmp_path):
    cfg, jobs = smoke_plan(tmp_path, shards=2)
    by = {j.name: j for j in jobs}
    f = lambda name: str(tmp_path / name)  # noqa: E731
    # gen-mpc as an array of 2 shards, then merge
    gen, merge = by["gen-mpc"], by["merge"]
    assert gen.array == 2 and flag(gen, "--shard") == f"{slurm.TASK}/2" and gen.outputs == [
        f("mpc.shard0of2.h5"), f("mpc.shard1of2.h5")]
    assert merge.argv == ["merge", *gen.outputs, "--out", f("mpc.h5")] and merge.after == ["gen-mpc"]
    assert by["bootstrap"].after == ["merge"] and flag(by["pretrain"], "--input") == f("boot.h5")
    # the curriculum: a segment to each refinement step, a refine job, the next segment from its window
    steps = train.refine_steps(cfg, BIG_T)
    assert steps == [9, 17, 25, 33]
    ckpt, labels = f("pretrain.pt"), f("boot.h5")
    for i, s in enumerate(steps, 1):
        seg, ref = by[f"curriculum-{i}"], by[f"refine-{i}"]
        assert flag(seg, "--checkpoint") == ckpt and flag(seg, "--input") == labels
        to = float(flag(seg, "--to-time"))
        # stops exactly after the refinement step: --to-time is the window start one step before it
        assert to == train.window_start(cfg, "curriculum", s - 1, BIG_T) and train.step_below(cfg, to, BIG_T) == s
        assert train.window_start(cfg, "curriculum", s, BIG_T) < BIG_T - i * cfg.curriculum.refine_every <= to
        if i > 1:
            assert float(flag(seg, "--from-time")) == train.window_start(cfg, "curriculum", steps[i - 2], BIG_T)
        else:
            assert flag(seg, "--from-time") is None
        assert seg.outputs == [f(f"curriculum.seg{i}.pt")] and seg.requeue
        assert ref.argv[0] == "refine" and flag(ref, "--checkpoint") == seg.outputs[0]
        assert flag(ref, "--out") == f(f"curriculum.refine-{i}.h5") and ref.after == [seg.name] and not ref.requeue
        ckpt, labels = seg.outputs[0], ref.outputs[0]
    last = by["curriculum"]
    assert flag(last, "--checkpoint") == ckpt and flag(last, "--input") == labels and flag(last, "--to-time") is None
    assert float(flag(last, "--from-time")) == train.window_start(cfg, "curriculum", steps[-1], BIG_T)
    assert flag(last, "--out") == f("curriculum.pt") and last.after == ["curriculum-4", "refine-4"]
    # finetune, ground truth, verify against it, plot with the Makefile's drone2d flags
    assert flag(by["finetune"], "--checkpoint") == f("curriculum.pt")
    assert flag(by["verify"], "--ground-truth") == f("groundtruth.h5") and "ground-truth" in by["verify"].after
    plot = by["plot"]
    assert plot.argv[-10:] == ["--labels", f("boot.h5"), "--x", "z", "--y", "vz", "--fix", "K=12", "--out", f("plots")]
    assert "filter" not in by
    # every stage gets the run's flags; the dependencies exist and have an order
    for j in jobs:
        if j.name != "merge":
            assert j.argv[1:7] == ["--config", str(PIPELINE), "--profile", "smoke", "--device", "cpu"], j.name
        assert all(d in by for d in j.after)
    done = [j.name for j in slurm.order(jobs)]
    assert sorted(done) == sorted(by) and all(done.index(d) < done.index(j.name) for j in jobs for d in j.after)
    assert {j.name for j in jobs if j.requeue} == {"pretrain", "finetune", "curriculum",
                                                   *(f"curriculum-{i}" for i in range(1, 5))}
    assert not any(j.gpu for j in jobs) and by["pretrain"].time == slurm.TIMES["smoke"]["pretrain"]


def test_one_shard_no_refinement_seed_and_sets(tmp_path):
    cfg, jobs = smoke_plan(tmp_path, shards=1, sets=("curriculum.refine=false",))
    by = {j.name: j for j in jobs}
    assert "merge" not in by and by["gen-mpc"].array is None and "--shard" not in by["gen-mpc"].argv
    assert flag(by["gen-mpc"], "--out") == str(tmp_path / "mpc.h5") and by["bootstrap"].after == ["gen-mpc"]
    cur = [j for j in jobs if j.argv[0] == "curriculum"]
    assert [j.name for j in cur] == ["curriculum"] and flag(cur[0], "--input") == str(tmp_path / "boot.h5")
    assert flag(cur[0], "--set") == "curriculum.refine=false"
    cfg = load_config(PIPELINE, "paper", [], seed=3)
    jobs = slurm.plan(cfg, read_case(PIPELINE), PIPELINE, "paper", 3, tmp_path, 1, "cuda", ground_truth=False)
    by = {j.name: j for j in jobs}
    assert flag(by["pretrain"], "--seed") == "3" and "ground-truth" not in by
    assert "--ground-truth" not in by["verify"].argv and by["pretrain"].time == slurm.TIMES["paper"]["pretrain"]


def test_bad_shards_are_one_line():
    with pytest.raises(ArgumentError, match="shards 0: must be at least 1"):
        smoke_plan("x", shards=0)
    with pytest.raises(ArgumentError, match="shards 3: only 2 MPC batches"):
        smoke_plan("x", shards=3)


def test_each_cases_plan_is_the_walk_reach_run_makes(tmp_path):
    """The plan's stages are the graph's order for the case's pipeline (truth, filter), its plot job carries the case's
    plot section as flags, and every job reads only files an earlier job writes."""
    for case in all_cases():
        path = find_config(case)
        spec, cfg = read_case(path), load_config(path, "smoke")
        jobs = slurm.plan(cfg, spec, path, "smoke", None, tmp_path, 1, "cpu")
        walk = graph.Graph(cfg, spec, tmp_path, {}).order(graph.pipeline_targets(spec))
        assert list(dict.fromkeys(j.argv[0] for j in jobs if j.argv[0] != "refine")) == walk, case
        plot_job = next(j for j in jobs if j.name == "plot")
        plot, p = plot_job.argv, spec.plot
        assert flag(plot_job, "--x") == p.x and flag(plot_job, "--y") == p.y, case
        assert ("--labels" in plot) == p.labels and (flag(plot_job, "--rollouts") or "0") == str(p.rollouts), case
        assert [plot[i + 1] for i, a in enumerate(plot) if a == "--slice"] == p.slices, case
        made = set()
        for j in slurm.order(jobs):
            files = [j.argv[i + 1] for i, a in enumerate(j.argv) if a in ("--input", "--checkpoint", "--verify",
                                                                             "--ground-truth", "--labels")]
            assert set(files) <= made, (case, j.name, files)
            made |= set(j.outputs)
    drone = next(j for j in slurm.plan(smoke(), read_case(PIPELINE), PIPELINE, "smoke", None, tmp_path, 1, "cpu")
                 if j.name == "plot")
    assert flag(drone, "--fix") == "K=12"


def test_the_filter_job_reads_the_checkpoint_filter_model_names(tmp_path):
    """F1TENTH's cpu profile filters with the curriculum's value, so its job passes curriculum.pt and no verify report
    (the pipeline's is of finetune.pt); the smoke profile keeps finetune.pt with its report."""
    path = ROOT / "pipelines" / "f1tenth.yaml"
    for profile, model, report in (("cpu", "curriculum.pt", False), ("smoke", "finetune.pt", True)):
        cfg = load_config(path, profile)
        job = {j.name: j for j in slurm.plan(cfg, read_case(path), path, profile, None, tmp_path, 1, "cpu")}["filter"]
        ck = job.argv[job.argv.index("--checkpoint") + 1]
        assert Path(ck).name == model and ("--verify" in job.argv) == report, (profile, job.argv)


def test_scripts_gpu_requeue_and_the_array_task(tmp_path):
    _, jobs = smoke_plan(tmp_path / "dag", shards=2, device="cuda")
    texts = slurm.render(jobs, tmp_path / "dag", tmp_path, reach=["printf", "%s\\n"])
    by = {j.name: j for j in jobs}
    assert set(texts) == {f"{j.name}.sbatch" for j in jobs} | {"submit.sh"}
    for name, job in by.items():
        text = texts[f"{name}.sbatch"]
        assert text.startswith("#!/bin/bash\n") and "set -euo pipefail" in text and f"cd {tmp_path}" in text
        assert f"#SBATCH --job-name=reach-{name}\n" in text and f"#SBATCH --time={job.time}\n" in text
        assert f"#SBATCH --cpus-per-task={job.cpus}\n" in text and f"--output={tmp_path}/dag/logs/{name}-" in text
        assert ("#SBATCH --gres=gpu:1" in text) == job.gpu == (name not in ("merge", "bootstrap", "plot")), name
        training = name.startswith(("pretrain", "curriculum", "finetune"))
        assert job.requeue == training == ("#SBATCH --signal=B:TERM@120\n#SBATCH --requeue\n" in text), name
        assert training == ("scontrol requeue" in text) == ("\ntrap '" in text), name
        assert ("--device cuda" in text) == job.gpu, name
        assert subprocess.run(["bash", "-n"], input=text, text=True).returncode == 0, name
    assert "#SBATCH --array=0-1\n" in texts["gen-mpc.sbatch"] and "%A_%a.out" in texts["gen-mpc.sbatch"]
    # the task's shard and file, as the shell expands them
    out = subprocess.run(["bash", "-c", texts["gen-mpc.sbatch"]], env={**os.environ, "SLURM_ARRAY_TASK_ID": "1"},
                         capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[out.index("--shard") + 1] == "1/2" and out[out.index("--out") + 1] == f"{tmp_path}/dag/mpc.shard1of2.h5"
    _, cpu_jobs = smoke_plan(tmp_path / "dag", shards=2, device="cpu")
    assert not any("--gres" in t for t in slurm.render(cpu_jobs, tmp_path / "dag", tmp_path).values())


FAKE_REACH = """#!/bin/bash
trap 'sleep 0.3; echo partial > "$STATE/partial"; exit 143' TERM
echo "$@" > "$STATE/started"
sleep 30 & wait
"""


def fake(path: Path, text: str) -> Path:
    path.write_text(text)
    path.chmod(0o755)
    return path


def test_a_training_job_forwards_sigterm_waits_and_requeues_itself(tmp_path):
    _, jobs = smoke_plan(tmp_path / "dag", shards=1)
    reach = fake(tmp_path / "reach", FAKE_REACH)
    fake(tmp_path / "scontrol", '#!/bin/bash\necho "$@" > "$STATE/scontrol"\n')
    text = slurm.render(jobs, tmp_path / "dag", tmp_path, reach=str(reach))["pretrain.sbatch"]
    env = {**os.environ, "STATE": str(tmp_path), "SLURM_JOB_ID": "77", "PATH": f"{tmp_path}:{os.environ['PATH']}"}
    shell = subprocess.Popen(["bash", "-c", text], env=env)
    deadline = time.monotonic() + 20
    while not (tmp_path / "started").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert (tmp_path / "started").read_text().startswith("pretrain --config")
    shell.send_signal(15)  # SLURM's --signal=B:TERM: to the batch shell only
    assert shell.wait(timeout=20) == 143
    assert (tmp_path / "partial").exists() and (tmp_path / "scontrol").read_text().split() == ["requeue", "77"]


def test_write_and_submit_in_dependency_order(tmp_path):
    _, jobs = smoke_plan(tmp_path / "dag", shards=2)
    paths = slurm.write(jobs, tmp_path / "dag", tmp_path / "scripts", workdir=tmp_path)
    assert paths[-1].name == "submit.sh" and len(paths) == len(jobs) + 1
    assert all(p.stat().st_mode & stat.S_IXUSR for p in paths) and (tmp_path / "dag" / "logs").is_dir()
    assert not list((tmp_path / "scripts").glob(".*tmp*"))
    fake(tmp_path / "sbatch", '#!/bin/bash\nn=$(( $(wc -l < "$STATE/calls" 2>/dev/null || echo 0) + 100 ))\n'
                              'echo "$n $*" >> "$STATE/calls"\necho "$n;cluster"\n')
    env = {**os.environ, "STATE": str(tmp_path), "PATH": f"{tmp_path}:{os.environ['PATH']}"}
    out = subprocess.run([str(paths[-1])], env=env, capture_output=True, text=True, check=True).stdout
    ids = dict(line.split() for line in out.splitlines())
    calls = {Path(c.split()[-1]).stem: c.split()[1:-1] for c in (tmp_path / "calls").read_text().splitlines()}
    assert list(calls) == [j.name for j in slurm.order(jobs)] and set(ids) == set(calls)
    for j in jobs:
        assert calls[j.name][0] == "--parsable"
        if j.after:
            assert f"--dependency=afterok:{':'.join(ids[d] for d in j.after)}" in calls[j.name], j.name
        else:
            assert not any(c.startswith("--dependency") for c in calls[j.name])


def test_cycles_unknown_names_and_failures_are_one_line(tmp_path):
    a, b, c = (slurm.Job(n, ["x"], after) for n, after in (("a", ["b"]), ("b", ["a"]), ("c", [])))
    with pytest.raises(ReachError, match="dependencies form a cycle: a after b after a"):
        slurm.order([c, a, b])
    with pytest.raises(ReachError, match="job 'c' runs after 'd', which no job is named"):
        slurm.order([slurm.Job("c", ["x"], ["d"])])
    with pytest.raises(ReachError, match="two jobs are named 'c'"):
        slurm.order([c, c])
    log = tmp_path / "log"
    code = ("import os, sys; open(sys.argv[1], 'a').write(os.environ.get('SLURM_ARRAY_TASK_ID', '-') + ' '"
            " + ' '.join(sys.argv[2:]) + '\\n'); sys.exit(sys.argv[2] == 'fail')")
    jobs = [slurm.Job("arr", [str(log), "arr", f"n{slurm.TASK}"], array=3),
            slurm.Job("one", [str(log), "one"], ["arr"]), slurm.Job("bad", [str(log), "fail"], ["one"]),
            slurm.Job("never", [str(log), "never"], ["bad"])]
    with pytest.raises(ReachError, match=r"job bad failed \(exit 1\): reach .* fail$"):
        slurm.run_local(jobs, [sys.executable, "-c", code], env={**os.environ, "SLURM_ARRAY_TASK_ID": "9"})
    assert log.read_text().splitlines() == ["0 arr n0", "1 arr n1", "2 arr n2", "- one", "- fail"]


# ---- the DAG run here equals the Makefile's chain ------------------------------------------------
def assert_same_h5(a: Path, b: Path) -> None:
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        names: list[str] = []
        fa.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        other: list[str] = []
        fb.visititems(lambda n, o: other.append(n) if isinstance(o, h5py.Dataset) else None)
        assert names and sorted(names) == sorted(other), a.name
        for n in names:
            x, y = fa[n][()], fb[n][()]
            nan = x.dtype.kind in "fc"  # NaN pads the trajectories past their ends
            assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=nan), f"{a.name}: {n}"


@pytest.mark.slow
def test_the_dag_run_locally_equals_the_makefiles_chain(tmp_path, smoke_case):
    """gen-mpc in 2 shards + merge, the curriculum in 2 segments with a refine job, as subprocesses in
    dependency order, against the unsharded stages with the in-process curriculum: the same labels,
    weights and verified set. (Ground truth and plot are left out: they add time and no wiring to check.)"""
    sets = ("curriculum.refine_every=0.6",)  # one refinement (step 21): two segments, to stay under a minute
    cfg, jobs = smoke_plan(tmp_path / "dag", shards=2, sets=sets, ground_truth=False)
    assert train.refine_steps(cfg, BIG_T) == [21]
    jobs = [j for j in jobs if j.name != "plot"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "REACH_NO_PROGRESS": "1"}
    slurm.run_local(jobs, [sys.executable, "-m", "reachcli.cli"], env=env)
    dag, make = tmp_path / "dag", tmp_path / "make"
    torch.set_num_threads(1)
    # the unsharded gen-mpc, bootstrap and pretrain: the shared smoke pipeline's (the set is of the curriculum only)
    make.mkdir()
    for name in ("mpc.h5", "boot.h5", "pretrain.pt"):
        shutil.copy2(smoke_case("drone2d") / name, make / name)
    stages.curriculum(cfg, make / "boot.h5", make / "pretrain.pt", make / "curriculum.pt")
    stages.finetune(cfg, make / "curriculum.pt", make / "finetune.pt")
    stages.verify(cfg, make / "finetune.pt", make / "verify.json", log=lambda m: None)
    h5 = sorted(p.name for p in make.glob("*.h5"))
    assert h5 == ["boot.h5", "curriculum.refine-1.h5", "finetune.labels-0.h5", "mpc.h5"]
    assert sorted(p.name for p in dag.glob("*.h5") if ".shard" not in p.name) == h5
    for name in h5:
        assert_same_h5(dag / name, make / name)
    for name in ("pretrain.pt", "curriculum.pt", "finetune.pt"):
        a, b = (torch.load(d / name, weights_only=True) for d in (dag, make))
        assert a["model"].keys() == b["model"].keys() and a["step"] == b["step"] and a["lambda"] == b["lambda"]
        assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"]), name
    assert torch.load(dag / "curriculum.pt", weights_only=True)["refinements"] == 1
    va, vb = (untimed(json.loads((d / "verify.json").read_text())) for d in (dag, make))
    for key in ("verified_set", "delta", "learned_volume", "recovered_volume", "rounds", "curve"):
        assert va[key] == vb[key], key


def untimed(report):
    """A report without its wall times."""
    if isinstance(report, dict):
        return {k: untimed(v) for k, v in report.items() if k not in ("seconds", "rollouts_per_s")}
    return [untimed(v) for v in report] if isinstance(report, list) else report


def test_several_gpus_run_training_and_verify_as_torchrun_ranks(tmp_path):
    """--gpus 2 on CUDA: the stages that share their work under torchrun launch two ranks on two GPUs, with the
    job's cores split between them; the others stay single-process on one GPU; the CLI writes the scripts."""
    cfg = load_config(ROOT / "pipelines" / "quadrotor.yaml", "paper", [], device="cuda")
    jobs = {j.name: j for j in slurm.plan(cfg, CaseSpec(), ROOT / "pipelines" / "quadrotor.yaml", "paper", None,
                                          tmp_path / "case", 8, "cuda", gpus=2)}
    assert {n for n, j in jobs.items() if j.ranks == 2} == {"pretrain", "curriculum-1", "curriculum-2",
                                                             "curriculum-3", "curriculum-4", "curriculum",
                                                             "finetune", "verify"}
    texts = slurm.render(list(jobs.values()), tmp_path / "case", tmp_path, reach=["py", "-m", "reachcli.cli"],
                         torchrun=["py", "-m", "torch.distributed.run"])
    cur = texts["curriculum-2.sbatch"]
    assert "#SBATCH --gres=gpu:2" in cur and "--nproc_per_node=2 -m reachcli.cli curriculum" in cur
    assert 'OMP_NUM_THREADS="$(( ${SLURM_CPUS_PER_TASK:-8} / 2 ))"' in cur
    assert "#SBATCH --gres=gpu:1" in texts["refine-2.sbatch"] and "torch.distributed" not in texts["refine-2.sbatch"]
    with pytest.raises(ArgumentError, match="must be 1, or more with --device cuda"):
        slurm.plan(load_config(PIPELINE, "smoke", []), CaseSpec(), PIPELINE, "smoke", None, tmp_path, 2, "cpu", gpus=2)
    r = subprocess.run([sys.executable, "-m", "reachcli.cli", "slurm", "--config", str(ROOT / "pipelines" /
                        "quadrotor.yaml"), "--profile", "paper", "--device", "cuda", "--gpus", "2", "--shards", "8",
                        "--out", str(tmp_path / "scripts")], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "16 job scripts; submit them with bash" in r.stdout
    assert (tmp_path / "scripts" / "submit.sh").stat().st_mode & stat.S_IXUSR


def test_the_training_plot_joins_the_curriculum_segments(tmp_path):
    """A curriculum run as segments logs each to its own file, its steps going on; the plot's axis puts them after
    pretrain in one run of steps, and the finetune after the last segment."""
    from reachcli.run.plots import training_series

    def log(name, phase, steps):
        (tmp_path / name).write_text("".join(json.dumps({"phase": phase, "step": s, "data": 1.0, "pde": 1.0,
                                                         "lam": 1.0, "window": 0.0}) + "\n" for s in steps))
        return tmp_path / name

    files = [log("pretrain.metrics.jsonl", "pretrain", [10, 20]), log("curriculum.seg1.metrics.jsonl", "curriculum",
             [5, 10]), log("curriculum.seg2.metrics.jsonl", "curriculum", [15, 20]),
             log("curriculum.metrics.jsonl", "curriculum", [25, 30]), log("finetune.metrics.jsonl", "finetune", [5])]
    series = training_series(files)
    assert [list(step) for _, step, _, _ in series] == [[10, 20], [25, 30], [35, 40], [45, 50], [55]]
    assert [first for *_, first in series] == [True, True, False, False, True]
