"""The paper's comparison (Table II): each baseline trained on the case's budget, the table from the artifacts."""

import json
import os

import pytest
import torch
from conftest import PIPELINE

from reachcli.config import load_config
from reachcli.errors import ReachError
from reachcli.run import stages
from reachcli.run.artifacts import read_attrs
from reachcli.run.case import read_case
from reachcli.run.checkpoint import load_checkpoint, network
from reachcli.run.stages import compare


def test_every_baseline_gets_the_proposed_methods_training_steps():
    cfg = load_config(PIPELINE, "cpu")
    n = cfg.pretrain.steps + cfg.curriculum.steps + cfg.finetune.steps
    assert compare.budget(cfg) == n
    vanilla = load_config(PIPELINE, "cpu", compare.overrides("vanilla", cfg))
    assert (vanilla.pretrain.steps, vanilla.curriculum.steps, vanilla.finetune.steps) == (0, n, 0)
    assert not vanilla.curriculum.use_data and vanilla.curriculum.time_curriculum
    distill = load_config(PIPELINE, "cpu", compare.overrides("distillation", cfg))
    assert distill.pretrain.steps == n and distill.mpc.num_states == cfg.compare.distill_states


@pytest.mark.slow
def test_compare_end_to_end_on_the_smoke_profile(tmp_path, smoke_case):
    extra = ["compare.distill_states=200", "compare.rollout_samples=500"]  # sections no stage of the case reads
    cfg = load_config(PIPELINE, "smoke", extra)
    b = smoke_case("drone2d").copy(tmp_path)  # the case's pipeline (the proposed method), to compare against
    mine = stages.read_report(b / "verify.json")
    table = compare.compare(lambda more: load_config(PIPELINE, "smoke", [*extra, *more]), b, log=lambda m: None)
    rows = {r["method"]: r for r in table["rows"]}
    assert list(rows) == list(compare.METHODS)
    # the columns come from the artifacts
    assert rows["proposed"]["learned_volume"] == mine["learned_volume"]
    assert rows["proposed"]["mse"] == mine["ground_truth"]["mse"]
    n = compare.budget(cfg)
    van = load_checkpoint(b / "compare" / "vanilla" / "curriculum.pt")
    assert (van["phase"], van["step"]) == ("curriculum", n)
    dis = load_checkpoint(b / "compare" / "distillation" / "pretrain.pt")
    assert (dis["phase"], dis["step"]) == ("pretrain", n)
    assert read_attrs(b / "compare" / "distillation" / "mpc.h5")["num_states"] == 200
    for name in ("vanilla", "distillation"):
        rep = json.loads((b / "compare" / name / "verify.json").read_text())
        assert rows[name]["recovered_volume"] == rep["recovered_volume"] and rows[name]["mse"] is not None
        assert rows[name]["recovered_of_true"] == rep["ground_truth"]["recovered_of_true"]
    cbf = rows["neural_cbf"]
    assert cbf["recovered_volume"] is None and cbf["mse"] is None and 0 <= cbf["learned_volume"] <= 1
    assert all(r["rollout_samples"] in (0, 500) for r in rows.values())
    assert table["stage"] == "compare" and table["torch_threads"] >= 1 and table["config_digest"] == cfg.digest()
    assert rows["vanilla"]["config_digest"] != rows["proposed"]["config_digest"]  # each row its own config
    md = (b / "compare.md").read_text().splitlines()
    assert len(md) == 2 + 4 and md[0].startswith("| method | learned | recovered | K=12")
    assert json.loads((b / "compare.json").read_text()) == json.loads(json.dumps(table))
    assert (b / "plots" / "compare_fig3.png").stat().st_size > 20_000  # Fig. 3: truth, data and the four methods
    case = tmp_path / "all" / "drone2d" / "smoke"
    case.mkdir(parents=True)
    (case / "compare.json").write_text((b / "compare.json").read_text())
    lines = compare.gather(tmp_path / "all", "smoke").splitlines()
    assert len(lines) == 2 + 4 and "| drone2d | vanilla |" in lines[3] and "0.00 (MSE 7.81)" in lines[3]
    of_true = f"{100 * mine['ground_truth']['recovered_of_true']:.2f}% of the true set"
    assert of_true in lines[2] and of_true in md[2]  # the proposed row, in the paper's unit for pubsub
    # a rerun of one method reuses its barrier and gives its row again (each method has its own random stream)
    cbf_pt = b / "compare" / "neural_cbf" / "cbf.pt"
    stamp = cbf_pt.stat().st_mtime_ns
    assert not (b / "compare" / "neural_cbf" / "cbf.pt.partial").exists()  # the finished run's partial is gone
    again = compare.compare(lambda more: load_config(PIPELINE, "smoke", [*extra, *more]), b, ["neural_cbf"],
                            log=lambda m: None)
    assert again["rows"] == table["rows"] and cbf_pt.stat().st_mtime_ns == stamp  # the other rows kept
    rep = b / "compare" / "vanilla" / "verify.json"
    stamp, said = rep.stat().st_mtime_ns, []
    again = compare.compare(lambda more: load_config(PIPELINE, "smoke", [*extra, *more]), b, ["vanilla"],
                            log=said.append)
    assert rep.stat().st_mtime_ns == stamp and any("verify.json: up to date" in m for m in said)  # not verified again
    assert again["rows"] == table["rows"]
    van_pt = b / "compare" / "vanilla" / "curriculum.pt"
    os.utime(van_pt, ns=(stamp + 10**9, stamp + 10**9))  # the same bytes, touched: still not verified again
    compare.compare(lambda more: load_config(PIPELINE, "smoke", [*extra, *more]), b, ["vanilla"], log=lambda m: None)
    assert rep.stat().st_mtime_ns == stamp
    said = []  # another training rate: the model is trained again, so its report is made again (verify unchanged)
    compare.compare(lambda more: load_config(PIPELINE, "smoke", [*extra, "train.lr=1e-4", *more]), b, ["vanilla"],
                    log=said.append)
    assert rep.stat().st_mtime_ns != stamp and any("an input changed" in m for m in said)
    said = []
    compare.compare(lambda more: load_config(PIPELINE, "smoke", [*extra, "compare.cbf_omega=5", *more]), b,
                    ["neural_cbf"], log=said.append)
    assert torch.load(cbf_pt, weights_only=True)["settings"]["omega"] == 5.0  # other settings: trained again
    assert any("trained with other settings" in m for m in said)


