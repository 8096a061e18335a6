"""Track maps: a synthetic ring's signed distance against its closed form, map_server fields, the shipped circuit."""

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from PIL import Image
from scipy import ndimage

from systems.trackmap import DEFAULT_TRACK, Track, load_centreline, load_map

GYM = Path("/work/shared/data/f1tenth/example_map.yaml")
RES, ORIGIN, CENTRE, R1, R2, SIZE = 0.05, (-3.2, 1.7), (2.0, 6.0), 1.0, 2.5, (200, 180)  # SIZE = (height, width)


def ring_free(res=RES, origin=ORIGIN, centre=CENTRE, size=SIZE) -> np.ndarray:
    """Free pixels (bottom-up) of the annulus R1 <= r <= R2 at their centres."""
    x = origin[0] + (np.arange(size[1]) + 0.5) * res - centre[0]
    y = origin[1] + (np.arange(size[0]) + 0.5) * res - centre[1]
    r = np.hypot(x[None, :], y[:, None])
    return (r >= R1) & (r <= R2)


def write_map(folder: Path, name: str, free: np.ndarray, res=RES, origin=ORIGIN, negate=0, ext="png", fields=None):
    """A map_server map of ``free`` (bottom-up); ``fields`` override the YAML's, a None one is left out."""
    grey = np.where(free, 254, 0).astype(np.uint8)
    Image.fromarray((255 - grey if negate else grey)[::-1]).save(folder / f"{name}.{ext}")  # row 0 = the top
    doc = {"image": f"{name}.{ext}", "resolution": res, "origin": [origin[0], origin[1], 0.0], "negate": negate,
           "occupied_thresh": 0.65, "free_thresh": 0.196, **(fields or {})}
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump({k: v for k, v in doc.items() if v is not None}))
    return path


def closed_form(xy: torch.Tensor, centre=CENTRE, scale=1.0) -> torch.Tensor:
    r = torch.hypot(xy[..., 0] - centre[0], xy[..., 1] - centre[1])
    return torch.minimum(r - R1 * scale, R2 * scale - r)


