"""Degenerate stretches along the road, where point-to-plane ICP is ill-conditioned along it.

Three kinds, laid out along the driven path's arc length by :func:`plan_stretches`:

* ``tunnel``: smooth walls on both sides at the back of the sidewalk and a flat roof 5.5 m above
  the road, nothing else within 30 m: every surface is parallel to the road.
* ``walls``: the same walls (3-6 m tall) without the roof, nothing else within 60 m.
* ``field``: open country: no object within 100 m, the ground's bumps and mounds flattened
  (only the smooth terrain, the road and its kerb remain).

Walls and roof are chains of 2 m boxes following the path (plain concrete, no window pattern).
"""

from __future__ import annotations

import numpy as np

from transfusionodom.sim.ground import Grid, bilinear
from transfusionodom.sim.raycast import KIND_BOX

KINDS = ("tunnel", "walls", "field")
CLEAR_M = {"tunnel": 30.0, "walls": 60.0, "field": 100.0}
TUNNEL_HEIGHT = 5.5
SEGMENT = 2.0
WALL_GAP = 1.0       # m behind the kerb line (road half width)
WALL_COLOR = (0.62, 0.62, 0.6)


def plan_stretches(rng: np.random.Generator, total: float) -> list[tuple[str, float, float]]:
    """(kind, start, end) arc-length intervals (m): 60-110 m long, 25-60 m apart, kinds in a shuffled cycle."""
    order = [KINDS[i] for i in rng.permutation(len(KINDS))]
    out = []
    s = rng.uniform(15.0, 40.0)
    k = 0
    while s < total - 30.0:
        e = min(s + rng.uniform(60.0, 110.0), total + 20.0)
        out.append((order[k % len(order)], float(s), float(e)))
        k += 1
        s = e + rng.uniform(25.0, 60.0)
    return out


def field_arcs(stretches) -> list[tuple[float, float]]:
    return [(a, b) for kind, a, b in stretches if kind == "field"]


def apply(stretches, grid: Grid, dist: np.ndarray, arc: np.ndarray, path_xy: np.ndarray, hw: float,
          prims: np.ndarray, colors: np.ndarray, labels: list[str]):
    """Clear the stretches of objects and add their walls / roofs; returns (prims, colors, labels)."""
    if not stretches:
        return prims, colors, labels
    # the node nearest each primitive's centre gives its distance to the road and the arc there
    ix = np.clip(np.rint((prims[:, 1] - grid.x0) / grid.cell).astype(np.int64), 0, dist.shape[1] - 1)
    iy = np.clip(np.rint((prims[:, 2] - grid.y0) / grid.cell).astype(np.int64), 0, dist.shape[0] - 1)
    d_p, s_p = dist[iy, ix], arc[iy, ix]
    keep = np.ones(len(prims), bool)
    for kind, a, b in stretches:
        keep &= ~((s_p > a - 15.0) & (s_p < b + 15.0) & (d_p < CLEAR_M[kind]))
    rows = [prims[keep]]
    cols = [colors[keep]]
    labs = [lab for lab, k in zip(labels, keep) if k]
    seg = np.linalg.norm(np.diff(path_xy, axis=0), axis=1)
    s_path = np.r_[0.0, np.cumsum(seg)]
    rng_h = np.random.default_rng(int(1000 * sum(a for _, a, _ in stretches)) % (2 ** 32))
    for kind, a, b in stretches:
        if kind == "field":
            continue
        height = TUNNEL_HEIGHT if kind == "tunnel" else float(rng_h.uniform(3.0, 6.0))
        new = _walls(grid, path_xy, s_path, a, min(b, s_path[-1]), hw, height, roof=kind == "tunnel")
        rows.append(new)
        cols.append(np.tile(WALL_COLOR, (len(new), 1)))
        labs += [f"{kind}-wall"] * len(new)
    return np.ascontiguousarray(np.concatenate(rows)), np.concatenate(cols), labs


def _walls(grid, path_xy, s_path, a, b, hw, height, roof):
    out = []
    hx = 0.5 * SEGMENT + 0.05           # a little overlap: no gap on the outside of a curve
    for s in np.arange(a, b, SEGMENT) + 0.5 * SEGMENT:
        p = np.array([np.interp(s, s_path, path_xy[:, 0]), np.interp(s, s_path, path_xy[:, 1])])
        q = np.array([np.interp(s + 0.5, s_path, path_xy[:, 0]), np.interp(s + 0.5, s_path, path_xy[:, 1])])
        d = q - np.array([np.interp(s - 0.5, s_path, path_xy[:, 0]), np.interp(s - 0.5, s_path, path_xy[:, 1])])
        h = d / max(np.hypot(*d), 1e-9)
        n = np.array([-h[1], h[0]])
        c, si = float(h[0]), float(h[1])
        z_road = float(bilinear(grid.height, grid.x0, grid.y0, grid.cell, p[0], p[1]))
        for side in (-1.0, 1.0):
            w = p + n * side * (hw + WALL_GAP + 0.15)
            zg = float(bilinear(grid.height, grid.x0, grid.y0, grid.cell, w[0], w[1]))
            top = z_road + height + (0.4 if roof else 0.0)
            out.append([KIND_BOX, w[0], w[1], zg - 0.5, max(top, zg + 1.0), hx, 0.15, c, si, 0.3, 0.0,
                        float(np.hypot(hx, 0.15))])
        if roof:
            hy = hw + WALL_GAP + 0.3
            out.append([KIND_BOX, p[0], p[1], z_road + height, z_road + height + 0.4, hx, hy, c, si, 0.3, 0.0,
                        float(np.hypot(hx, hy))])
    return np.asarray(out, np.float64).reshape(-1, 12)
