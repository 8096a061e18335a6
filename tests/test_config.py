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
    assert smoke.system == "drone2d" and smoke.curriculum.refine_every == 0.24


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


def _leaves(cls, prefix=""):
    """(dotted key, type) of every key of a config dataclass."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from _leaves(tp, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", tp


def _wrong_values(tp):
    """Values of the wrong type, an unknown choice, and values just outside each bound."""
    import types
    import typing

    from reachcli.schema import Range

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Annotated:
        base, *marks = args
        out = _wrong_values(base)
        for r in (m for m in marks if isinstance(m, Range)):
            out += [b - 1 if base is int else b - 1e-3 for b in (r.ge,) if b is not None]
            out += [r.gt] if r.gt is not None else []
            out += [b + 1 if base is int else b + 1e-3 for b in (r.le,) if b is not None]
            out += [r.lt] if r.lt is not None else []
        return out
    if origin is typing.Literal:
        return ["no-such-choice", 3]
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _wrong_values(inner[0])[:1] if len(inner) == 1 else [object.__name__]
    if origin is list:
        return [5, "x"] + [[w] for w in _wrong_values(args[0])[:1]]
    if origin is dict:
        return [5, "x"]
    return {bool: [3, "yes"], int: ["x", 2.5, True], float: ["x", True], str: [5, [1]]}.get(tp, [])


def test_every_key_refuses_a_wrong_value_in_one_line():
    """A sweep of every key of the config: each wrong type, unknown choice or value out of range is one line
    naming the key and the file (verify.integrator and train.loss fell back silently before)."""
    import yaml

    checked = 0
    for key, tp in _leaves(Config):
        if key in ("system", "device"):
            continue
        for bad in _wrong_values(tp):
            with pytest.raises(ReachError) as e:
                load_config(PIPELINE, "smoke", [f"{key}={yaml.safe_dump(bad, default_flow_style=True).strip()}"])
            msg = str(e.value)
            assert "\n" not in msg and f"'{key}" in msg and "drone2d.yaml" in msg, (key, bad, msg)
            checked += 1
    assert checked > 150


@pytest.mark.parametrize("item", ["verify.integrator=rk45", "train.loss=l3", "mpc.integrator=midpoint",
                                  "ground_truth.dtype=float16", "verify.method=magic"])
def test_unknown_choices_are_refused(item):
    key = item.split("=")[0]
    with pytest.raises(ReachError, match=f"config key '{key}' must be one of"):
        load_config(PIPELINE, "smoke", [item])
