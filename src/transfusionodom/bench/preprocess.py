"""Speed of the pre-processing (called by ``tfodom bench``).

``bench_preprocess()`` times, after a warm-up (numba compilation / cache load), the
median over ``repeats`` calls of: the projection (eq. 1), the normal map (eq. 2),
both together, and the IMU image of one pair (resample + normalise + bilinear
resize). The scan is the real KITTI HDL-64 scan in ../shared when present,
otherwise a synthetic 124k-point HDL-64-like scan (``source`` says which).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from transfusionodom.bench.timing import time_calls
from transfusionodom.io.formats import read_bin
from transfusionodom.preprocess import (ImuNormalizer, ProjectionParams, imu_image, normals, project_params,
                                        resample_imu)

REAL_SCAN = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "kitti" / "scans" / "000000.bin"


def synthetic_scan(n_rings: int = 64, n_azimuth: int = 1950, seed: int = 0) -> np.ndarray:
    """An HDL-64-like scan (n_rings * n_azimuth points, float32 x y z reflectance):

    rays from +2 to -24.8 deg elevation hit the ground 1.73 m below or a cylinder wall of
    radius 8-30 m (varying with azimuth), whichever is closer, with 1 cm range noise.
    """
    rs = np.random.default_rng(seed)
    el = np.radians(np.linspace(2.0, -24.8, n_rings))[:, None]               # (R, 1)
    az = np.linspace(-np.pi, np.pi, n_azimuth, endpoint=False)[None, :]     # (1, A)
    wall = 19.0 + 11.0 * np.sin(3.0 * az) * np.cos(az)                       # (1, A) radius, m
    r_wall = wall / np.cos(el)                                              # (R, A)
    with np.errstate(divide="ignore"):
        r_ground = np.where(el < 0, 1.73 / np.sin(-el), np.inf)
    r = np.minimum(r_wall, r_ground) + rs.normal(0.0, 0.01, (n_rings, n_azimuth))
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el),
                    rs.uniform(0, 1, r.shape)], axis=-1)
    return pts.reshape(-1, 4).astype(np.float32)


def _median_ms(fn, repeats: int) -> float:
    return float(np.median(time_calls(fn, repeats)) * 1e3)


def bench_preprocess(repeats: int = 50, points: np.ndarray | None = None, params=None,
                     imu_gamma: int = 10) -> dict:
    """Median timings in ms (keys ``project_ms``, ``normals_ms``, ``scan_total_ms``,
    ``imu_image_ms``) plus what was measured (points, size, valid pixels, source)."""
    import torch

    source = "given"
    if points is None:
        if REAL_SCAN.is_file():
            points, source = read_bin(REAL_SCAN), str(REAL_SCAN)
        else:
            points, source = synthetic_scan(), "synthetic HDL-64-like scan"
    params = params or ProjectionParams()
    # warm-up: numba compile or cache load, first-touch of memory
    ri = project_params(points, params)
    normals(ri.vertex, ri.range, ri.mask)

    project_ms = _median_ms(lambda: project_params(points, params), repeats)
    normals_ms = _median_ms(lambda: normals(ri.vertex, ri.range, ri.mask), repeats)

    def both():
        r = project_params(points, params)
        normals(r.vertex, r.range, r.mask)

    total_ms = _median_ms(both, repeats)

    t = np.arange(13) * 0.0083                                      # ~12 raw samples in 0.1 s
    raw = np.column_stack([np.sin(t * k) for k in range(1, 7)])
    norm = ImuNormalizer.identity()
    imu_image(norm(resample_imu(t, raw, 0.0, 0.0996, imu_gamma)), params.height, params.width)

    def imu():
        imu_image(norm(resample_imu(t, raw, 0.0, 0.0996, imu_gamma)), params.height, params.width)

    imu_ms = _median_ms(imu, repeats)
    return {
        "project_ms": project_ms,
        "normals_ms": normals_ms,
        "scan_total_ms": total_ms,
        "imu_image_ms": imu_ms,
        "points": int(points.shape[0]),
        "valid_pixels": int(ri.mask.sum()),
        "height": params.height,
        "width": params.width,
        "repeats": int(repeats),
        "source": source,
        "torch_threads": int(torch.get_num_threads()),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS", ""),
        "load_avg_1min": float(os.getloadavg()[0]) if hasattr(os, "getloadavg") else float("nan"),
    }
