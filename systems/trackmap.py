"""Race-track maps: a ROS map_server map (YAML + PNG/PGM) as a signed distance l(x, y) to the walls, in metres.

Arrays here are indexed ``[j, i]`` with ``j`` counted from the bottom of the map (y up) and ``i`` from the left (x
right), so pixel ``[j, i]`` has its centre at ``origin + ((i + 0.5) res, (j + 0.5) res)``; the file's row 0 is the top.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
import yaml
from PIL import Image, UnidentifiedImageError
from scipy import ndimage

DEFAULT_TRACK = Path(__file__).resolve().parent / "tracks" / "circuit.yaml"  # the project's own circuit


@dataclass(frozen=True)
class RosMap:
    """A map_server map as read: the grey image (bottom-up, see the module docstring) and the YAML's fields."""

    path: Path
    grey: np.ndarray  # uint8 [H, W]
    resolution: float
    origin: tuple[float, float]
    negate: int
    occupied_thresh: float
    free_thresh: float

    @property
    def occupancy(self) -> np.ndarray:
        """ROS's occupancy probability p in [0, 1] per pixel."""
        p = self.grey.astype(np.float64) / 255.0
        return p if self.negate else 1.0 - p

    @property
    def free(self) -> np.ndarray:
        return self.occupancy < self.free_thresh

    @property
    def occupied(self) -> np.ndarray:
        return self.occupancy > self.occupied_thresh


def _first_line(e: Exception) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


def _number(doc: dict, key: str, where: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (lo <= value <= hi):
        raise ValueError(f"{where}: field {key!r} must be a number in [{lo}, {hi}], got {value!r}")
    return float(value)


def load_map(yaml_path: str | Path) -> RosMap:
    """Read a ROS map_server map; any bad input is a one-line ValueError naming the YAML file and the field."""
    path = Path(yaml_path)
    where = f"map {path}"
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise ValueError(f"{where}: cannot read the YAML ({_first_line(e)})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: expected a mapping of map_server fields, got {type(doc).__name__}")
    image = doc.get("image")
    if not isinstance(image, str) or not image:
        raise ValueError(f"{where}: field 'image' must be a file name, got {image!r}")
    resolution = _number(doc, "resolution", where, lo=1e-9)
    origin = doc.get("origin")
    if (not isinstance(origin, (list, tuple)) or len(origin) not in (2, 3)
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in origin)):
        raise ValueError(f"{where}: field 'origin' must be [x, y, yaw] in numbers, got {origin!r}")
    if len(origin) == 3 and origin[2] != 0:
        raise ValueError(f"{where}: field 'origin' has yaw {origin[2]}; only yaw 0 (an axis-aligned map) is supported")
    negate = doc.get("negate")
    if negate not in (0, 1) or isinstance(negate, float):
        raise ValueError(f"{where}: field 'negate' must be 0 or 1, got {negate!r}")
    occupied_thresh = _number(doc, "occupied_thresh", where, 0.0, 1.0)
    free_thresh = _number(doc, "free_thresh", where, 0.0, occupied_thresh)
    if doc.get("mode", "trinary") not in ("trinary", "scale"):
        raise ValueError(f"{where}: field 'mode' must be trinary or scale, got {doc.get('mode')!r}")
    image_path = path.parent / image
    try:
        with Image.open(image_path) as im:
            grey = np.asarray(im.convert("L"), dtype=np.uint8)
    except (OSError, UnidentifiedImageError, ValueError) as e:
        raise ValueError(f"{where}: field 'image': cannot read {image_path} ({type(e).__name__})") from None
    if grey.ndim != 2 or min(grey.shape) < 2:
        raise ValueError(f"{where}: field 'image': {image_path} must be at least 2 x 2 pixels, got {grey.shape}")
    return RosMap(path, np.ascontiguousarray(grey[::-1]), resolution, (float(origin[0]), float(origin[1])),
                  int(negate), occupied_thresh, free_thresh)


