"""Relative poses and their six components, the quantities the sigmas are predicted for.

``c = [x, y, z, roll, pitch, yaw]``: translation (m) and the Euler angles of docs/ARCHITECTURE.md's
convention (rad), in :data:`transfusionodom.axes.AXES` order.
"""

from __future__ import annotations

import numpy as np
import torch

from transfusionodom.geometry import matrix_to_euler


def wrap_angles(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def relative_poses(poses: np.ndarray) -> np.ndarray:
    """f2f poses ``inv(T_i) @ T_{i+1}``: (N, 4, 4) -> (N-1, 4, 4)."""
    poses = np.asarray(poses, dtype=np.float64)
    return np.linalg.inv(poses[:-1]) @ poses[1:]


def pose_components(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 6): translation (m) and roll, pitch, yaw (rad), ARCHITECTURE.md's Euler convention."""
    T = np.asarray(T, dtype=np.float64)
    eul = matrix_to_euler(torch.as_tensor(T[..., :3, :3])).numpy()
    return np.concatenate([T[..., :3, 3], eul], axis=-1)


def pair_errors(rel_pred: np.ndarray, rel_gt: np.ndarray) -> np.ndarray:
    """Per-axis error (..., 6) of relative poses (..., 4, 4): translation (m) and wrapped Euler
    angles (rad), prediction minus ground truth (the quantities the sigmas are predicted for)."""
    d = pose_components(rel_pred) - pose_components(rel_gt)
    d[..., 3:] = wrap_angles(d[..., 3:])
    return d


def relative_errors(pred_velo: np.ndarray, gt_velo: np.ndarray) -> np.ndarray:
    """Per-axis f2f error (N-1, 6) of two trajectories given in the LiDAR frame.

    Translation in metres, Euler angles in radians (wrapped); prediction minus ground truth.
    """
    pred_velo = np.asarray(pred_velo, dtype=np.float64)
    gt_velo = np.asarray(gt_velo, dtype=np.float64)
    if pred_velo.shape != gt_velo.shape:
        raise ValueError(f"trajectories differ in length: {pred_velo.shape} vs {gt_velo.shape}")
    return pair_errors(relative_poses(pred_velo), relative_poses(gt_velo))
