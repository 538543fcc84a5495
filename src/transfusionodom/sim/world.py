"""The simulated world: a seeded town built around a driven path.

* Ground: a height field on a regular grid (bilinear between nodes) made of a smooth
  low-frequency terrain (gentle slopes; the vehicle follows it), a road along the path with a
  raised kerb and sidewalk, and bumps / mounds off the road. A second grid holds the LiDAR
  reflectance (asphalt, lane markings, concrete, textured grass), a third the material for the
  camera's colours.
* Objects: buildings (yawed boxes with a window pattern), walls, parked cars (boxes), poles
  and tree trunks (vertical cylinders), tree crowns (spheres), in stretches of "urban",
  "suburban" and "open" character along both sides of the road, plus scattered background
  objects away from it. Nothing is placed on any part of the road.

All lengths are metres in the world frame (x, y horizontal, z up, gravity along -z).
Different seeds give different terrain, stretch sequences, sizes and placements.
"""

from __future__ import annotations

from dataclasses import dataclass
import numpy as np
from scipy import ndimage

from .raycast import KIND_BOX, KIND_CYLINDER, KIND_SPHERE

SENSOR_HEIGHT = 1.73  # LiDAR above the road surface (KITTI's Velodyne mount), m

MAT_GRASS, MAT_ROAD, MAT_SIDEWALK, MAT_MARKING = 0, 1, 2, 3
ALBEDO = {MAT_GRASS: 0.35, MAT_ROAD: 0.12, MAT_SIDEWALK: 0.28, MAT_MARKING: 0.7}


@dataclass
class Grid:
    """Height field and surface grids; node (iy, ix) sits at (x0 + ix*cell, y0 + iy*cell)."""

    x0: float
    y0: float
    cell: float
    height: np.ndarray       # (ny, nx) float64, ground z (m)
    albedo: np.ndarray       # (ny, nx) float64, LiDAR reflectance 0..1
    material: np.ndarray     # (ny, nx) uint8, MAT_*
    block: int               # cells per side of a ray-marching block
    block_max: np.ndarray    # (nby, nbx) highest ground z in the 3 x 3 blocks around each block
    block_slope: np.ndarray  # (nby, nbx) bound on |grad h| there (for safe ray marching)

    def height_at(self, x, y) -> np.ndarray:
        """Ground z (m) at world (x, y): the same bilinear interpolation the ray caster uses."""
        return _bilinear(self.height, self.x0, self.y0, self.cell, x, y)

    def albedo_at(self, x, y) -> np.ndarray:
        return _bilinear(self.albedo, self.x0, self.y0, self.cell, x, y)

    def material_at(self, x, y) -> np.ndarray:
        ix = np.clip(np.rint((np.asarray(x) - self.x0) / self.cell).astype(np.int64), 0, self.material.shape[1] - 1)
        iy = np.clip(np.rint((np.asarray(y) - self.y0) / self.cell).astype(np.int64), 0, self.material.shape[0] - 1)
        return self.material[iy, ix]


def _bilinear(g, x0, y0, cell, x, y):
    ny, nx = g.shape
    fx = np.clip((np.asarray(x, np.float64) - x0) / cell, 0.0, nx - 1.000001)
    fy = np.clip((np.asarray(y, np.float64) - y0) / cell, 0.0, ny - 1.000001)
    ix = fx.astype(np.int64)
    iy = fy.astype(np.int64)
    ax = fx - ix
    ay = fy - iy
    return ((g[iy, ix] * (1 - ax) + g[iy, ix + 1] * ax) * (1 - ay)
            + (g[iy + 1, ix] * (1 - ax) + g[iy + 1, ix + 1] * ax) * ay)


@dataclass
class World:
    grid: Grid
    prims: np.ndarray        # (P, 12) float64, see raycast.py for the columns
    colors: np.ndarray       # (P, 3) float64 RGB 0..1 for the camera
    labels: list[str]        # (P,) "building" | "wall" | "car" | "pole" | "trunk" | "crown"
    road_half_width: float

    def summary(self) -> dict:
        kinds, counts = np.unique(np.asarray(self.labels), return_counts=True) if self.labels else ([], [])
        g = self.grid
        return {"objects": {str(k): int(c) for k, c in zip(kinds, counts)},
                "grid_cells": [int(g.height.shape[0]), int(g.height.shape[1])], "cell_m": g.cell,
                "road_half_width_m": round(self.road_half_width, 3)}


# --------------------------------------------------------------------------- terrain