@pytest.mark.slow
def test_the_ablation_runs_for_a_case_without_a_ground_truth(tmp_path):
    """Table III for the quadrotor (no grid in 13-D): the variants train and verify; MSE and FP stay empty."""
    from reachcli.run.stages.ablation import ablation, format_table

    path = PIPELINE.parent / "quadrotor.yaml"
    rows = ablation(lambda more: load_config(path, "smoke", more), tmp_path, ["full", "no finetuning"],
                             log=lambda m: None)
    assert [r["variant"] for r in rows] == ["full", "no finetuning"]
    assert all(r["mse"] is None and r["fp"] is None for r in rows)
    assert not (tmp_path / "groundtruth.h5").exists()
    text = format_table(rows, "fig4", read_case(path).paper.ablation)
    failed = [r["variant"] for r in rows if r["not_verified"]]  # one line each says why (at smoke size, likely)
    assert "paper (quadrotor): full 93.69%" in text and text.count("\n") == 3 + len(failed)
    assert all(f"{v}: not verified: " in text for v in failed)


def test_an_interrupted_barrier_training_resumes_from_its_partial_checkpoint(tmp_path, monkeypatch):
    """SIGTERM during the CBF's training leaves ``cbf.pt.partial``; the same call resumes it and ends with the
    barrier of an uninterrupted run; a partial of other settings is not resumed."""
    import signal

    from reachcli.run import signals
    from reachcli.run.stages.common import build_system

    cfg = load_config(PIPELINE, "smoke")
    system = build_system(cfg)
    safe = system.sample_states(300, torch.Generator().manual_seed(0))
    settings = compare._cbf_settings(cfg)

    def train(d, log=lambda m: None):
        torch.manual_seed(cfg.seed)
        model = compare._barrier(cfg, system, "cpu")
        compare._train_barrier(cfg, system, model, safe, settings, d / "cbf.pt", "cpu", log)
        return model

    whole = train(tmp_path / "whole")
    calls = [0]
    real_take = signals.take

    def take():
        calls[0] += 1
        return int(signal.SIGTERM) if calls[0] == 33 else real_take()

    monkeypatch.setattr(signals, "take", take)
    d = tmp_path / "cut"
    with pytest.raises(signals.Interrupted):
        train(d)
    assert torch.load(d / "cbf.pt.partial", weights_only=True)["step"] == 33
    said = []
    resumed = train(d, said.append)
    assert said == [f"neural_cbf: resuming the interrupted run {d / 'cbf.pt.partial'} at step 33"]
    for a, b in zip(whole.parameters(), resumed.parameters(), strict=True):
        assert torch.equal(a, b)
    assert not (d / "cbf.pt.partial").exists()  # the finished partial became cbf.pt: a checkpoint as V's
    ck = load_checkpoint(d / "cbf.pt")
    assert (ck["network"], ck["phase"], ck["settings"]) == ("barrier", "neural_cbf", settings)
    assert ck["step"] == compare.budget(cfg)
    with pytest.raises(ReachError, match="not a value network"):
        network(ck)
    (d / "cbf.pt").replace(d / "cbf.pt.partial")
    settings["lr"] = 2 * settings["lr"]  # the partial on disk now has other settings
    said.clear()
    train(d, said.append)
    assert len(said) == 1 and "has other settings" in said[0]


