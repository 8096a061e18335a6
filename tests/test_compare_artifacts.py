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