@dataclass
class SmoothTerrain:
    """Low-frequency analytic terrain: a sum of long sinusoids (gentle slopes, a few %)."""

    amp: np.ndarray   # (K,) m
    kx: np.ndarray    # (K,) rad/m
    ky: np.ndarray
    phase: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, k: int = 3) -> "SmoothTerrain":
        lam = rng.uniform(180.0, 450.0, k)
        ang = rng.uniform(0, 2 * np.pi, k)
        amp = rng.uniform(0.4, 2.2, k)
        return cls(amp, 2 * np.pi / lam * np.cos(ang), 2 * np.pi / lam * np.sin(ang), rng.uniform(0, 2 * np.pi, k))

    def height(self, x, y):
        x = np.asarray(x, np.float64)[..., None]
        y = np.asarray(y, np.float64)[..., None]
        return np.sum(self.amp * np.sin(self.kx * x + self.ky * y + self.phase), axis=-1)

    def gradient(self, x, y):
        x = np.asarray(x, np.float64)[..., None]
        y = np.asarray(y, np.float64)[..., None]
        c = self.amp * np.cos(self.kx * x + self.ky * y + self.phase)
        return np.sum(c * self.kx, axis=-1), np.sum(c * self.ky, axis=-1)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _noise(rng, shape, sigma_cells):
    n = ndimage.gaussian_filter(rng.standard_normal(shape), sigma_cells, mode="wrap")
    return n / max(float(n.std()), 1e-12)


def build_grid(rng: np.random.Generator, path_xy: np.ndarray, path_ground_z: np.ndarray | None,
               terrain: SmoothTerrain | None, margin: float, road_half_width: float,
               max_cells: int = 9_000_000) -> tuple[Grid, np.ndarray, np.ndarray]:
    """Ground grids around a path (M, 2) sampled every <= 0.5 m.

    The low-frequency ground is ``terrain`` (town) or, if None, the road height
    ``path_ground_z`` (M,) carried sideways from the nearest path point and blended into a
    blurred version of itself away from the road (KITTI replay). Returns the grid, the distance
    of every node to the road centre line (m) and the arc length of the nearest path point.
    """
    lo = path_xy.min(0) - margin
    hi = path_xy.max(0) + margin
    cell = 0.5
    while np.prod(np.ceil((hi - lo) / cell) + 1) > max_cells:
        cell *= 1.25
    nx, ny = (np.ceil((hi - lo) / cell) + 1).astype(int)
    x0, y0 = float(lo[0]), float(lo[1])
    ix = np.clip(np.rint((path_xy[:, 0] - x0) / cell).astype(int), 0, nx - 1)
    iy = np.clip(np.rint((path_xy[:, 1] - y0) / cell).astype(int), 0, ny - 1)
    owner = np.full((ny, nx), -1, np.int64)
    owner[iy, ix] = np.arange(len(path_xy))
    dist_cells, (ny_idx, nx_idx) = ndimage.distance_transform_edt(owner < 0, return_indices=True)
    dist = dist_cells * cell
    nearest = owner[ny_idx, nx_idx]                     # (ny, nx) index of the nearest path sample
    seg = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path_xy, axis=0), axis=1))]
    arc = seg[nearest]

    X = x0 + cell * np.arange(nx)[None, :]
    Y = y0 + cell * np.arange(ny)[:, None]
    if terrain is not None:
        base = terrain.height(X, Y)
    else:
        carried = path_ground_z[nearest]
        blurred = ndimage.gaussian_filter(carried, 12.0 / cell, mode="nearest")
        w = 1.0 - _smoothstep((dist - road_half_width - 2.0) / 20.0)
        base = w * carried + (1 - w) * blurred
    hw = road_half_width
    kerb = 0.12 * _smoothstep((dist - hw) / 0.8)
    off_road = _smoothstep((dist - hw - 2.5) / 3.0)
    far = _smoothstep((dist - hw - 10.0) / 15.0)
    bumps = (0.12 * _noise(rng, (ny, nx), 3.0 / cell) + 0.03 * _noise(rng, (ny, nx), 0.8 / cell)) * off_road
    mounds = rng.uniform(0.3, 0.9) * _noise(rng, (ny, nx), 12.0 / cell) * far
    rough = 0.01 * _noise(rng, (ny, nx), 1.5 / cell)
    height = base + kerb + bumps + mounds + rough

    material = np.full((ny, nx), MAT_GRASS, np.uint8)
    material[dist < hw + 2.0] = MAT_SIDEWALK
    material[dist < hw] = MAT_ROAD
    edge = (dist > hw - 0.65) & (dist < hw - 0.15)
    centre = (dist < 0.2) & ((arc % 9.0) < 4.5)
    material[edge | centre] = MAT_MARKING
    albedo = np.vectorize(ALBEDO.get)(material).astype(np.float64)
    tex = 0.5 * _noise(rng, (ny, nx), 2.0 / cell) + 0.5 * _noise(rng, (ny, nx), 0.6 / cell)
    albedo *= 1.0 + np.where(material == MAT_GRASS, 0.25, 0.08) * tex
    albedo = np.clip(albedo, 0.02, 1.0)

    block_max, block_slope = _blocks(height, cell, BLOCK)
    grid = Grid(x0, y0, cell, np.ascontiguousarray(height), np.ascontiguousarray(albedo), material,
                BLOCK, block_max, block_slope)
    return grid, dist, arc


