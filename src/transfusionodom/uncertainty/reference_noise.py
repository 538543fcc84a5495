"""Who carries a pair's error: the three-cornered hat on per-pair motions, the reference included.

A frame-to-frame error against a ground truth is the estimate's error minus the ground truth's own. Where
the reference is a GPS/INS (a KITTI raw drive's OXTS), its per-pair noise can be as large as a good
odometry's, and then no sigma of the odometry alone can cover the errors measured against it. Three
estimates of the same pairs whose errors are independent separate the three noises (the three-cornered
hat of clock metrology): with ``v_AB`` the mean square of the per-axis difference of A and B,

    s_A^2 = (v_AB + v_AC - v_BC) / 2,   and the same for B and C.

Per axis, components as :func:`transfusionodom.uncertainty.poses.pair_errors` gives them (x, y, z in m,
roll, pitch, yaw in rad; the LiDAR frame). Mean squares, not variances: a constant error counts.

Contract and limits:

- :func:`hat_variances` takes three (N, 4, 4) relative-pose arrays of the same pairs and returns (3, 6)
  mean squares, which can come out negative where an estimate's share is below the sampling noise of the
  others' (a short drive, 20 pairs, resolves an axis to tens of per cent); :func:`hat_sd` turns them into
  standard deviations with NaN there;
- an error that two of the three share (two LiDAR odometries on the same distorted scans; a gyro and the
  GPS/INS that holds the same gyro) cancels in their difference and is assigned to the third;
- :func:`with_reference` adds a reference's per-pair sd to an estimate's sigmas in quadrature: what the
  errors *measured against that reference* should follow if the sigmas are right for the estimate itself
  (its own error and the reference's independent). Unresolved (NaN) axes add nothing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transfusionodom.geometry import velo_from_cam
from transfusionodom.io.formats import read_poses
from transfusionodom.uncertainty.poses import pair_errors, relative_poses


def hat_variances(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Three (N, 4, 4) estimates of the same N relative motions -> (3, 6) per-axis mean squares of each
    one's own error (rows a, b, c; module docstring)."""
    if not (len(a) == len(b) == len(c)) or len(a) < 2:
        raise ValueError(f"three estimates of the same pairs (>= 2) are needed, got {len(a)}, {len(b)}, {len(c)}")
    v_ab, v_ac, v_bc = ((pair_errors(x, y) ** 2).mean(0) for x, y in ((a, b), (a, c), (b, c)))
    return 0.5 * np.stack([v_ab + v_ac - v_bc, v_ab + v_bc - v_ac, v_ac + v_bc - v_ab])


def hat_sd(var: np.ndarray) -> np.ndarray:
    """Mean squares -> standard deviations, NaN where the mean square came out negative (unresolved)."""
    var = np.asarray(var, dtype=np.float64)
    return np.where(var >= 0, np.sqrt(np.abs(var)), np.nan)


def who_errs(gt_file: Path, pred_a: Path, pred_b: Path, Tr: np.ndarray) -> np.ndarray:
    """(3, 6) per-pair standard deviations of the errors of two predictions (``NN.txt`` files, cam0 frame
    where ``Tr`` maps the LiDAR into cam0) and of the ground truth ``gt_file`` (same frame), rows
    pred_a, pred_b, ground truth (:func:`hat_sd`)."""
    rel = [relative_poses(velo_from_cam(read_poses(p)[0], Tr)) for p in (pred_a, pred_b, gt_file)]
    return hat_sd(hat_variances(*rel))


def with_reference(sigmas: np.ndarray, reference_sd: np.ndarray) -> np.ndarray:
    """(N, 6) sigmas of an estimate and the (6,) per-pair sd of the reference it is scored against ->
    the (N, 6) sd of the measured errors, ``sqrt(sigma^2 + sd^2)`` (NaN sd: 0, an axis the hat left unresolved)."""
    ref = np.nan_to_num(np.asarray(reference_sd, dtype=np.float64), nan=0.0)
    if ref.shape != (6,) or np.any(ref < 0):
        raise ValueError(f"reference_sd must be 6 numbers >= 0 or NaN, got {reference_sd!r}")
    return np.sqrt(np.asarray(sigmas, dtype=np.float64) ** 2 + ref ** 2)
