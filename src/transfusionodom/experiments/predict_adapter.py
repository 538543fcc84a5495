"""Prediction for the demo and the experiments: ``transfusionodom.predict`` when it offers a
Python function for folders, otherwise this module's own small loop over the cache.

Either way the outputs are what ``tfodom predict`` writes: ``OUT/NN.txt`` (KITTI format, cam0
frame, chained from the identity) and ``OUT/NN_sigma.txt`` (one line per pair, the six predicted
standard deviations x y z [m], roll pitch yaw [rad], LiDAR frame).
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Sequence

import numpy as np
import torch


def _library_predict():
    """``predict.predict_dirs``-like function of the predict module, or None."""
    try:
        from transfusionodom import predict as mod
    except Exception:  # not there yet, or broken: use the loop below
        return None
    for name in ("predict_sequences", "predict_dirs", "predict_dataset"):
        fn = getattr(mod, name, None)
        if callable(fn):
            return fn
    return None


def predict(checkpoint: Path, data: Path, seqs: Sequence[str], out: Path, progress: bool = False,
            batch_size: int = 16) -> Path:
    fn = _library_predict()
    if fn is not None:
        params = inspect.signature(fn).parameters
        kw = {}
        for key, val in (("checkpoint", checkpoint), ("data", data), ("seqs", list(seqs)), ("out", out),
                         ("progress", progress)):
            if key in params:
                kw[key] = val
        if {"checkpoint", "data", "seqs", "out"} <= set(kw):
            fn(**kw)
            return Path(out)
    return predict_with_cache(checkpoint, data, seqs, out, batch_size=batch_size)


@torch.no_grad()
def predict_with_cache(checkpoint: Path, data: Path, seqs: Sequence[str], out: Path, batch_size: int = 16) -> Path:
    """Every consecutive pair of each sequence through the checkpoint's model; chained, to cam0."""
    from transfusionodom import geometry
    from transfusionodom.data.datamodule import TFOdomDataModule
    from transfusionodom.experiments.common import ensure_cache
    from transfusionodom.fsutil import write_text
    from transfusionodom.io.formats import read_calib, write_poses
    from transfusionodom.train import OdometryModule, flatten_inputs, read_checkpoint

    ckpt = read_checkpoint(checkpoint)
    hp = ckpt["hyper_parameters"]
    module = OdometryModule(hp["config"], hp.get("norm_stats") or {})
    module.load_state_dict(ckpt["state_dict"])
    module.eval()
    cfg = module.cfg
    cfg.data.root = str(Path(data).resolve())
    cfg.data.cache = ""
    ensure_cache(cfg, seqs, progress=False)
    stats = hp.get("norm_stats") or None
    dm = TFOdomDataModule(cfg, normalization_stats=stats if stats and "mean" in stats else None)
    out = Path(out)
    for s in seqs:
        ds = dm.pairs_dataset(s)
        Ts, Ss = [], []
        for a in range(0, len(ds), batch_size):
            batch = ds.get_batch(list(range(a, min(a + batch_size, len(ds)))))
            T, logv = module.predict_pairs(flatten_inputs(batch["inputs"]))     # (B, 4, 4), (B, 6)
            Ts.append(T.cpu().numpy())
            Ss.append(torch.exp(0.5 * logv).cpu().numpy())
        rel = np.concatenate(Ts).astype(np.float64)                             # (N-1, 4, 4) LiDAR frame
        sig = np.concatenate(Ss).astype(np.float64)                             # (N-1, 6)
        poses_velo = geometry.chain(rel)                                        # (N, 4, 4)
        Tr = read_calib(Path(data) / "sequences" / s / "calib.txt")["Tr"]
        write_poses(out / f"{s}.txt", geometry.cam_from_velo(poses_velo, Tr))
        write_text(out / f"{s}_sigma.txt", "# sigma x y z [m] roll pitch yaw [rad], LiDAR frame, one line per pair\n"
                   + "".join(" ".join(f"{v:.6e}" for v in row) + "\n" for row in sig))
    return out
