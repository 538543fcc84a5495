"""Normal map from a vertex map (paper Sec. III.A, eq. 2).

For a valid pixel p with vertex v_p and range r_p, and its four neighbours in the
cyclic order up (row - 1), right (column + 1), down (row + 1), left (column - 1):

    n_p = sum_{i=0..3} w(p_i, p) (v_{p_i} - v_p) x w(p_{i+1}, p) (v_{p_{i+1}} - v_p),
    w(a, b) = exp(-0.5 |r_a - r_b|),   p_4 = p_0,

i.e. the pairs (up, right), (right, down), (down, left), (left, up). Columns wrap
around (the scan covers 360 deg: column W-1 is the left neighbour of column 0),
rows do not (row 0 has no up neighbour). A pair counts only where p and both of
its neighbours are valid. The sum is normalised to unit length; no sign flip is
applied; the normal is 0 where p is empty or no pair counts (or the pairs cancel).

Sign: with the projection of :mod:`.projection` (rows grow downwards, columns grow
towards -y), every pair's cross product points *away from the sensor* for a
surface seen from the front: a wall x = 10 m ahead gets n = (+1, 0, 0), the
ground below gets n ~ (0, 0, -1). So n . v_p > 0 for such surfaces.

The kernel is a numba loop over the pixels (~1 ms for 64 x 720 on one core).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _cross(ax, ay, az, bx, by, bz):  # pragma: no cover - compiled
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@numba.njit(cache=True, nogil=True)
def _normals_kernel(vertex, rng, mask):  # pragma: no cover - compiled
    H, W = mask.shape
    out = np.zeros((H, W, 3), np.float32)
    half = np.float32(-0.5)
    zero = np.float32(0.0)
    for i in range(H):
        for j in range(W):
            if not mask[i, j]:
                continue
            r0 = rng[i, j]
            px = vertex[i, j, 0]
            py = vertex[i, j, 1]
            pz = vertex[i, j, 2]
            jr = j + 1 if j + 1 < W else 0       # columns wrap
            jl = j - 1 if j > 0 else W - 1
            # weighted differences; an invalid neighbour gives the zero vector, so
            # every pair it belongs to adds exactly nothing (the pair does not count)
            ux = uy = uz = rx = ry = rz = dx = dy = dz = lx = ly = lz = zero
            if i > 0 and mask[i - 1, j]:         # up; rows do not wrap
                w = np.float32(math.exp(half * abs(rng[i - 1, j] - r0)))
                ux = w * (vertex[i - 1, j, 0] - px)
                uy = w * (vertex[i - 1, j, 1] - py)
                uz = w * (vertex[i - 1, j, 2] - pz)
            if mask[i, jr]:                      # right
                w = np.float32(math.exp(half * abs(rng[i, jr] - r0)))
                rx = w * (vertex[i, jr, 0] - px)
                ry = w * (vertex[i, jr, 1] - py)
                rz = w * (vertex[i, jr, 2] - pz)
            if i + 1 < H and mask[i + 1, j]:     # down
                w = np.float32(math.exp(half * abs(rng[i + 1, j] - r0)))
                dx = w * (vertex[i + 1, j, 0] - px)
                dy = w * (vertex[i + 1, j, 1] - py)
                dz = w * (vertex[i + 1, j, 2] - pz)
            if mask[i, jl]:                      # left
                w = np.float32(math.exp(half * abs(rng[i, jl] - r0)))
                lx = w * (vertex[i, jl, 0] - px)
                ly = w * (vertex[i, jl, 1] - py)
                lz = w * (vertex[i, jl, 2] - pz)
            a = _cross(ux, uy, uz, rx, ry, rz)   # (up, right)
            b = _cross(rx, ry, rz, dx, dy, dz)   # (right, down)
            c = _cross(dx, dy, dz, lx, ly, lz)   # (down, left)
            d = _cross(lx, ly, lz, ux, uy, uz)   # (left, up)
            nx = a[0] + b[0] + c[0] + d[0]
            ny = a[1] + b[1] + c[1] + d[1]
            nz = a[2] + b[2] + c[2] + d[2]
            norm = math.sqrt(nx * nx + ny * ny + nz * nz)
            if norm > 0.0:
                out[i, j, 0] = nx / norm
                out[i, j, 1] = ny / norm
                out[i, j, 2] = nz / norm
    return out


def normals(vertex: np.ndarray, range_map: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Normal map (H, W, 3) float32 of eq. 2 from vertex (H,W,3), range (H,W), mask (H,W).

    Unit vectors in the LiDAR frame; 0 where the pixel is empty or no pair counts.
    """
    vertex = np.ascontiguousarray(vertex, dtype=np.float32)
    range_map = np.ascontiguousarray(range_map, dtype=np.float32)
    mask = np.ascontiguousarray(mask, dtype=np.bool_)
    if vertex.ndim != 3 or vertex.shape[2] != 3 or vertex.shape[:2] != mask.shape or range_map.shape != mask.shape:
        raise ValueError(f"need vertex (H,W,3), range (H,W), mask (H,W); got {vertex.shape}, "
                         f"{range_map.shape}, {mask.shape}")
    return _normals_kernel(vertex, range_map, mask)
