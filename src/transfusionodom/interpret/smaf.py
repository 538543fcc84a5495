"""SMAF masks against the motion (paper Fig. 8a): per-layer mask means, yaw rates, turns.

- :func:`smaf_means`: spatial mean of each layer's vertex / normal mask, (N, layers, 2).
- :func:`yaw_rates` / :func:`turning_spans`: GT yaw rate (rad/s) of each pair; runs of turning pairs.
- :func:`write_smaf`: ``smaf.png`` + ``smaf.npz`` and the summary entry of ``tfodom attention``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.interpret import plots


def smaf_means(smaf_masks: list) -> np.ndarray:
    """Per-sample spatial mean of each layer's vertex and normal masks.

    ``smaf_masks``: list over layers of (mask_v, mask_n), each (N, H_l, W_l).
    Returns (N, layers, 2): [..., 0] vertex, [..., 1] normal.
    """
    return np.stack([np.stack([np.asarray(v).reshape(len(v), -1).mean(1),
                               np.asarray(n).reshape(len(n), -1).mean(1)], axis=-1)
                     for v, n in smaf_masks], axis=1)


def yaw_rates(f2f_velo: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Yaw rate (rad/s) of each pair from its GT f2f pose (LiDAR frame, z up) and duration (s)."""
    R = np.asarray(f2f_velo)[:, :3, :3]
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return yaw / np.asarray(dt, dtype=np.float64)


def turning_spans(turning: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True as half-open index spans [a, b)."""
    t = np.asarray(turning, dtype=bool).astype(np.int8)
    d = np.diff(np.concatenate([[0], t, [0]]))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def write_smaf(frames, smaf: list, yaw_rate: list, out: Path, turn_threshold_deg: float = 5.0, pdf: bool = False,
               title: str = "") -> tuple[list[Path], dict]:
    """Fig. 8a into ``out``: ``frames`` (N,) pair indices, ``smaf`` N x (layers, 2) mask means,
    ``yaw_rate`` (N,) rad/s (NaN without GT); turns are |yaw rate| above ``turn_threshold_deg``
    deg/s. Returns (files written, the summary's ``smaf`` entry)."""
    written: list[Path] = []
    frames = np.asarray(frames)
    means = np.stack(smaf)                                   # (N, layers, 2)
    yr = np.asarray(yaw_rate)
    has_gt = bool(np.all(np.isfinite(yr)))
    turning = np.abs(yr) > np.radians(turn_threshold_deg) if has_gt else None
    written += plots.save(plots.smaf_figure(frames, means, yr if has_gt else None, turning, turn_threshold_deg,
                                            f"{title}SMAF masks per layer"), out / "smaf.png", pdf)
    written.append(plots.save_npz(out / "smaf.npz", frames=frames, vertex=means[..., 0], normal=means[..., 1],
                             yaw_rate=yr, turning=np.zeros(len(frames), bool) if turning is None else turning))
    smaf_info = {"layers": int(means.shape[1]),
                 "mean_vertex": means[..., 0].mean(0).round(5).tolist(),
                 "mean_normal": means[..., 1].mean(0).round(5).tolist()}
    if turning is not None and turning.any() and (~turning).any():
        smaf_info["normal_turning_minus_straight"] = (means[turning, :, 1].mean(0)
                                                      - means[~turning, :, 1].mean(0)).round(5).tolist()
    return written, smaf_info
