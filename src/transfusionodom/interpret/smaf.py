"""SMAF masks against the motion (paper Fig. 8a): per-layer mask means, yaw rates, turns.

- :func:`smaf_means`: spatial mean of each layer's vertex / normal mask, (N, layers, 2).
- :func:`yaw_rates` / :func:`turning_spans`: GT yaw rate (rad/s) of each pair; runs of turning pairs.
- :func:`smaf_figure`: the masks against the frame index, turns shaded (Fig. 8a).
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


def smaf_figure(frames: np.ndarray, means: np.ndarray, yaw_rate: np.ndarray | None, turning: np.ndarray | None,
                threshold_deg: float, title: str):
    """Fig. 8a: mean vertex and normal SMAF mask per layer against the frame index, turns shaded.

    Args:
        frames: (N,) frame index of each pair.
        means: (N, layers, 2) from :func:`smaf_means` ([..., 0] vertex, [..., 1] normal).
        yaw_rate: (N,) GT yaw rate, rad/s, or None; drawn in a bottom panel.
        turning: (N,) bool, |yaw rate| above ``threshold_deg`` deg/s.
    """
    import matplotlib.pyplot as plt

    L = means.shape[1]
    rows = L + (yaw_rate is not None)
    fig, axs = plt.subplots(rows, 1, figsize=(10, 1.9 * rows + 0.8), sharex=True, squeeze=False)
    axs = axs.ravel()
    spans = turning_spans(turning) if turning is not None else []

    def shade(ax):
        for k, (a, b) in enumerate(spans):
            ax.axvspan(frames[a] - 0.5, frames[b - 1] + 0.5, color="tab:orange", alpha=0.2, lw=0,
                       label=f"turning (|yaw rate| > {threshold_deg:g}°/s)" if k == 0 else None)

    for l in range(L):
        ax = axs[l]
        shade(ax)
        ax.plot(frames, means[:, l, 0], color="tab:blue", lw=1.2, label="vertex mask $M_{vertex}$")
        ax.plot(frames, means[:, l, 1], color="tab:green", lw=1.2, label="normal mask $M_{normal}$")
        ax.set_ylabel(f"layer {l + 1}\nmean mask")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=7, ncol=3)
    if yaw_rate is not None:
        ax = axs[-1]
        shade(ax)
        ax.plot(frames, np.degrees(yaw_rate), color="k", lw=1.0)
        ax.axhline(threshold_deg, color="tab:orange", ls="--", lw=0.8)
        ax.axhline(-threshold_deg, color="tab:orange", ls="--", lw=0.8)
        ax.set_ylabel("GT yaw rate\n[deg/s]")
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("frame index")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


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
    written += plots.save(smaf_figure(frames, means, yr if has_gt else None, turning, turn_threshold_deg,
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
