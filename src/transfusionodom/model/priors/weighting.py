"""Rotation priors weighted by their own uncertainty (``model.prior_fusion=inverse_variance``; not in
the paper): per pair and per axis, the ICP's rotation and the gyro's count in proportion to their
inverse variances, instead of by gains fixed on the training motion.

- The ICP's variance is its Gauss-Newton variance (``priors.icp.projective_icp(with_sigma=True)``: the
  residuals' variance times the inverse normal matrix), times one fitted scale per axis: it is large
  where the scene leaves an axis unconstrained, so a degenerate pair leans on the gyro.
- The gyro's variance and bias are those of its disagreement with the ICP,
  ``d = theta_icp - beta * theta_gyro``, over the pairs of a recording (:func:`gyro_stats`): the median
  of d is the bias, and the robust spread of d less the ICP's own variance is the gyro's variance.
  Estimated from the recording being predicted (no ground truth needed), they follow the IMU at hand:
  a 10 Hz, late or rotated IMU disagrees more and counts less, so it does not override a better ICP.

Everything here is elementwise torch, so it runs under any autocast and exports to ONNX.
"""

from __future__ import annotations

import torch

PRIOR_FUSIONS = ("gain", "inverse_variance")
MAD_TO_SIGMA = 1.4826                 # a Gaussian's sigma over its median absolute deviation
VAR_FLOOR = 1e-12                     # rad^2: no source is ever given infinite weight
MIN_PAIRS = 20                        # fewer pairs than this give no estimate (the model's own is kept)


def fuse_rotation(theta_icp: torch.Tensor, var_icp: torch.Tensor, theta_gyro: torch.Tensor,
                  var_gyro: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3) ICP rotation and its variance, (N, 3) gyro rotation (bias-corrected, LiDAR axes) and its
    variance (3,) or (N, 3) -> (N, 3) inverse-variance mean and (N, 3) the ICP's weight in [0, 1]."""
    var_icp = var_icp.clamp_min(VAR_FLOOR)
    var_gyro = var_gyro.clamp_min(VAR_FLOOR)
    w = var_gyro / (var_gyro + var_icp)
    return w * theta_icp + (1.0 - w) * theta_gyro, w


def robust_location_scale(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, k) -> (k,) median and (k,) MAD-based standard deviation of each column."""
    med = x.median(dim=0).values
    return med, MAD_TO_SIGMA * (x - med).abs().median(dim=0).values


def gyro_stats(theta_icp: torch.Tensor, var_icp: torch.Tensor, theta_gyro: torch.Tensor,
               floor: float = VAR_FLOOR) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The gyro's bias and variance per axis from its disagreement with the ICP over one recording.

    ``theta_icp`` (N, 3), ``var_icp`` (N, 3) its scaled Gauss-Newton variance, ``theta_gyro`` (N, 3)
    already in the LiDAR's axes and scale -> ((3,) bias to add to the gyro, (3,) its variance), or None
    with fewer than :data:`MIN_PAIRS` pairs. Robust (median, MAD), so pairs where the ICP failed do not
    move it; the variance is the spread of the disagreement less the ICP's median variance, floored."""
    if theta_icp.shape[0] < MIN_PAIRS:
        return None
    d = (theta_icp - theta_gyro).double()
    bias, spread = robust_location_scale(d)
    var = (spread * spread - var_icp.double().median(dim=0).values).clamp_min(floor)
    return bias.to(theta_icp.dtype), var.to(theta_icp.dtype)


def median_ratio_scale(error: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """(N, k) errors and (N, k) predicted variances -> (k,) the factor that makes ``error^2 / (s var)``
    have the median of a chi-square with one degree of freedom (0.4549): a variance scale that pairs
    with large errors (failed registrations) do not set."""
    ratio = (error.double() ** 2) / var.double().clamp_min(VAR_FLOOR)
    return (ratio.median(dim=0).values / 0.4549).to(error.dtype)
