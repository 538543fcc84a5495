"""``bench_simulator``: scans per second of the LiDAR simulation, for ``tfodom bench --what simulator``."""

from __future__ import annotations

import time

import numba
import numpy as np

from transfusionodom.sim.lidar import Lidar, lidar_model
from transfusionodom.sim.realism import Realism
from transfusionodom.sim.simulate import ground_truth


def bench_simulator(scans: int = 20, lidar: str = "hdl64", seed: int = 0, columns: int | None = None,
                    sweep: bool = False) -> dict:
    """Scans per second of the LiDAR simulation (ray casting + noise, no disk), after warm-up.

    ``sweep``: with the rotating-sweep distortion (one origin per column, poses per column).
    """
    sc = ground_truth("00", scans + 1, seed, realism=Realism(sweep=sweep))
    lid = Lidar(lidar_model(lidar, columns))
    rng = np.random.default_rng(0)
    lid.scan(sc.world, sc.scan_pose(0, lid.model.columns), rng)  # compile / load the numba cache
    t0 = time.perf_counter()
    n = 0
    for i in range(1, scans + 1):
        n += len(lid.scan(sc.world, sc.scan_pose(i, lid.model.columns), rng))
    dt = time.perf_counter() - t0
    return {"scans_per_s": scans / dt, "points_per_scan": n / scans, "lidar": lidar,
            "rays_per_scan": len(lid.dirs), "threads": numba.get_num_threads(), "sweep": bool(sweep)}
