"""Draw the project's own race track: ``circuit.png`` + ``circuit.yaml`` (a ROS map_server map) and its centreline.

Run from the project root as ``python -m systems.tracks.make_circuit`` (or ``python systems/tracks/make_circuit.py``);
it rewrites the three files beside this script, byte for byte the same each time. The lap is a closed periodic spline
through hand-placed control points, counter-clockwise, inside the F1TENTH case's box x in [0, 62.5], y in [0, 50]:
a main straight, a fast sweeper, a back straight, a slow corner, a chicane, a slow hairpin, an infield loop of
medium corners and a second hairpin back onto the straight. The corridor is every pixel whose centre lies within
``HALF_WIDTH`` of the centreline; the walls are the 1-2 px band just outside it, dark on a free background, drawn the
way the f1tenth_gym example map is. The first centreline point (on the main straight, heading +x) is the default
start.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.interpolate import CubicSpline
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

HERE = Path(__file__).resolve().parent
NAME = "circuit"
RESOLUTION = 0.0625  # m per pixel, as the gym map
ORIGIN = (-2.0, -2.0)  # world position of the image's lower-left corner
SIZE = (1064, 864)  # pixels (width, height): x in [-2, 64.5], y in [-2, 52]
HALF_WIDTH = 1.5  # m: the corridor is 3 m wide
WALL = 1.5  # wall band in px: > sqrt(2) px, so even an 8-connected flood (or a diagonal ray) cannot cross it
SPACING = 0.2  # m between the centreline CSV's points
CLEARANCE = 2 * HALF_WIDTH + 1.0  # m: least distance between two parts of the lap that are far apart along it

# Control points (x, y) in metres, counter-clockwise, starting on the main straight heading +x.
CONTROL = np.array([
    (16.0, 4.0), (23.0, 4.0), (30.0, 4.0), (37.0, 4.0), (44.0, 4.0),  # main straight
    (52.5, 5.5), (57.5, 11.0), (58.5, 19.0),  # fast left sweeper
    (58.5, 30.0), (57.5, 39.0),  # back straight
    (54.0, 44.5), (48.0, 46.0),  # slow left corner onto the top straight
    (43.0, 46.0), (38.5, 45.6), (35.5, 43.2), (32.0, 43.0), (29.0, 45.4), (24.0, 46.0),  # chicane
    (14.0, 46.0), (8.0, 45.0),  # top straight
    (4.5, 41.0), (5.0, 36.0), (9.0, 33.5),  # slow left hairpin, into the infield
    (16.0, 32.0), (22.0, 28.5),  # medium right
    (23.5, 22.0), (20.0, 16.5),  # medium right, heading south-west
    (13.0, 13.5), (7.0, 13.0),  # short straight west
    (3.5, 10.0), (4.5, 5.5), (9.0, 4.0),  # slow left hairpin back onto the main straight
], dtype=np.float64)


def centreline(spacing: float) -> np.ndarray:
    """Points [K, 2] about ``spacing`` apart along the closed spline, the first at CONTROL[0], not repeated."""
    closed = np.vstack([CONTROL, CONTROL[:1]])
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]
    spline = CubicSpline(chord, closed, bc_type="periodic")
    fine = np.linspace(0.0, chord[-1], int(chord[-1] / 0.002) + 1)
    pts = spline(fine)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    k = max(int(round(arc[-1] / spacing)), 8)
    s = np.interp(np.arange(k) * (arc[-1] / k), arc, fine)
    return spline(s)


def check(points: np.ndarray) -> tuple[float, float]:
    """Least radius of curvature and least clearance between far-apart parts of the lap; raise if too tight."""
    prev, nxt = np.roll(points, 1, axis=0), np.roll(points, -1, axis=0)
    back, ahead = points - prev, nxt - points
    a, b, c = np.linalg.norm(back, axis=1), np.linalg.norm(ahead, axis=1), np.linalg.norm(nxt - prev, axis=1)
    cross = np.abs(back[:, 0] * ahead[:, 1] - back[:, 1] * ahead[:, 0])
    radius = float(np.min(a * b * c / np.maximum(2 * cross, 1e-12)))  # the circle through three neighbours
    step = float(np.mean(b))
    k = len(points)
    gap = np.abs(np.arange(k)[:, None] - np.arange(k)[None, :])
    along = np.minimum(gap, k - gap) * step
    far = along > np.pi * CLEARANCE  # parts of the lap less than half a circle of this size apart are neighbours
    dist = np.linalg.norm(points[:, None] - points[None, :], axis=-1)
    clearance = float(dist[far].min())
    if radius <= 1.5 * HALF_WIDTH or clearance < CLEARANCE:
        raise SystemExit(f"make_circuit: the lap is too tight (least radius {radius:.2f} m, "
                         f"clearance {clearance:.2f} m)")
    return radius, clearance


def draw(points: np.ndarray) -> np.ndarray:
    """The map image, 8-bit grey, row 0 at the top: 0 on the walls, 255 elsewhere."""
    width, height = SIZE
    xs = ORIGIN[0] + (np.arange(width) + 0.5) * RESOLUTION
    ys = ORIGIN[1] + (np.arange(height) + 0.5) * RESOLUTION
    reach = HALF_WIDTH + (WALL + 1) * RESOLUTION
    cols, rows = ((points - ORIGIN) / RESOLUTION).astype(np.int64).T
    marked = np.ones((height, width), dtype=bool)
    marked[rows, cols] = False
    near = distance_transform_edt(marked) <= (reach / RESOLUTION + 1)  # a superset of the pixels within reach
    d = np.full((height, width), np.inf)
    centres = np.stack([xs[np.nonzero(near)[1]], ys[np.nonzero(near)[0]]], axis=-1)
    d[near] = cKDTree(points).query(centres, distance_upper_bound=reach)[0]
    wall = (d >= HALF_WIDTH) & (d < HALF_WIDTH + WALL * RESOLUTION)
    grey = np.where(wall, 0, 255).astype(np.uint8)
    return grey[::-1]  # row 0 = the top of the map


def main(out_dir: Path = HERE) -> list[Path]:
    """Write the map image, its YAML and the centreline CSV into ``out_dir``; return their paths."""
    points = centreline(SPACING)
    radius, clearance = check(points)
    grey = draw(centreline(0.01))
    out_dir = Path(out_dir)
    png, yaml_path, csv = out_dir / f"{NAME}.png", out_dir / f"{NAME}.yaml", out_dir / f"{NAME}_centreline.csv"
    Image.fromarray(grey, mode="L").save(png, optimize=True)
    yaml_path.write_text(
        f"image: {png.name}\nresolution: {RESOLUTION}\norigin: [{ORIGIN[0]}, {ORIGIN[1]}, 0.0]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    rows = [f"{x:.4f},{y:.4f},{HALF_WIDTH:.4f},{HALF_WIDTH:.4f}" for x, y in points]
    csv.write_text("# x_m, y_m, w_tr_right_m, w_tr_left_m\n" + "\n".join(rows) + "\n")
    lap = float(np.sum(np.linalg.norm(np.diff(np.vstack([points, points[:1]]), axis=0), axis=1)))
    print(f"{NAME}: {SIZE[0]}x{SIZE[1]} px, lap {lap:.1f} m, {len(points)} centreline points, "
          f"least radius {radius:.2f} m, clearance {clearance:.2f} m -> {png}, {yaml_path.name}, {csv.name}")
    return [png, yaml_path, csv]


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
