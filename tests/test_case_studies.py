"""The quadrotor and pubsub pipelines end to end on their smoke profiles (in process), and the refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import ROOT
from test_cli import one_line_error, reach

from reachcli.config import load_config
from reachcli.errors import ReachError
from reachcli.run import plots, stages
from reachcli.run.artifacts import read_labels
from reachcli.run.case import read_case
from reachcli.run.load import load_value_function


def _pipeline(case: str, tmp_path, ground_truth: bool):
    cfg = load_config(ROOT / "pipelines" / f"{case}.yaml", "smoke")
    p = {name: tmp_path / name for name in ("mpc.h5", "boot.h5", "pre.pt", "cur.pt", "fin.pt", "gt.h5", "v.json")}
    stages.gen_mpc(cfg, p["mpc.h5"])
    stages.bootstrap(cfg, p["mpc.h5"], p["boot.h5"])
    stages.pretrain(cfg, p["boot.h5"], p["pre.pt"])
    stages.curriculum(cfg, p["boot.h5"], p["pre.pt"], p["cur.pt"])
    stages.finetune(cfg, p["cur.pt"], p["fin.pt"])
    gt = None
    if ground_truth:
        stages.ground_truth(cfg, p["gt.h5"])
        gt = p["gt.h5"]
    report = stages.verify(cfg, p["fin.pt"], p["v.json"], None, gt, log=lambda m: None)
    assert json.loads(p["v.json"].read_text())["method"] == "scenario"
    return cfg, p, report


@pytest.mark.slow
def test_quadrotor_smoke_pipeline(tmp_path):
    cfg, p, report = _pipeline("quadrotor", tmp_path, ground_truth=False)
    system = stages.build_system(cfg)
    labels = read_labels(p["boot.h5"], system)
    x = torch.as_tensor(labels.x, dtype=torch.float64)
    assert np.allclose(x[:, 3:7].norm(dim=-1).numpy(), 1.0, atol=1e-5)  # renormalised along every trajectory
    assert bool((torch.as_tensor(labels.v) <= system.boundary(x).float() + 1e-5).all())  # avoid: V <= l
    assert set(report["slices"]) == {"fig4", "level-hover"} and "ground_truth" not in report
    vf = load_value_function(p["fin.pt"])
    _, circles = read_case(ROOT / "pipelines" / "quadrotor.yaml").scenery(system, "px", "py")
    assert circles == [(0.0, 0.0, system.collision_radius)]  # the cylinder its case draws
    out = plots.plot_slice(system, vf, tmp_path / "fig4.png", "px", "py", cfg.verify.slices["fig4"],
                           report["delta"], rollouts=4, obstacles=circles)
    assert out.stat().st_size > 10_000


@pytest.mark.slow
def test_pubsub_smoke_pipeline_against_its_exact_ground_truth(tmp_path):
    cfg, p, report = _pipeline("pubsub", tmp_path, ground_truth=True)
    system = stages.build_system(cfg)
    assert system.mode == "reach" and system.state_dim == 40
    truth = load_value_function(p["gt.h5"])
    labels = read_labels(p["mpc.h5"], system)
    keep = labels.t >= 0  # horizons up to 1.1 T reach below t = 0, where the truth stops
    t, x = (torch.as_tensor(a[keep], dtype=torch.float64) for a in (labels.t, labels.x))
    # reach: an MPC label is the cost of one concrete control sequence, so it lies above the optimum
    # (up to Euler's error at dt = 0.034 and the truth's grid error)
    gap = truth.value(t, x) - torch.as_tensor(labels.v[keep], dtype=torch.float64)
    assert float(gap.max()) < 0.05
    gt = report["ground_truth"]
    assert 0.3 < gt["true_volume"] < 0.5  # V < 0 on 39-40% of the box (1e5 states of the pipeline's truth)
    assert gt["fp_rate_denominator"] == "states in the verified set"
    assert set(report["slices"]) == {"symmetric", "others-zero", "others-half"}
    sym = stages.build_system(cfg)
    out = plots.plot_slice(sym, load_value_function(p["fin.pt"]), tmp_path / "sym.png", "x0", "x1",
                           cfg.verify.slices["symmetric"], report["delta"], truth)
    assert out.stat().st_size > 10_000


@pytest.mark.slow
def test_ground_truth_of_the_quadrotor_is_refused(tmp_path):
    out = tmp_path / "gt.h5"
    r = reach("ground-truth", "--config", ROOT / "pipelines" / "quadrotor.yaml", "--profile", "smoke", "--out", out)
    one_line_error(r, "quadrotor has 13 dimensions", "no grid answer")
    assert not out.exists()


def test_decomposition_is_refused_for_a_system_without_one(tmp_path):
    cfg = load_config(ROOT / "pipelines" / "drone2d.yaml", "smoke", ["ground_truth.method=decomposition"])
    with pytest.raises(ReachError, match="drone2d has no decomposition"):
        stages.ground_truth(cfg, tmp_path / "gt.h5")
    assert not (tmp_path / "gt.h5").exists()


@pytest.mark.slow
def test_a_users_own_system_runs_the_whole_chain(tmp_path):
    """examples/dubins3d.py, outside the package: the installed ``reach`` command (not ``python -m``, which would
    put the folder on sys.path) finds it from the project root; the chain runs; the grid solves theta
    periodically; a checkpoint reloads the system where the module is importable, and says why where not."""
    import os
    import subprocess
    import sys

    exe = ROOT / ".venv" / "bin" / "reach"
    if not exe.exists():
        pytest.skip("needs the project's .venv")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"REACH_NO_PROGRESS": "1"}
    yaml = ROOT / "examples" / "dubins3d.yaml"
    r = subprocess.run([str(exe), "gen-mpc", "--config", str(yaml), "--profile", "smoke", "--out", tmp_path / "mpc.h5"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    cfg = load_config(yaml, "smoke")
    assert cfg.system == "examples.dubins3d:Dubins3D"
    p = {name: tmp_path / name for name in ("boot.h5", "pre.pt", "cur.pt", "fin.pt", "gt.h5", "v.json")}
    stages.bootstrap(cfg, tmp_path / "mpc.h5", p["boot.h5"])
    stages.pretrain(cfg, p["boot.h5"], p["pre.pt"])
    stages.curriculum(cfg, p["boot.h5"], p["pre.pt"], p["cur.pt"])
    stages.finetune(cfg, p["cur.pt"], p["fin.pt"])
    stages.ground_truth(cfg, p["gt.h5"])
    report = stages.verify(cfg, p["fin.pt"], p["v.json"], None, p["gt.h5"], log=lambda m: None)
    assert report["ground_truth"]["true_volume"] > 0.5 and set(report["slices"]) == {"heading-0", "heading-pi/2"}
    truth = load_value_function(p["gt.h5"])
    assert truth.attrs["periodic_dims"] == [2] and truth.periodic == [False, False, True]
    vf = load_value_function(p["fin.pt"])
    assert vf.system.name == "dubins3d" and vf.system.params() == {"speed": 1.0, "turn_rate": 1.2, "radius": 0.5,
                                                                   "horizon": 1.0}
    code = f"import reachcli; reachcli.load_value_function({str(p['fin.pt'])!r})"
    elsewhere = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert elsewhere.returncode != 0 and "cannot import module 'examples.dubins3d'" in elsewhere.stderr


@pytest.mark.slow
def test_f1tenth_smoke_pipeline_and_its_safety_filter(tmp_path):
    """The car's chain on its own circuit, the x-y slice over the track, a short filter run and the export."""
    from reachcli.method.certificate import certificate
    from reachcli.run.export import load_program
    from reachcli.run.stages import filter as flt

    cfg, p, report = _pipeline("f1tenth", tmp_path, ground_truth=False)
    system = stages.build_system(cfg)
    labels = read_labels(p["mpc.h5"], system)
    assert float(system.boundary(torch.as_tensor(labels.x)).min()) >= -1.0  # MPC states near the track
    assert set(report["slices"]) == {"v8-east", "v8-north"}
    vf = load_value_function(p["fin.pt"])
    case = read_case(ROOT / "pipelines" / "f1tenth.yaml")
    background, _ = case.scenery(system, "x", "y")  # the track's map, from the case's plot.background
    out = plots.plot_slice(system, vf, tmp_path / "xy.png", "x", "y", cfg.verify.slices["v8-east"], rollouts=2,
                           background=background)
    assert out.stat().st_size > 10_000
    r = flt.run_filter(cfg, p["fin.pt"], tmp_path / "filter.json", episodes=3, filters=("none", "blend", "mpc"),
                       horizon_s=1.0, log=lambda m: None, latency_samples=5, verify_json=p["v.json"],
                       margin=cfg.filter.margin, case=case)
    rep = json.loads((tmp_path / "filter.json").read_text(), parse_constant=lambda c: 1 / 0)
    assert rep["episodes"] == 3 and set(rep["filters"]) == {"none", "blend", "mpc"} == set(r["filters"])
    # the smoke set is (nearly) empty or not verified: the filter starts in the learned set and says why
    cert = certificate(report)
    assert rep["start_set"] == ("verified" if cert.verified and rep["start_set_reason"] is None else "learned")
    assert rep["level_source"] == ("verified" if cert.kind == "level" else "learned")
    keys = {"collision_rate", "mean_distance_m", "intervention_rate", "latency_ms_median", "latency_ms_p99"}
    assert all(keys <= set(f) for f in rep["filters"].values())
    assert (tmp_path / "filter.png").stat().st_size > 10_000
    r = reach("export", p["fin.pt"], "--out", tmp_path / "car.pt2", "--verify", p["v.json"])
    assert r.returncode == 0, r.stderr
    program, meta = load_program(tmp_path / "car.pt2")
    assert meta["certificate"]["verified_set"] == cert.kind and meta["certificate"]["delta"] == cert.delta
    x = system.sample_states(16, torch.Generator().manual_seed(0), verify=True)
    v, g = program(torch.zeros(16), x)
    torch.testing.assert_close(v, vf.value(torch.zeros(16), x), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(g, vf.gradient(torch.zeros(16), x), rtol=1e-4, atol=1e-5)
    assert meta["system"] == "f1tenth"
