"""Trajectory error metrics (pure NumPy, no files): KITTI t_rel / r_rel, ATE, RPE, Umeyama.

All poses are (N, 4, 4) float64 transforms of one frame in the frame of frame 0 (for KITTI: the
cam0 of each frame in the cam0 of frame 0), ground truth and prediction indexed alike.

KITTI relative metrics follow the official odometry devkit (``evaluate_odometry.cpp``):

- path distance ``dist[i]`` = summed ground-truth translation steps up to frame i;
- start frames ``0, step, 2 step, ...`` (``step`` = 10), lengths 100, 200, ..., 800 m;
- a segment ``(first, L)`` ends at the first frame ``last`` with ``dist[last] > dist[first] + L``
  (strictly); segments running past the end are dropped;
- ``E = inv(inv(P_first) P_last) @ inv(G_first) G_last``; rotation error
  ``acos(clamp((trace(R_E) - 1) / 2, -1, 1)) / L`` (rad/m), translation error ``|t_E| / L``;
- a sequence's (and the pooled "all") figure is the mean over all its (first, L) segments.

Reported units: ``t_rel`` in percent (100 * m/m), ``r_rel`` in degrees per 100 m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

KITTI_LENGTHS: tuple[float, ...] = (100, 200, 300, 400, 500, 600, 700, 800)
KITTI_STEP = 10
RAD2DEG = 180.0 / np.pi


# --------------------------------------------------------------------------- small helpers


def _as_poses(poses, name: str) -> np.ndarray:
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (N, 4, 4) transforms, got shape {P.shape}")
    return P


def relative(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``inv(A) @ B`` for stacks (..., 4, 4) (general inverse, like the devkit)."""
    return np.linalg.solve(A, B)


