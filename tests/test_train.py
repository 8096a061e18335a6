"""Training: the window and refinement schedule, resume after a real kill, segments = one run, NaN guard."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import PIPELINE, ROOT

from reachcli.config import load_config
from reachcli.errors import ReachError
from reachcli.method import train
from reachcli.method.labels import policy
from reachcli.method.model import build_model
from reachcli.run import stages
from reachcli.run.artifacts import stamped, write_labels
from reachcli.run.checkpoint import TrainState, load_checkpoint


def smoke(*sets):
    return load_config(PIPELINE, "smoke", list(sets))


@pytest.fixture(scope="module")
def labels(smoke_case):
    return smoke_case("drone2d") / "boot.h5"  # the shared smoke pipeline's


def weights(path):
    return torch.load(path, weights_only=True)["model"]


def assert_same_weights(a, b):
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def test_window_and_refinement_schedule():
    cfg = smoke("curriculum.steps=100", "curriculum.refine_every=0.24")
    assert train.window_start(cfg, "pretrain", 5, 1.2) == 1.2
    assert train.window_start(cfg, "curriculum", 0, 1.2) == 1.2
    assert train.window_start(cfg, "curriculum", 50, 1.2) == pytest.approx(0.6)
    assert train.window_start(cfg, "curriculum", 100, 1.2) == 0.0
    # after step n the window starts at T (N_c - n) / N_c; a refinement is due when it first drops below
    # T - k H_R (k = 1..4; none at 0): integer steps, so no float drift delays a trigger
    steps = train.refine_steps(cfg, 1.2)
    assert steps == [21, 41, 61, 81]
    for n, k in zip(steps, range(1, 5), strict=True):
        assert train.window_start(cfg, "curriculum", n, 1.2) < 1.2 - k * 0.24 <= train.window_start(
            cfg, "curriculum", n - 1, 1.2)
    assert train.refine_steps(smoke("curriculum.refine=false"), 1.2) == []
    assert train.window_start(smoke("curriculum.time_curriculum=false"), "curriculum", 0, 1.2) == 0.0


def test_pretraining_fits_the_labels(tmp_path, labels):
    cfg = smoke("pretrain.steps=150", "model.width=64", "train.lr=1e-3")
    out = stages.pretrain(cfg, labels, tmp_path / "p.pt")
    data = [json.loads(x)["data"] for x in (tmp_path / "p.metrics.jsonl").read_text().splitlines()]
    assert data[-1] < 0.5 * data[0]
    ck = torch.load(out, weights_only=True)
    assert ck["phase"] == "pretrain" and ck["step"] == 150 and not (tmp_path / "p.pt.partial").exists()


@pytest.mark.slow
def test_resume_after_a_real_kill(tmp_path, labels):
    sets = ["--set", "pretrain.steps=300", "--set", "train.checkpoint_every=25"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "REACH_NO_PROGRESS": "1"}
    cmd = [sys.executable, "-m", "reachcli.cli", "pretrain", "--config", str(PIPELINE), "--profile", "smoke",
           "--input", str(labels), *sets]
    whole = tmp_path / "whole.pt"
    subprocess.run([*cmd, "--out", str(whole)], check=True, env=env, cwd=ROOT, capture_output=True, timeout=300)
    killed = tmp_path / "killed.pt"
    proc = subprocess.Popen([*cmd, "--out", str(killed)], env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    partial = tmp_path / "killed.pt.partial"
    deadline = time.time() + 120
    while time.time() < deadline and not (partial.exists() and torch.load(partial, weights_only=True)["step"] >= 50):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not killed.exists(), "the run finished before it was killed"
    step = torch.load(partial, weights_only=True)["step"]
    assert 50 <= step < 300
    r = subprocess.run([*cmd, "--out", str(killed)], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert_same_weights(whole, killed)
    # the metrics log holds each step once
    steps = [json.loads(x)["step"] for x in (tmp_path / "killed.metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 300


def test_segments_and_refine_jobs_equal_one_run(tmp_path, labels):
    torch.set_num_threads(1)
    cfg = smoke()
    pre = stages.pretrain(cfg, labels, tmp_path / "pre.pt")
    one = stages.curriculum(cfg, None, pre, tmp_path / "one.pt")
    assert torch.load(one, weights_only=True)["refinements"] == 4
    # a cluster pipeline: curriculum to each refinement, a refine job, the next segment on its labels
    big_t = 1.2
    bounds = [big_t - k * cfg.curriculum.refine_every for k in range(1, 5)]
    prev, inp = pre, None
    for i, b in enumerate(bounds):
        seg = stages.curriculum(cfg, inp, prev, tmp_path / f"seg{i}.pt", to_time=b)
        ck = torch.load(seg, weights_only=True)
        assert ck["pending_refine"] and ck["refinements"] == i + 1
        inp = stages.refine(cfg, seg, tmp_path / f"refine{i}.h5")
        prev = seg
    last = stages.curriculum(cfg, inp, prev, tmp_path / "last.pt")
    assert_same_weights(one, last)
    # a segment that needs a refine job's labels says so
    with pytest.raises(ReachError, match="input missing: a refinement is due after"):
        stages.curriculum(cfg, None, tmp_path / "seg0.pt", tmp_path / "x.pt")


def test_nan_stops_the_stage_and_keeps_the_last_good_checkpoint(tmp_path, labels, monkeypatch):
    cfg = smoke("pretrain.steps=30", "train.checkpoint_every=10")
    real = train.losses.data_loss
    calls = {"n": 0}

    def flaky(v, y, kind="l1"):
        calls["n"] += 1
        out = real(v, y, kind)
        return out * math.nan if calls["n"] > 15 else out

    monkeypatch.setattr(train.losses, "data_loss", flaky)
    with pytest.raises(ReachError, match="non-finite at step 16.*last good checkpoint"):
        stages.pretrain(cfg, labels, tmp_path / "p.pt")
    ck = torch.load(tmp_path / "p.pt.partial", weights_only=True)
    assert ck["step"] == 10 and all(torch.isfinite(w).all() for w in ck["model"].values())
    assert not (tmp_path / "p.pt").exists()


def test_finetune_and_checkpoint_as_value_function(tmp_path, labels):
    from reachcli.run.load import load_value_function

    cfg = smoke()
    pre = stages.pretrain(cfg, labels, tmp_path / "pre.pt")
    cur = stages.curriculum(cfg, None, pre, tmp_path / "cur.pt")
    fin = stages.finetune(cfg, cur, tmp_path / "fin.pt")
    ck = torch.load(fin, weights_only=True)
    assert ck["phase"] == "finetune" and ck["step"] == 20 and ck["parents"] == [str(cur)]
    assert ck["torch_threads"] == torch.get_num_threads() and ck["torch_version"] == torch.__version__
    assert ck["optimizer"]["param_groups"][0]["lr"] < cfg.finetune.lr  # the decay ran
    vf = load_value_function(fin)
    x = torch.tensor([[1.5, 0.0, 12.0], [0.2, -3.0, 1.0]])
    assert vf.value(torch.full((2,), 1.2), x).tolist() == pytest.approx([1.5, 0.2], abs=1e-6)
    assert vf.safe_control(torch.zeros(2), x).shape == (2, 1)
    with pytest.raises(ReachError, match="cannot start a curriculum"):
        stages.curriculum(cfg, labels, fin, tmp_path / "bad.pt")


def test_finetune_rollouts_can_start_near_the_boundary(tmp_path, labels):
    from reachcli.run.artifacts import read_labels
    from reachcli.run.load import load_value_function

    pre = stages.pretrain(smoke("pretrain.steps=5"), labels, tmp_path / "pre.pt")
    vf = load_value_function(pre)

    def start_values(*sets):  # |V(0, x)| at the rollout starts of the finetune's label set
        cfg = smoke(*sets)
        labels = stamped(policy.policy_labels(cfg, vf.system, vf, 0, "cpu"), cfg, vf.system, "policy-labels", [])
        path = write_labels(tmp_path / f"l{len(sets)}.h5", labels)
        lab = read_labels(path, vf.system)
        x = torch.as_tensor(lab.x[abs(lab.t) < 0.005])  # starts whose own label was kept (t0 = 0)
        return vf.value(torch.zeros(len(x)), x).detach().abs()

    uniform = start_values()
    edge = start_values("finetune.boundary_fraction=1.0", "finetune.boundary_band=0.3")
    assert len(edge) > 10 and len(uniform) > 10
    assert float(uniform.max()) > 1.0 and float(edge.max()) < 0.3
    x = policy.near_boundary_states(vf.system, vf, 300, 0.4, 0.2, torch.Generator().manual_seed(1), "cpu")
    assert x.shape == (300, 3) and float(vf.value(torch.full((300,), 0.4), x).abs().max()) < 0.2
    with pytest.raises(ReachError, match=r"finetune.boundary_band' \(1e-12\): only 0 of 2000000"):
        policy.near_boundary_states(vf.system, vf, 5, 0.0, 1e-12, torch.Generator().manual_seed(0), "cpu",
                                    chunk=500_000)
    with pytest.raises(ReachError, match=r"'finetune.boundary_fraction' must be >= 0 and <= 1, got 1.5"):
        stages.finetune(smoke("finetune.boundary_fraction=1.5"), pre, tmp_path / "f.pt")


def test_finetune_relabels_from_the_current_policy(tmp_path, labels):
    """Every relabel_every steps new policy labels replace the old: one label set per block, each drawn
    from the network of that step (so the rollouts differ), the checkpoint naming the last one."""
    from reachcli.run.artifacts import read_labels
    from reachcli.run.load import load_value_function

    cfg = smoke("finetune.relabel_every=8")  # 20 steps: label sets at steps 0, 8 and 16
    pre = stages.pretrain(cfg, labels, tmp_path / "pre.pt")
    fin = stages.finetune(cfg, pre, tmp_path / "fin.pt")
    sets = sorted(tmp_path.glob("fin.labels-*.h5"))
    assert [p.name for p in sets] == ["fin.labels-0.h5", "fin.labels-1.h5", "fin.labels-2.h5"]
    system = stages.build_system(cfg)
    lab = [read_labels(p, system) for p in sets]
    assert [int(x.attrs["relabel"]) for x in lab] == [0, 1, 2]
    vf0 = load_value_function(pre)  # the same draws from the starting network: set 0 alone is theirs
    same = [policy.policy_labels(cfg, system, vf0, i, "cpu") for i in (0, 2)]
    assert len(same[0].v) == len(lab[0].v) and np.allclose(same[0].v, lab[0].v, atol=1e-6)
    assert not (len(same[1].v) == len(lab[2].v) and np.allclose(same[1].v, lab[2].v, atol=1e-6))
    assert torch.load(fin, weights_only=True)["labels_path"] == str(sets[-1])
    assert not list(tmp_path.glob("fin.failures-*"))  # no pool by default (the reference)
    with pytest.raises(ReachError, match=r"'finetune.relabel_every' must be >= 1, got 0"):
        stages.finetune(smoke("finetune.relabel_every=0"), pre, tmp_path / "f.pt")


def test_finetune_keeps_a_pool_of_its_false_positives(tmp_path, labels):
    """finetune.failure_fraction: at each relabel the labels unsafe where the network says safe join a
    pool kept over relabels, and that share of every data batch is drawn from it."""
    from reachcli.run.artifacts import read_labels
    from reachcli.run.load import load_value_function

    pre = stages.pretrain(smoke("pretrain.steps=5"), labels, tmp_path / "pre.pt")
    cfg = smoke("finetune.relabel_every=8", "finetune.failure_fraction=0.25", "finetune.num_states=200")
    stages.finetune(cfg, pre, tmp_path / "fin.pt")
    system = stages.build_system(cfg)
    pools = [read_labels(tmp_path / f"fin.failures-{i}.h5", system) for i in range(3)]
    sets = [read_labels(tmp_path / f"fin.labels-{i}.h5", system) for i in range(3)]
    vf0 = load_value_function(pre)  # pool 0: exactly the false positives of set 0 under the starting network
    fp0 = system.false_positive(vf0.value(torch.as_tensor(sets[0].t), torch.as_tensor(sets[0].x)),
                          torch.as_tensor(sets[0].v)).numpy()
    assert fp0.sum() > 0 and len(pools[0]) == fp0.sum() and np.array_equal(pools[0].v, sets[0].v[fp0])
    assert (pools[0].v < 0).all() and int(pools[0].attrs["found"]) == fp0.sum()
    for a, b in zip(pools, pools[1:], strict=False):  # kept: each pool starts with the one before
        assert len(b) == len(a) + int(b.attrs["found"]) and np.array_equal(b.v[:len(a)], a.v)
    # the mix: 25% of a draw from the pool (marked by t = 5 here), at random places
    base = train.Labels(sets[0], "cpu")
    marked = read_labels(tmp_path / "fin.failures-0.h5", system)
    marked.t[:] = 5.0
    mix = train.MixedLabels(base, train.Labels(marked, "cpu"), 0.25)
    t, _, _ = mix.sample(400, 0.0, torch.Generator().manual_seed(0))
    assert int((t == 5.0).sum()) == 100 and not (t[:300] != 5.0).all()
    with pytest.raises(ReachError, match=r"'finetune.failure_fraction' must be >= 0 and < 1, got 1.0"):
        stages.finetune(smoke("finetune.failure_fraction=1.0"), pre, tmp_path / "f.pt")
    assert not list(tmp_path.glob("f.*"))


def test_finetune_pde_points_sets_its_collocation_count(monkeypatch, tmp_path, labels):
    """finetune.pde_points draws that many PDE points per finetune step; the other phases keep
    train.pde_points, and 0 (the default) means train.pde_points in the finetune too."""
    cfg = smoke("finetune.pde_points=100")
    system = stages.build_system(cfg)
    seen, sample = [], train.sample_pde
    monkeypatch.setattr(train, "sample_pde", lambda s, n, *a: (seen.append(n), sample(s, n, *a))[1])
    g = torch.Generator().manual_seed(0)
    for c, phase in ((cfg, "finetune"), (cfg, "curriculum"), (smoke(), "finetune")):
        model = build_model(system, c.model, "cpu")
        train.train_step(model, train.make_optimizer(model, 1e-5), c, TrainState(phase=phase), None, 0.0, g)
    assert seen == [100, cfg.train.pde_points, cfg.train.pde_points] and cfg.train.pde_points != 100
    pre = stages.pretrain(smoke("pretrain.steps=2"), labels, tmp_path / "pre.pt")
    with pytest.raises(ReachError, match=r"'finetune.pde_points' must be >= 0, got -1"):
        stages.finetune(smoke("finetune.pde_points=-1"), pre, tmp_path / "f.pt")
    assert not list(tmp_path.glob("f.*"))


def test_bad_checkpoints_are_named(tmp_path, labels):
    cfg = smoke("pretrain.steps=5")
    good = stages.pretrain(cfg, labels, tmp_path / "p.pt")
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(good.read_bytes()[:500])
    with pytest.raises(ReachError, match="trunc.pt: not a readable checkpoint"):
        load_checkpoint(trunc)
    with pytest.raises(ReachError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "none.pt")
    torch.save({"kind": "something"}, tmp_path / "other.pt")
    with pytest.raises(ReachError, match="not a reach checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    # a network of another omega loads without a shape error: the stages going on from it refuse it
    with pytest.raises(ReachError, match=r"p.pt: its network has model.omega = 30.0, the config's is 10.0"):
        stages.curriculum(smoke("model.omega=10"), labels, good, tmp_path / "c.pt")
    with pytest.raises(ReachError, match=r"model.omega = 30.0.*set model.omega to 30.0"):
        stages.finetune(smoke("model.omega=10"), good, tmp_path / "f.pt")
    assert not (tmp_path / "c.pt").exists() and not (tmp_path / "f.pt").exists()
    # a partial checkpoint from another config is not silently resumed
    (tmp_path / "q.pt.partial").write_bytes(good.read_bytes())
    with pytest.raises(ReachError, match="another config; delete it"):
        stages.pretrain(smoke("pretrain.steps=9"), labels, tmp_path / "q.pt")


def test_resume_ignores_settings_that_do_not_change_training(tmp_path, labels):
    cfg = smoke("pretrain.steps=5")
    good = stages.pretrain(cfg, labels, tmp_path / "p.pt")
    (tmp_path / "q.pt.partial").write_bytes(good.read_bytes())
    # verify and ground-truth settings (or a new key there) leave a training run resumable
    out = stages.pretrain(smoke("pretrain.steps=5", "verify.epsilon=0.01", "ground_truth.save_every=0.2"), labels,
                          tmp_path / "q.pt")
    assert out.exists() and not (tmp_path / "q.pt.partial").exists()
    assert load_checkpoint(out)["step"] == 5


class _Recorder:
    """An optimiser that keeps the gradients a step hands it (and changes nothing)."""

    def __init__(self):
        self.grads = None

    def step(self):
        self.grads = [p.grad.clone() for p in self.params]

    def zero_grad(self, set_to_none=True):
        for p in self.params:
            p.grad = None


def test_auto_micro_batches_give_the_one_batch_step(monkeypatch, labels):
    """micro_batches = auto (the default) cuts a step's points into pieces of at most AUTO_ELEMENTS activations:
    the same losses, lambda and gradients as one batch, within float rounding; an explicit count still wins."""
    from reachcli.method import model as model_mod
    from reachcli.run.artifacts import read_labels

    assert smoke().train.micro_batches == "auto"
    assert model_mod.micro_batches("auto", 65000, 512) == 16 and model_mod.micro_batches("auto", 8000, 128) == 1
    assert model_mod.micro_batches(3, 65000, 512) == 3 and model_mod.micro_batches("auto", 65000, 512, "cuda") == 1
    with pytest.raises(ReachError, match=r"train.micro_batches' must be >= 1, got 0"):
        smoke("train.micro_batches=0")
    monkeypatch.setattr(model_mod, "AUTO_ELEMENTS", 32 * 100)  # smoke: width 32, so 100 points a piece
    cfg_auto, cfg_one = smoke("train.pde_points=1000", "train.data_points=250"), smoke(
        "train.pde_points=1000", "train.data_points=250", "train.micro_batches=1")
    seen = []
    real = model_mod.ValueNetwork.value_and_grads
    monkeypatch.setattr(model_mod.ValueNetwork, "value_and_grads",
                        lambda self, t, x, create_graph=True: (seen.append(len(t)), real(self, t, x, create_graph))[1])
    system = stages.build_system(cfg_one)
    lab = train.Labels(read_labels(labels, system), "cpu")
    out = []
    for cfg in (cfg_one, cfg_auto):
        torch.manual_seed(0)
        model = build_model(system, cfg.model, "cpu")
        opt = _Recorder()
        opt.params = list(model.parameters())
        res = train.train_step(model, opt, cfg, TrainState(phase="curriculum"), lab, 0.6,
                               torch.Generator().manual_seed(3))
        out.append((res, opt.grads))
    assert seen == [1000] + [100] * 10
    (r1, g1), (r2, g2) = out
    for key in ("loss", "pde", "data", "lam"):
        assert getattr(r2, key) == pytest.approx(getattr(r1, key), rel=1e-5), key
    for a, b in zip(g1, g2, strict=True):
        torch.testing.assert_close(b, a, atol=1e-6, rtol=1e-4)
