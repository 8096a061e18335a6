"""The stage graph and its runner: an edit to one config section remakes the stages that read it and those after
them, and nothing else, for every caller (``reach run`` / ``make``, compare's baselines, ablation's variants)."""

import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time

import h5py
import pytest
import torch
import yaml
from conftest import PIPELINE, ROOT

from reachcli.config import load_config
from reachcli.errors import ReachError
from reachcli.run import graph, runner
from reachcli.run.case import CaseSpec, all_cases, find_config, read_case
from reachcli.run.checkpoint import FORMAT


def test_every_stage_reads_the_system_and_every_config_section_is_read():
    cfg = load_config(PIPELINE, "smoke")
    read = {sec for st in graph.STAGES for sec in st.sections} | {"compare"}  # compare: `reach compare`'s walk
    assert read == set(cfg.to_dict()) - {"device"}  # the device changes where, not what
    assert all({"system", "system_params"} <= set(st.sections) for st in graph.STAGES)


@pytest.mark.parametrize("edit, stale", [
    (["verify.rounds=2"], {"verify", "plot"}),
    (["mpc.samples=8"], {"gen-mpc", "curriculum", "refine", "finetune", "filter"}),  # filter: its MPC
    (["filter.episodes=5"], {"filter"}),
    (["finetune.lr=3e-6"], {"finetune"}),
    (["compare.cbf_lr=1e-4"], set()),
    (["ground_truth.cfl=0.5"], {"ground-truth"}),
    (["train.lr=1e-4"], {"pretrain", "curriculum", "finetune"}),
    (["seed=3"], {"gen-mpc", "pretrain", "curriculum", "refine", "finetune", "verify", "filter"}),
    (["device=cuda"], set()),
])
def test_a_stage_digest_changes_only_with_the_sections_it_reads(edit, stale):
    base, edited = load_config(PIPELINE, "smoke"), load_config(PIPELINE, "smoke", edit)
    assert {s for s in graph.BY_NAME if graph.stage_digest(base, s) != graph.stage_digest(edited, s)} == stale


@pytest.fixture
def fakes(monkeypatch):
    """Every stage replaced by one that writes its digest and its inputs' bytes (so the same config and inputs give
    the same file) and records that it ran."""
    calls = []

    def make(name):
        def run(c):
            ins = {p: hashlib.sha256(path.read_bytes()).hexdigest() for p, path in sorted(c.inputs.items())}
            c.out.parent.mkdir(parents=True, exist_ok=True)
            rec = {"stage": name, "digest": graph.stage_digest(c.config, name), "inputs": ins,
                   "config": c.config.to_dict()}
            if c.out.suffix == ".h5":  # the stored config where the real formats keep it
                with h5py.File(c.out, "w") as f:
                    f.attrs["config"] = json.dumps(rec["config"])
                    f.attrs["fake"] = json.dumps(rec)
            elif c.out.suffix == ".pt":
                torch.save({"kind": "checkpoint", "format": FORMAT, **rec}, c.out)
            else:
                c.out.write_text(json.dumps(rec))
            calls.append(name)
        return run

    for name, st in list(graph.BY_NAME.items()):
        monkeypatch.setitem(graph.BY_NAME, name, dataclasses.replace(st, run=make(name), summary=lambda p: "fake"))
    return calls


def test_the_runner_remakes_what_an_edit_touches_and_nothing_else(tmp_path, fakes):
    cfg = load_config(PIPELINE, "smoke")
    case = read_case(PIPELINE)
    said = []
    run = lambda c, targets=("verify", "plot"): runner.run(c, case, tmp_path, targets, log=said.append)  # noqa: E731
    assert run(cfg) == ["gen-mpc", "bootstrap", "pretrain", "curriculum", "finetune", "ground-truth", "verify",
                        "plot"]  # drone2d: a truth, and the plot draws the labels
    assert run(cfg) == [] and any("up to date" in m for m in said)
    edited = load_config(PIPELINE, "smoke", ["curriculum.steps=41"])
    assert run(edited) == ["curriculum", "finetune", "verify", "plot"]
    assert any("its config sections changed" in m for m in said)
    assert run(cfg) == ["curriculum", "finetune", "verify", "plot"]  # back to the old config: remade again
    assert run(load_config(PIPELINE, "smoke", ["verify.rounds=2"])) == ["verify", "plot"]
    # a remade input with the same bytes (a copy, a new mtime) remakes nothing after it
    boot = tmp_path / "boot.h5"
    data = boot.read_bytes()
    boot.unlink()
    boot.write_bytes(data)
    os.utime(boot, ns=(time.time_ns() + 10**9,) * 2)
    assert run(load_config(PIPELINE, "smoke", ["verify.rounds=2"])) == []
    # a changed input remakes what reads it, and on down
    boot.write_bytes(data + b"x")
    assert run(load_config(PIPELINE, "smoke", ["verify.rounds=2"])) == ["pretrain", "curriculum", "finetune",
                                                                          "verify", "plot"]
    assert any("an input changed" in m for m in said)


