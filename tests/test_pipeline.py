"""The stage table and its stamps: an edit to one config section reruns only the stages that read it."""

import os
import shutil
import subprocess
import time

import pytest
import yaml
from conftest import PIPELINE, ROOT

from reachcli.config import load_config
from reachcli.pipeline import BY_NAME, STAGES, stage_digest, write_stamps


def test_every_stage_reads_the_system_and_every_config_section_is_read():
    cfg = load_config(PIPELINE, "smoke")
    read = {sec for st in STAGES for sec in st.sections}
    assert read == set(cfg.to_dict()) - {"device"}  # the device changes where, not what
    assert all({"system", "system_params"} <= set(st.sections) for st in STAGES)


@pytest.mark.parametrize("edit, rerun", [
    (["verify.rounds=2"], {"verify", "plot", "compare"}),
    (["mpc.samples=8"], {"gen-mpc", "curriculum", "refine", "finetune", "filter", "compare"}),  # filter: its MPC
    (["filter.episodes=5"], {"filter"}),
    (["finetune.lr=3e-6"], {"finetune", "compare"}),
    (["compare.cbf_lr=1e-4"], {"compare"}),
    (["ground_truth.cfl=0.5"], {"ground-truth"}),
    (["train.lr=1e-4"], {"pretrain", "curriculum", "finetune", "compare"}),
    (["seed=3"], {"gen-mpc", "pretrain", "curriculum", "refine", "finetune", "verify", "filter", "compare"}),
    (["device=cuda"], set()),
])
def test_stamps_change_only_for_the_stages_that_read_the_edited_section(tmp_path, edit, rerun):
    base = load_config(PIPELINE, "smoke")
    assert set(write_stamps(base, tmp_path)) == set(BY_NAME)  # a new folder: every stamp is written
    before = {st.name: (tmp_path / ".config" / st.name).stat().st_mtime_ns for st in STAGES}
    assert write_stamps(base, tmp_path) == []  # the same config rewrites nothing
    edited = load_config(PIPELINE, "smoke", edit)
    assert set(write_stamps(edited, tmp_path)) == rerun
    after = {st.name: (tmp_path / ".config" / st.name).stat().st_mtime_ns for st in STAGES}
    assert {k for k in before if before[k] != after[k]} == rerun
    assert {s for s in BY_NAME if stage_digest(base, s) != stage_digest(edited, s)} == rerun


@pytest.mark.slow
def test_make_reruns_only_verify_and_plot_after_a_verify_edit(tmp_path):
    """The real Makefile on a copy of the smoke config: an edit to its verify section remakes verify.json and
    the plots, and no label set or checkpoint."""
    if shutil.which("make") is None or not (ROOT / ".venv" / "bin" / "reach").exists():
        pytest.skip("needs make and the project's .venv")
    case = f"stamptest{os.getpid()}"
    cfg = tmp_path / "case.yaml"
    text = PIPELINE.read_text()
    cfg.write_text(text)
    folder = ROOT / "artifacts" / case / "smoke"
    make = ["make", "-s", "-C", str(ROOT), f"CONFIG_{case}={cfg}", f"artifacts/{case}/smoke/plots/training.png"]
    env = {**os.environ, "REACH_NO_PROGRESS": "1"}
    try:
        subprocess.run(make, check=True, capture_output=True, env=env)
        files = ["mpc.h5", "boot.h5", "pretrain.pt", "curriculum.pt", "finetune.pt", "verify.json",
                 "plots/training.png"]
        first = {f: (folder / f).stat().st_mtime_ns for f in files}
        time.sleep(1.1)
        subprocess.run(make, check=True, capture_output=True, env=env)  # nothing changed: nothing reruns
        assert {f: (folder / f).stat().st_mtime_ns for f in files} == first
        data = yaml.safe_load(text)
        data["profiles"]["smoke"].setdefault("verify", {})["rounds"] = 2
        cfg.write_text(yaml.safe_dump(data))
        time.sleep(1.1)
        subprocess.run(make, check=True, capture_output=True, env=env)
        now = {f: (folder / f).stat().st_mtime_ns for f in files}
        assert {f for f in files if now[f] != first[f]} == {"verify.json", "plots/training.png"}
    finally:
        shutil.rmtree(ROOT / "artifacts" / case, ignore_errors=True)