BLOCK = 8


def _blocks(height: np.ndarray, cell: float, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Per block of b x b cells: max height and max slope over its 3 x 3 block neighbourhood."""
    ny, nx = height.shape
    nby, nbx = -(-ny // b), -(-nx // b)
    pad = np.pad(height, ((0, nby * b + 1 - ny), (0, nbx * b + 1 - nx)), mode="edge")
    gx = np.abs(np.diff(pad, axis=1)) / cell     # (nby*b+1, nbx*b) x slope of each cell edge
    gy = np.abs(np.diff(pad, axis=0)) / cell     # (nby*b, nbx*b+1)
    cells_max = np.maximum(np.maximum(pad[:-1, :-1], pad[1:, :-1]), np.maximum(pad[:-1, 1:], pad[1:, 1:]))
    bm = cells_max[:nby * b, :nbx * b].reshape(nby, b, nbx, b).max(axis=(1, 3))
    sx = np.maximum(gx[:-1], gx[1:])             # (nby*b, nbx*b) bound on |dh/dx| in each cell
    sy = np.maximum(gy[:, :-1], gy[:, 1:])
    bs = np.hypot(sx, sy).reshape(nby, b, nbx, b).max(axis=(1, 3))
    bm = ndimage.maximum_filter(bm, size=3, mode="nearest")
    bs = ndimage.maximum_filter(bs, size=3, mode="nearest") * 1.05 + 1e-3
    return np.ascontiguousarray(bm), np.ascontiguousarray(bs)


# --------------------------------------------------------------------------- objects


class _Placer:
    """Collects primitives, refusing any whose footprint comes near a road."""

    def __init__(self, grid: Grid, dist: np.ndarray, road_half_width: float, rng: np.random.Generator):
        self.grid, self.dist, self.hw, self.rng = grid, dist, road_half_width, rng
        self.rows: list[list[float]] = []
        self.colors: list[tuple[float, float, float]] = []
        self.labels: list[str] = []

    def road_distance(self, x, y):
        g = self.grid
        return _bilinear(self.dist, g.x0, g.y0, g.cell, x, y)

    def _clear(self, pts: np.ndarray, clearance: float) -> bool:
        return bool(np.all(self.road_distance(pts[:, 0], pts[:, 1]) >= clearance))

    def box(self, cx, cy, yaw, hx, hy, height, albedo, color, label, clearance, texture=0) -> bool:
        c, s = np.cos(yaw), np.sin(yaw)
        u = np.array([-1, 0, 1])
        lx, ly = np.meshgrid(u * hx, u * hy)
        pts = np.c_[cx + c * lx.ravel() - s * ly.ravel(), cy + s * lx.ravel() + c * ly.ravel()]
        if not self._clear(pts, clearance):
            return False
        zg = float(self.grid.height_at(pts[:, 0], pts[:, 1]).min())
        self.rows.append([KIND_BOX, cx, cy, zg - 0.5, zg + height, hx, hy, c, s, albedo, texture,
                          float(np.hypot(hx, hy))])
        self.colors.append(color)
        self.labels.append(label)
        return True

    def tree(self, cx, cy, clearance) -> bool:
        rng = self.rng
        r_t = rng.uniform(0.12, 0.35)
        crown = rng.uniform(1.4, 3.8)
        h_t = crown + rng.uniform(1.5, 3.5)
        pts = np.array([[cx, cy], [cx + r_t, cy], [cx - r_t, cy], [cx, cy + r_t], [cx, cy - r_t]])
        if not self._clear(pts, clearance):
            return False
        zg = float(self.grid.height_at(cx, cy))
        self.rows.append([KIND_CYLINDER, cx, cy, zg - 0.3, zg + h_t, r_t, 0, 1, 0, rng.uniform(0.2, 0.3), 0, r_t])
        self.colors.append((0.35, 0.25, 0.15))
        self.labels.append("trunk")
        self.rows.append([KIND_SPHERE, cx, cy, zg + h_t + 0.6 * crown, 0, crown, 0, 1, 0,
                          rng.uniform(0.25, 0.45), 2, crown])
        g = rng.uniform(0.35, 0.6)
        self.colors.append((0.15, g, 0.12))
        self.labels.append("crown")
        return True

    def pole(self, cx, cy, clearance) -> bool:
        r = self.rng.uniform(0.08, 0.18)
        if not self._clear(np.array([[cx, cy]]), clearance):
            return False
        zg = float(self.grid.height_at(cx, cy))
        self.rows.append([KIND_CYLINDER, cx, cy, zg - 0.3, zg + self.rng.uniform(4.0, 9.0), r, 0, 1, 0,
                          self.rng.uniform(0.4, 0.7), 0, r])
        self.colors.append((0.55, 0.55, 0.6))
        self.labels.append("pole")
        return True


_BUILDING_COLORS = np.array([[0.75, 0.7, 0.62], [0.65, 0.45, 0.38], [0.8, 0.78, 0.75], [0.55, 0.58, 0.62],
                             [0.85, 0.75, 0.55], [0.6, 0.62, 0.5]])
_CAR_COLORS = np.array([[0.7, 0.1, 0.1], [0.1, 0.2, 0.6], [0.85, 0.85, 0.85], [0.15, 0.15, 0.15],
                        [0.5, 0.5, 0.52], [0.2, 0.45, 0.25]])


def _pick(rng, table):
    return tuple(float(v) for v in table[rng.integers(len(table))] * rng.uniform(0.85, 1.1))


def place_objects(rng: np.random.Generator, grid: Grid, dist: np.ndarray, path_xy: np.ndarray,
                  road_half_width: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Roadside stretches (urban / suburban / open) on both sides plus background objects."""
    P = _Placer(grid, dist, road_half_width, rng)
    hw = road_half_width
    seg = np.linalg.norm(np.diff(path_xy, axis=0), axis=1)
    arc = np.r_[0.0, np.cumsum(seg)]
    total = arc[-1]

    def frame_at(s):
        i = int(np.clip(np.searchsorted(arc, s), 1, len(arc) - 1))
        d = path_xy[i] - path_xy[i - 1]
        n = np.hypot(*d)
        h = d / n if n > 1e-9 else np.array([1.0, 0.0])
        a = (s - arc[i - 1]) / max(arc[i] - arc[i - 1], 1e-9)
        return path_xy[i - 1] + a * d, h, np.array([-h[1], h[0]]), float(np.arctan2(h[1], h[0]))

    s = -30.0
    while s < total + 30.0:
        length = rng.uniform(40.0, 130.0)
        zone = rng.choice(["urban", "suburban", "open"], p=[0.42, 0.36, 0.22])
        for side in (-1.0, 1.0):
            u = s + rng.uniform(0, 6)
            while u < s + length:
                p, h, n, yaw = frame_at(min(max(u, 0.0), total))
                if u < 0 or u > total:  # before the start / after the end: continue straight
                    p = p + h * (u - min(max(u, 0.0), total))
                if zone == "urban":
                    along = rng.uniform(4.0, 13.0)
                    depth = rng.uniform(4.0, 10.0)
                    setback = rng.uniform(2.5, 9.0)
                    c = p + h * along + n * side * (hw + setback + depth)
                    P.box(c[0], c[1], yaw, along, depth, rng.uniform(5.0, 24.0), rng.uniform(0.25, 0.6),
                          _pick(rng, _BUILDING_COLORS), "building", hw + 1.5, texture=1)
                    u += 2 * along + rng.uniform(0.0, 9.0) * (rng.random() < 0.6)
                elif zone == "suburban":
                    r = rng.random()
                    if r < 0.35:
                        along = rng.uniform(3.0, 7.0)
                        depth = rng.uniform(3.0, 6.0)
                        c = p + h * along + n * side * (hw + rng.uniform(5.0, 12.0) + depth)
                        P.box(c[0], c[1], yaw + rng.normal(0, 0.1), along, depth, rng.uniform(3.5, 8.0),
                              rng.uniform(0.3, 0.6), _pick(rng, _BUILDING_COLORS), "building", hw + 1.5, texture=1)
                        u += 2 * along + rng.uniform(2.0, 10.0)
                    elif r < 0.75:
                        c = p + n * side * (hw + rng.uniform(2.3, 6.0))
                        P.tree(c[0], c[1], hw + 2.0)
                        u += rng.uniform(4.0, 12.0)
                    else:
                        along = rng.uniform(3.0, 12.0)
                        c = p + h * along + n * side * (hw + rng.uniform(2.2, 3.5))
                        P.box(c[0], c[1], yaw, along, rng.uniform(0.1, 0.4), rng.uniform(0.8, 2.2),
                              rng.uniform(0.2, 0.5), (0.62, 0.6, 0.56), "wall", hw + 2.0)
                        u += 2 * along + rng.uniform(1.0, 6.0)
                else:  # open: an occasional tree far from the kerb
                    if rng.random() < 0.3:
                        c = p + n * side * (hw + rng.uniform(6.0, 25.0))
                        P.tree(c[0], c[1], hw + 4.0)
                    u += rng.uniform(12.0, 35.0)
            # street furniture and parked cars along the kerb of this side
            if zone != "open":
                u = s + rng.uniform(0, 10)
                while u < min(s + length, total):
                    p, h, n, yaw = frame_at(max(u, 0.0))
                    c = p + n * side * (hw + 0.6)
                    P.pole(c[0], c[1], hw + 0.4)
                    u += rng.uniform(18.0, 40.0)
                u = s + rng.uniform(0, 5)
                while u < min(s + length, total):
                    if rng.random() < 0.45:
                        p, h, n, yaw = frame_at(max(u, 0.0))
                        lateral = hw - 1.15
                        c = p + n * side * lateral
                        if P.road_distance(c[0], c[1]) > lateral - 0.3:
                            P.box(c[0], c[1], yaw + rng.normal(0, 0.03), rng.uniform(1.9, 2.4), rng.uniform(0.8, 0.95),
                                  rng.uniform(1.4, 1.9), rng.uniform(0.3, 0.7), _pick(rng, _CAR_COLORS), "car",
                                  lateral - 1.3)
                    u += rng.uniform(5.5, 9.0)
        s += length

    # background: scattered buildings and trees away from the road
    ny, nx = grid.height.shape
    area = nx * ny * grid.cell ** 2
    for _ in range(int(min(area / 2500.0, 600))):
        x = grid.x0 + rng.uniform(0, nx - 1) * grid.cell
        y = grid.y0 + rng.uniform(0, ny - 1) * grid.cell
        if P.road_distance(x, y) < hw + 12.0:
            continue
        if rng.random() < 0.45:
            P.box(x, y, rng.uniform(0, np.pi), rng.uniform(3, 15), rng.uniform(3, 12), rng.uniform(4, 30),
                  rng.uniform(0.25, 0.6), _pick(rng, _BUILDING_COLORS), "building", hw + 8.0, texture=1)
        else:
            P.tree(x, y, hw + 8.0)
    prims = np.asarray(P.rows, np.float64).reshape(-1, 12)
    colors = np.asarray(P.colors, np.float64).reshape(-1, 3)
    return np.ascontiguousarray(prims), colors, P.labels


def build_world(rng: np.random.Generator, path_xy: np.ndarray, path_ground_z: np.ndarray | None = None,
                terrain: SmoothTerrain | None = None, margin: float = 130.0,
                road_half_width: float | None = None) -> World:
    """A world around ``path_xy`` (M, 2), the driven road's centre line."""
    cols = np.asarray(path_xy, np.float64)
    if path_ground_z is not None:
        cols = np.c_[cols, np.asarray(path_ground_z, np.float64)]
    cols = _resample(cols, 0.4)
    path_xy = cols[:, :2]
    path_ground_z = cols[:, 2] if path_ground_z is not None else None
    hw = float(road_half_width if road_half_width is not None else rng.uniform(3.8, 5.5))
    grid, dist, _ = build_grid(rng, path_xy, path_ground_z, terrain, margin, hw)
    prims, colors, labels = place_objects(rng, grid, dist, path_xy, hw)
    return World(grid, prims, colors, labels, hw)


def _resample(cols: np.ndarray, step: float) -> np.ndarray:
    """Rows (M, k) along the polyline of the first two columns, at most ``step`` metres apart."""
    d = np.linalg.norm(np.diff(cols[:, :2], axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(d)]
    if s[-1] <= 0:
        return cols[:1].repeat(2, 0)
    n = max(int(np.ceil(s[-1] / step)) + 1, 2)
    q = np.linspace(0, s[-1], n)
    return np.stack([np.interp(q, s, c) for c in cols.T], axis=1)
