"""Data-parallel training under torchrun: the batch split, and K = 2 Gloo ranks against one process."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch
from conftest import PIPELINE, ROOT

from reachcli.config import load_config
from reachcli.run import distributed, stages

SMOKE = ["--config", str(PIPELINE), "--profile", "smoke"]


@pytest.mark.parametrize("n", [7, 64, 65])
def test_k_ranks_of_one_piece_cut_the_batch_as_one_process_of_k_pieces(monkeypatch, n):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    monkeypatch.delenv("RANK", raising=False)
    one = distributed.share(n, 4)
    assert sum(s.stop - s.start for s in one) == n and one[0].start == 0 and one[-1].stop == n
    ranks = []
    for r in range(4):
        monkeypatch.setenv("WORLD_SIZE", "4")
        monkeypatch.setenv("RANK", str(r))
        ranks += distributed.share(n, 1)
    assert ranks == one
    # two pieces on each of two ranks: rank r holds pieces 2r, 2r + 1 of the same four
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert distributed.share(n, 2) == one[2:]


def test_a_single_process_stage_refuses_under_torchrun(monkeypatch, tmp_path):
    monkeypatch.setenv("WORLD_SIZE", "2")
    r = subprocess.run([sys.executable, "-m", "reachcli.cli", "gen-mpc", *SMOKE, "--out", str(tmp_path / "m.h5")],
                       capture_output=True, text=True, cwd=ROOT, env={**os.environ, "WORLD_SIZE": "2"})
    assert r.returncode == 2
    assert "reach gen-mpc runs in one process; under torchrun" in r.stderr
    assert not (tmp_path / "m.h5").exists()


def _env():
    return {**os.environ, "OMP_NUM_THREADS": "1", "REACH_NO_PROGRESS": "1"}


def _torchrun(*args, k=2):
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={k}",
            "-m", "reachcli.cli", *args]


def _load(path):
    return torch.load(path, weights_only=True)


def _max_diff(a, b):
    return max(float((a["model"][k] - b["model"][k]).abs().max()) for k in a["model"])


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory, smoke_case):
    """A folder of the tests' own with the shared drone2d smoke pipeline's labels and pretrain checkpoint."""
    d = tmp_path_factory.mktemp("ddp")
    drone = smoke_case("drone2d")
    shutil.copy2(drone / "boot.h5", d / "boot.h5")
    shutil.copy2(drone / "pretrain.pt", d / "pre.pt")
    return d


@pytest.mark.slow
def test_two_gloo_ranks_train_the_curriculum_of_one_process(pretrained):
    """K = 2 with one piece each adds the same two half-batch gradients as one process with two micro-batches
    (a + b in either order is the same float): equal bit for bit, refinements (MPC split over ranks) included.
    Against one process of one batch the sums are grouped differently: equal within float rounding."""
    torch.set_num_threads(1)
    d = pretrained
    common = [*SMOKE, "--checkpoint", str(d / "pre.pt"), "--input", str(d / "boot.h5")]
    r = subprocess.run(_torchrun("curriculum", *common, "--out", str(d / "k2.pt")), capture_output=True, text=True,
                       cwd=ROOT, env=_env())
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("wrote ") == 1  # rank 0 says it
    cfg = load_config(PIPELINE, "smoke", ["train.micro_batches=2"])
    stages.curriculum(cfg, d / "boot.h5", d / "pre.pt", d / "k1m2.pt")
    stages.curriculum(load_config(PIPELINE, "smoke", []), d / "boot.h5", d / "pre.pt", d / "k1.pt")
    k2, k1m2, k1 = _load(d / "k2.pt"), _load(d / "k1m2.pt"), _load(d / "k1.pt")
    assert k2["refinements"] == 4 and k2.keys() == k1.keys()  # the format does not depend on K
    assert _max_diff(k2, k1m2) == 0.0 and k2["lambda"] == k1m2["lambda"]
    assert torch.equal(k2["rng"], k1m2["rng"]) and torch.equal(k2["rng"], k1["rng"])  # one stream, whatever K
    assert 0.0 < _max_diff(k2, k1) < 1e-5 and k2["lambda"] == pytest.approx(k1["lambda"], rel=1e-5)
    for i in range(1, 5):  # the refinement labels the two ranks made together are those of one process
        a, b = (d / f"{s}.refine-{i}.h5" for s in ("k2", "k1m2"))
        import h5py

        with h5py.File(a) as fa, h5py.File(b) as fb:
            for key in ("t", "x", "v"):
                assert (fa[key][()] == fb[key][()]).all(), (i, key)


@pytest.mark.slow
def test_a_sigterm_stops_every_rank_at_one_step_and_the_run_resumes(pretrained, tmp_path):
    d = pretrained
    args = [*SMOKE, "--set", "curriculum.steps=200", "--set", "curriculum.refine=false",
            "--checkpoint", str(d / "pre.pt"), "--input", str(d / "boot.h5")]
    out = tmp_path / "long.pt"
    p = subprocess.Popen(_torchrun("curriculum", *args, "--out", str(out)), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_env())
    metrics = tmp_path / "long.metrics.jsonl"
    deadline = time.time() + 120
    while not (metrics.exists() and metrics.stat().st_size > 0) and time.time() < deadline:
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert "interrupted by SIGTERM; kept" in err
    part = _load(str(out) + ".partial")
    assert 0 < part["step"] < 200 and not out.exists()
    r = subprocess.run(_torchrun("curriculum", *args, "--out", str(out)), capture_output=True, text=True, cwd=ROOT,
                       env=_env())
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"resuming the interrupted run {out}.partial at step {part['step']}" in r.stderr
    cfg = load_config(PIPELINE, "smoke", ["curriculum.steps=200", "curriculum.refine=false", "train.micro_batches=2"])
    stages.curriculum(cfg, d / "boot.h5", d / "pre.pt", tmp_path / "one.pt")
    assert _max_diff(_load(out), _load(tmp_path / "one.pt")) == 0.0


def _untimed(d):
    if isinstance(d, dict):
        return {k: _untimed(v) for k, v in d.items() if k not in ("seconds", "rollouts_per_s")}
    if isinstance(d, list):
        return [_untimed(v) for v in d]
    return d


@pytest.mark.slow
def test_verification_on_two_ranks_repeats_one_process(tmp_path):
    """Rounds, re-check, volumes, metrics and the conformal curve split over two Gloo ranks (candidate batches
    and rollout chunks from their own streams) give the numbers of one process, up to timings."""
    script = str(ROOT / "tests" / "ddp_verify.py")
    one, two = tmp_path / "one.json", tmp_path / "two.json"
    r = subprocess.run([sys.executable, script, str(one)], capture_output=True, text=True, cwd=ROOT, env=_env())
    assert r.returncode == 0, r.stderr[-3000:]
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", script,
                        str(two)], capture_output=True, text=True, cwd=ROOT, env=_env())
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = (json.loads(p.read_text()) for p in (one, two))
    assert a["kind"] == "level" and len(a["rounds"]) >= 2 and a["rounds"][0]["violations"] > 0  # a real search
    assert _untimed(a) == _untimed(b)
