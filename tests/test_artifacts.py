"""Artifacts: label-set round trip, schema checks, atomic writes, and shard merging."""

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from reachcli.config import load_config
from reachcli.errors import ReachError
from reachcli.method.labels import LabelSet
from reachcli.run.artifacts import check_system, merge_labels, provenance, read_labels, write_labels
from systems import Drone2D


def make_labels(n=10, names=("z", "vz", "K"), **attrs):
    rng = np.random.default_rng(0)
    base = {"system_name": "drone2d", "state_names": list(names), "horizon": 1.2, "mode": "avoid"}
    return LabelSet(t=rng.random(n, dtype=np.float32), x=rng.random((n, len(names)), dtype=np.float32),
                    v=rng.random(n, dtype=np.float32), attrs={**base, **attrs},
                    traj_x=rng.random((n, 4, len(names)), dtype=np.float32),
                    traj_u=rng.random((n, 3, 1), dtype=np.float32), traj_t0=rng.random(n, dtype=np.float32))


def test_round_trip(tmp_path):
    lab = make_labels(mpc={"samples": 100}, parents=["a.h5"])
    path = write_labels(tmp_path / "l.h5", lab)
    back = read_labels(path, Drone2D())
    for name in ("t", "x", "v", "traj_x", "traj_u", "traj_t0"):
        np.testing.assert_array_equal(getattr(back, name), getattr(lab, name))
    assert back.attrs["state_names"] == ["z", "vz", "K"]
    assert back.attrs["mpc"] == {"samples": 100} and back.attrs["parents"] == ["a.h5"]
    assert back.attrs["num_labels"] == 10 and back.attrs["kind"] == "labels"


def test_provenance_records_the_thread_count(tmp_path):
    # float sums, hence artifacts, repeat bit for bit only at the same torch build and thread count
    cfg = load_config(Path(__file__).parents[1] / "pipelines" / "drone2d.yaml", "smoke", [])
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        lab = make_labels(**provenance(cfg, "bootstrap", ["mpc.h5"]))
        torch.set_num_threads(2)
        again = make_labels(**provenance(cfg, "bootstrap", ["mpc.h5"]))
    finally:
        torch.set_num_threads(before)
    back = read_labels(write_labels(tmp_path / "l.h5", lab), Drone2D())
    assert back.attrs["torch_threads"] == 1 and back.attrs["torch_version"] == torch.__version__
    assert again.attrs["torch_threads"] == 2 and back.attrs["config_digest"] == cfg.digest()


def test_schema_errors(tmp_path):
    with pytest.raises(ReachError, match="no such file"):
        read_labels(tmp_path / "none.h5")
    good = write_labels(tmp_path / "good.h5", make_labels())
    truncated = tmp_path / "trunc.h5"
    truncated.write_bytes(good.read_bytes()[:1500])
    with pytest.raises(ReachError, match="trunc.h5: not a readable HDF5 file"):
        read_labels(truncated)
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["kind"] = "groundtruth"
    with pytest.raises(ReachError, match="not a label set"):
        read_labels(tmp_path / "other.h5")
    with h5py.File(tmp_path / "nov.h5", "w") as f:
        f.attrs["kind"] = "labels"
        f["t"], f["x"] = np.zeros(3), np.zeros((3, 3))
    with pytest.raises(ReachError, match="no dataset 'v'"):
        read_labels(tmp_path / "nov.h5")


def test_system_mismatch_is_named(tmp_path):
    two_d = write_labels(tmp_path / "2d.h5", make_labels(names=("v", "z")))
    with pytest.raises(ReachError, match=r"state names \['v', 'z'\] \(dimension 2\)"):
        read_labels(two_d, Drone2D())
    other = make_labels(system_name="quadrotor")
    with pytest.raises(ReachError, match="made for system 'quadrotor'"):
        check_system("x.h5", other.attrs, Drone2D())
    with pytest.raises(ReachError, match="horizon 1.0 differs"):
        check_system("x.h5", make_labels(horizon=1.0).attrs, Drone2D())


def test_merge_checks_the_shards(tmp_path):
    a = write_labels(tmp_path / "a.h5", make_labels(shard="0/2", num_states=10, seed=0, config_digest="d"))
    b = write_labels(tmp_path / "b.h5", make_labels(shard="1/2", num_states=10, seed=0, config_digest="d"))
    merged = merge_labels([b, a])  # any order: shards are joined by index
    assert len(merged) == 20 and merged.attrs["num_states"] == 20 and merged.attrs["shard"] == ""
    with pytest.raises(ReachError, match=r"missing \[1\]"):
        merge_labels([a])
    c = write_labels(tmp_path / "c.h5", make_labels(shard="1/2", num_states=10, seed=1, config_digest="d"))
    with pytest.raises(ReachError, match="differs .* in 'seed'"):
        merge_labels([a, c])
    d = write_labels(tmp_path / "d.h5", make_labels())
    with pytest.raises(ReachError, match="not a shard"):
        merge_labels([a, d])


def test_label_sets_say_what_horizon_each_mpc_batch_had(tmp_path):
    """At the reference's mpc.dt 0.034 for pubsub, T = 1 is not a whole number of steps: the full horizon is
    ceil(1 / 0.034) = 30 steps, 1.02 s, and the label set says so for every batch."""
    from reachcli.run import stages
    from reachcli.run.artifacts import read_attrs

    cfg = load_config(Path(__file__).resolve().parents[1] / "pipelines" / "pubsub.yaml", "smoke",
                      ["mpc.dt=0.034", "mpc.num_states=60", "mpc.batch_size=10"])
    stages.gen_mpc(cfg, tmp_path / "mpc.h5")
    stages.bootstrap(cfg, tmp_path / "mpc.h5", tmp_path / "boot.h5")
    lab = read_labels(tmp_path / "mpc.h5")
    horizons = read_attrs(tmp_path / "mpc.h5")["batch_horizons"]
    assert len(horizons) == 6 and horizons[0] == pytest.approx(30 * 0.034)
    for b, h in enumerate(horizons):  # each batch's states start h seconds before T
        t0 = lab.traj_t0[b * 10:(b + 1) * 10]
        np.testing.assert_allclose(1.0 - t0, h, atol=1e-6)
        assert h <= 1.1 * 1.0 + 1e-9 and round(h / 0.034, 6).is_integer()
    assert read_attrs(tmp_path / "boot.h5")["batch_horizons"] == horizons
