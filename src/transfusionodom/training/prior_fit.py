"""The pose head's fixed parts, fitted on the training split before the first step (not learned): its
output standardisation and log-variances at the training motion (:func:`start_head_at_prior`), and with a
prior the gains of each prior column and the decoders' correction scale (:func:`fit_prior_gain`), for the
IMU as recorded and, with the gyro, as a one-sample-a-scan IMU gives it (``PoseHead.sparse_imu``).

Contract: every function reads the training windows (and the model's own priors on them) only, writes the
head's buffers in place, and is deterministic for a given dataset and model.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from torch.utils.data import Dataset

from transfusionodom import geometry
from transfusionodom.data.windows import sparse_imu_view
from transfusionodom.model.network import PRIOR_KEYS
from transfusionodom.model.priors import weighting
from transfusionodom.training.module import OdometryModule


def start_head_at_prior(module: OdometryModule, train: Optional[Dataset]) -> bool:
    """Start the pose head at the training split's mean motion, per-axis spread and matching
    log-variances (:meth:`OdometryLoss.prior`); a no-op for datasets that are not window datasets."""
    targets = getattr(train, "f2f_targets", None)
    if targets is None or not len(train):
        return False
    prior = module.criterion.prior(torch.from_numpy(targets()))
    module.model.head.set_prior(prior["translation"], prior["rotation"], prior["log_var"],
                                prior["translation_scale"], prior["rotation_scale"], prior.get("log_var_f2g"))
    gyro = getattr(module.model, "gyro", None)
    if gyro is not None and getattr(train, "normalizer", None) is not None:   # the IMU input's statistics
        gyro.set_normalizer(train.normalizer.mean, train.normalizer.std)
    if getattr(module.model.head, "prior", False):
        fit_prior_gain(module, train)
    return True


CORRECTION_MIN = 0.01     # smallest correction scale (a prior that explains 99.99 % of the variance)
PRIOR_GAIN_WINDOWS = 96     # training windows the LiDAR prior's gains are fitted on (768 pairs of ICP at
                            # 0.14 s per 32 pairs on one loaded core: ~3.4 s)


@torch.no_grad()
def fit_prior_gain(module: OdometryModule, train: Dataset, windows: int = PRIOR_GAIN_WINDOWS) -> torch.Tensor:
    """``model.lidar_prior`` / ``model.imu_prior``: start the gains at the least-squares fit of the
    training motion on the prior columns of each output axis, about the head's mean
    (``y_a - mean_a ~ sum_j alpha_j (g_j - mean_a)`` over the columns j of axis a), so the untrained
    model predicts the best linear combination of the estimates: about 1 for the ICP alone with the
    default iterations (one iteration underestimates the motion: slopes 0.4-0.7); for a rotation axis
    with both the ICP and the gyro, the mix that explains the training motion best. Clamped to [0, 3]."""
    head = module.model.head
    picks = np.unique(np.linspace(0, len(train) - 1, min(windows, len(train))).round().astype(int))
    g, y, sig = [], [], []
    for k in picks:
        sample = train[int(k)]
        ok = sample["valid"]
        priors = module.model.motion_priors(sample["inputs"])
        g.append(torch.cat([priors[k] for k in PRIOR_KEYS if k in priors], dim=1)[ok])   # (W', P)
        if "lidar_prior_sigma" in priors:
            sig.append(priors["lidar_prior_sigma"][ok])
        t, r = geometry.pose_to_representation(sample["f2f"].double(), module.criterion.cfg.f2f_rotation)
        y.append(torch.cat([t, r[..., -3:]], dim=-1).float()[ok])                  # (W', 6)
    g, y = torch.cat(g).double(), torch.cat(y).double()
    mean = torch.cat([head.t_mean, head.r_mean[-3:]]).double()
    if head.weighted:
        return _fit_weighted(head, g, torch.cat(sig).double(), y, mean)
    axes = torch.tensor(head.prior_axes)
    gain = _least_squares_gains(g, y, mean, axes)
    head.prior_gain.copy_(gain.float())
    if "gyro_prior" in priors:     # the same pairs as a one-sample-a-scan IMU gives them (PoseHead.sparse_imu)
        gyro = []
        with sparse_imu_view(train):
            for k in picks:
                sample = train[int(k)]
                gyro.append(module.model.gyro(sample["inputs"]["imu"])[sample["valid"]])
        sparse = torch.cat([g[:, :-3], torch.cat(gyro).double()], dim=1)          # the ICP's columns, then the gyro's
        head.prior_gain_sparse.copy_(_least_squares_gains(sparse, y, mean, axes).float())
        head.sparse_fitted.fill_(1.0)
    # the decoders' correction in units of what the prior leaves: residual RMS / the motion's spread
    onehot = head.prior_onehot.double()                                               # (P, 6) column -> axis
    residual = (y - mean) - ((g - mean[axes]) * gain) @ onehot                       # (N, 6)
    has = onehot.sum(0) > 0
    ratio = _correction_ratio(head, residual)
    head.correction_scale.copy_(torch.where(has, ratio, torch.ones_like(ratio)).float())
    return gain.float()


def _least_squares_gains(g: torch.Tensor, y: torch.Tensor, mean: torch.Tensor, axes: torch.Tensor) -> torch.Tensor:
    """(N, P) prior columns, (N, 6) motion, (6,) the head's mean, (P,) each column's axis -> (P,) the
    least-squares gains of each axis' columns about the mean, clamped to [0, 3]."""
    gain = torch.zeros(len(axes), dtype=torch.float64)
    for a in axes.unique().tolist():
        cols = (axes == a).nonzero()[:, 0]
        X, dy = g[:, cols] - mean[a], y[:, a] - mean[a]
        A = X.T @ X + 1e-12 * torch.eye(len(cols), dtype=X.dtype) * len(X)
        gain[cols] = torch.linalg.solve(A, X.T @ dy)
    return gain.clamp(0.0, 3.0)


