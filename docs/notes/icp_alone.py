"""The network's ICP prior alone on a simulated (KITTI-layout) dataset, as KITTI pose files.

    .venv/bin/python docs/notes/icp_alone.py DATA_DIR OUT_DIR [SEQ ...]
    .venv/bin/tfodom evaluate --gt DATA_DIR/poses --pred icp=OUT_DIR --out EVAL_DIR

Pre-processes DATA_DIR with configs/small.yaml + model.lidar_prior=point_to_plane (the demo's
range / vertex / normal maps, 32 x 256), runs model/priors/icp.py's projective_icp on every
consecutive pair (its default iterations) and chains the motions. Poses are written in cam0
(KITTI's convention, ``Tr`` from each sequence's calib.txt). Used by
docs/notes/2026-12-22-simulator-realism.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from transfusionodom.config import load_config
from transfusionodom.geometry import cam_from_velo, np_so3_exp
from transfusionodom.io.formats import read_calib, write_poses
from transfusionodom.model.priors.icp import projective_icp
from transfusionodom.preprocess.cache import ensure_cache, load_cache


def icp_poses(vertex: np.ndarray, normal: np.ndarray, fov, batch: int = 32) -> np.ndarray:
    """(N, 4, 4) chained LiDAR poses relative to frame 0 from (N, 3, H, W) vertex / normal maps."""
    steps = []
    for a in range(0, len(vertex) - 1, batch):
        b = min(a + batch, len(vertex) - 1)
        v = torch.from_numpy(np.concatenate([vertex[a:b], vertex[a + 1:b + 1]], axis=1).astype(np.float32))
        n = torch.from_numpy(np.concatenate([normal[a:b], normal[a + 1:b + 1]], axis=1).astype(np.float32))
        steps.append(projective_icp(v, n, *fov).double().numpy())
    motion = np.concatenate(steps)
    T = [np.eye(4)]
    for m in motion:
        D = np.eye(4)
        D[:3, :3] = np_so3_exp(m[3:])
        D[:3, 3] = m[:3]
        T.append(T[-1] @ D)
    return np.stack(T)


def main(data: str, out: str, seqs: list[str]) -> None:
    data_dir = Path(data)
    seqs = seqs or sorted(p.stem for p in (data_dir / "poses").glob("*.txt"))
    cfg = load_config("configs/small.yaml", [f"data.root={data_dir}", "model.lidar_prior=point_to_plane"])
    cache = ensure_cache(cfg, seqs, workers=1, progress=False)
    fov = (cfg.preprocess.fov_up, cfg.preprocess.fov_down)
    for seq, c in load_cache(cache, cfg, seqs).items():
        T_velo = icp_poses(np.asarray(c.vertex), np.asarray(c.normal), fov)
        Tr = read_calib(data_dir / "sequences" / seq / "calib.txt")["Tr"]
        write_poses(Path(out) / f"{seq}.txt", cam_from_velo(T_velo, Tr))


if __name__ == "__main__":
    torch.set_num_threads(1)
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
