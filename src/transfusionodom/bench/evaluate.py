"""Speed of the evaluation (for ``tfodom bench --what evaluate``): :func:`bench_evaluate`."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from transfusionodom.bench.timing import time_calls
from transfusionodom.evaluation.evaluate import evaluate_sequence, perturb_poses
from transfusionodom.io.formats import read_poses

KITTI_00 = Path(__file__).resolve().parents[4] / "shared" / "data" / "kitti" / "poses" / "00.txt"


def bench_evaluate(repeats: int = 3) -> dict:
    """Time :func:`evaluate_sequence` on KITTI sequence 00 (4541 poses) against a perturbed copy.

    Uses the real ground truth in ../shared/data/kitti/poses/00.txt when present, else a
    synthetic 4541-pose trajectory. Returns ``{"name", "poses", "segments", "seconds"
    (best of ``repeats``), "read_seconds" (parsing the file, when real), "source"}``.
    """
    read_s = None
    if KITTI_00.is_file():
        t0 = time.perf_counter()
        G, _ = read_poses(KITTI_00)
        read_s = time.perf_counter() - t0
        source = str(KITTI_00)
    else:
        n = 4541
        yaw = np.cumsum(np.full(n, 0.002))
        G = np.tile(np.eye(4), (n, 1, 1))
        G[:, 0, 0] = G[:, 2, 2] = np.cos(yaw)
        G[:, 0, 2], G[:, 2, 0] = np.sin(yaw), -np.sin(yaw)
        G[:, 0, 3], G[:, 2, 3] = np.cumsum(np.sin(yaw)), np.cumsum(np.cos(yaw))
        source = "synthetic"
    P = perturb_poses(G, seed=0)
    res = {}
    best = min(time_calls(lambda: res.update(evaluate_sequence(G, P)), repeats))
    return {"name": "evaluate_sequence", "poses": int(len(G)), "segments": res["segments"],
            "seconds": best, "read_seconds": read_s, "source": source}
