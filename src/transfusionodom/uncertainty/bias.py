"""The gyro's bias, estimated from the LiDAR along a sequence (not in the paper).

With the gyro prior, the fused model's roll and pitch errors are mostly a constant per sequence (the
gyro's bias integrated over the pair), which a network that sees one pair cannot tell from motion.
The model's own ICP (``model.lidar_prior``) measures each pair's rotation without the gyro, noisy but
with a small, steady offset of its own. For pair k of a sequence the bias estimate is

    b_k = mean_{j<k} (theta(rel_j) - theta_icp_j) + c        (0 for the first ``warmup`` pairs)

with ``theta`` the small-angle rotation vector of the predicted relative rotation (the ICP's
convention, vee of the antisymmetric part: :func:`transfusionodom.geometry.small_angle`), ``c`` the
ICP's mean rotation error on the fit pairs (``theta_icp - theta_true``), and only the pairs before k
(the estimate is causal, as a streaming filter's). The corrected relative pose is ``rel_k`` with its
rotation times ``exp(-b_k)`` on the chosen axes (``calibration.bias_axes``).

The ICP's per-sequence error sums (:func:`add_icp_errors`) give ``c`` (:func:`rotation_offset`) and the
variance of an error shared by a sequence's pairs (:func:`shared_error_var`); the pass that runs the ICP
over a dataset is :func:`transfusionodom.inference.calibrate.icp_offsets`.

Why, and what limits it: docs/notes/2026-12-17-uncertainty-calibration.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from transfusionodom.axes import ROTATION_AXES
from transfusionodom.geometry import small_angle  # noqa: F401  (re-exported: the ICP's theta)

WARMUP = 50          # pairs before the first correction (5 s at 10 Hz)


def _exp(theta: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(theta).as_matrix()


@dataclass
class RotationBias:
    """Causal per-sequence bias estimate of the predicted rotations (module docstring)."""

    axes: list = field(default_factory=list)          # indices into ROTATION_AXES
    lidar_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))   # c (rad)
    warmup: int = WARMUP

    @property
    def active(self) -> bool:
        return bool(self.axes)

    def warm_rows(self, n: int) -> np.ndarray:
        """(n,) True for the pairs of one sequence (in order) that the estimate has not reached: the
        first ``warmup`` (at least the first, which has no earlier pair)."""
        return np.arange(int(n)) < max(int(self.warmup), 1)

    def estimates(self, rel: np.ndarray, theta_lidar: np.ndarray) -> np.ndarray:
        """Relative poses (N, 4, 4) and the ICP's rotations (N, 3) of one sequence in order ->
        (N, 3) the bias estimate b_k used for pair k (zero on the axes not corrected)."""
        d = small_angle(np.asarray(rel)[:, :3, :3]) - np.asarray(theta_lidar, dtype=np.float64)
        n = len(d)
        b = np.zeros((n, 3))
        if n > 1:
            b[1:] = np.cumsum(d, 0)[:-1] / np.arange(1, n)[:, None] + self.lidar_offset
        b[: self.warmup] = 0.0
        keep = np.zeros(3, bool)
        keep[list(self.axes)] = True
        b[:, ~keep] = 0.0
        return b

    def correct(self, rel: np.ndarray, theta_lidar: np.ndarray) -> np.ndarray:
        """(N, 4, 4) relative poses with the bias estimate removed from their rotations."""
        rel = np.array(rel, dtype=np.float64)
        if not self.active or not len(rel):
            return rel
        b = self.estimates(rel, theta_lidar)
        rel[:, :3, :3] = rel[:, :3, :3] @ _exp(-b)
        return rel

    def to_dict(self) -> Optional[dict]:
        if not self.active:
            return None
        return {"axes": [ROTATION_AXES[a] for a in self.axes], "lidar_offset": [float(v) for v in self.lidar_offset],
                "warmup": int(self.warmup)}

    @classmethod
    def from_dict(cls, d: Optional[dict]) -> "RotationBias":
        if not d:
            return cls()
        names = list(d.get("axes", []))
        bad = [a for a in names if a not in ROTATION_AXES]
        c = np.asarray(d.get("lidar_offset", [0, 0, 0]), dtype=np.float64)
        if bad or c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"rotation_bias needs axes among {', '.join(ROTATION_AXES)} "
                             "and 3 finite lidar_offset values")
        return cls([ROTATION_AXES.index(a) for a in names], c, int(d.get("warmup", WARMUP)))


class StreamingBias:
    """The same estimate one pair at a time (the streaming ``Predictor``)."""

    def __init__(self, bias: RotationBias):
        self.bias = bias
        self.reset()

    def reset(self) -> None:
        self.sum = np.zeros(3)
        self.count = 0

    def correct(self, rel: np.ndarray, theta_lidar: np.ndarray) -> np.ndarray:
        """One relative pose (4, 4) and its ICP rotation (3,) -> the corrected pose; updates the sums."""
        rel = np.array(rel, dtype=np.float64)
        if not self.bias.active:
            return rel
        d = small_angle(rel[:3, :3]) - np.asarray(theta_lidar, dtype=np.float64)
        if self.count >= max(self.bias.warmup, 1):
            b = np.zeros(3)
            axes = list(self.bias.axes)
            b[axes] = (self.sum / self.count + self.bias.lidar_offset)[axes]
            rel[:3, :3] = rel[:3, :3] @ _exp(-b)
        self.sum += d
        self.count += 1
        return rel


def fit_rotation_bias(theta_lidar: np.ndarray, rel_true: np.ndarray, axes, warmup: int = WARMUP,
                      lidar_offset: Optional[np.ndarray] = None) -> RotationBias:
    """The ICP's mean rotation error ``c`` on fit pairs ((N, 3) ICP rotations, (N, 4, 4) true relative
    poses), or ``lidar_offset`` when given (:func:`transfusionodom.inference.calibrate.icp_offsets`), and
    the axes to correct (names or indices)."""
    idx = axis_indices(axes)
    if lidar_offset is not None:
        return RotationBias(idx, np.asarray(lidar_offset, dtype=np.float64), int(warmup))
    err = np.asarray(theta_lidar, dtype=np.float64) - small_angle(np.asarray(rel_true)[:, :3, :3])
    c = err.mean(0) if len(err) else np.zeros(3)
    return RotationBias(idx, c, int(warmup))


def add_icp_errors(out: dict, motion: np.ndarray, rel_true: np.ndarray, seqs) -> dict:
    """Add pairs to ``out``, per sequence ``(n, sum, sum of squares)`` of the ICP's component error
    ``[t_icp - t_true, theta_icp - theta_true]`` (6,) (m, rad); ``out`` is changed in place and
    returned. ``motion`` (N, 6) the ICP's ``[t, theta]``, ``rel_true`` (N, 4, 4), ``seqs`` N names."""
    T = np.asarray(rel_true, dtype=np.float64)
    m = np.asarray(motion, dtype=np.float64)
    err = np.concatenate([m[:, :3] - T[:, :3, 3], m[:, 3:] - small_angle(T[:, :3, :3])], 1)
    seqs = [str(v) for v in seqs]
    for q in dict.fromkeys(seqs):
        e = err[[i for i, v in enumerate(seqs) if v == q]]
        n, s1, s2 = out.get(q, (0, np.zeros(6), np.zeros(6)))
        out[q] = (n + len(e), s1 + e.sum(0), s2 + (e ** 2).sum(0))
    return out


