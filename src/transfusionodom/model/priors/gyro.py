"""The gyro prior (``model.imu_prior=gyro``; not in the paper): the rotation of each pair from the
gyroscope, read off the network's own IMU input, which the pose head adds to its rotation output
beside the LiDAR prior (``heads.PoseHead``), so the fused model starts from "translation from the
LiDAR, rotation from the IMU" (the paper's Sec. IV.C reading of its attention) instead of having to
find both in a few hundred CPU steps.

Why: with the LiDAR prior alone the fused model's rotation drifted 1.2-1.9 deg/100 m on the demo's
test worlds, while integrating the simulated gyro (bias 5e-4 rad/s) drifts 0.44 (docs/demo.md, the
strapdown row); the translation error of a chained trajectory grows with its rotation error.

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

Measured (issue 17, dev worlds 16-20 of seed 5151): the simulator's scans, like KITTI's, come every
~0.1035 s, so this prior reads 3.5 % less rotation than the pair's (slope of its yaw error on the true
yaw -3.46 to -3.57 % on every world; the ICP's -0.17 to +0.45 %). With the ICP on the same axis the
fitted mix absorbs most of it, not all: the fused model's yaw error has a slope of -0.09 to -0.29 % on
the true yaw, and on world 17's sharp turns (|yaw| > 20 mrad a pair, 39 pairs) its error is -93 urad
against the turn, 124 urad RMS against 63 on the other pairs; 9 of that world's 12 yaw errors beyond 3
calibrated sigmas are in two such turns. But the shortfall is not their cause: multiplying by the
training sequences' median interval (0.1036 s) instead, the retrained model's error on those turns was
-113 urad against them, 153 RMS (one retrain, 300 steps; dev t_rel 0.70 % against 0.67), so that change
was not kept.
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