def load_centreline(csv_path: str | Path) -> np.ndarray:
    """World (x, y) [K, 2] from a CSV in the F1TENTH racetrack format (``# x_m, y_m, w_tr_right_m, w_tr_left_m``)."""
    try:
        data = np.loadtxt(csv_path, delimiter=",", comments="#", ndmin=2, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise ValueError(f"centreline {csv_path}: cannot read it ({_first_line(e)})") from None
    if data.shape[1] < 2 or len(data) < 2 or not np.isfinite(data[:, :2]).all():
        raise ValueError(f"centreline {csv_path}: expected rows of at least x_m, y_m (finite), got shape {data.shape}")
    return np.ascontiguousarray(data[:, :2])


def ring_centreline(corridor: np.ndarray, xs: np.ndarray, ys: np.ndarray, start: tuple[float, float],
                    spacing: float = 0.2, smooth: float | None = None, source: str = "array") -> np.ndarray:
    """The centreline of a ring-shaped corridor, for maps that ship walls but no centreline CSV: ``[K, 2]``.

    The points equidistant from the two walls: the zero level of d(infield) - d(outside), where the outside is the
    non-corridor component that touches the map's edge and the infield the largest one that does not. The level's
    longest closed line is resampled every ``spacing`` m of arc, smoothed by a circular Gaussian of ``smooth`` m
    (default three pixels: the pixel staircase would make pure pursuit's steering chatter, more would cut corners),
    turned counter-clockwise (the lap's direction: the map gives none) and rolled to start nearest ``start``.
    """
    from contourpy import contour_generator

    walls = ~np.pad(corridor, 1)  # the map's edge is a wall, as for l
    labels, count = ndimage.label(walls, structure=np.ones((3, 3), dtype=bool))
    border = labels[0, 0]
    inner = [k for k in range(1, count + 1) if k != border]
    if not inner:
        raise ValueError(f"track {source}: the corridor is not a ring (no infield inside it), so no centreline "
                         "can be derived; give one as <map>_centreline.csv")
    sizes = ndimage.sum(np.ones(labels.shape), labels, inner)
    infield = labels == inner[int(np.argmax(sizes))]
    phi = (ndimage.distance_transform_edt(~infield) - ndimage.distance_transform_edt(labels != border))[1:-1, 1:-1]
    lines = [line for line in contour_generator(xs, ys, phi).lines(0.0) if len(line) >= 4]
    if not lines:
        raise ValueError(f"track {source}: no line lies midway between the walls; give a centreline CSV")
    line = max(lines, key=len)
    if np.linalg.norm(line[0] - line[-1]) > 2 * float(xs[1] - xs[0]):
        raise ValueError(f"track {source}: the line midway between the walls is not closed; give a centreline CSV")
    closed = np.vstack([line[:-1], line[:1]]) if np.allclose(line[0], line[-1]) else np.vstack([line, line[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    k = max(int(round(arc[-1] / spacing)), 8)
    s = np.arange(k) * (arc[-1] / k)
    points = np.stack([np.interp(s, arc, closed[:, 0]), np.interp(s, arc, closed[:, 1])], -1)
    smooth = 3 * float(xs[1] - xs[0]) if smooth is None else smooth
    if smooth > 0:
        points = ndimage.gaussian_filter1d(points, smooth / (arc[-1] / k), axis=0, mode="wrap")
    x, y = points[:, 0], points[:, 1]
    if np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) < 0:  # twice the signed area: < 0 is clockwise
        points = points[::-1]
    first = int(np.argmin(np.linalg.norm(points - np.asarray(start, dtype=np.float64), axis=1)))
    return np.ascontiguousarray(np.roll(points, -first, axis=0))


class Track:
    """The drivable corridor of a map and its signed distance l (metres, > 0 inside the corridor).

    The corridor is the 4-connected component of free pixels that holds ``start``: 4-connectivity, because a wall
    drawn as a 1 px 8-connected line has diagonal gaps an 8-connected flood would leak through. Unknown, occupied,
    free-but-elsewhere (the infield, the outside of the track) and everything beyond the map's edge are not drivable.
    l at a pixel centre is the distance to the nearest non-corridor pixel centre minus half a pixel (inside) or minus
    the distance to the nearest corridor pixel centre plus half a pixel (outside), so its zero level lies on the
    boundary between corridor and non-corridor pixels; the map's edge counts as a wall.
    """

    def __init__(self, free: np.ndarray, resolution: float, origin: tuple[float, float], start: tuple[float, float],
                 centreline: np.ndarray | None = None, image: np.ndarray | None = None, source: str = "array") -> None:
        free = np.asarray(free, dtype=bool)
        if free.ndim != 2 or min(free.shape) < 2:
            raise ValueError(f"track {source}: the free mask must be 2-D and at least 2 x 2, got {free.shape}")
        self.resolution, self.origin, self.source = float(resolution), (float(origin[0]), float(origin[1])), source
        self.shape = height, width = free.shape
        try:
            start = (float(start[0]), float(start[1]))
        except (TypeError, ValueError, IndexError):
            raise ValueError(f"track {source}: start must be (x, y) in metres, got {start!r}") from None
        i, j = (math.floor((s - o) / self.resolution) for s, o in zip(start, self.origin, strict=True))
        if not (0 <= i < width and 0 <= j < height):
            raise ValueError(f"track {source}: start {start} lies outside the map "
                             f"(x in [{self.bounds[0]:g}, {self.bounds[1]:g}], y in [{self.bounds[2]:g}, "
                             f"{self.bounds[3]:g}])")
        if not free[j, i]:
            raise ValueError(f"track {source}: start {start} is not in free space")
        self.start = start  # (x, y): the point that picked the corridor
        labels, _ = ndimage.label(free)  # the default structure: 4-connectivity
        self.corridor = labels == labels[j, i]
        padded = np.pad(self.corridor, 1)  # the map's edge is a wall
        inside = ndimage.distance_transform_edt(padded)[1:-1, 1:-1]
        outside = ndimage.distance_transform_edt(~padded)[1:-1, 1:-1]
        sdf = np.where(self.corridor, inside - 0.5, 0.5 - outside) * self.resolution
        self.grid = torch.from_numpy(sdf.astype(np.float32))
        self.xs = torch.tensor(self.origin[0] + (np.arange(width) + 0.5) * self.resolution, dtype=torch.float64)
        self.ys = torch.tensor(self.origin[1] + (np.arange(height) + 0.5) * self.resolution, dtype=torch.float64)
        self.centreline = None if centreline is None else np.asarray(centreline, dtype=np.float64).reshape(-1, 2)
        self.centreline_source = "given" if centreline is not None else None
        self._image = image if image is not None else np.where(free, 255, 0).astype(np.uint8)
        self._grids: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}

    @classmethod
    def from_map(cls, yaml_path: str | Path = DEFAULT_TRACK, start: tuple[float, float] | None = None,
                 centreline: str | Path | None = None) -> Track:
        """The track of a map_server map. ``centreline`` defaults to ``<yaml stem>_centreline.csv`` beside the YAML
        (None if absent); ``start`` defaults to the centreline's first point."""
        rosmap = load_map(yaml_path)
        path = Path(yaml_path)
        if centreline is None and (beside := path.with_name(f"{path.stem}_centreline.csv")).is_file():
            centreline = beside
        points = None if centreline is None else load_centreline(centreline)
        if start is None:
            if points is None:
                raise ValueError(f"track {path}: give a start (x, y) in the corridor, or a centreline to start on")
            start = tuple(points[0])
        return cls(rosmap.free, rosmap.resolution, rosmap.origin, start, points, rosmap.grey, str(path))

    def derive_centreline(self) -> np.ndarray:
        """Set (and return) the centreline midway between the walls where the map came without one."""
        if self.centreline is None:
            self.centreline = ring_centreline(self.corridor, self.xs.numpy(), self.ys.numpy(), self.start,
                                              source=self.source)
            self.centreline_source = "derived"
        return self.centreline

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """The whole map's (xmin, xmax, ymin, ymax) in world metres."""
        height, width = self.shape
        x0, y0 = self.origin
        return x0, x0 + width * self.resolution, y0, y0 + height * self.resolution

    @cached_property
    def extent(self) -> tuple[float, float, float, float]:
        """The corridor's bounding box (xmin, xmax, ymin, ymax) in world metres, at its pixels' outer edges.

        Computed once: the system's box reads it on every clip to the box (a 4.5 ms scan of the map each time).
        """
        rows, cols = np.nonzero(self.corridor)
        x0, y0, res = *self.origin, self.resolution
        i0, i1, j0, j1 = int(cols.min()), int(cols.max()) + 1, int(rows.min()), int(rows.max()) + 1
        return x0 + i0 * res, x0 + i1 * res, y0 + j0 * res, y0 + j1 * res

    def start_pose(self) -> tuple[float, float, float]:
        """The default start (x, y, heading in rad): the centreline's first point, facing its second."""
        if self.centreline is None:
            raise ValueError(f"track {self.source}: no centreline, so no default start pose")
        (x, y), (x1, y1) = self.centreline[0], self.centreline[1]
        return float(x), float(y), math.atan2(y1 - y, x1 - x)

    def image(self) -> tuple[np.ndarray, tuple[float, float, float, float]]:
        """The map's grey image and its (left, right, bottom, top): draw with ``imshow(img, origin="lower",
        extent=extent, cmap="gray")``."""
        return self._image, self.bounds

    def _grid(self, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        key = (device, dtype)
        if key not in self._grids:
            self._grids[key] = self.grid.to(device=device, dtype=dtype)
        return self._grids[key]

    def distance(self, xy: torch.Tensor) -> torch.Tensor:
        """l at world points ``xy [..., 2]`` (metres) -> ``[...]``: bilinear in the grid, differentiable.

        Off the map l is min(edge-clamped value, signed distance to the map's rectangle): negative, continuous.
        """
        if not xy.is_floating_point():
            xy = xy.float()
        grid = self._grid(xy.device, xy.dtype)
        height, width = grid.shape
        x, y = xy[..., 0], xy[..., 1]
        nan = torch.isnan(x) | torch.isnan(y)  # a diverged rollout: NaN out, not an out-of-range index
        u = ((x - self.origin[0]) / self.resolution - 0.5).clamp(0, width - 1).masked_fill(nan, 0.0)
        v = ((y - self.origin[1]) / self.resolution - 0.5).clamp(0, height - 1).masked_fill(nan, 0.0)
        i0 = u.detach().floor().clamp(max=width - 2).long()
        j0 = v.detach().floor().clamp(max=height - 2).long()
        fu, fv = u - i0, v - j0
        top = grid[j0 + 1, i0] * (1 - fu) + grid[j0 + 1, i0 + 1] * fu
        bottom = grid[j0, i0] * (1 - fu) + grid[j0, i0 + 1] * fu
        value = bottom * (1 - fv) + top * fv
        xmin, xmax, ymin, ymax = self.bounds
        qx = torch.maximum(xmin - x, x - xmax)  # < 0 inside the map
        qy = torch.maximum(ymin - y, y - ymax)
        squared = qx.clamp(min=0) ** 2 + qy.clamp(min=0) ** 2
        beyond = torch.where(squared > 0, squared.clamp(min=1e-30).sqrt(), torch.zeros_like(squared))
        box = -(beyond + torch.maximum(qx, qy).clamp(max=0))  # signed distance to the map's rectangle
        return torch.minimum(value, box).masked_fill(nan, math.nan)

    def __repr__(self) -> str:
        height, width = self.shape
        return (f"Track({self.source}, {width}x{height} px at {self.resolution:g} m, "
                f"max l {float(self.grid.max()):.3f} m)")
