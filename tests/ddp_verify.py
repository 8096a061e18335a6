"""Run by tests/test_distributed.py, alone or under torchrun: a scenario verification of a planted-optimism
value function (the drone's grid truth + 0.3) with its volumes and metrics; rank 0 writes them as JSON."""

import json
import sys

import torch

from reachcli.config import GroundTruthConfig, VerifyConfig
from reachcli.method import groundtruth as gt
from reachcli.method import verify as ver
from reachcli.method.valuefn import GridValueFunction
from reachcli.run import distributed
from reachcli.run.stages.common import run_context
from systems import Drone2D


class Shifted(GridValueFunction):
    def value(self, t, x):
        return super().value(t, x) + 0.3


def main(out: str) -> None:
    torch.set_num_threads(1)
    distributed.setup(torch.device("cpu"))
    s = Drone2D()
    gcfg = GroundTruthConfig(grid=[41, 41, 5], domain=[[-8.0, 6.5], [-16.0, 8.0], [0.0, 12.0]], compile=False,
                             dissipation="local", save_every=0.3)
    g = gt.make_grid(s, gcfg, "cpu", torch.float32)
    times, values, _ = gt.solve(s, g, gcfg)
    axes = [a.numpy() for a in g.axes]
    truth, vf = GridValueFunction(s, axes, times, values), Shifted(s, axes, times, values)
    cfg = VerifyConfig(epsilon=0.05, beta=1e-3, dt=0.02, rounds=5, volume_samples=10000, candidate_batch=700,
                       max_candidates=400000, conformal_samples=1000, conformal_levels=30, chunk=300)
    streams, ctx = ver.Streams(7, "cpu"), run_context()
    res = ver.scenario(s, vf, cfg, streams, "cpu", log=lambda m: None, ctx=ctx)
    verified = res.pop("verified")
    res.update(kind=verified.kind, delta=verified.delta,
               volumes=ver.volumes(s, vf, verified, 10000, streams, "cpu", chunk=3000, ctx=ctx),
               compare=ver.compare(s, vf, truth, verified, 10000, streams, "cpu", {"K": 12.0}, chunk=3000, ctx=ctx),
               conformal=ver.conformal(s, vf, cfg, streams, "cpu", log=lambda m: None, ctx=ctx)["curve"])
    if distributed.is_main():
        with open(out, "w") as f:
            json.dump(res, f)


if __name__ == "__main__":
    main(sys.argv[1])