def axis_indices(axes) -> list[int]:
    """Rotation axes as names (roll, pitch, yaw) or indices -> indices 0-2."""
    return [ROTATION_AXES.index(a) if isinstance(a, str) else int(a) for a in axes]


def rotation_offset(stats: dict[str, tuple]) -> tuple[np.ndarray, int]:
    """The pooled mean rotation error (3,) and the number of pairs of :func:`add_icp_errors`' sums."""
    n = sum(v[0] for v in stats.values())
    total = sum((v[1] for v in stats.values()), np.zeros(6))
    return total[3:] / max(n, 1), n


def shared_error_var(stats: dict[str, tuple], removed=()) -> np.ndarray:
    """(6,) the second moment of a sequence's mean error per component, less what the sampling noise
    of each mean explains (at least 0), from :func:`add_icp_errors`' sums: the variance of an
    error shared by all pairs of an unseen sequence. About 0 (the pooled mean counts: nothing removes
    it), except on the rotation axes in ``removed`` (indices 0-2, the bias estimate's, whose pooled mean
    ``c`` is removed), where it is the variance between the sequences. Zeros with fewer than 3."""
    rows = [(n, s1 / n, s2 / n - (s1 / n) ** 2) for n, s1, s2 in stats.values() if n > 1]
    if len(rows) < 3:
        return np.zeros(6)
    means = np.stack([r[1] for r in rows])
    noise = np.mean([r[2] / r[0] for r in rows], 0)
    centred = np.zeros(6, bool)
    centred[[3 + int(a) for a in removed]] = True
    moment = np.where(centred, means.var(0, ddof=1), (means ** 2).mean(0))
    return np.maximum(moment - noise, 0.0)