def test_artifacts_made_before_stamps_are_kept_only_where_their_config_matches(tmp_path, fakes):
    cfg = load_config(PIPELINE, "smoke")
    case = CaseSpec(truth="none")
    runner.run(cfg, case, tmp_path, ["verify"], log=lambda m: None)
    shutil.rmtree(tmp_path / ".graph")  # as if the old Makefile had made them
    fakes.clear()
    said = []
    runner.run(cfg, case, tmp_path, ["verify"], log=said.append)
    assert fakes == [] and any("kept" in m for m in said)  # each file's stored config has this run's sections
    shutil.rmtree(tmp_path / ".graph")
    assert runner.run(load_config(PIPELINE, "smoke", ["verify.rounds=2"]), case, tmp_path, ["verify"],
                     log=lambda m: None) == ["verify"]


def test_a_walk_copies_a_stage_equal_to_another_folders_and_reads_shared_files(tmp_path, fakes):
    """The ablation's rule: a variant's stage with the full variant's sections and input bytes is that file."""
    case = CaseSpec(truth="none")
    base, full, var = tmp_path / "base", tmp_path / "full", tmp_path / "variant"
    cfg = load_config(PIPELINE, "smoke")
    runner.run(cfg, case, base, ["bootstrap"], log=lambda m: None)
    shared = {"bootstrap": base / "boot.h5"}
    fakes.clear()
    runner.run(cfg, case, full, ["verify"], shared=shared, log=lambda m: None)
    assert fakes == ["pretrain", "curriculum", "finetune", "verify"]  # gen-mpc and bootstrap are the base's
    fakes.clear()
    said = []
    no_ft = load_config(PIPELINE, "smoke", ["finetune.steps=0"])
    runner.run(no_ft, case, var, ["verify"], shared=shared, reuse_from=[full], log=said.append)
    assert fakes == ["verify"] and sum("copied" in m for m in said) == 2  # pretrain and curriculum copied
    assert (var / "curriculum.pt").read_bytes() == (full / "curriculum.pt").read_bytes()
    assert json.loads((var / "verify.json").read_text())["inputs"]["checkpoint"] == \
        hashlib.sha256((full / "curriculum.pt").read_bytes()).hexdigest()  # no finetune: the curriculum verified
    fakes.clear()
    runner.run(load_config(PIPELINE, "smoke", ["pretrain.steps=0"]), case, tmp_path / "v2", ["verify"], shared=shared,
              reuse_from=[full], log=lambda m: None)
    assert fakes == ["curriculum", "finetune", "verify"]  # no pretraining: the curriculum starts from nothing


def test_the_model_a_walk_verifies_and_bad_targets():
    cfg = load_config(PIPELINE, "smoke")
    assert graph.model_stage(cfg) == "finetune"
    assert graph.model_stage(load_config(PIPELINE, "smoke", ["finetune.steps=0"])) == "curriculum"
    g = graph.Graph(cfg, CaseSpec(), ROOT / "nowhere", {}, model="pretrain")
    assert g.order(["verify"]) == ["gen-mpc", "bootstrap", "pretrain", "ground-truth", "verify"]
    with pytest.raises(ReachError, match="no stage 'fit'"):
        g.order(["fit"])
    with pytest.raises(ReachError, match="no stage writes it"):
        graph.stage_of("model.pt")
    assert graph.parse_folder("artifacts/pubsub/cpu-seed2/plots/training.png") == ("pubsub", "cpu", 2,
                                                                                 "plots/training.png")
    with pytest.raises(ReachError, match="expected artifacts/<case>"):
        graph.parse_folder("pubsub/cpu/boot.h5")


def test_every_case_file_declares_a_case_the_graph_can_walk(tmp_path):
    """pipelines/ and examples/ are the list of cases: each reads, its plot names states of its system, and its
    pipeline has a truth exactly where the system has one (a grid up to 4-D or a decomposition)."""
    from reachcli.run.stages.common import build_system

    assert {"drone2d", "quadrotor", "pubsub", "f1tenth", "dubins3d"} <= set(all_cases())
    for name in all_cases():
        path = find_config(name)
        spec, cfg = read_case(path), load_config(path, "smoke")
        system = build_system(cfg)
        for state in [spec.plot.x, spec.plot.y, *spec.plot.fix]:
            assert state is None or state in system.state_names, (name, state)
        order = graph.Graph(cfg, spec, tmp_path, {}).order(graph.pipeline_targets(spec))
        assert ("ground-truth" in order) == (system.state_dim <= 4 or system.decomposition() is not None), name
        assert ("filter" in order) == (name == "f1tenth"), name


