"""Config: profiles, --set overrides, and one-line errors that name the key and the file."""

import pytest
from conftest import PIPELINE

from reachcli.config import Config, load_config, parse_set
from reachcli.errors import ReachError


def test_profiles_override_the_top_level():
    base = load_config(PIPELINE)
    smoke = load_config(PIPELINE, "smoke")
    assert base.mpc.samples == 100 and base.mpc.iterations == 10 and base.mpc.dt == 0.02
    assert smoke.mpc.samples == 16 and smoke.mpc.dt == 0.02  # untouched keys come from the top level
    assert smoke.system == "drone2d" and smoke.system_params["k_max"] == 12.0


def test_set_overrides_and_flags():
    cfg = load_config(PIPELINE, "smoke", ["mpc.samples=7", "mpc.noise_std=[0.5]", "ground_truth.grid=[9, 9, 2]"],
                      seed=5, device="cpu")
    assert cfg.mpc.samples == 7 and cfg.mpc.noise_std == [0.5] and cfg.ground_truth.grid == [9, 9, 2]
    assert cfg.seed == 5
    assert parse_set(["a.b=1", "a.c=x"]) == {"a": {"b": 1, "c": "x"}}


def test_defaults_without_a_file():
    cfg = load_config(None)
    assert isinstance(cfg, Config) and cfg.mpc.samples == 100


def test_digest_tracks_the_resolved_config():
    a, b = load_config(PIPELINE, "smoke"), load_config(PIPELINE, "smoke")
    assert a.digest() == b.digest()
    assert load_config(PIPELINE, "smoke", ["mpc.samples=3"]).digest() != a.digest()


@pytest.mark.parametrize("items, message", [
    (["mpc.sampels=3"], "config key 'mpc.sampels' does not exist"),
    (["mpc.samples=many"], "config key 'mpc.samples' must be an integer"),
    (["mpc.samples=2.5"], "config key 'mpc.samples' must be an integer"),
    (["mpc.dt=fast"], "config key 'mpc.dt' must be a number"),
    (["bootstrap.keep_initial=3"], "config key 'bootstrap.keep_initial' must be true or false"),
    (["mpc=3"], "config key 'mpc' must be a mapping"),
    (["ground_truth.grid=5"], "config key 'ground_truth.grid' must be a list"),
    (["nokey"], "expected key=value"),
])
def test_bad_values_name_the_key(items, message):
    with pytest.raises(ReachError, match=message):
        load_config(PIPELINE, "smoke", items)


def test_unknown_profile_and_bad_files(tmp_path):
    with pytest.raises(ReachError, match="no profile 'huge'.*paper"):
        load_config(PIPELINE, "huge")
    bad = tmp_path / "bad.yaml"
    bad.write_text("mpc: [1, 2\n")
    with pytest.raises(ReachError, match="bad.yaml: not valid YAML"):
        load_config(bad)
    with pytest.raises(ReachError, match="cannot read the config"):
        load_config(tmp_path / "missing.yaml")
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("mpc:\n  iterations: ten\n")
    with pytest.raises(ReachError, match=r"wrong.yaml: config key 'mpc.iterations' must be an integer"):
        load_config(wrong)
