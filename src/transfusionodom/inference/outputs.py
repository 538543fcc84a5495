"""The uncertainty files ``tfodom predict`` writes beside ``NN.txt``, and reading them back.

- ``NN_sigma.txt``: one line per pair i (frames i -> i+1), the six standard deviations of x, y, z (m)
  and roll, pitch, yaw (rad) of the relative pose, LiDAR frame, after a ``#`` header naming the
  columns: **calibrated**, the raw ``exp(s_a / 2)`` through the checkpoint's per-axis map
  (:mod:`transfusionodom.uncertainty.calibration`; the identity for an uncalibrated checkpoint or an
  ONNX model);
- ``NN_sigma_raw.txt``: the same for the raw network sigmas ``exp(s / 2)``;
- ``NN_cov.txt``, ``NN_traj_cov.txt``, ``NN_traj_sigma.txt``: the per-pair diagonal covariances
  (calibrated), the chained trajectory covariances and position sigmas
  (:mod:`transfusionodom.uncertainty.covariance` defines the formats and conventions).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from transfusionodom import geometry
from transfusionodom.axes import AXES
from transfusionodom.errors import UserError, first_line
from transfusionodom.uncertainty import covariance
from transfusionodom.uncertainty.calibration import IDENTITY
from transfusionodom.uncertainty.turn_rate import pair_yaw

SIGMA_HEADER = ("# predicted standard deviations of each relative pose (pair i: frame i -> i+1), LiDAR frame\n"
                "# sigma_x[m] sigma_y[m] sigma_z[m] sigma_roll[rad] sigma_pitch[rad] sigma_yaw[rad]\n")
RAW_NOTE = "# raw network sigmas exp(s/2), before the checkpoint's calibration (NN_sigma.txt holds the calibrated ones)\n"
CAL_NOTE = "# calibrated, {method}: sigma / raw sigma per axis = {factors}\n"


def sigma_text(s: np.ndarray, note: str = "") -> str:
    """Log-variances (M, 6) -> the NN_sigma.txt text (header + one line of six sigmas per pair);
    ``note``: extra ``#`` header lines."""
    sig = np.exp(0.5 * np.asarray(s, dtype=np.float64))
    return SIGMA_HEADER + note + "".join(" ".join(f"{v:.6e}" for v in row) + "\n" for row in sig)


def uncertainty_texts(seq: str, rel: np.ndarray, s_raw: np.ndarray, calibration=None,
                      icp_sigma: Optional[np.ndarray] = None) -> dict[str, str]:
    """The uncertainty files of one sequence: ``{file name: text}``.

    Args:
        rel: predicted relative poses (M, 4, 4), LiDAR frame.
        s_raw: raw (bounded) log-variances (M, 6).
        calibration: a :class:`~transfusionodom.uncertainty.calibration.Calibration` (None: identity).
        icp_sigma: (M, 6) the ICP's Gauss-Newton sigmas, for a calibration that reads them.
    """
    cal = calibration or IDENTITY
    # the pairs the bias estimate has not reached (only where it ran: the ICP's output is there)
    warm = cal.warm_rows(len(rel)) if icp_sigma is not None else None
    yaw = pair_yaw(rel) if cal.needs_yaw else None        # the turn term's feature
    s_cal = cal.apply_log_var(np.asarray(s_raw, dtype=np.float64), icp_sigma, warm, yaw)
    var = np.exp(s_cal)                                   # (M, 6) m^2, rad^2
    P = covariance.propagate(rel, var, bias_cov=cal.sequence_var)   # (M+1, 6, 6)
    poses = geometry.chain(rel) if len(rel) else np.eye(4)[None]
    factors = " ".join(f"{a} {lo:.4g}" if lo == hi else f"{a} {lo:.4g}..{hi:.4g}"
                       for a, (lo, hi) in zip(AXES, cal.factors()))
    return {f"{seq}_sigma.txt": sigma_text(s_cal, CAL_NOTE.format(method=cal.method, factors=factors)),
            f"{seq}_sigma_raw.txt": sigma_text(s_raw, RAW_NOTE),
            f"{seq}_cov.txt": covariance.pair_cov_text(var),
            f"{seq}_traj_cov.txt": covariance.traj_cov_text(P),
            f"{seq}_traj_sigma.txt": covariance.traj_sigma_text(covariance.position_sigmas(poses, P))}


def read_sigmas(path: str | Path, n_pairs: int | None = None) -> np.ndarray:
    """Read ``NN_sigma.txt``: one line per pair, six standard deviations (x, y, z, roll, pitch, yaw).

    Lines starting with ``#`` are comments; a seventh leading column (pair index) is dropped.
    Units: metres and radians, LiDAR frame (:func:`sigma_text`'s format). ``n_pairs``: the number of
    lines expected (None: any).
    """
    path = Path(path)
    if not path.is_file():
        raise UserError("sigma file not found (run tfodom predict, which writes NN_sigma.txt)", path)
    try:
        s = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    except ValueError as exc:
        raise UserError(f"not a table of numbers ({first_line(exc)})", path) from None
    if s.shape[1] == 7:
        s = s[:, 1:]
    if s.shape[1] != 6:
        raise UserError(f"expected 6 sigmas per line (x y z roll pitch yaw), got {s.shape[1]}", path)
    if n_pairs is not None and len(s) != n_pairs:
        raise UserError(f"{len(s)} sigma lines but the trajectory has {n_pairs} pairs", path)
    if np.any(~np.isfinite(s)) or np.any(s <= 0):
        raise UserError("sigmas must be finite and positive", path)
    return s
