"""Failing well: signals, unwritable outputs, full disks, stale temporary files, strict JSON, bad values.

Signals and file systems are tested on real ``reach`` processes. CI runs as root, so an unwritable
output is a path under a regular file, and a full disk is ``RLIMIT_FSIZE`` (Python ignores SIGXFSZ:
a write past the limit fails with EFBIG).
"""

import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import PIPELINE, ROOT

from reachcli.config import load_config
from reachcli.errors import ReachError
from reachcli.run import files, signals, stages
from reachcli.run.artifacts import read_json, write_json
from reachcli.run.checkpoint import load_checkpoint

SMOKE = ("--config", PIPELINE, "--profile", "smoke")


def env(**extra) -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    e.update({"PYTHONPATH": str(Path(__file__).parent), "REACH_NO_PROGRESS": "1", "OMP_NUM_THREADS": "1", **extra})
    return e


def reach(*args, limit: int | None = None, timeout: float = 300):
    """Run ``reach``; with ``limit``, under a file-size limit of that many bytes (a full disk)."""
    pre = (lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))) if limit else None
    return subprocess.run([sys.executable, "-m", "reachcli.cli", *map(str, args)], capture_output=True, text=True,
                          env=env(), cwd=ROOT, timeout=timeout, preexec_fn=pre)


def error_line(r) -> str:
    """The one error line of a failed run, its last (after the stage's first line and its log); no traceback."""
    assert "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if re.match(r"reach: (error|interrupted)", ln)]
    assert len(errors) == 1 and lines[-1] == errors[0], r.stderr
    return errors[0]


@pytest.fixture(scope="module")
def chain(tmp_path_factory, smoke_case):
    """A smoke label set and pretrain checkpoint of drone2d (the shared pipeline's), and a checkpoint of another
    system."""
    d = tmp_path_factory.mktemp("chain")
    drone = smoke_case("drone2d")
    mpc, boot, pre = drone / "mpc.h5", drone / "boot.h5", drone / "pretrain.pt"
    small = ["mpc.num_states=20", "mpc.batch_size=20", "mpc.samples=8", "mpc.iterations=2", "pretrain.steps=2",
             "train.pde_points=64", "train.data_points=32", "model.width=16", "model.hidden_layers=1"]
    toy = load_config(None, None, small, system="toy_systems:DoubleIntegrator")
    tb = stages.bootstrap(toy, stages.gen_mpc(toy, d / "toy_mpc.h5"), d / "toy_boot.h5")
    other = stages.pretrain(toy, tb, d / "toy.pt")
    return {"mpc": mpc, "boot": boot, "pretrain": pre, "other": other}