class _ExactDoubleIntegrator(torch.nn.Module):
    """The double integrator's exact value plus theta * (T - t) sin(3 x1): exact at theta = 0, and with the
    network's interface (``system``, ``x_mid``, ``value_and_grads``) so a training step can take it. Reach
    (target x1 <= 0): full braking u = -1 gives x1 + x2 s - s^2 / 2, concave in s, so its minimum over the
    remaining tau = T - t is at an end: V = min(x1, x1 + x2 tau - tau^2 / 2)."""

    def __init__(self, theta: float, mode: str = "avoid") -> None:
        super().__init__()
        from toy_systems import DoubleIntegrator

        self.system = DoubleIntegrator(mode)
        self.theta = torch.nn.Parameter(torch.tensor(theta))
        self.register_buffer("x_mid", torch.zeros(2))

    def forward(self, t, x):
        from test_losses import analytic_di

        tau = self.system.horizon - t
        if self.system.mode == "avoid":
            exact = analytic_di(t, x, self.system.horizon)
        else:
            exact = torch.minimum(x[:, 0], x[:, 0] + x[:, 1] * tau - tau**2 / 2)
        return exact + self.theta * tau * torch.sin(3 * x[:, 0])

    def value_and_grads(self, t, x):
        t, x = t.detach().requires_grad_(True), x.detach().requires_grad_(True)
        v = self(t, x)
        dvdt, dvdx = torch.autograd.grad(v.sum(), (t, x), create_graph=True)
        return v, dvdt, dvdx


@pytest.mark.parametrize("mode", ["avoid", "reach"])
def test_the_vanilla_loss_vanishes_on_the_exact_value_and_only_there(mode):
    """Vanilla's training step (the curriculum with its overrides: PDE only, no labels) on the exact value: zero
    loss and zero gradient; off it by a representable term, a positive loss whose gradient points back. Reach
    too: pubsub's vanilla row is the only reach problem the comparison trains."""
    from reachcli.method.train import train_step
    from reachcli.run.checkpoint import TrainState

    base = load_config(PIPELINE, "smoke")
    cfg = load_config(PIPELINE, "smoke", [*compare.overrides("vanilla", base), "train.pde_points=4000"])

    class Seen(torch.optim.SGD):  # a step that leaves theta where it is and keeps the gradient it was given
        def step(self, closure=None):
            self.grad = float(self.param_groups[0]["params"][0].grad)
            return super().step(closure)

    def step(theta):
        model = _ExactDoubleIntegrator(theta, mode)
        opt = Seen(model.parameters(), lr=0.0)
        res = train_step(model, opt, cfg, TrainState(phase="curriculum"), None, 0.0, torch.Generator().manual_seed(0))
        return res, opt.grad

    exact, grad = step(0.0)
    assert exact.pde < 1e-5 and exact.data == 0.0 and abs(grad) < 1e-5
    off, grad = step(0.2)
    assert off.pde > 1e-2 and grad > 0  # gradient descent lowers theta towards the exact 0


