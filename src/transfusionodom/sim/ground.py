"""The ground of the simulated world: height-field grids around the driven path.

A smooth low-frequency terrain (:class:`SmoothTerrain`; gentle slopes, the vehicle follows it), a road
along the path with a raised kerb and sidewalk, and bumps / mounds off the road, on a regular grid
(bilinear between nodes). Beside the height, grids of the LiDAR reflectance (asphalt, lane markings,
concrete, textured grass) and of the material for the camera's colours, and the per-block bounds the
ray caster marches over (:mod:`.raycast`). Lengths in metres, world frame (z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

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
        return bilinear(self.height, self.x0, self.y0, self.cell, x, y)

    def albedo_at(self, x, y) -> np.ndarray:
        return bilinear(self.albedo, self.x0, self.y0, self.cell, x, y)

    def material_at(self, x, y) -> np.ndarray:
        ix = np.clip(np.rint((np.asarray(x) - self.x0) / self.cell).astype(np.int64), 0, self.material.shape[1] - 1)
        iy = np.clip(np.rint((np.asarray(y) - self.y0) / self.cell).astype(np.int64), 0, self.material.shape[0] - 1)
        return self.material[iy, ix]


def bilinear(g, x0, y0, cell, x, y):
    """Grid ``g`` (node (iy, ix) at (x0 + ix*cell, y0 + iy*cell)) interpolated bilinearly at world (x, y)."""
    ny, nx = g.shape
    fx = np.clip((np.asarray(x, np.float64) - x0) / cell, 0.0, nx - 1.000001)
    fy = np.clip((np.asarray(y, np.float64) - y0) / cell, 0.0, ny - 1.000001)
    ix = fx.astype(np.int64)
    iy = fy.astype(np.int64)
    ax = fx - ix
    ay = fy - iy
    return ((g[iy, ix] * (1 - ax) + g[iy, ix + 1] * ax) * (1 - ay)
            + (g[iy + 1, ix] * (1 - ax) + g[iy + 1, ix + 1] * ax) * ay)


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
               max_cells: int = 9_000_000, field_arcs=None) -> tuple[Grid, np.ndarray, np.ndarray]:
    """Ground grids around a path (M, 2) sampled every <= 0.5 m.

    The low-frequency ground is ``terrain`` (town) or, if None, the road height
    ``path_ground_z`` (M,) carried sideways from the nearest path point and blended into a
    blurred version of itself away from the road (KITTI replay). Returns the grid, the distance
    of every node to the road centre line (m) and the arc length of the nearest path point.
    ``field_arcs``: arc-length intervals (m) of open fields, where bumps and mounds are flattened
    (20 m ramps at the ends; :mod:`.degenerate`).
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
    if field_arcs:
        flat = np.zeros((ny, nx))
        for a, b in field_arcs:
            flat = np.maximum(flat, _smoothstep((arc - a + 20.0) / 20.0) * _smoothstep((b + 20.0 - arc) / 20.0))
        bumps = bumps * (1.0 - flat)
        mounds = mounds * (1.0 - flat)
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
