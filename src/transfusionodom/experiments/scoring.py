"""Scoring a case: poses read back, KITTI t_rel / r_rel, ATE, attitude and RPE summarised.

- :func:`load_gt` / :func:`load_pred`: ``{seq: (N, 4, 4)}`` cam0 poses of a dataset / a prediction folder.
- :func:`summarize`: pooled and per-sequence metrics (t_rel %, r_rel deg/100 m, ATE m, RPE m / deg).
- :func:`per_frame_rotation_error_deg`: every pair's rotation error (deg), for box plots.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from transfusionodom.evaluation.evaluate import evaluate_poses
from transfusionodom.evaluation.metrics import rotation_angle, sequence_errors
from transfusionodom.io.formats import read_poses


def load_gt(data: Path, seqs: Sequence[str]) -> dict[str, np.ndarray]:
    return {s: read_poses(Path(data) / "poses" / f"{s}.txt")[0] for s in seqs}


def load_pred(pred_dir: Path, seqs: Sequence[str]) -> dict[str, np.ndarray]:
    return {s: read_poses(Path(pred_dir) / f"{s}.txt")[0] for s in seqs}


def attitude_rmse_deg(gt: np.ndarray, pred: np.ndarray) -> float:
    """RMS over frames of the absolute rotation error angle (deg), both trajectories from the identity."""
    R = np.einsum("nji,njk->nik", gt[:, :3, :3], pred[:, :3, :3])
    return float(np.degrees(np.sqrt(np.mean(rotation_angle(R) ** 2))))


def summarize(gts: dict, preds: dict) -> dict:
    """t_rel / r_rel pooled over the sequences, ATE (raw, m), attitude RMSE (deg), RPE; per sequence too."""
    res = evaluate_poses(gts, {"m": preds}, plots=False)["methods"]["m"]
    out = {"all": {k: res["all"][k] for k in ("t_rel", "r_rel", "segments", "rpe_trans_rmse", "rpe_rot_rmse_deg")}}
    ates = [res["sequences"][s]["ate_rmse"] for s in gts]
    atts = [attitude_rmse_deg(gts[s], preds[s]) for s in gts]
    out["all"]["ate_rmse"] = float(np.mean(ates))
    out["all"]["attitude_rmse_deg"] = float(np.mean(atts))
    out["sequences"] = {}
    for s, att in zip(gts, atts):
        e = res["sequences"][s]
        out["sequences"][s] = {k: e[k] for k in ("t_rel", "r_rel", "segments", "ate_rmse", "rpe_trans_rmse",
                                                 "rpe_rot_rmse_deg")}
        out["sequences"][s]["attitude_rmse_deg"] = att
    return out


def per_frame_rotation_error_deg(gts: dict, preds: dict) -> np.ndarray:
    """Frame-to-frame rotation error (deg) of every pair of every sequence, concatenated."""
    return np.concatenate([np.degrees(sequence_errors(gts[s], preds[s]).rpe_rot) for s in gts])

