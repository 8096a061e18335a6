"""benchmarks/compare_artifacts.py, the refactor proof's comparer: it must see a one-ulp change and ignore times."""

import importlib.util
import json
from pathlib import Path

import h5py
import numpy as np
import torch

spec = importlib.util.spec_from_file_location(
    "compare_artifacts", Path(__file__).resolve().parents[1] / "benchmarks" / "compare_artifacts.py")
ca = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ca)


def write_run(d: Path, value: float = 1.0, seconds: float = 3.0, w: float = 0.5) -> None:
    d.mkdir(parents=True)
    with h5py.File(d / "labels.h5", "w") as f:
        f["values"] = np.array([0.25, value], dtype=np.float32)
        f.attrs["config"] = json.dumps({"seed": 0, "seconds": seconds})
    torch.save({"model": {"w": torch.tensor([w, 2.0])}, "seconds": seconds, "labels_path": str(d / "labels.h5")},
               d / "model.pt")
    (d / "report.json").write_text(json.dumps({"delta": 0.125, "seconds": seconds, "created": str(seconds),
                                               "model": str(d / "model.pt")}))


def test_the_same_numbers_pass_whatever_the_times_and_folders(tmp_path):
    write_run(tmp_path / "a", seconds=3.0)
    write_run(tmp_path / "b", seconds=99.0)
    assert ca.compare(tmp_path / "a", tmp_path / "b") == []


def test_a_one_ulp_change_anywhere_is_found(tmp_path):
    write_run(tmp_path / "a")
    write_run(tmp_path / "b", value=float(np.nextafter(np.float32(1.0), np.float32(2.0))))
    write_run(tmp_path / "c", w=float(np.nextafter(np.float32(0.5), np.float32(1.0))))
    assert ca.compare(tmp_path / "a", tmp_path / "b") == ["differs: labels.h5 at /values"]
    assert ca.compare(tmp_path / "a", tmp_path / "c") == ["differs: model.pt at /model/w"]
    (tmp_path / "c" / "extra.json").write_text("{}")
    assert "only after: extra.json" in ca.compare(tmp_path / "a", tmp_path / "c")


def test_new_config_keys_are_left_out_only_when_named_and_numbers_still_count(tmp_path, monkeypatch):
    """A change that adds a config key at its default: with --new-config-keys its stored configs and digests match,
    a one-ulp change of a number is still found; without it the config difference is reported; the machinery's
    stamps and a markdown table's time column never count."""
    for name, extra in (("a", {}), ("b", {"mpc": {"k": 4}})):
        d = tmp_path / name
        d.mkdir()
        (d / "r.json").write_text(json.dumps({"config": {"mpc": {"s": 1, **extra.get("mpc", {})}}, "delta": 0.5,
                                              "config_digest": name}))
        (d / ".graph").mkdir()
        (d / ".graph" / "verify.json").write_text(name)
        (d / "t.md").write_text(f"| method | MSE | train s |\n|---|---|---|\n| x | 0.1 | {len(name) * 7} |\n")
        with h5py.File(d / "l.h5", "w") as f:  # a label set's attributes hold its config too
            f["v"] = np.array([0.5, 1.0])
            f.attrs["config"] = json.dumps({"mpc": {"s": 1, **extra.get("mpc", {})}})
            f.attrs["mpc"] = json.dumps({"s": 1, **extra.get("mpc", {})})  # a section as its own attribute
    assert sorted(ca.compare(tmp_path / "a", tmp_path / "b")) == ["differs: l.h5 at ///config/mpc/k",
                                                                  "differs: r.json at /config/mpc/k"]
    monkeypatch.setattr(ca, "NEW_KEYS", [["mpc", "k"]])
    assert ca.compare(tmp_path / "a", tmp_path / "b") == []
    with h5py.File(tmp_path / "b" / "l.h5", "a") as f:
        f["v"][1] = 1.0000001
    assert ca.compare(tmp_path / "a", tmp_path / "b") == ["differs: l.h5 at /v"]
    with h5py.File(tmp_path / "b" / "l.h5", "a") as f:
        f["v"][1] = 1.0
    (tmp_path / "b" / "r.json").write_text(json.dumps({"config": {"mpc": {"s": 1, "k": 4}}, "delta": 0.5000001}))
    assert ca.compare(tmp_path / "a", tmp_path / "b") == ["differs: r.json at /delta"]
