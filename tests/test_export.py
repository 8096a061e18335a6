"""The exported program: V and grad V of the network, in an interpreter that has torch and nothing of reach."""

import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from reachcli.config import ModelConfig, load_config
from reachcli.errors import ArgumentError, ReachError
from reachcli.method.model import build_model
from reachcli.run.checkpoint import TrainState, save_checkpoint
from reachcli.run.export import export_program, load_program
from reachcli.run.load import load_value_function
from systems import get_system
from systems.base import ControlAffineSystem

GRID = "test_export:GridWall"


class GridWall(ControlAffineSystem):
    """A Dubins car avoiding a disc whose signed distance is a float32 grid, read by bilinear interpolation
    (as a track map is): l indexes a constant tensor, and its gradient is the interpolant's."""

    name = "gridwall"
    state_names = ("px", "py", "th")
    control_names = ("w",)
    angle_dims = (2,)
    mode = "avoid"

    def __init__(self, radius: float = 0.5, cells: int = 41, horizon: float = 1.0) -> None:
        self.radius, self.cells, self.horizon = float(radius), int(cells), float(horizon)
        axis = torch.linspace(-2.0, 2.0, self.cells, dtype=torch.float64)
        gx, gy = torch.meshgrid(axis, axis, indexing="ij")
        self.sdf = (torch.sqrt(gx**2 + gy**2) - self.radius).float()
        super().__init__()

    @property
    def state_bounds(self) -> torch.Tensor:
        return torch.tensor([[-2.0, 2.0], [-2.0, 2.0], [-math.pi, math.pi]], dtype=torch.float64)

    @property
    def control_bounds(self) -> torch.Tensor:
        return torch.tensor([[-1.0, 1.0]], dtype=torch.float64)

    def open_loop_dynamics(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([torch.cos(x[..., 2]), torch.sin(x[..., 2]), torch.zeros_like(x[..., 0])], -1)

    def control_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        zero = torch.zeros_like(x[..., 0])
        return torch.stack([zero, zero, zero + 1], -1).unsqueeze(-1)

    def cell(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The lower grid corner (long) and the fraction within the cell of each position."""
        k = self.cells - 1
        u = ((x[..., :2] + 2.0) / 4.0 * k).clamp(0, k)
        lo = u.floor().clamp(max=k - 1)
        return lo.long(), u - lo

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        (i, j), (fx, fy) = (a.unbind(-1) for a in self.cell(x))
        flat = self.sdf.reshape(-1)

        def at(di: int, dj: int) -> torch.Tensor:
            idx = (i + di) * self.cells + j + dj
            return flat.gather(0, idx.reshape(-1)).reshape(idx.shape)

        return (1 - fx) * (1 - fy) * at(0, 0) + fx * (1 - fy) * at(1, 0) + (1 - fx) * fy * at(0, 1) + fx * fy * at(1, 1)


class Branchy(GridWall):
    """A boundary with a Python branch on the state's values: it cannot become one program."""

    name = "branchy"

    def boundary(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., 0] if bool((x[..., 0] > 0).all()) else -x[..., 0]


def make_checkpoint(path: Path, spec: str, width: int = 32, layers: int = 2) -> Path:
    """An untrained network of ``spec`` saved as a training phase would save it."""
    torch.manual_seed(0)
    system = get_system(spec)
    config = load_config(None, system=spec)
    model = build_model(system, ModelConfig(width=width, hidden_layers=layers), "cpu")
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    return save_checkpoint(path, model, opt, None, TrainState(phase="pretrain"), torch.Generator(), config, system,
                           "digest")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """``exported(spec)``: (checkpoint, program) of a small network of ``spec``, made once per module."""
    root, made = tmp_path_factory.mktemp("export"), {}

    def get(spec: str) -> tuple[Path, Path]:
        if spec not in made:
            stem = root / spec.replace(":", "_")
            ck = make_checkpoint(stem.with_suffix(".pt"), spec)
            made[spec] = ck, export_program(ck, stem.with_suffix(".pt2"))
        return made[spec]

    return get


def inputs(spec: str, batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random t in [0, T] and states in the box (quaternions normalised), float32."""
    system = get_system(spec)
    g = torch.Generator().manual_seed(seed)
    x = system.sample_states(batch, g, dtype=torch.float32)
    return torch.rand(batch, generator=g) * system.horizon, x


def assert_float32_close(got: torch.Tensor, want: torch.Tensor) -> None:
    assert got.shape == want.shape and got.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5 * max(1.0, float(want.abs().max())))


CHILD = textwrap.dedent("""
    import sys
    sys.path.append(sys.argv[1])  # torch's site-packages, without its .pth files (reach's editable finder)
    for name in ("reachcli", "systems"):
        try:
            __import__(name)
        except ImportError:
            continue
        raise SystemExit(f"{name} is importable here")
    import json, torch
    torch.set_num_threads(1)
    for stem in sys.argv[2:]:
        extra = {"reach.json": ""}
        program = torch.export.load(stem + ".pt2", extra_files=extra).module()
        assert json.loads(extra["reach.json"])["kind"] == "reach-program"
        cases = torch.load(stem + ".in.pt")
        torch.save({b: program(t, x) for b, (t, x) in cases.items()}, stem + ".out.pt")
""")


@pytest.mark.slow
def test_program_matches_the_network_without_reach(exported, tmp_path):
    site = str(Path(torch.__file__).resolve().parents[1])
    stems = []
    for spec in ("drone2d", "quadrotor", GRID):
        ck, program = exported(spec)
        stem = str(program.with_suffix(""))
        torch.save({b: inputs(spec, b, seed=b) for b in (1, 1000)}, stem + ".in.pt")
        stems.append((spec, ck, stem))
    child = tmp_path / "child.py"
    child.write_text(CHILD)
    # -I -S: no script folder, no PYTHON* variables, no site (so no editable install of reach); cwd outside the repo
    done = subprocess.run([sys.executable, "-I", "-S", str(child), site, *(s for _, _, s in stems)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    for spec, ck, stem in stems:
        vf = load_value_function(ck)
        cases, outs = torch.load(stem + ".in.pt"), torch.load(stem + ".out.pt")
        for b, (t, x) in cases.items():
            v, dvdx = outs[b]
            assert v.shape == (b,) and dvdx.shape == (b, x.shape[1]), spec
            assert_float32_close(v, vf.value(t, x))
            assert_float32_close(dvdx, vf.gradient(t, x))


def test_grid_boundary_gradient_is_the_interpolants(exported):
    ck, path = exported(GRID)
    program, _ = load_program(path)
    system = GridWall()
    t, x = inputs(GRID, 300, seed=3)
    v, dvdx = program(torch.full_like(t, system.horizon), x)  # at t = T, V = l exactly
    (i, j), (fx, fy) = (a.unbind(-1) for a in system.cell(x))
    g = system.sdf
    scale = (system.cells - 1) / 4.0
    want_x = ((1 - fy) * (g[i + 1, j] - g[i, j]) + fy * (g[i + 1, j + 1] - g[i, j + 1])) * scale
    want_y = ((1 - fx) * (g[i, j + 1] - g[i, j]) + fx * (g[i + 1, j + 1] - g[i + 1, j])) * scale
    assert_float32_close(v, system.boundary(x))
    assert_float32_close(dvdx, torch.stack([want_x, want_y, torch.zeros_like(want_x)], -1))
    vf = load_value_function(ck)
    v, dvdx = program(t, x)
    assert_float32_close(v, vf.value(t, x))
    assert_float32_close(dvdx, vf.gradient(t, x))


def test_program_records_what_it_holds(exported):
    ck, path = exported("drone2d")
    _, meta = load_program(path)
    extra = {"reach.json": ""}
    torch.export.load(str(path), extra_files=extra)
    assert json.loads(extra["reach.json"]) == meta  # readable with torch alone
    data = torch.load(ck, weights_only=True)
    assert meta["system"] == "drone2d" and meta["system_params"] == data["system_params"]
    assert meta["state_names"] == ["z", "vz", "K"] and meta["mode"] == "avoid" and meta["horizon"] == 1.2
    assert meta["config_digest"] == data["config_digest"] and meta["torch_version"] == torch.__version__
    assert meta["state_bounds"] == [[-0.5, 3.5], [-4.0, 4.0], [0.0, 12.0]]
    assert meta["model_config"]["width"] == 32 and meta["phase"] == "pretrain"


def test_bad_inputs_are_one_line_errors(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    torch.save({"kind": "labels"}, tmp_path / "foreign.pt")
    (tmp_path / "file").write_text("")
    cases = [
        (lambda: export_program(tmp_path / "missing.pt", tmp_path / "a.pt2"), "no such checkpoint"),
        (lambda: export_program(tmp_path / "junk.pt", tmp_path / "a.pt2"), "not a readable checkpoint"),
        (lambda: export_program(tmp_path / "foreign.pt", tmp_path / "a.pt2"), "not a reach checkpoint"),
        (lambda: export_program(tmp_path / "foreign.pt", tmp_path / "file" / "a.pt2"), "cannot write there"),
        (lambda: export_program(tmp_path / "foreign.pt", tmp_path), "is a folder"),
        (lambda: load_program(tmp_path / "junk.pt"), "not a readable exported program"),
        (lambda: load_program(tmp_path / "missing.pt2"), "no such program"),
    ]
    for call, words in cases:
        with pytest.raises(ReachError) as e:
            call()
        assert words in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ArgumentError, match="example_batch"):
        export_program(tmp_path / "foreign.pt", tmp_path / "a.pt2", example_batch=1)
    assert not (tmp_path / "a.pt2").exists()


def test_boundary_with_python_branches_is_refused(tmp_path):
    ck = make_checkpoint(tmp_path / "b.pt", "test_export:Branchy", width=8, layers=1)
    with pytest.raises(ReachError, match="cannot export the value") as e:
        export_program(ck, tmp_path / "b.pt2")
    assert "\n" not in str(e.value) and not (tmp_path / "b.pt2").exists()


def test_program_carries_the_certificate_of_its_verify_report(exported, tmp_path):
    """``--verify``: the program's reach.json holds the report's certificate, readable with torch alone; a failed
    guarantee is carried as failed, with no delta for a filter to use."""
    from reachcli.run.artifacts import write_json

    ck, _ = exported("drone2d")
    report = {"verified_set": "level", "delta": 0.42, "epsilon": 1e-3, "beta": 1e-16, "guarantee_holds": True,
              "method": "scenario", "system": "drone2d", "model": str(ck)}
    for holds in (True, False):
        write_json(tmp_path / "verify.json", {**report, "guarantee_holds": holds, "converged": holds})
        path = export_program(ck, tmp_path / f"p{holds}.pt2", verify_json=tmp_path / "verify.json")
        extra = {"reach.json": ""}
        torch.export.load(str(path), extra_files=extra)
        cert = json.loads(extra["reach.json"])["certificate"]
        assert cert["epsilon"] == 1e-3 and cert["beta"] == 1e-16 and cert["guarantee_holds"] is holds
        assert cert["verify_bounds"] == [[-0.5, 3.5], [-4.0, 4.0], [0.0, 12.0]]
        if holds:
            assert (cert["verified_set"], cert["delta"], cert["reason"]) == ("level", 0.42, None)
        else:
            assert cert["verified_set"] == "failed" and cert["delta"] is None and "converge" in cert["reason"]
    write_json(tmp_path / "other.json", {**report, "system": "quadrotor"})
    with pytest.raises(ReachError, match="a verify report of 'quadrotor'"):
        export_program(ck, tmp_path / "q.pt2", verify_json=tmp_path / "other.json")
    assert load_program(exported("drone2d")[1])[1]["certificate"] is None  # exported without a report


def test_a_reach_avoid_program_clips_v_to_its_bounds_as_the_value_function_does(exported):
    """A reach-avoid network's V lies in [-g, max(l, -g)] where it is read (verify, the filter, the export): the
    program gives the value function's clipped V, not the raw network's, and the clip binds on some states."""
    from reachcli.method.valuefn import network_value_and_gradient

    ck, program = exported("quadrotor_ra")
    prog, meta = load_program(program)
    assert meta["mode"] == "reach_avoid"
    vf = load_value_function(ck)
    t, x = inputs("quadrotor_ra", 2000, seed=3)
    v, dvdx = prog(t, x)
    assert_float32_close(v, vf.value(t, x))
    assert_float32_close(dvdx, vf.gradient(t, x))
    raw, _ = network_value_and_gradient(vf.model, t, x)
    s = vf.system
    low, high = -s.obstacle(x), torch.maximum(s.boundary(x), -s.obstacle(x))
    assert bool(((v >= low - 1e-6) & (v <= high + 1e-6)).all())
    assert int(((raw < low) | (raw > high)).sum()) > 20  # where the untrained network leaves the bounds
