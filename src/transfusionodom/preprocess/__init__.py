"""Pre-processing of paper Sec. III.A: vertex/range/normal maps (eq. 1-2) and IMU images (eq. 3).

Public API (see docs/preprocess.md):

    project(points, height, width, fov_up, fov_down, min_range, max_range) -> RangeImage
    project_params(points, ProjectionParams) -> RangeImage; ProjectionParams.from_config(cfg.preprocess)
    PRESETS["paper"] (60 x 720), PRESETS["hdl64"] (64 x 720), fov +3 / -25 deg
    normals(vertex, range, mask) -> (H, W, 3)
    scan_maps(points, params) -> ScanMaps(vertex, range, mask, normal, index)
    resample_imu(t, samples, t0, t1, gamma) -> (gamma, 6)
    savgol_filter_stream(samples, window, order) -> same shape
    ImuNormalizer.fit(windows) / to_dict() / from_dict(d) / __call__(x)
    imu_image(windows (..., gamma, 6), height, width, channels) -> (..., C, H, W)
    plot_imu_image(raw, image, path)

Timings of these: :func:`transfusionodom.bench.preprocess.bench_preprocess`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from transfusionodom.preprocess.imu_image import (
    CHANNELS,
    ImuNormalizer,
    imu_image,
    plot_imu_image,
    resample_imu,
    savgol_filter_stream,
)
from transfusionodom.preprocess.normals import normals
from transfusionodom.preprocess.projection import (
    PRESETS,
    ProjectionParams,
    RangeImage,
    project,
    project_params,
)


class ScanMaps(NamedTuple):
    """Everything the network needs from one scan (LiDAR frame, metres)."""

    vertex: np.ndarray  # (H, W, 3) float32
    range: np.ndarray   # (H, W) float32
    mask: np.ndarray    # (H, W) bool
    normal: np.ndarray  # (H, W, 3) float32 unit vectors, 0 where empty
    index: np.ndarray   # (H, W) int64 point index, -1 where empty


def scan_maps(points: np.ndarray, params: ProjectionParams | None = None) -> ScanMaps:
    """Project a scan (N, 3|4) and compute its normal map (eq. 1 + eq. 2)."""
    ri = project_params(points, params or ProjectionParams())
    return ScanMaps(ri.vertex, ri.range, ri.mask, normals(ri.vertex, ri.range, ri.mask), ri.index)


__all__ = [
    "CHANNELS", "ImuNormalizer", "PRESETS", "ProjectionParams", "RangeImage", "ScanMaps",
    "imu_image", "normals", "plot_imu_image", "project", "project_params",
    "resample_imu", "savgol_filter_stream", "scan_maps",
]
