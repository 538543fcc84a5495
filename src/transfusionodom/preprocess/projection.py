"""Spherical projection of a LiDAR scan to vertex / range maps (paper Sec. III.A, eq. 1).

For a point p = (x, y, z) in the LiDAR (Velodyne) frame, metres, with range
r = |p|, the pixel is

    u = floor(0.5 * (1 - atan2(y, x) / pi) * W)                       (column)
    v = floor((1 - (asin(z / r) - fov_down) / (fov_up - fov_down)) * H)  (row)

both clipped into the image. Column 0 is azimuth +pi (behind the sensor, seen
from the left), the image centre column W/2 looks along +x and columns grow
clockwise seen from above (towards -y). Row 0 is the top (elevation fov_up).
The paper writes arctan(p_z / d) for the elevation; asin(z / r) is the angle
itself. Points whose range is outside [min_range, max_range] or not finite are
dropped; where several points fall in one pixel the closest one wins (on equal
ranges the first in the scan).

The angles are computed in float32 with NumPy (vectorised) and the scatter into
the image is one pass of a small numba kernel: ~2 ms for a 124k-point HDL-64
scan on one core (see :func:`transfusionodom.bench.preprocess.bench_preprocess`).
Pixels whose float32 column/row falls within a rounding error of a pixel border
can differ by one from a float64 evaluation (2 of 36,665 on the real KITTI scan).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from transfusionodom.errors import UserError


@dataclass(frozen=True)
class ProjectionParams:
    """Image size and field of view of the spherical projection.

    Angles in degrees (elevation, positive up), ranges in metres.
    """

    height: int = 64
    width: int = 720
    fov_up: float = 3.0
    fov_down: float = -25.0
    min_range: float = 1.0
    max_range: float = 120.0

    def __post_init__(self) -> None:
        if self.height < 1 or self.width < 1:
            raise UserError(f"projection size {self.height} x {self.width} must be at least 1 x 1")
        if not self.fov_up > self.fov_down:
            raise UserError(f"fov_up ({self.fov_up} deg) must be above fov_down ({self.fov_down} deg)")
        if not (0.0 <= self.min_range < self.max_range):
            raise UserError(f"need 0 <= min_range < max_range, got [{self.min_range}, {self.max_range}] m")

    @classmethod
    def from_config(cls, cfg) -> "ProjectionParams":
        """From a :class:`transfusionodom.config.PreprocessConfig` (or anything with those fields)."""
        return cls(int(cfg.height), int(cfg.width), float(cfg.fov_up), float(cfg.fov_down),
                   float(cfg.min_range), float(cfg.max_range))


# "paper": the paper's implementation table uses 60 x 720 inputs (B*W*720*60*6) and does
# not state the field of view; we use the HDL-64E's +3 / -25 deg as for "hdl64", so the
# 60 rows are slightly coarser than the laser rings.
PRESETS: dict[str, ProjectionParams] = {
    "paper": ProjectionParams(height=60, width=720, fov_up=3.0, fov_down=-25.0),
    "hdl64": ProjectionParams(height=64, width=720, fov_up=3.0, fov_down=-25.0),
}


class RangeImage(NamedTuple):
    """Result of :func:`project`; unpacks as ``vertex, range, mask, index``."""

    vertex: np.ndarray  # (H, W, 3) float32, x y z in the LiDAR frame (m); 0 where empty
    range: np.ndarray   # (H, W) float32, |p| in m; 0 where empty
    mask: np.ndarray    # (H, W) bool, True where a point landed
    index: np.ndarray   # (H, W) int64, index of that point in the input scan, -1 where empty


@numba.njit(cache=True, nogil=True)
def _scatter_closest(x, y, z, r, u, v, keep, height, width):  # pragma: no cover - compiled
    """One pass over the points: keep the closest point in each pixel."""
    rng = np.zeros((height, width), np.float32)
    vertex = np.zeros((height, width, 3), np.float32)
    index = np.full((height, width), -1, np.int64)
    for i in range(r.shape[0]):
        if not keep[i]:
            continue
        row = int(v[i])
        col = int(u[i])
        if index[row, col] < 0 or r[i] < rng[row, col]:
            rng[row, col] = r[i]
            vertex[row, col, 0] = x[i]
            vertex[row, col, 1] = y[i]
            vertex[row, col, 2] = z[i]
            index[row, col] = i
    return vertex, rng, index


def project(points: np.ndarray, height: int = 64, width: int = 720, fov_up: float = 3.0,
            fov_down: float = -25.0, min_range: float = 1.0, max_range: float = 120.0) -> RangeImage:
    """Project a scan (N, 3 | 4) (LiDAR frame, metres; a 4th column is ignored) to maps.

    Returns :class:`RangeImage` ``(vertex (H,W,3) float32, range (H,W) float32,
    mask (H,W) bool, index (H,W) int64 or -1)``. An empty scan, or one with no
    point in range, gives all-empty maps (the caller decides whether to warn or refuse).
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (N, 3) or (N, 4), got shape {pts.shape}")
    H, W = int(height), int(width)
    up, down = math.radians(fov_up), math.radians(fov_down)
    fov = up - down
    x = np.ascontiguousarray(pts[:, 0], dtype=np.float32)
    y = np.ascontiguousarray(pts[:, 1], dtype=np.float32)
    z = np.ascontiguousarray(pts[:, 2], dtype=np.float32)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        r = np.sqrt(x * x + y * y + z * z)                         # (N,)
        keep = (r >= min_range) & (r <= max_range) & (r > 0)       # NaN / inf fail these
        # u = floor(0.5 * (1 - atan2(y, x) / pi) * W), written as a * W/2 + b to save passes
        u = np.arctan2(y, x)
        u *= np.float32(-0.5 * W / math.pi)
        u += np.float32(0.5 * W)
        np.floor(u, out=u)
        np.clip(u, 0, W - 1, out=u)
        # v = floor((1 - (asin(z / r) - fov_down) / fov) * H)
        v = np.arcsin(z / r)
        v *= np.float32(-H / fov)
        v += np.float32(H * (1.0 + down / fov))
        np.floor(v, out=v)
        np.clip(v, 0, H - 1, out=v)
    vertex, rng, index = _scatter_closest(x, y, z, r, u, v, keep, H, W)
    return RangeImage(vertex, rng, index >= 0, index)


def project_params(points: np.ndarray, params: ProjectionParams) -> RangeImage:
    """:func:`project` with a :class:`ProjectionParams` (e.g. ``PRESETS["paper"]``)."""
    return project(points, params.height, params.width, params.fov_up, params.fov_down,
                   params.min_range, params.max_range)