def _correction_ratio(head, residual: torch.Tensor) -> torch.Tensor:
    """(N, 6) training residual after the fitted prior -> (6,) its RMS over the motion's spread per axis,
    clamped to [CORRECTION_MIN, 1]: the decoders' correction in units of what the prior leaves."""
    spread = torch.cat([head.t_scale, head.r_scale[-3:]]).double()
    return (residual.pow(2).mean(0).sqrt() / spread.clamp_min(1e-12)).clamp(CORRECTION_MIN, 1.0)


def _slope(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(N, k) x, (N, k) y, both about a mean -> (k,) least-squares slopes of y on x, clamped to [0, 3]."""
    return ((x * y).sum(0) / (x * x).sum(0).clamp_min(1e-24)).clamp(0.0, 3.0)


def _fit_weighted(head, g: torch.Tensor, sigma: torch.Tensor, y: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """``model.prior_fusion=inverse_variance``'s fit on the training pairs (``priors.weighting``): the scale of the ICP's Gauss-Newton variance, the
    gyro's bias and variance from its disagreement with the ICP (as at run time, where they are estimated
    again on each recording), the gains alpha of [t_icp, fused rotation], the decoders' view of the ICP's
    sigmas and the correction scale."""
    # the gyro's gain is one number for its three axes (it stands for the true scan interval over the
    # nominal 0.1 s), the least-squares slope on the axis that turns most: on roll and pitch, where the
    # gyro's noise is as large as the motion, a slope would shrink towards 0
    axis = 3 + int((y[:, 3:] - mean[3:]).pow(2).mean(0).argmax())
    beta = _slope(g[:, axis + 3:axis + 4] - mean[axis], y[:, axis:axis + 1] - mean[axis]).expand(3)
    head.prior_gain.copy_(torch.cat([torch.ones(6, dtype=beta.dtype), beta]).float())
    head.icp_var_scale.copy_(weighting.median_ratio_scale(y[:, 3:] - g[:, 3:6], sigma[:, 3:] ** 2).float())
    stats = weighting.gyro_stats(g[:, 3:6].float(), head.icp_var_scale * sigma[:, 3:].float() ** 2,
                                 beta.float() * g[:, 6:].float())
    if stats is not None:
        head.set_gyro_stats(*stats)
    fused, _ = head.weighted_prior(g.float(), sigma.float())
    alpha = _slope(fused.double() - mean, y - mean)
    head.prior_gain[:6].copy_(alpha.float())
    log_sigma = torch.log(sigma.clamp_min(1e-12))
    head.log_sigma_mean.copy_(log_sigma.mean(0).float())
    head.log_sigma_std.copy_(log_sigma.std(0).clamp_min(1e-3).float())
    head.correction_scale.copy_(_correction_ratio(head, (y - mean) - alpha * (fused.double() - mean)).float())
    return head.prior_gain.clone()
