"""Streaming odometry: :class:`Predictor`, one scan and the IMU samples since the previous scan at a time.

``step(scan, imu, time)`` with one scan (N, 4) and the IMU samples (K, 7) ``[t, ax, ay, az, wx, wy, wz]``
received since the previous scan returns the current pose (4x4, LiDAR frame of the first scan), the six
(calibrated) sigmas of the last relative pose and the propagated 6x6 covariance of the pose, with the
checkpoint's gyro-bias estimate run causally (the batch one of ``tfodom predict`` uses only earlier pairs
too, so both give the same poses).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from transfusionodom.errors import UserError
from transfusionodom.inference.adapt import RunningGyroStats, extra_inputs
from transfusionodom.inference.checkpoint import load_module
from transfusionodom.inference.onnx import OnnxModel
from transfusionodom.inference.imu_rate import imu_rate_hz, set_imu_regime
from transfusionodom.inference.runner import model_pair_fn
from transfusionodom.preprocess import scan_maps
from transfusionodom.preprocess.imu_image import (ImuNormalizer, imu_image, imu_input_size, resample_imu,
                                                  savgol_filter_stream)
from transfusionodom.preprocess.projection import ProjectionParams
from transfusionodom.uncertainty import covariance
from transfusionodom.uncertainty.bias import StreamingBias
from transfusionodom.uncertainty.calibration import IDENTITY
from transfusionodom.uncertainty.turn_rate import pair_yaw


@dataclass
class StreamResult:
    """One step of :class:`Predictor`."""

    pose: np.ndarray             # (4, 4) pose of the current scan in the LiDAR frame of the first scan
    relative: np.ndarray         # (4, 4) motion from the previous scan (identity for the first)
    sigma: Optional[np.ndarray]  # (6,) calibrated sigmas of `relative` (x, y, z m; roll, pitch, yaw rad); None first
    imu_valid: bool              # the IMU covered the interval (else a zero IMU window was used)
    sigma_raw: Optional[np.ndarray] = None   # (6,) the raw network sigmas; None first
    covariance: Optional[np.ndarray] = None  # (6, 6) of `pose`, [rho, phi] right perturbation (covariance.py)


class Predictor:
    """Streaming odometry: one scan and the IMU samples since the previous scan at a time.

    The same pre-processing as the cache (spherical projection + normals with the checkpoint's
    ``preprocess`` config, maps stored at float16 precision like the cache; Savitzky-Golay
    filtered IMU resampled to gamma rows on [t_prev, t_now], normalised with the checkpoint's
    statistics). The filter sees only the recent past (``imu_history`` samples), so its end
    effects differ slightly from the offline cache, which filters the whole stream.

    Example::

        p = Predictor.from_checkpoint("runs/small/checkpoints/best.ckpt")   # or Predictor.from_onnx("model.onnx")
        for scan, imu, t in stream:          # (N, 4) float32, (K, 7) [t, ax..wz], seconds
            r = p.step(scan, imu, t)
            r.pose, r.sigma

    ``priors_only=True`` predicts with the decoders' motion correction switched off: the model's fitted
    priors alone (``tfodom predict --priors-only``; the sigmas still come from its log-variance decoders);
    refused for a model without a prior.

    ``compile=True`` runs the network through ``torch.compile`` (one graph at batch 1, built on the first
    pair: a minute or more on a laptop CPU, the same poses to float rounding). :meth:`reset` keeps the
    compiled graph, so one Predictor serves many recordings at the compiled speed.
    """

    def __init__(self, module, device: str | torch.device = "cpu", imu_history: int = 64, precision: str = "auto",
                 priors_only: bool = False, compile: bool = False):
        onnx = isinstance(module, OnnxModel)   # runs on the CPU in float32
        if priors_only and onnx:
            raise UserError("priors_only: an ONNX model is a fixed graph with its decoders in it; "
                            "use the checkpoint (Predictor.from_checkpoint)", "Predictor")
        if compile and onnx:
            raise UserError("compile: an ONNX model runs in ONNX Runtime, torch.compile does not apply; "
                            "use the checkpoint (Predictor.from_checkpoint)", "Predictor")
        self.priors_only = bool(priors_only)
        self.module = module if onnx else module.eval().to(device)
        self.device = device
        self.cfg = module.cfg
        stats = module.hparams.get("norm_stats") or None
        self.normalizer = ImuNormalizer.from_dict(stats) if stats else ImuNormalizer.identity()
        self.params = ProjectionParams.from_config(self.cfg.preprocess)
        self.imu_history = int(imu_history)
        self._fn = module.pair_fn() if onnx else model_pair_fn(self.module, device, precision, compile=compile,
                                                               priors_only=self.priors_only)
        self.calibration = getattr(module, "calibration", None) or IDENTITY   # an ONNX model carries its own
        self.reset()

    @classmethod
    def from_checkpoint(cls, checkpoint: str | Path, device: str | torch.device = "cpu", **kw) -> "Predictor":
        return cls(load_module(checkpoint, device), device, **kw)

    @classmethod
    def from_onnx(cls, path: str | Path, **kw) -> "Predictor":
        """A model written by ``tfodom export`` (ONNX Runtime, CPU, float32)."""
        return cls(OnnxModel(path), "cpu", **kw)

    def reset(self) -> None:
        """Start a new trajectory at the identity."""
        self._prev: Optional[dict[str, np.ndarray]] = None
        self._prev_time: Optional[float] = None
        self._imu = np.zeros((0, 7))
        self.pose = np.eye(4)
        self.covariance = np.zeros((6, 6))
        self._cross = np.zeros((6, 6))      # Cov(pose, the sequence's shared error): covariance.propagate
        self._bias = StreamingBias(self.calibration.rotation_bias)   # the gyro-bias estimate, restarted
        # model.prior_fusion=inverse_variance: the gyro's bias and variance on this recording, restarted
        default = getattr(self._fn, "default_stats", None)
        self._gyro = None if default is None else RunningGyroStats(default)

    def _maps(self, scan: np.ndarray) -> dict[str, np.ndarray]:
        m = scan_maps(np.asarray(scan, dtype=np.float32), self.params)
        # the cache stores (3, H, W) float16 maps
        return {"vertex": m.vertex.transpose(2, 0, 1).astype(np.float16).astype(np.float32),
                "normal": m.normal.transpose(2, 0, 1).astype(np.float16).astype(np.float32)}

    def _imu_window(self, t0: float, t1: float) -> tuple[np.ndarray, bool]:
        p = self.cfg.preprocess
        gamma = int(p.imu_gamma)
        buf = self._imu
        if len(buf) < 2 or buf[0, 0] > t0 + 0.02 or buf[-1, 0] < t1 - 0.02:
            return np.zeros((gamma, 6), np.float32), False
        filt = savgol_filter_stream(buf, int(p.savgol_window), int(p.savgol_order))
        if filt[0, 0] > t0:  # hold the end values within one sample period, like the cache
            filt = np.vstack([np.r_[t0, filt[0, 1:]], filt])
        if filt[-1, 0] < t1:
            filt = np.vstack([filt, np.r_[t1, filt[-1, 1:]]])
        return resample_imu(filt[:, 0], filt[:, 1:], t0, t1, gamma).astype(np.float32), True

    def _inputs(self, cur: dict, imu_win: np.ndarray) -> dict[str, torch.Tensor]:
        x: dict[str, torch.Tensor] = {}
        for m in ("vertex", "normal"):
            if m in self.cfg.data.modalities:
                x[m] = torch.from_numpy(np.concatenate([self._prev[m], cur[m]], 0))[None, None]  # (1, 1, 6, H, W)
        if "imu" in self.cfg.data.modalities:
            img = imu_image(self.normalizer(imu_win[None]), *imu_input_size(self.cfg),
                            int(self.cfg.preprocess.imu_channels))  # (1, C, Hi, Wi)
            x["imu"] = torch.from_numpy(img)[None]  # (1, 1, C, Hi, Wi)
        other = [m for m in self.cfg.data.modalities if m not in x]
        if other:
            raise UserError(f"the streaming Predictor handles vertex, normal and imu only, not {other}")
        return x

    def step(self, scan: np.ndarray, imu: Optional[np.ndarray], time: float) -> StreamResult:
        """Add one scan (N, 4) at ``time`` (s) and the IMU rows (K, 7) received since the previous scan."""
        if imu is not None and len(imu):
            imu = np.asarray(imu, dtype=np.float64).reshape(-1, 7)
            self._imu = np.vstack([self._imu, imu])[-self.imu_history:]
        cur = self._maps(scan)
        time = float(time)
        if self._prev is None:
            self._prev, self._prev_time = cur, time
            return StreamResult(self.pose.copy(), np.eye(4), None, True, None, self.covariance.copy())
        if not time > self._prev_time:
            raise UserError(f"scan time {time:.6f} s is not after the previous scan ({self._prev_time:.6f} s)")
        win, ok = self._imu_window(self._prev_time, time)
        if hasattr(self._fn, "model"):   # the sparse-IMU gains while the IMU runs at <= 20 Hz (KITTI sync)
            set_imu_regime(self._fn.model, imu_rate_hz(self._imu))
        batch = {"inputs": self._inputs(cur, win)}
        if self._gyro is None:
            T, s, *lidar = self._fn(batch)
        else:   # inverse_variance: the ICP runs once, the gyro's stats come from the earlier pairs
            pre = self._fn.priors(batch)
            bias, var = self._gyro.current()
            T, s, *lidar = self._fn(batch, extra_inputs(pre, bias, var))
            self._gyro.add(pre["sources"].cpu())
        rel = T[0].double().numpy()
        icp = lidar[0] if lidar else None
        warm = None
        if icp is not None:
            rows = self.calibration.warm_rows(self._bias.count + 1)   # this pair is number count
            warm = None if rows is None else bool(rows[-1])
            rel = self._bias.correct(rel, icp["theta"][0].double().numpy())
        s_raw = s[0].double().numpy()
        s_cal = self.calibration.apply_log_var(s_raw, None if icp is None else icp["sigma"][0].double().numpy(), warm,
                                               pair_yaw(rel) if self.calibration.needs_yaw else None)
        P, self._cross = covariance.propagate(rel[None], np.exp(s_cal)[None], self.covariance,
                                              self.calibration.sequence_var, self._cross, return_cross=True)
        self.covariance = P[-1]
        self.pose = self.pose @ rel
        self._prev, self._prev_time = cur, time
        # keep the samples that can still reach into the next interval
        keep = self._imu[:, 0] >= time - 1.0
        self._imu = self._imu[keep] if keep.any() else self._imu[-1:]
        return StreamResult(self.pose.copy(), rel, np.exp(0.5 * s_cal), ok, np.exp(0.5 * s_raw),
                            self.covariance.copy())