def test_distillation_reproduces_labels_it_can_fit(tmp_path):
    """Labels made by a teacher of the student's own architecture (so a perfect fit exists) at uniform states of
    the window: distillation's supervised training reproduces the teacher at fresh states."""
    from reachcli.method.labels import LabelSet
    from reachcli.method.model import build_model
    from reachcli.run.artifacts import provenance, system_attrs, write_labels
    from reachcli.run.stages.common import build_system

    shape = ["model.omega=3", "model.width=32", "model.hidden_layers=2", "train.lr=3e-3", "train.data_points=256"]
    base = load_config(PIPELINE, "smoke", shape)
    cfg = load_config(PIPELINE, "smoke", [*shape, *compare.overrides("distillation", base), "pretrain.steps=800"])
    system = build_system(cfg)
    torch.manual_seed(1234)  # the student starts from the config's seed 0: another network
    teacher = build_model(system, cfg.model, "cpu")

    def draws(n, seed):
        g = torch.Generator().manual_seed(seed)
        return torch.rand(n, generator=g) * float(system.horizon), system.sample_states(n, g)

    t, x = draws(3000, 5)
    with torch.no_grad():
        v = teacher(t, x)
    attrs = {**provenance(cfg, "bootstrap"), **system_attrs(system)}
    write_labels(tmp_path / "teacher.h5", LabelSet(t=t.numpy(), x=x.numpy(), v=v.numpy(), attrs=attrs))
    out = stages.pretrain(cfg, tmp_path / "teacher.h5", tmp_path / "student.pt")
    student = build_model(system, cfg.model, "cpu")
    student.load_state_dict(torch.load(out, weights_only=True)["model"])
    t, x = draws(4000, 7)
    with torch.no_grad():
        want, got = teacher(t, x), student(t, x)
        before = (build_model(system, cfg.model, "cpu")(t, x) - want).abs().mean()
    err = float((got - want).abs().mean())
    assert err < 0.1 * float(want.std()) and err < 0.2 * float(before)


def test_a_row_makes_only_the_pipeline_stages_it_reads(tmp_path):
    """Vanilla and distillation read nothing of the case's pipeline but its truth; the CBF row reads its labels; the
    proposed row its model and verify report: each walk makes what is missing of them and nothing more."""
    def make(more):
        return load_config(PIPELINE, "smoke", ["curriculum.steps=2", "pretrain.steps=0", "finetune.steps=0",
                                                "compare.rollout_samples=50", *more])

    def made():
        return sorted(p.name for p in tmp_path.iterdir() if p.is_file())

    table = compare.compare(make, tmp_path, ["vanilla"], log=lambda m: None)
    assert [r["method"] for r in table["rows"]] == ["vanilla"] and "figure" not in table
    assert made() == ["compare.json", "compare.md", "groundtruth.h5"]
    compare.compare(make, tmp_path, ["neural_cbf"], log=lambda m: None)
    assert made() == ["boot.h5", "compare.json", "compare.md", "groundtruth.h5", "mpc.h5"]
    table = compare.compare(make, tmp_path, ["proposed"], log=lambda m: None)
    assert "finetune.pt" not in made() and {"curriculum.pt", "verify.json"} <= set(made())
    assert table["rows"][0]["model"] == str(tmp_path / "curriculum.pt")  # no finetune steps: the curriculum's row