def random_points(n: int, seed: int = 0, half: float = 3.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    unit = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1
    return torch.tensor(CENTRE, dtype=torch.float64) + unit * half


@pytest.fixture
def ring(tmp_path) -> Path:
    return write_map(tmp_path, "ring", ring_free())


def test_ring_matches_its_closed_form_and_the_image_orientation(ring):
    track = Track.from_map(ring, start=(CENTRE[0] + 1.7, CENTRE[1]))
    xy = random_points(4000)
    err = track.distance(xy) - closed_form(xy)
    assert err.abs().max() < RES, f"max error {err.abs().max():.4f} m"  # under a pixel
    assert err.mean().abs() < 0.1 * RES  # the zero level on the pixels' boundary: no half-pixel bias
    img, ext = track.image()
    assert img.shape == track.grid.shape and np.array_equal(img > 128, ring_free())  # origin="lower"
    assert ext == pytest.approx((ORIGIN[0], ORIGIN[0] + SIZE[1] * RES, ORIGIN[1], ORIGIN[1] + SIZE[0] * RES))
    xmin, xmax, ymin, ymax = track.extent
    assert (xmin, xmax, ymin, ymax) == pytest.approx((CENTRE[0] - R2, CENTRE[0] + R2, CENTRE[1] - R2, CENTRE[1] + R2),
                                                     abs=RES)
    assert track.centreline is None
    l32 = track.distance(xy.float().reshape(40, 100, 2))
    assert l32.shape == (40, 100) and l32.dtype == torch.float32
    assert torch.allclose(l32.double().reshape(-1), track.distance(xy), atol=1e-5)


def test_negate_pgm_and_a_moved_rescaled_map_agree(tmp_path, ring):
    base = Track.from_map(ring, start=(CENTRE[0], CENTRE[1] + 1.7))
    negated = Track.from_map(write_map(tmp_path, "neg", ring_free(), negate=1, ext="pgm"),
                             start=(CENTRE[0], CENTRE[1] + 1.7))
    xy = random_points(2000, seed=1)
    assert torch.allclose(negated.distance(xy), base.distance(xy), atol=1e-6)
    origin2 = (10.0, -4.0)  # the same pixels at twice the resolution, elsewhere
    shift = torch.tensor(origin2, dtype=torch.float64) - 2 * torch.tensor(ORIGIN, dtype=torch.float64)
    start = 2 * torch.tensor((CENTRE[0] + 1.7, CENTRE[1]), dtype=torch.float64) + shift
    moved = Track.from_map(write_map(tmp_path, "moved", ring_free(), res=2 * RES, origin=origin2), start=start.tolist())
    assert torch.allclose(moved.distance(2 * xy + shift), 2 * base.distance(xy), atol=1e-5)
    centre2 = (origin2[0] + 2 * (CENTRE[0] - ORIGIN[0]), origin2[1] + 2 * (CENTRE[1] - ORIGIN[1]))
    assert (moved.distance(2 * xy + shift) - closed_form(2 * xy + shift, centre2, 2.0)).abs().max() < 2 * RES


def test_gradient_matches_finite_differences_and_points_along_the_normal(ring):
    track = Track.from_map(ring, start=(CENTRE[0] + 1.7, CENTRE[1]))
    xy = random_points(3000, seed=2)
    r = torch.hypot(xy[:, 0] - CENTRE[0], xy[:, 1] - CENTRE[1])
    keep = (r > R1 + 0.15) & (r < R2 - 0.15) & ((r - (R1 + R2) / 2).abs() > 0.2)  # off the walls and the medial axis
    xy = xy[keep][:300].clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(track.distance(xy).sum(), xy)
    h, fd = 1e-6, torch.empty_like(grad)
    with torch.no_grad():
        for k in range(2):
            e = torch.zeros(2, dtype=torch.float64)
            e[k] = h
            fd[:, k] = (track.distance(xy + e) - track.distance(xy - e)) / (2 * h)
    assert torch.allclose(grad, fd, atol=1e-4)
    radial = (xy.detach() - torch.tensor(CENTRE, dtype=torch.float64)) / r[keep][:300, None]
    sign = torch.where(r[keep][:300] < (R1 + R2) / 2, 1.0, -1.0).double()
    cos = (grad * radial).sum(-1) * sign / grad.norm(dim=-1)
    assert cos.min() > 0.9 and cos.mean() > 0.98  # an EDT of a pixelated circle: its normal to a few degrees


def test_off_the_map_is_failure_and_continuous(tmp_path, ring):
    track = Track.from_map(ring, start=(CENTRE[0] + 1.7, CENTRE[1]))
    xmin, xmax, ymin, ymax = track.bounds
    outside = torch.tensor([[xmin - 0.01, 5.0], [xmax + 3.0, 5.0], [0.0, ymin - 100.0], [xmax + 1, ymax + 1]])
    assert (track.distance(outside) < 0).all()
    # A map free everywhere: l is the signed distance to its rectangle, across its edge too.
    full_map = write_map(tmp_path, "full", np.ones((40, 60), bool), res=0.1, origin=(1.0, 2.0))
    full = Track.from_map(full_map, start=(2, 3))
    g = torch.Generator().manual_seed(3)
    xy = torch.tensor([1.0, 2.0]) + (torch.rand(2000, 2, generator=g) * 1.4 - 0.2) * torch.tensor([6.0, 4.0])
    q = torch.maximum(torch.tensor([1.0, 2.0]) - xy, xy - torch.tensor([7.0, 6.0]))
    box = -(q.clamp(min=0).norm(dim=-1) + q.max(-1).values.clamp(max=0))
    off = (q > 0).any(-1)
    assert off.sum() > 100 and (full.distance(xy)[off] - box[off]).abs().max() < 1e-5
    assert (full.distance(xy) - box).abs().max() < 0.5 * 0.1  # bilinear across the medial axis: half a pixel
    edge = torch.tensor([[7.0 - 1e-4, 4.0], [7.0 + 1e-4, 4.0]])
    assert (full.distance(edge).abs() < 2e-4).all()
    # a diverged rollout's NaN state reads NaN (it indexed the map out of range before), its neighbours unchanged
    mixed = torch.tensor([[float("nan"), 4.0], [3.0, float("nan")], [3.0, 4.0]])
    d = full.distance(mixed)
    assert bool(d[:2].isnan().all()) and float(d[2]) == float(full.distance(mixed[2:])[0])


def test_unknown_is_not_drivable_and_the_start_must_be_free(tmp_path):
    free = np.ones((10, 20), bool)
    path = write_map(tmp_path, "split", free, res=0.5, origin=(0.0, 0.0))
    grey = np.full((10, 20), 254, np.uint8)
    grey[:, 10] = 180  # p = 0.29: between free_thresh and occupied_thresh
    Image.fromarray(grey).save(tmp_path / "split.png")
    track = Track.from_map(path, start=(1.0, 1.0))
    assert track.corridor[:, :10].all() and not track.corridor[:, 10:].any()
    assert track.distance(torch.tensor([[8.0, 2.5]])) < 0
    with pytest.raises(ValueError, match=r"start \(5\.2, 1\.0\).*split\.yaml|split\.yaml.*start \(5\.2, 1\.0\)"):
        Track.from_map(path, start=(5.2, 1.0))
    with pytest.raises(ValueError, match="outside the map"):
        Track.from_map(path, start=(-0.1, 1.0))
    with pytest.raises(ValueError, match="give a start"):
        Track.from_map(path)


BAD = [
    ({"image": None}, "image"), ({"image": "nope.png"}, "image"), ({"image": "garbage.png"}, "image"),
    ({"resolution": None}, "resolution"), ({"resolution": "abc"}, "resolution"), ({"resolution": -1}, "resolution"),
    ({"origin": [0.0, 0.0, 0.3]}, "origin"), ({"origin": "here"}, "origin"), ({"negate": 2}, "negate"),
    ({"occupied_thresh": None}, "occupied_thresh"), ({"free_thresh": "low"}, "free_thresh"),
]


@pytest.mark.parametrize(("fields", "name"), BAD)
def test_bad_yaml_is_one_line_naming_the_field(tmp_path, fields, name):
    (tmp_path / "garbage.png").write_bytes(b"not an image")
    path = write_map(tmp_path, "bad", ring_free(), fields=fields)
    with pytest.raises(ValueError) as info:
        load_map(path)
    assert "\n" not in str(info.value) and f"'{name}'" in str(info.value) and "bad.yaml" in str(info.value)


def test_bad_files_are_one_line(tmp_path):
    for text in (None, "- a list\n", "image: [unclosed\n"):
        path = tmp_path / "m.yaml"
        if text is not None:
            path.write_text(text)
        with pytest.raises(ValueError, match="m.yaml") as info:
            load_map(path)
        assert "\n" not in str(info.value)
    (tmp_path / "c.csv").write_text("# x_m, y_m\n1.0,abc\n")
    with pytest.raises(ValueError, match="c.csv"):
        load_centreline(tmp_path / "c.csv")


def test_centreline_is_found_beside_the_yaml_or_given(tmp_path, ring):
    rows = "\n".join(f"{CENTRE[0] + 1.75 * np.cos(a):.4f}, {CENTRE[1] + 1.75 * np.sin(a):.4f}, 0.75, 0.75"
                     for a in np.linspace(0, 2 * np.pi, 50, endpoint=False))
    (tmp_path / "ring_centreline.csv").write_text("# x_m, y_m, w_tr_right_m, w_tr_left_m\n" + rows + "\n")
    track = Track.from_map(ring)
    assert track.centreline.shape == (50, 2)
    x, y, heading = track.start_pose()
    assert (x, y) == pytest.approx((CENTRE[0] + 1.75, CENTRE[1])) and heading == pytest.approx(np.pi / 2, abs=0.1)
    (tmp_path / "other.csv").write_text(rows.splitlines()[0] + "\n" + rows.splitlines()[1] + "\n")
    assert Track.from_map(ring, centreline=tmp_path / "other.csv").centreline.shape == (2, 2)


def assert_ring(track: Track) -> None:
    """One corridor that does not reach the image's border, with an infield and an outside that are not corridor."""
    c = track.corridor
    assert not (c[0].any() or c[-1].any() or c[:, 0].any() or c[:, -1].any())
    labels, n = ndimage.label(~c, structure=np.ones((3, 3)))
    border = set(np.unique(np.r_[labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    assert n == 2 and len(border) == 1  # the outside touches the border, the infield does not


def test_the_shipped_circuit():
    track = Track.from_map(DEFAULT_TRACK)
    assert_ring(track)
    labels8, _ = ndimage.label(load_map(DEFAULT_TRACK).free, structure=np.ones((3, 3)))
    assert np.array_equal(labels8 == labels8[track.corridor][0], track.corridor)  # walls seal 8-connected too
    assert 1.2 <= float(track.grid.max()) <= 2.0
    xmin, xmax, ymin, ymax = track.extent
    assert xmax - xmin <= 70 and ymax - ymin <= 60 and xmin >= 0 and ymin >= 0 and xmax <= 62.5 and ymax <= 50
    assert track.distance(torch.from_numpy(track.centreline)).min() > 1.0
    x, y, heading = track.start_pose()
    assert (x, y) == tuple(track.centreline[0]) == track.start and abs(heading) < 0.1


def test_the_circuit_regenerates_identically(tmp_path):
    from systems.tracks import make_circuit

    for path in make_circuit.main(tmp_path):
        shipped = DEFAULT_TRACK.parent / path.name
        if path.suffix == ".png":  # another numpy or Pillow may round a few wall pixels the other way
            new, old = (np.asarray(Image.open(p).convert("L"), dtype=np.int16) for p in (path, shipped))
            assert new.shape == old.shape and int((new != old).sum()) <= 50, path.name
        elif path.suffix == ".csv":
            np.testing.assert_allclose(load_centreline(path), load_centreline(shipped), atol=2e-4)
        else:
            assert path.read_text() == shipped.read_text(), path.name


def test_the_gym_example_map():
    if not GYM.is_file():
        pytest.skip(f"{GYM} is absent")
    track = Track.from_map(GYM, start=(0.0, 0.0))
    assert_ring(track)
    assert 1.4 <= float(track.grid.max()) <= 1.6  # the reference says about 1.56 m
    xmin, xmax, ymin, ymax = track.extent
    assert 50 < xmax - xmin < 60 and 40 < ymax - ymin < 50
    c = track.derive_centreline()  # the map ships walls only
    lap = np.linalg.norm(np.diff(c, axis=0), axis=1).sum()
    assert track.distance(torch.from_numpy(c)).min() > 1.0 and 150 < lap < 175


def test_a_ring_without_a_centreline_gets_the_midline_counter_clockwise_from_the_start(ring):
    start = (CENTRE[0], CENTRE[1] - 1.7)  # the bottom of the ring
    track = Track.from_map(ring, start=start)
    assert track.centreline is None
    c = track.derive_centreline()
    assert track.centreline is c and track.centreline_source == "derived"
    r = np.hypot(c[:, 0] - CENTRE[0], c[:, 1] - CENTRE[1])
    assert np.abs(r - (R1 + R2) / 2).max() < 2 * RES  # midway between the walls, to the pixel
    assert np.linalg.norm(c[0] - np.array([CENTRE[0], CENTRE[1] - 1.75])) < 0.2  # begins nearest the start
    angle = np.unwrap(np.arctan2(c[:, 1] - CENTRE[1], c[:, 0] - CENTRE[0]))
    assert np.all(np.diff(angle) > 0) and angle[-1] - angle[0] == pytest.approx(2 * np.pi, abs=0.2)  # one CCW lap
    assert np.linalg.norm(np.diff(c, axis=0), axis=1).max() < 0.21  # 0.2 m spacing


def test_the_derived_midline_of_the_circuit_is_its_shipped_centreline():
    track = Track.from_map(DEFAULT_TRACK)
    shipped, track.centreline = track.centreline, None
    derived = track.derive_centreline()
    nearest = np.linalg.norm(derived[:, None, :] - shipped[None, :, :], axis=-1).min(1)
    assert nearest.max() < 0.15  # the CSV's points are 0.2 m apart: within half of that, plus a pixel
    assert np.linalg.norm(derived[0] - shipped[0]) < 0.2


def test_a_corridor_that_is_no_ring_has_no_midline(tmp_path):
    free = np.zeros((60, 60), dtype=bool)
    free[10:50, 10:50] = True  # a plain room: no infield
    track = Track.from_map(write_map(tmp_path, "room", free), start=(ORIGIN[0] + 1.5, ORIGIN[1] + 1.5))
    with pytest.raises(ValueError, match=r"room.yaml.*not a ring.*centreline\.csv"):
        track.derive_centreline()
