"""Shared fixtures: fast, single-threaded, no progress bars."""

import os
import sys
from pathlib import Path

import pytest
import torch

os.environ.setdefault("REACH_NO_PROGRESS", "1")
sys.path.insert(0, str(Path(__file__).parent))
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ROOT / "pipelines" / "drone2d.yaml"


@pytest.fixture
def smoke_config():
    from reachcli.config import load_config

    return load_config(PIPELINE, "smoke")
