"""The ``reach`` command end to end on the smoke profile, and one-line errors for bad input."""

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import PIPELINE, ROOT

from reachcli.run.artifacts import read_labels

STAGES = ["gen-mpc", "bootstrap", "pretrain", "curriculum", "refine", "finetune", "verify", "ground-truth"]


def reach(*args, env=None, cwd=None):
    full_env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    full_env.update({"PYTHONPATH": str(Path(__file__).parent), "REACH_NO_PROGRESS": "1", **(env or {})})
    return subprocess.run([sys.executable, "-m", "reachcli.cli", *map(str, args)], capture_output=True, text=True,
                          env=full_env, cwd=cwd or ROOT, timeout=300)


SMOKE = ("--config", PIPELINE, "--profile", "smoke")


@pytest.mark.slow
def test_help_lists_every_stage():
    out = reach("--help")
    assert out.returncode == 0
    for name in [*STAGES, "systems", "merge", "info"]:
        assert name in out.stdout
    systems = reach("systems")
    assert systems.returncode == 0 and "drone2d" in systems.stdout and "1.2" in systems.stdout


@pytest.mark.slow
def test_smoke_pipeline(tmp_path, smoke_case):
    mpc, boot, gt = tmp_path / "mpc.h5", tmp_path / "boot.h5", tmp_path / "gt.h5"
    r = reach("gen-mpc", *SMOKE, "--out", mpc)
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stdout and "states/s" in r.stdout
    r = reach("bootstrap", *SMOKE, "--input", mpc, "--out", boot)
    assert r.returncode == 0, r.stderr
    labels = read_labels(boot)
    assert len(labels) > 200 and labels.attrs["parents"] == [str(mpc)] and labels.attrs["stage"] == "bootstrap"
    r = reach("ground-truth", *SMOKE, "--out", gt)
    assert r.returncode == 0, r.stderr
    info = reach("info", gt)
    assert info.returncode == 0 and "groundtruth" in info.stdout and "[values]" in info.stdout
    # the training stages, verify, plot and summary through the CLI
    pre, cur, fin = tmp_path / "pretrain.pt", tmp_path / "curriculum.pt", tmp_path / "finetune.pt"
    for args in (("pretrain", "--input", boot, "--out", pre),
                 ("curriculum", "--checkpoint", pre, "--input", boot, "--out", cur),
                 ("finetune", "--checkpoint", cur, "--out", fin),
                 ("verify", "--checkpoint", fin, "--ground-truth", gt, "--out", tmp_path / "verify.json")):
        r = reach(args[0], *SMOKE, *args[1:])
        assert r.returncode == 0, (args[0], r.stderr)
    assert "recovered volume" in r.stdout and "MSE vs truth" in r.stdout
    info = reach("info", fin)
    assert info.returncode == 0 and "finetune" in info.stdout and "history" in info.stdout
    r = reach("plot", *SMOKE, "--checkpoint", fin, "--verify", tmp_path / "verify.json", "--ground-truth", gt,
              "--labels", boot, "--out", tmp_path / "plots")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "plots" / "slice_z_vz_K12.png").stat().st_size > 10_000
    r = reach("summary", tmp_path)
    assert r.returncode == 0 and "curriculum" in r.stdout and "total" in r.stdout
    assert "verified set" in r.stdout and "conformal curve" in r.stdout  # the summary shows both
    # same config and seed: the same labels (the shared pipeline's, made in another process: pytest's)
    np.testing.assert_array_equal(read_labels(smoke_case("drone2d") / "mpc.h5").v, read_labels(mpc).v)


def test_report_says_when_the_rounds_did_not_converge():
    """A scenario run whose last round still found violations says so (the JSON's converged: false)."""
    from reachcli.run.report import format_report

    rd = [{"round": 1, "delta": math.inf, "samples": 10, "drawn": 10, "violations": 3},
          {"round": 2, "delta": -0.1, "samples": 10, "drawn": 30, "violations": 1}]
    r = {"method": "scenario", "epsilon": 1e-3, "beta": 1e-16, "delta": -0.12, "guarantee_holds": True,
         "learned_volume": 0.4, "recovered_volume": 0.3, "rounds": rd, "seconds": 1.0}
    assert "converged" not in format_report({**r, "converged": True})
    line = next(ln for ln in format_report({**r, "converged": False}).splitlines() if "converged" in ln)
    assert "no: the last round still had violations" in line


def test_the_report_shows_the_conformal_curve_beside_the_scenario_delta():
    """One rare failure sets the scenario delta; the curve of round 1 says how safe the rest of the set is."""
    from reachcli.run.report import format_report

    curve = [{"set": "whole_box", "delta": None, "in_set": 75683, "violations": 3670, "volume": 1.0, "epsilon": 0.05},
             {"set": "level", "delta": 0.0, "in_set": 67000, "violations": 40, "volume": 0.885, "epsilon": 1.1e-3},
             {"set": "level", "delta": 0.13, "in_set": 65800, "violations": 10, "volume": 0.87, "epsilon": 9.8e-4}]
    r = {"method": "scenario", "epsilon": 1e-3, "beta": 1e-16, "verified_set": "level", "delta": 1.055,
         "guarantee_holds": True, "learned_volume": 0.894, "recovered_volume": 0.63, "seconds": 1.0,
         "rounds": [{"round": 1, "delta": None, "samples": 75683, "drawn": 75683, "violations": 3670}],
         "curve": curve, "curve_source": "round 1: uniform over the box"}
    text = format_report(r)
    assert "V > delta = 1.05500" in text and "whole box: 3670 violations / 75,683 rollouts" in text
    line = next(ln for ln in text.splitlines() if "conformal curve" in ln)
    assert "eps 9.80e-04 at delta 0.13: 87.00% of the box" in line
    assert "the whole box (no rollout failed)" in format_report({**r, "verified_set": "whole_box", "delta": None})
    assert "empty" in format_report({**r, "verified_set": "empty", "delta": None, "curve": curve[:1]})


