"""The gyro prior (``model.imu_prior=gyro``; not in the paper): the rotation of each pair from the
gyroscope, read off the network's own IMU input, which the pose head adds to its rotation output
beside the LiDAR prior (``heads.PoseHead``), so the fused model starts from "translation from the
LiDAR, rotation from the IMU" (the paper's Sec. IV.C reading of its attention) instead of having to
find both in a few hundred CPU steps.

Why: the gyro's rotation drifts far less than the LiDAR prior's, and a chained trajectory's translation
error grows with its rotation error (measurements: docs/notes/2026-12-17-gyro-prior.md).

The IMU input is the pair's (gamma, 6) window ``[ax, ay, az, wx, wy, wz]`` at ``linspace(t0, t1,
gamma)``, standardised per channel (``(x - mean) / std``, the training split's statistics) and
bilinearly resized to (H, W) (``preprocess.imu_image``). Every step is linear, so the trapezoid
mean of a gyro channel over the interval is a fixed linear functional of the image: with ``A``
(H x gamma) and ``B`` (W x 6) the resize operators along time and channels, weights ``v`` (H) with
``A^T v = tau`` (``tau`` the trapezoid weights, summing to 1) and ``u_k`` (W) with ``B^T u_k = e_k``
give ``sum_hw v_h u_k,w image_hw`` = the standardised mean rate of channel k (exact when H >= gamma;
least squares otherwise). De-standardised and times :data:`NOMINAL_INTERVAL_S` it is the rotation
vector of the pair in the IMU frame; the head's fitted per-axis gain absorbs the true scan interval
and the sign of an axis, and its decoders correct the rest (IMU-to-LiDAR rotation, bias).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

IMU_PRIORS = ("none", "gyro")
NOMINAL_INTERVAL_S = 0.1      # KITTI's and the simulator's 10 Hz scans
GYRO = (3, 4, 5)              # wx, wy, wz among the six IMU channels


def resize_operator(n_in: int, n_out: int) -> torch.Tensor:
    """(n_out, n_in) matrix of a 1-D bilinear resize with ``align_corners=False`` (the resize of
    ``preprocess.imu_image.imu_image`` along one axis); the identity when n_in == n_out."""
    eye = torch.eye(n_in, dtype=torch.float64).view(n_in, 1, n_in, 1)
    out = F.interpolate(eye, size=(n_out, 1), mode="bilinear", align_corners=False)   # (n_in, 1, n_out, 1)
    return out[:, 0, :, 0].T.contiguous()


def gyro_weights(gamma: int, height: int, width: int) -> torch.Tensor:
    """(3, H, W) weights whose inner product with a (H, W) IMU image gives the trapezoid mean of
    the standardised wx, wy, wz over the pair's interval (the module docstring)."""
    A, B = resize_operator(gamma, height), resize_operator(6, width)         # (H, gamma), (W, 6)
    tau = torch.full((gamma,), 1.0, dtype=torch.float64)
    tau[0] = tau[-1] = 0.5
    tau /= tau.sum()
    v = torch.linalg.pinv(A.T) @ tau                                          # (H,) min-norm A^T v = tau
    U = torch.linalg.pinv(B.T) @ torch.eye(6, dtype=torch.float64)[:, list(GYRO)]   # (W, 3) B^T U = E
    return torch.einsum("h,wk->khw", v, U).float()


class GyroPrior(nn.Module):
    """IMU input (N, C, H, W) (standardised, resized) -> (N, 3) rotation vector of the pair (rad).

    ``imu_mean`` / ``imu_std`` are the standardisation's statistics (identity until
    :meth:`set_normalizer`; saved with the model)."""

    def __init__(self, gamma: int, height: int, width: int):
        super().__init__()
        self.register_buffer("weights", gyro_weights(gamma, height, width))
        self.register_buffer("imu_mean", torch.zeros(6))
        self.register_buffer("imu_std", torch.ones(6))

    @torch.no_grad()
    def set_normalizer(self, mean, std) -> None:
        self.imu_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.imu_std.copy_(torch.as_tensor(std, dtype=torch.float32))

    def forward(self, imu: torch.Tensor) -> torch.Tensor:
        with torch.no_grad(), torch.autocast(imu.device.type, enabled=False):
            z = torch.einsum("nhw,khw->nk", imu[:, 0].float(), self.weights)      # (N, 3) standardised
            rate = z * self.imu_std[list(GYRO)] + self.imu_mean[list(GYRO)]      # rad/s
            return rate * NOMINAL_INTERVAL_S