def test_a_case_section_is_not_config_and_profiles_cannot_set_it(tmp_path):
    data = yaml.safe_load(PIPELINE.read_text())
    plain = {k: v for k, v in yaml.safe_load(PIPELINE.read_text()).items() if k != "case"}
    (tmp_path / "plain.yaml").write_text(yaml.safe_dump(plain))
    assert load_config(tmp_path / "plain.yaml", "smoke").digest() == load_config(PIPELINE, "smoke").digest()
    data["profiles"]["smoke"]["case"] = {"filter": True}
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ReachError, match="profile 'smoke' sets 'case'"):
        read_case(tmp_path / "bad.yaml")
    (tmp_path / "typo.yaml").write_text(yaml.safe_dump({**plain, "case": {"plot": {"rollout": 3}}}))
    with pytest.raises(ReachError, match=r"typo.yaml: .*case.plot.rollout"):
        read_case(tmp_path / "typo.yaml")
    with pytest.raises(ReachError, match="no pipelines/nocase.yaml or examples/nocase.yaml"):
        find_config("nocase")


def test_make_targets_are_walks_of_the_graph():
    if shutil.which("make") is None:
        pytest.skip("needs make")
    dry = lambda *t: subprocess.run(["make", "-n", "-C", str(ROOT), "-o", ".venv/.installed", *t],  # noqa: E731
                                    capture_output=True, text=True, check=True).stdout
    assert "reach run --config pipelines/drone2d.yaml --profile cpu --device cpu --seed 1" in dry("drone2d", "SEED=1")
    assert "reach run --config examples/dubins3d.yaml --profile smoke" in dry("dubins3d", "PROFILE=smoke")
    assert "reach compare --config pipelines/pubsub.yaml" in dry("pubsub-compare")
    assert "reach run --device cpu artifacts/quadrotor/smoke/boot.h5" in dry("artifacts/quadrotor/smoke/boot.h5")


@pytest.mark.slow
def test_reach_run_remakes_only_verify_and_plot_after_a_verify_edit(tmp_path, smoke_case):
    """The real stages on a copy of the smoke config: a file target makes just what it needs; the whole pipeline
    as ``reach run`` made it (the shared smoke pipeline's folder, copied) is up to date for the copy; an edit to
    its verify section remakes verify.json and the plots, and no label set or checkpoint."""
    cfg = tmp_path / "stamptest.yaml"
    text = PIPELINE.read_text()
    cfg.write_text(text)
    run = [sys.executable, "-m", "reachcli.cli", "run", "--config", str(cfg), "--profile", "smoke"]
    env = {**os.environ, "REACH_NO_PROGRESS": "1", "PYTHONPATH": str(ROOT)}
    (tmp_path / "fresh").mkdir()
    r = subprocess.run([*run, "bootstrap"], check=True, capture_output=True, text=True, env=env, cwd=tmp_path / "fresh")
    made = tmp_path / "fresh" / "artifacts" / "stamptest" / "smoke"
    assert sorted(p.name for p in made.iterdir() if not p.name.startswith(".")) == ["boot.h5", "mpc.h5"], r.stderr
    folder = smoke_case("drone2d").copy(tmp_path / "artifacts" / "stamptest" / "smoke")  # what `reach run` makes
    files = ["mpc.h5", "boot.h5", "pretrain.pt", "curriculum.pt", "finetune.pt", "groundtruth.h5", "verify.json",
             "plots/training.png"]
    first = {f: (folder / f).stat().st_mtime_ns for f in files}
    r = subprocess.run(run, check=True, capture_output=True, text=True, env=env, cwd=tmp_path)
    assert {f: (folder / f).stat().st_mtime_ns for f in files} == first and "stage" in r.stdout  # the summary
    data = yaml.safe_load(text)
    data["profiles"]["smoke"].setdefault("verify", {})["rounds"] = 2
    cfg.write_text(yaml.safe_dump(data))
    subprocess.run(run, check=True, capture_output=True, env=env, cwd=tmp_path)
    now = {f: (folder / f).stat().st_mtime_ns for f in files}
    assert {f for f in files if now[f] != first[f]} == {"verify.json", "plots/training.png"}