# ---- 1. signals ------------------------------------------------------------------------------------
def _default_sigint() -> None:
    """SIGINT as a terminal gives it: a shell's ``cmd &`` starts its job (and so pytest's children) ignoring it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(args, err_path: Path) -> subprocess.Popen:
    err = err_path.open("w")
    return subprocess.Popen([sys.executable, "-m", "reachcli.cli", *map(str, args)], stdout=subprocess.DEVNULL,
                            stderr=err, env=env(), cwd=ROOT, preexec_fn=_default_sigint)


def _wait_for(cond, proc: subprocess.Popen, what: str, timeout: float = 120) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert proc.poll() is None, f"the process ended (rc {proc.returncode}) before {what}"
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.1)


def _steps(metrics: Path) -> list[int]:
    if not metrics.exists():
        return []
    return [json.loads(ln)["step"] for ln in metrics.read_text().splitlines() if ln.strip()]


@pytest.mark.slow
def test_sigterm_checkpoints_and_exits_143_sigint_exits_130_and_a_rerun_resumes(tmp_path, chain):
    out = tmp_path / "p.pt"
    partial, metrics = Path(str(out) + ".partial"), tmp_path / "p.metrics.jsonl"
    args = ["pretrain", *SMOKE, "--input", chain["boot"], "--out", out, "--set", "pretrain.steps=10000000",
            "--set", "train.log_every=1", "--set", "train.checkpoint_every=1000000"]
    proc = _start(args, tmp_path / "err1")
    _wait_for(lambda: len(_steps(metrics)) >= 3, proc, "three training steps")
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 143
    line = error_line(subprocess.CompletedProcess([], 143, "", (tmp_path / "err1").read_text()))
    assert line.startswith("reach: interrupted by SIGTERM; kept ") and str(partial) in line and "resumes" in line
    first = int(load_checkpoint(partial)["step"])
    assert first >= 3 and f"step {first} of" in line  # a checkpoint written at the signal, not the last periodic one
    assert not out.exists() and not list(tmp_path.glob(".*tmp*"))

    proc = _start(args, tmp_path / "err2")
    _wait_for(lambda: "resuming" in (tmp_path / "err2").read_text(), proc, "the resume")
    _wait_for(lambda: max(_steps(metrics), default=0) > first + 2, proc, "steps past the first run's")
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 130
    text = (tmp_path / "err2").read_text()
    assert f"at step {first}" in text and "interrupted by SIGINT; kept " in text
    assert int(load_checkpoint(partial)["step"]) > first + 2
    assert _steps(metrics) == sorted(set(_steps(metrics)))  # the resumed log goes on, no step twice


@pytest.mark.slow
def test_sigint_of_a_data_stage_writes_nothing(tmp_path):
    out = tmp_path / "mpc.h5"
    proc = _start(["gen-mpc", *SMOKE, "--set", "mpc.num_states=100000", "--out", out], tmp_path / "err")
    _wait_for(lambda: "reach gen-mpc:" in (tmp_path / "err").read_text(), proc, "the stage's start")
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 130
    line = error_line(subprocess.CompletedProcess([], 130, "", (tmp_path / "err").read_text()))
    assert line == "reach: interrupted by SIGINT; nothing was written (outputs are written whole or not at all)"
    assert [p.name for p in tmp_path.iterdir()] == ["err"]


def test_a_held_signal_waits_for_the_step_and_a_second_one_does_not():
    old = signal.signal(signal.SIGTERM, signals._handler)
    try:
        with signals.deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)
            assert signals.take() == signal.SIGTERM  # held until asked for, not raised
            with pytest.raises(signals.Interrupted):
                os.kill(os.getpid(), signal.SIGTERM)  # held ...
                time.sleep(0.01)
                os.kill(os.getpid(), signal.SIGTERM)  # ... and a second one interrupts at once
                time.sleep(0.01)
        with pytest.raises(signals.Interrupted):  # outside deferred(): at once
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)
    finally:
        signals.take()
        signal.signal(signal.SIGTERM, old)


# ---- 2. unwritable outputs, checked before the work --------------------------------------------------
def _no_work(*a, **k):
    raise AssertionError("the work started before the output was checked")


@pytest.mark.parametrize("where", ["under_a_file", "a_folder"])
def test_an_unwritable_output_fails_before_the_work(tmp_path, chain, monkeypatch, where):
    from reachcli.method import train
    from reachcli.method.labels import mpc
    from reachcli.run.stages import data, evaluate

    blocker = tmp_path / "file"
    blocker.write_text("x")
    bad = blocker / "out" if where == "under_a_file" else tmp_path
    why = "is a file, not a folder" if where == "under_a_file" else "is a folder"
    cfg = load_config(PIPELINE, "smoke")
    monkeypatch.setattr(mpc, "generate", _no_work)
    monkeypatch.setattr(data, "bootstrap_labels", _no_work)
    monkeypatch.setattr(train, "run_phase", _no_work)
    monkeypatch.setattr(evaluate.ver, "scenario", _no_work)
    monkeypatch.setattr(data.gt, "solve", _no_work)
    for call in (lambda: stages.gen_mpc(cfg, bad), lambda: stages.bootstrap(cfg, chain["mpc"], bad),
                 lambda: stages.pretrain(cfg, chain["boot"], bad), lambda: stages.ground_truth(cfg, bad),
                 lambda: stages.verify(cfg, chain["pretrain"], bad), lambda: stages.merge([chain["mpc"]], bad),
                 lambda: stages.refine(cfg, chain["pretrain"], bad)):
        with pytest.raises(ReachError, match=why):
            call()
    if where == "under_a_file":
        with pytest.raises(ReachError, match=why):
            stages.plot(cfg, chain["pretrain"], bad)
    assert blocker.read_text() == "x"


@pytest.mark.slow
def test_an_unwritable_output_is_one_line_on_the_command_line(tmp_path, chain):
    (tmp_path / "file").write_text("x")
    r = reach("bootstrap", *SMOKE, "--input", chain["mpc"], "--out", tmp_path / "file" / "boot.h5")
    assert r.returncode == 2
    assert error_line(r) == f"reach: error: {tmp_path / 'file' / 'boot.h5'}: cannot write there: " \
                            f"{tmp_path / 'file'} is a file, not a folder"


# ---- 3. a full disk ----------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("stage, limit", [("gen-mpc", 2_000), ("gen-mpc", 20_000), ("pretrain", 100),
                                          ("pretrain", 2_000), ("verify", 500)])
def test_a_full_disk_is_one_line_and_leaves_nothing(tmp_path, chain, stage, limit):
    out = tmp_path / "out" / {"gen-mpc": "mpc.h5", "pretrain": "p.pt", "verify": "v.json"}[stage]
    extra = {"gen-mpc": [], "pretrain": ["--input", chain["boot"]], "verify": ["--checkpoint", chain["pretrain"]]}
    r = reach(stage, *SMOKE, *extra[stage], "--out", out, limit=limit)
    assert r.returncode == 2, r.stderr  # not a crash of the HDF5 library (it was 139, a segfault)
    assert "File too large" in error_line(r)
    assert list(out.parent.iterdir()) == []  # no partial file, tmp file or metrics log beside the target


def test_a_failed_write_keeps_the_old_artifact(tmp_path):
    target = tmp_path / "out.h5"
    target.write_text("old")
    with pytest.raises(RuntimeError), files.atomic_buffer(target) as buf:
        buf.write(b"half")
        raise RuntimeError("killed")
    assert target.read_text() == "old" and list(tmp_path.iterdir()) == [target]


# ---- 4. stale temporary files --------------------------------------------------------------------------
@pytest.mark.slow
def test_a_stage_removes_the_stale_temporary_files_of_its_target_only(tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    alive = subprocess.Popen(["sleep", "60"])
    try:
        out = tmp_path / "mpc.h5"
        stale = tmp_path / f".mpc.h5.tmp-{files.HOST}-{dead.pid}"
        live = tmp_path / f".mpc.h5.tmp-{files.HOST}-{alive.pid}"
        remote = tmp_path / f".mpc.h5.tmp-node17-{dead.pid}"  # another node's writer: cannot be checked
        other = tmp_path / f".boot.h5.tmp-{files.HOST}-{dead.pid}"  # another target's
        for p in (stale, live, remote, other):
            p.write_text("half")
        r = reach("gen-mpc", *SMOKE, "--out", out)
        assert r.returncode == 0, r.stderr
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, live.name, remote.name, other.name])
    finally:
        alive.kill()
        alive.wait()


def test_temporary_names_carry_host_and_pid(tmp_path):
    name = files.tmp_path(tmp_path / "a.h5").name
    assert name == f".a.h5.tmp-{files.HOST}-{os.getpid()}"


# ---- 4b. one writer per output ------------------------------------------------------------------------
@pytest.mark.slow
def test_a_second_run_on_the_same_output_stops_in_one_line_and_leaves_the_first_alone(tmp_path, chain):
    """Two pretrain runs on one --out: the second names the first's pid and touches nothing; once the first
    is stopped, its lock is gone and the same command resumes from its partial."""
    out = tmp_path / "p.pt"
    partial = Path(str(out) + ".partial")
    args = ["pretrain", *SMOKE, "--input", chain["boot"], "--out", out, "--set", "pretrain.steps=10000000",
            "--set", "train.log_every=1", "--set", "train.checkpoint_every=5"]
    first = _start(args, tmp_path / "err1")
    try:
        _wait_for(lambda: partial.exists(), first, "the first partial checkpoint")
        r = reach(*args)
        assert r.returncode == 2 and first.poll() is None
        line = error_line(r)
        assert line.startswith(f"reach: error: {out}: reach (pid {first.pid} on ") and "--out" in line, line
        assert "resuming" not in r.stderr  # it stopped before reading the partial
    finally:
        first.send_signal(signal.SIGTERM)
        assert first.wait(60) == 143
    assert not files.lock_path(out).exists()
    again = _start(args, tmp_path / "err3")
    try:
        _wait_for(lambda: "resuming" in (tmp_path / "err3").read_text(), again, "the resume")
    finally:
        again.send_signal(signal.SIGTERM)
        assert again.wait(60) == 143
    assert not files.lock_path(out).exists()


def test_a_killed_holder_frees_its_output_and_one_process_may_nest(tmp_path):
    out = tmp_path / "a.h5"
    code = ("import os, signal, sys; from reachcli.run import files\n"
            "with files.exclusive_scope():\n    files.prepare(sys.argv[1]); os.kill(os.getpid(), signal.SIGKILL)")
    r = subprocess.run([sys.executable, "-c", code, str(out)], env=env(), cwd=ROOT)
    assert r.returncode == -signal.SIGKILL and files.lock_path(out).exists()  # the file stays, its lock does not
    with files.exclusive_scope():
        files.prepare(out)
        assert f"pid {os.getpid()}" in files.lock_path(out).read_text()
        with files.exclusive_scope():
            files.prepare(out)  # the same process again (a stage inside a stage): no conflict with itself
        assert files.lock_path(out).exists()  # the inner scope did not take it, so it does not free it
        code = ("import sys; from reachcli import errors; from reachcli.run import files\n"
                "try:\n    with files.exclusive_scope(): files.prepare(sys.argv[1])\n"
                "except errors.ReachError as e: print(e)")
        r = subprocess.run([sys.executable, "-c", code, str(out)], env=env(), cwd=ROOT, capture_output=True,
                           text=True)
        assert r.stdout.startswith(f"{out}: reach (pid {os.getpid()} on "), r.stdout
    assert list(tmp_path.iterdir()) == []
    files.prepare(out)  # outside a stage: no lock, nothing left behind
    assert list(tmp_path.iterdir()) == []


# ---- 5. strict JSON ------------------------------------------------------------------------------------
def _refuse(c):
    raise ValueError(f"non-standard JSON constant {c}")


def test_reports_are_strict_json(tmp_path):
    path = write_json(tmp_path / "r.json", {"delta": float("-inf"), "eps": float("nan"), "x": [1.0, float("inf")]})
    obj = json.loads(path.read_text(), parse_constant=_refuse)
    assert obj == {"delta": None, "eps": None, "x": [1.0, None]} == read_json(path)


# ---- 6. a verification that cannot be met -----------------------------------------------------------------
def test_an_epsilon_the_sample_budget_cannot_certify_is_refused():
    with pytest.raises(ReachError, match=r"'verify.epsilon' = 1e-09 .* 15,815,510,558 rollouts .* max_candidates"):
        load_config(PIPELINE, "smoke", ["verify.epsilon=1e-9"])
    with pytest.raises(ReachError, match=r"below what 2,000 conformal samples can show"):
        load_config(PIPELINE, "smoke", ["verify.method=conformal", "verify.epsilon=1e-5"])
    load_config(PIPELINE, "smoke", ["verify.epsilon=1e-3", "verify.max_candidates=10000000"])  # 6.9e3 * 2e3: fits


@pytest.mark.slow
def test_verify_flags_epsilon_and_beta(tmp_path, chain):
    r = reach("verify", *SMOKE, "--checkpoint", chain["pretrain"], "--epsilon", "1e-9", "--out", tmp_path / "v.json")
    assert error_line(r).startswith("reach: error: --epsilon 1e-09: with beta = 0.001 needs 15,815,510,558")
    r = reach("verify", *SMOKE, "--checkpoint", chain["pretrain"], "--beta", "1.5", "--out", tmp_path / "v.json")
    assert error_line(r) == "reach: error: --beta 1.5: must be > 0 and < 1"
    r = reach("verify", *SMOKE, "--checkpoint", chain["pretrain"], "--epsilon", "0.1", "--beta", "0.01",
              "--out", tmp_path / "v.json")
    assert r.returncode == 0, r.stderr
    rep = read_json(tmp_path / "v.json")
    assert (rep["epsilon"], rep["beta"], rep["scenario_samples"]) == (0.1, 0.01, 113)  # ceil(112.1)
    assert list(tmp_path.iterdir()) == [tmp_path / "v.json"]


# ---- 7. bad values, each one line ----------------------------------------------------------------------
CASES = [
    (["gen-mpc", "--seed", "-1"], "--seed -1: must be >= 0 and <= 9,223,372,036,854,775,807"),
    (["gen-mpc", "--seed", "99999999999999999999"], "--seed 99999999999999999999: must be >= 0"),
    (["gen-mpc", "--set", "system_params.gravity=-9.8"], "gravity >= 0"),
    (["gen-mpc", "--set", "system_params.horizon=0"], "the horizon must be > 0"),
    (["gen-mpc", "--set", "mpc.warm_start_fraction=1.5"], "'mpc.warm_start_fraction' must be >= 0 and <= 1"),
    (["gen-mpc", "--set", "mpc.dt=0"], "'mpc.dt' must be > 0"),
    (["gen-mpc", "--set", "mpc.samples=1000000000"], "needs at least 4,470.3 GiB on cpu"),
    (["pretrain", "--set", "train.lr=-1"], "'train.lr' must be > 0"),
    (["pretrain", "--set", "model.width=0"], "'model.width' must be >= 1"),
    (["verify", "--set", "verify.rounds=0"], "'verify.rounds' must be >= 1"),
    (["verify", "--set", "verify.volume_samples=-5"], "'verify.volume_samples' must be >= 1"),
    (["refine", "--checkpoint", "{pretrain}", "--time", "nan"], "--time nan: the window start must be in [0, T = 1.2]"),
    (["refine", "--checkpoint", "{pretrain}", "--time", "5"], "--time 5.0: the window start must be in [0, T = 1.2]"),
    (["curriculum", "--checkpoint", "{pretrain}", "--from-time", "nan"], "--from-time nan: a window start must be"),
    (["curriculum", "--checkpoint", "{pretrain}", "--to-time", "-1"], "--to-time -1.0: a window start must be"),
    (["plot", "--checkpoint", "{pretrain}", "--time", "nan"], "--time nan: the slice's time must be in [0, T = 1.2]"),
    (["plot", "--checkpoint", "{pretrain}", "--x", "z", "--y", "z"], "--y 'z': the two axes need two different"),
    (["plot", "--checkpoint", "{pretrain}", "--rollouts", "-3"], "--rollouts -3: must be >= 0"),
    (["plot", "--checkpoint", "{other}"], "a value function of 'double_integrator', not of the config's 'drone2d'"),
]


@pytest.mark.slow
@pytest.mark.parametrize("args, fragment", CASES, ids=[" ".join(a[:1] + a[-2:]) for a, _ in CASES])
def test_bad_values_are_one_line(tmp_path, chain, args, fragment):
    args = [a.format(**chain) for a in args]
    out = tmp_path / ("plots" if args[0] == "plot" else "out")
    r = reach(args[0], *SMOKE, *args[1:], "--out", out)
    assert r.returncode == 2
    assert fragment in error_line(r)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_reports_and_user_systems_fail_in_one_line(tmp_path):
    (tmp_path / "verify.json").write_text('{"verified_set": "lev')
    assert "verify.json: not a JSON report" in error_line(reach("summary", tmp_path))
    assert "not a JSON report" in error_line(reach("info", tmp_path / "verify.json"))
    r = reach("gen-mpc", "--system", "examples.dubins3d:Dubins3D", "--profile", "cpu", "--out", tmp_path / "a.h5")
    assert error_line(r) == ("reach: error: system 'examples.dubins3d:Dubins3D' has no pipeline file "
                             "(pipelines/<name>.yaml), so no profile 'cpu': give --config FILE with a 'profiles' "
                             "mapping (e.g. examples/dubins3d.yaml)")


@pytest.mark.slow
def test_info_reads_a_verify_report(tmp_path, chain):
    assert reach("verify", *SMOKE, "--checkpoint", chain["pretrain"], "--out", tmp_path / "v.json").returncode == 0
    r = reach("info", tmp_path / "v.json")
    assert r.returncode == 0 and "verify report of drone2d" in r.stdout and "verified set" in r.stdout


def test_memory_beyond_the_device_is_refused_before_allocating(monkeypatch):
    from reachcli.method.labels import mpc
    from reachcli.run import memory
    from systems.drone2d import Drone2D

    cfg = load_config(PIPELINE, "smoke").mpc
    need = 60 * 20 * 16 * 1 * 4  # steps (1.2 / 0.02) x states per chunk x samples x controls x float32
    monkeypatch.setattr(memory, "available", lambda device: need - 1)
    bytes_, what, hint = mpc.memory_need(Drone2D(), cfg)
    assert bytes_ == need
    with pytest.raises(ReachError, match=r"the MPC \(60 steps x 20 states x 16 samples x 1 controls\) needs at least"):
        memory.check(bytes_, torch.device("cpu"), what, hint)
    monkeypatch.setattr(memory, "available", lambda device: need)
    memory.check(bytes_, torch.device("cpu"), what, hint)


# ---- 8. the profile in the first line; 9. what a new user trips on -------------------------------------------
@pytest.mark.slow
def test_every_stage_says_its_profile_first(tmp_path, chain):
    r = reach("bootstrap", *SMOKE, "--input", chain["mpc"], "--out", tmp_path / "b.h5")
    assert r.returncode == 0
    assert r.stderr.splitlines()[0] == (f"reach bootstrap: drone2d, profile smoke of {PIPELINE}, seed 0, cpu -> "
                                        f"{tmp_path / 'b.h5'}")
    r = reach("bootstrap", "--config", PIPELINE, "--input", chain["mpc"], "--out", tmp_path / "c.h5")
    assert r.returncode == 0
    assert r.stderr.splitlines()[0].startswith(f"reach bootstrap: drone2d, no profile: the top-level settings of "
                                               f"{PIPELINE} (its profiles: cpu, paper, smoke; see --profile)")


@pytest.mark.slow
def test_reach_config_prints_the_effective_config_that_loads_back(tmp_path):
    r = reach("config", *SMOKE, "--set", "mpc.samples=7")
    assert r.returncode == 0, r.stderr
    path = tmp_path / "resolved.yaml"
    path.write_text(r.stdout)
    again = load_config(path)
    assert again == load_config(PIPELINE, "smoke", ["mpc.samples=7"]) and again.mpc.samples == 7


def test_progress_prints_plain_lines_when_not_a_terminal(monkeypatch, capsys):
    from reachcli.run import progress

    monkeypatch.delenv("REACH_NO_PROGRESS", raising=False)
    monkeypatch.setenv("REACH_LOG_EVERY", "0")
    with progress.bar("curriculum", 40) as pb:
        pb.update(10, loss="0.5", steps_s="12.0")
        pb.update(20, loss="0.25", steps_s="12.5")
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and lines[1].startswith("curriculum: 20/40 (50%), ")
    assert lines[1].endswith("loss=0.25  steps_s=12.5")
