"""The simulated world: a seeded town built around a driven path.

* Ground: the height-field grids of :mod:`.ground` (terrain, road, kerb, sidewalk, bumps).
* Objects: buildings (yawed boxes with a window pattern), walls, parked cars (boxes), poles
  and tree trunks (vertical cylinders), tree crowns (spheres), in stretches of "urban",
  "suburban" and "open" character along both sides of the road, plus scattered background
  objects away from it. Nothing is placed on any part of the road.

All lengths are metres in the world frame (x, y horizontal, z up, gravity along -z).
Different seeds give different terrain, stretch sequences, sizes and placements.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from transfusionodom.sim.degenerate import apply as apply_stretches, field_arcs, plan_stretches
from transfusionodom.sim.ground import Grid, SmoothTerrain, bilinear, build_grid
from transfusionodom.sim.raycast import KIND_BOX, KIND_CYLINDER, KIND_SPHERE

SENSOR_HEIGHT = 1.73  # LiDAR above the road surface (KITTI's Velodyne mount), m


@dataclass
class World:
    grid: Grid
    prims: np.ndarray        # (P, 12) float64, see raycast.py for the columns
    colors: np.ndarray       # (P, 3) float64 RGB 0..1 for the camera
    labels: list[str]        # (P,) "building" | "wall" | "car" | "pole" | "trunk" | "crown"
    road_half_width: float
    stretches: list = field(default_factory=list)   # (kind, start, end) degenerate stretches, arc length m

    def summary(self) -> dict:
        kinds, counts = np.unique(np.asarray(self.labels), return_counts=True) if self.labels else ([], [])
        g = self.grid
        out = {"objects": {str(k): int(c) for k, c in zip(kinds, counts)},
               "grid_cells": [int(g.height.shape[0]), int(g.height.shape[1])], "cell_m": g.cell,
               "road_half_width_m": round(self.road_half_width, 3)}
        if self.stretches:
            out["degenerate_stretches"] = [[k, round(a, 1), round(b, 1)] for k, a, b in self.stretches]
        return out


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
        return bilinear(self.dist, g.x0, g.y0, g.cell, x, y)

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
                road_half_width: float | None = None, degenerate_rng: np.random.Generator | None = None) -> World:
    """A world around ``path_xy`` (M, 2), the driven road's centre line.

    With ``degenerate_rng`` the road runs through tunnels, walls and open fields (:mod:`.degenerate`).
    """
    cols = np.asarray(path_xy, np.float64)
    if path_ground_z is not None:
        cols = np.c_[cols, np.asarray(path_ground_z, np.float64)]
    cols = _resample(cols, 0.4)
    path_xy = cols[:, :2]
    path_ground_z = cols[:, 2] if path_ground_z is not None else None
    hw = float(road_half_width if road_half_width is not None else rng.uniform(3.8, 5.5))
    stretches = []
    if degenerate_rng is not None:
        total = float(np.sum(np.linalg.norm(np.diff(path_xy, axis=0), axis=1)))
        stretches = plan_stretches(degenerate_rng, total)
    grid, dist, arc = build_grid(rng, path_xy, path_ground_z, terrain, margin, hw,
                                 field_arcs=field_arcs(stretches))
    prims, colors, labels = place_objects(rng, grid, dist, path_xy, hw)
    prims, colors, labels = apply_stretches(stretches, grid, dist, arc, path_xy, hw, prims, colors, labels)
    return World(grid, prims, colors, labels, hw, stretches)


def _resample(cols: np.ndarray, step: float) -> np.ndarray:
    """Rows (M, k) along the polyline of the first two columns, at most ``step`` metres apart."""
    d = np.linalg.norm(np.diff(cols[:, :2], axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(d)]
    if s[-1] <= 0:
        return cols[:1].repeat(2, 0)
    n = max(int(np.ceil(s[-1] / step)) + 1, 2)
    q = np.linspace(0, s[-1], n)
    return np.stack([np.interp(q, s, c) for c in cols.T], axis=1)