def rotation_angle_devkit(R: np.ndarray) -> np.ndarray:
    """Devkit rotation error: ``acos(clamp((trace(R) - 1) / 2, -1, 1))`` rad. (..., 3, 3) -> (...)."""
    d = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) accurate at every angle: ``atan2(|axis part|, cos part)``.

    Used for the frame-to-frame RPE, where angles are tiny and ``acos`` of a number near 1
    loses precision (an angle below ~1e-8 rad comes out as 0).
    """
    s = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                        R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(np.linalg.norm(s, axis=-1), c)


def path_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path distance (m) along the translations: (N, 4, 4) -> (N,), ``dist[0] = 0``."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def kitti_segments(dist: np.ndarray, lengths=KITTI_LENGTHS, step: int = KITTI_STEP):
    """The devkit's segments: arrays ``(first, last, length)`` over every start and length.

    ``first`` runs over ``0, step, ...``; for each length ``last`` is the first frame whose path
    distance exceeds ``dist[first] + length`` strictly; segments with no such frame are dropped.
    Ordered like the devkit (start-major, then length).
    """
    lengths = np.asarray(lengths, dtype=np.float64)
    firsts = np.arange(0, len(dist), step)
    first = np.repeat(firsts, len(lengths))            # (S*L,)
    length = np.tile(lengths, len(firsts))             # (S*L,)
    # dist is non-decreasing: side="right" gives the first index with dist > value.
    last = np.searchsorted(dist, dist[first] + length, side="right")
    keep = last < len(dist)
    return first[keep], last[keep], length[keep]


# --------------------------------------------------------------------------- Umeyama / ATE


def umeyama_se3(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid ``(R, t)`` minimising ``sum |R src_i + t - dst_i|^2`` (Umeyama 1991, no scale).

    ``src``, ``dst``: (N, 3). Degenerate inputs are handled: with a single point (or all points
    equal) ``R = I``; with collinear points the rotation about the line is not determined and
    any minimiser is returned (the residual is the same), always a proper rotation (det +1).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)                        # (3, 3)
    U, S, Vt = np.linalg.svd(cov)
    scale = max(1.0, float(np.abs(xs).max(initial=0.0)), float(np.abs(xd).max(initial=0.0)))
    if S[0] <= 1e-12 * scale * scale:                 # no spread: translation only
        R = np.eye(3)
    else:
        D = np.eye(3)
        if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # reflection: flip the weakest direction
            D[2, 2] = -1.0
        R = U @ D @ Vt
    t = mu_d - R @ mu_s
    return R, t


def ate_rmse(gt_xyz: np.ndarray, pred_xyz: np.ndarray, align: bool) -> float:
    """Absolute trajectory error RMSE (m) of positions (N, 3), optionally after SE(3) Umeyama."""
    if len(gt_xyz) == 0:
        return float("nan")
    p = pred_xyz
    if align:
        R, t = umeyama_se3(pred_xyz, gt_xyz)
        p = pred_xyz @ R.T + t
    return float(np.sqrt(np.mean(np.sum((p - gt_xyz) ** 2, axis=1))))


# --------------------------------------------------------------------------- one sequence


@dataclass
class SequenceErrors:
    """Every per-segment and per-frame error of one sequence (the arrays plots are made from).

    Segment arrays (K,): ``first``, ``last`` frame, nominal ``length`` (m), ``t_err`` (m/m),
    ``r_err`` (rad/m). RPE arrays (M,): ``rpe_frame`` (frame i of pair i -> i+1),
    ``rpe_trans`` (m), ``rpe_rot`` (rad). ``skipped_segments``: devkit segments not counted
    because a prediction for one of their two ends is missing (13-number form).
    """

    first: np.ndarray
    last: np.ndarray
    length: np.ndarray
    t_err: np.ndarray
    r_err: np.ndarray
    rpe_frame: np.ndarray
    rpe_trans: np.ndarray
    rpe_rot: np.ndarray
    ate_rmse: float
    ate_rmse_aligned: float
    n_gt: int
    n_pred: int
    skipped_segments: int = 0
    lengths: tuple = field(default=KITTI_LENGTHS)


def sequence_errors(gt_poses, pred_poses, pred_indices=None, lengths=KITTI_LENGTHS,
                    step: int = KITTI_STEP) -> SequenceErrors:
    """Compute all errors of one sequence, vectorised.

    Args:
        gt_poses: (N, 4, 4) ground truth.
        pred_poses: (N, 4, 4) prediction, or (M, 4, 4) with ``pred_indices``.
        pred_indices: (M,) strictly increasing frame indices in [0, N) of the predicted poses
            (KITTI's 13-number form); segments and RPE pairs need both ends present, ATE uses
            the present frames.
        lengths: segment lengths (m); step: frames between segment starts.
    Raises:
        ValueError: shapes that do not match (the CLI checks files before calling).
    """
    G = _as_poses(gt_poses, "gt_poses")
    P_in = _as_poses(pred_poses, "pred_poses")
    n = len(G)
    if pred_indices is None:
        if len(P_in) != n:
            raise ValueError(f"prediction has {len(P_in)} poses, ground truth {n}")
        present = np.ones(n, dtype=bool)
        P = P_in
    else:
        idx = np.asarray(pred_indices, dtype=np.int64)
        if idx.shape != (len(P_in),):
            raise ValueError("pred_indices must have one index per predicted pose")
        if len(idx) and (idx.min() < 0 or idx.max() >= n or np.any(np.diff(idx) <= 0)):
            raise ValueError(f"pred_indices must be strictly increasing in [0, {n})")
        present = np.zeros(n, dtype=bool)
        present[idx] = True
        P = np.tile(np.eye(4), (n, 1, 1))
        P[idx] = P_in

    # KITTI relative errors over the devkit's segments.
    dist = path_distances(G)
    first, last, length = kitti_segments(dist, lengths, step)
    both = present[first] & present[last]
    skipped = int((~both).sum())
    first, last, length = first[both], last[both], length[both]
    dG = relative(G[first], G[last])                   # (K, 4, 4)
    dP = relative(P[first], P[last])                   # (K, 4, 4)
    E = relative(dP, dG)                               # inv(dP) @ dG
    t_err = np.linalg.norm(E[:, :3, 3], axis=1) / length
    r_err = rotation_angle_devkit(E[:, :3, :3]) / length

    # Frame-to-frame RPE over pairs with both frames present.
    pair = np.nonzero(present[:-1] & present[1:])[0]
    Ef = relative(relative(P[pair], P[pair + 1]), relative(G[pair], G[pair + 1]))
    rpe_trans = np.linalg.norm(Ef[:, :3, 3], axis=1)
    rpe_rot = rotation_angle(Ef[:, :3, :3])

    gt_xyz, pred_xyz = G[present, :3, 3], P[present, :3, 3]
    return SequenceErrors(
        first=first, last=last, length=length, t_err=t_err, r_err=r_err,
        rpe_frame=pair, rpe_trans=rpe_trans, rpe_rot=rpe_rot,
        ate_rmse=ate_rmse(gt_xyz, pred_xyz, align=False),
        ate_rmse_aligned=ate_rmse(gt_xyz, pred_xyz, align=True),
        n_gt=n, n_pred=int(present.sum()), skipped_segments=skipped,
        lengths=tuple(float(v) for v in lengths),
    )


# --------------------------------------------------------------------------- summaries


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if len(x) else float("nan")


def relative_summary(errs: list[SequenceErrors]) -> dict:
    """Pooled KITTI relative errors of one or more sequences (mean over all their segments).

    Returns ``t_rel`` (%), ``r_rel`` (deg/100 m), ``segments``, ``skipped_segments`` and
    ``per_length`` {"100": {"t_rel", "r_rel", "segments"}, ...}. NaN where there are no
    segments (a sequence shorter than the shortest length).
    """
    t = np.concatenate([e.t_err for e in errs]) if errs else np.zeros(0)
    r = np.concatenate([e.r_err for e in errs]) if errs else np.zeros(0)
    L = np.concatenate([e.length for e in errs]) if errs else np.zeros(0)
    lengths = errs[0].lengths if errs else KITTI_LENGTHS
    per_length = {}
    for length in lengths:
        m = L == length
        per_length[f"{length:g}"] = {"t_rel": 100.0 * _mean(t[m]), "r_rel": 100.0 * RAD2DEG * _mean(r[m]),
                                     "segments": int(m.sum())}
    return {
        "t_rel": 100.0 * _mean(t),
        "r_rel": 100.0 * RAD2DEG * _mean(r),
        "segments": int(len(t)),
        "skipped_segments": int(sum(e.skipped_segments for e in errs)),
        "per_length": per_length,
    }


def rpe_summary(errs: list[SequenceErrors]) -> dict:
    """Frame-to-frame RPE pooled over the given sequences: mean and RMSE, m and degrees."""
    t = np.concatenate([e.rpe_trans for e in errs]) if errs else np.zeros(0)
    r = np.concatenate([e.rpe_rot for e in errs]) * RAD2DEG if errs else np.zeros(0)
    return {"rpe_trans_mean": _mean(t), "rpe_trans_rmse": _rms(t),
            "rpe_rot_mean_deg": _mean(r), "rpe_rot_rmse_deg": _rms(r), "rpe_pairs": int(len(t))}


def summarize_sequence(e: SequenceErrors) -> dict:
    """The metrics.json entry of one sequence (floats, NaN where undefined)."""
    out = relative_summary([e])
    out.update({"ate_rmse": e.ate_rmse, "ate_rmse_aligned": e.ate_rmse_aligned})
    out.update(rpe_summary([e]))
    out.update({"poses_gt": e.n_gt, "poses_pred": e.n_pred})
    return out


def evaluate_sequence(gt_poses, pred_poses, pred_indices=None, lengths=KITTI_LENGTHS,
                      step: int = KITTI_STEP) -> dict:
    """All metrics of one sequence as a dict (the shape of one metrics.json sequence entry).

    Keys: ``t_rel`` (%), ``r_rel`` (deg/100 m), ``segments``, ``skipped_segments``,
    ``per_length``, ``ate_rmse``, ``ate_rmse_aligned`` (m), ``rpe_trans_mean``,
    ``rpe_trans_rmse`` (m), ``rpe_rot_mean_deg``, ``rpe_rot_rmse_deg`` (deg), ``rpe_pairs``,
    ``poses_gt``, ``poses_pred``. See :func:`sequence_errors` for the arguments.
    """
    return summarize_sequence(sequence_errors(gt_poses, pred_poses, pred_indices, lengths, step))