@pytest.mark.slow
def test_shards_merge_to_the_unsharded_run(tmp_path, smoke_case):
    full = smoke_case("drone2d") / "mpc.h5"  # the unsharded run: the shared pipeline's gen-mpc
    s0, s1 = tmp_path / "s0.h5", tmp_path / "s1.h5"
    assert reach("gen-mpc", *SMOKE, "--shard", "0/2", "--out", s0).returncode == 0
    # a cluster array job: the shard comes from SLURM's variables
    r = reach("gen-mpc", *SMOKE, "--out", s1, env={"SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "2"})
    assert r.returncode == 0, r.stderr
    merged = tmp_path / "merged.h5"
    r = reach("merge", s1, s0, "--out", merged)
    assert r.returncode == 0, r.stderr
    a, b = read_labels(merged), read_labels(full)
    for name in ("t", "x", "v", "traj_x", "traj_u", "traj_t0"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def one_line_error(r, *fragments):
    """Exit 2 and one error line (after the stage's first line, which says what ran), no traceback."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not re.match(r"reach [a-z-]+: ", ln)]
    assert len(lines) == 1 and lines[0].startswith("reach: error: "), r.stderr
    for f in fragments:
        assert f in lines[0], lines[0]


@pytest.fixture(scope="module")
def drone_labels(smoke_case):
    return smoke_case("drone2d") / "mpc.h5"


@pytest.mark.parametrize("args, fragments", [
    (("gen-mpc", "--system", "quadcopter"), ["unknown system 'quadcopter'"]),
    (("gen-mpc", *SMOKE, "--set", "mpc.sampels=3"), ["drone2d.yaml", "'mpc.sampels' does not exist"]),
    (("gen-mpc", *SMOKE, "--set", "mpc.samples=lots"), ["'mpc.samples' must be an integer"]),
    (("gen-mpc", *SMOKE, "--shard", "3/2"), ["--shard 3/2"]),
    (("gen-mpc", *SMOKE, "--shard", "x"), ["--shard 'x'"]),
    (("gen-mpc", *SMOKE, "--profile", "huge"), ["no profile 'huge'"]),
    (("gen-mpc", *SMOKE, "--device", "tpu"), ["--device 'tpu'"]),
    (("verify", *SMOKE, "--method", "magic"), ["--method 'magic'"]),
    (("pretrain", *SMOKE, "--input", "nowhere.h5"), ["nowhere.h5: no such file"]),
])
@pytest.mark.slow
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, args, fragments):
    out = tmp_path / "out.h5"
    one_line_error(reach(*args, "--out", out), *fragments)
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_bad_label_sets(tmp_path, drone_labels):
    out = tmp_path / "boot.h5"
    out.write_text("precious")  # an existing artifact is never clobbered by a failed run
    r = reach("bootstrap", "--system", "toy_systems:DoubleIntegrator", "--input", drone_labels, "--out", out)
    one_line_error(r, "made for system 'drone2d'")
    one_line_error(reach("bootstrap", *SMOKE, "--input", tmp_path / "none.h5", "--out", out), "no such file")
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(drone_labels.read_bytes()[:2000])
    one_line_error(reach("bootstrap", *SMOKE, "--input", trunc, "--out", out), "trunc.h5", "truncated")
    boot = tmp_path / "b.h5"
    assert reach("bootstrap", *SMOKE, "--input", drone_labels, "--out", boot).returncode == 0
    one_line_error(reach("bootstrap", *SMOKE, "--input", boot, "--out", out), "no trajectories")
    assert out.read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.h5", "boot.h5", "trunc.h5"]


@pytest.mark.parametrize("command, section, key, fragment", [
    ("run", {"filter": {"nominal": "systems.drone2d:no_such", "pipeline": True}}, "case.filter.nominal",
     "systems.drone2d has no function 'no_such'"),
    ("run", {"plot": {"background": "systems.nowhere:track_map"}}, "case.plot.background", "does not import"),
    ("run", {"filter": {"pipeline": True}}, "case.filter.nominal", "is missing"),
    ("filter", {"filter": {"start_states": "systems.f1tenth:racing_poses"}}, "case.filter.nominal",
     "no nominal controller"),
])
def test_a_case_naming_a_missing_function_fails_in_one_line_before_any_work(tmp_path, command, section, key,
                                                                              fragment):
    """A case: section naming a function that does not import, or a filter with no nominal controller, is refused
    in one line that names the file and the key, before any stage runs (no artifact folder)."""
    data = yaml.safe_load(PIPELINE.read_text())
    data["case"] = {**data["case"], **section}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    here = {"PYTHONPATH": os.pathsep.join(map(str, (ROOT, Path(__file__).parent)))}  # run in tmp_path, this checkout
    one_line_error(reach(command, "--config", path, "--profile", "smoke", cwd=tmp_path, env=here), str(path),
                   f"'{key}'", fragment)
    assert list(tmp_path.iterdir()) == [path]


def test_the_ablation_command_reaches_its_stage(tmp_path):
    """`reach ablation` runs the ablation module's function (the package's `ablation` name is the function: the
    command once failed with AttributeError); an unknown variant is a one-line error before any training."""
    out = reach("ablation", *SMOKE, "--variant", "no such thing", env={"REACH_ARTIFACTS": str(tmp_path)})
    assert out.returncode == 2, out.stderr[-500:]
    assert "no such thing" in out.stderr and "Traceback" not in out.stderr
