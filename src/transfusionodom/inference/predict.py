"""Prediction: trajectories (KITTI format) with per-axis sigmas, batched from a dataset or streamed.

``tfodom predict --checkpoint CKPT --data DIR --seqs 09 10 --out PRED_DIR [--batch-size B]``
pre-processes DIR through the project's cache (with the checkpoint's pre-processing config),
runs every consecutive pair of each sequence, chains the relative poses from the identity and
writes

- ``PRED_DIR/NN.txt``: KITTI poses (12 numbers a line, one line per frame); in the cam0 frame
  for KITTI-layout data (``Tr`` of ``DIR/sequences/NN/calib.txt``), else in the LiDAR frame; for a
  checkpoint whose calibration holds a gyro-bias estimate (:mod:`transfusionodom.uncertainty.bias`: models with
  both priors) the relative rotations are chained with the running bias estimate removed;
- ``PRED_DIR/NN_sigma.txt``: one line per pair i (frames i -> i+1), the six predicted standard
  deviations of x, y, z (m) and roll, pitch, yaw (rad) of the relative pose, LiDAR frame, after
  a ``#`` header naming the columns: **calibrated**, the raw ``exp(s_a / 2)`` through the
  checkpoint's per-axis map (:mod:`transfusionodom.uncertainty.calibration`: isotonic or a variance scale;
  the identity for an uncalibrated checkpoint or an ONNX model);
- ``PRED_DIR/NN_sigma_raw.txt``: the same for the raw network sigmas ``exp(s / 2)``;
- ``PRED_DIR/NN_cov.txt``, ``NN_traj_cov.txt``, ``NN_traj_sigma.txt``: the per-pair diagonal
  covariances (calibrated), the chained trajectory covariances and position sigmas
  (:mod:`transfusionodom.uncertainty.covariance` defines the formats and conventions).

:class:`Predictor` is the streaming API: ``step(scan, imu, time)`` with one scan (N, 4) and the
IMU samples (K, 7) ``[t, ax, ay, az, wx, wy, wz]`` received since the previous scan returns the
current pose (4x4, LiDAR frame of the first scan), the six (calibrated) sigmas of the last
relative pose and the propagated 6x6 covariance of the pose, with the same bias estimate run
causally (the batch one uses only earlier pairs too, so both give the same poses).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from transfusionodom import config as config_mod
from transfusionodom.errors import UserError
from transfusionodom.training.loss import AXES
from transfusionodom.uncertainty.turn_rate import pair_yaw

SIGMA_HEADER = ("# predicted standard deviations of each relative pose (pair i: frame i -> i+1), LiDAR frame\n"
                "# sigma_x[m] sigma_y[m] sigma_z[m] sigma_roll[rad] sigma_pitch[rad] sigma_yaw[rad]\n")
RAW_NOTE = "# raw network sigmas exp(s/2), before the checkpoint's calibration (NN_sigma.txt holds the calibrated ones)\n"
CAL_NOTE = "# calibrated, {method}: sigma / raw sigma per axis = {factors}\n"

# (batch) -> relative poses (B, 4, 4) float64, log-variances (B, 6)
# (batch) -> relative poses (B, 4, 4), log-variances (B, 6)[, the ICP's {"theta": (B, 3), "sigma": (B, 6)} or None]
PairFn = Callable[[dict], tuple]


def load_module(checkpoint: str | Path, device: str | torch.device = "cpu"):
    """OdometryModule from a checkpoint (weights_only load), in eval mode on ``device``."""
    from transfusionodom.uncertainty.calibration import checkpoint_calibration
    from transfusionodom.training.checkpoints import load_weights, read_checkpoint
    from transfusionodom.training.module import OdometryModule

    ckpt = read_checkpoint(checkpoint)
    hp = ckpt["hyper_parameters"]
    module = OdometryModule(hp["config"], hp.get("norm_stats") or None)
    load_weights(module, ckpt["state_dict"], checkpoint)
    try:
        module.calibration = checkpoint_calibration(ckpt)   # identity when the checkpoint has none
    except ValueError as exc:
        raise UserError(f"bad calibration entry ({exc})", checkpoint) from None
    return module.eval().to(device)


def model_pair_fn(module, device: str | torch.device = "cpu", precision: str = "fp32",
                  compile: bool = False) -> PairFn:
    """The network as a :data:`PairFn` (no autograd).

    ``precision="fp32"``: the model as trained. ``"bf16"``: the fast inference path measured by
    ``tfodom bench`` (BatchNorm folded into the convolutions, channels-last, bfloat16 autocast;
    relative poses still built in float64); ``"fp16"`` the same in float16 (CUDA only).
    ``"auto"``: bf16 where the device runs it natively, fp16 on older GPUs, else fp32
    (:func:`transfusionodom.precision.inference_precision`). ``compile`` wraps that network in
    ``torch.compile`` (one graph per batch shape; the last, shorter batch of a sequence compiles once more).
    The third output is the ICP prior's ``{"theta": rotation (B, 3), "t": translation (B, 3), "sigma":
    Gauss-Newton sigmas (B, 6)}``
    (``model.lidar_prior``; None without it): the reference of the gyro-bias estimate
    (:mod:`transfusionodom.uncertainty.bias`) and a feature of the sigma calibration.
    """
    from transfusionodom.model.network import optimize_for_inference
    from transfusionodom.precision import announce, inference_precision
    from transfusionodom.training.module import flatten_inputs

    dev = torch.device(device)
    if precision not in ("fp32", "bf16", "auto") and not (precision == "fp16" and dev.type == "cuda"):
        raise UserError(f"precision {precision!r} on {dev.type}: auto, fp32 or bf16 (fp16 on CUDA)", "tfodom predict")
    precision = announce(inference_precision(precision, str(dev)), "inference")
    low = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)   # None: float32
    net = optimize_for_inference(module.model) if low is not None else module.model
    if compile:
        net = torch.compile(net, dynamic=False)

    @torch.no_grad()
    def fn(batch: dict):
        inputs = {k: v.to(dev) for k, v in flatten_inputs(batch["inputs"]).items()}  # (B*1, C, H, W)
        if low is not None:
            inputs = {k: v.contiguous(memory_format=torch.channels_last) for k, v in inputs.items()}
        with torch.autocast(device_type=dev.type, dtype=low or torch.bfloat16, enabled=low is not None):
            out = net(inputs)
        T, s = module.pairs_from_output(out)
        lidar = out.get("lidar_prior")
        icp = None if lidar is None else {"theta": lidar[:, 3:].float().cpu(), "t": lidar[:, :3].float().cpu(),
                                          "sigma": out["lidar_prior_sigma"].float().cpu()}
        return T.cpu(), s.cpu(), icp

    return fn


def predict_pairs(pairs, fn: PairFn, batch_size: int = 32, desc: str = "predict",
                  progress: bool = True, with_lidar: bool = False) -> tuple:
    """Every pair of a :class:`~transfusionodom.data.windows.SequencePairs` in order.

    Returns relative poses (N-1, 4, 4) float64 and log-variances (N-1, 6); with ``with_lidar`` also
    the ICP prior's ``{"theta": (N-1, 3), "sigma": (N-1, 6)}`` (None when ``fn`` gives none: no prior,
    or ONNX).
    """
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from transfusionodom.data.windows import collate_windows

    loader = DataLoader(pairs, batch_size=batch_size, shuffle=False, collate_fn=collate_windows)
    Ts, ss, ls = [], [], []
    for batch in tqdm(loader, desc=desc, unit="batch", disable=not progress):
        T, s, *lidar = fn(batch)
        Ts.append(T.double().numpy())
        ss.append(s.float().numpy())
        ls.append(lidar[0] if lidar else None)
    rel, s = np.concatenate(Ts), np.concatenate(ss)
    if not with_lidar:
        return rel, s
    if any(x is None for x in ls):
        return rel, s, None
    return rel, s, {k: np.concatenate([x[k].double().numpy() for x in ls]) for k in ls[0]}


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
    from transfusionodom import geometry
    from transfusionodom.uncertainty import covariance
    from transfusionodom.uncertainty.calibration import IDENTITY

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


def read_sigmas(path: str | Path) -> np.ndarray:
    """Read an NN_sigma.txt back: (M, 6) float64."""
    return np.loadtxt(path, comments="#", ndmin=2)


def _calib_tr(data: Path, seq: str) -> Optional[np.ndarray]:
    from transfusionodom.io.formats import read_calib

    calib = data / "sequences" / seq / "calib.txt"
    return read_calib(calib)["Tr"] if calib.is_file() else None


def sequence_pairs(cfg, norm_stats: dict, data: str | Path, seqs: list[str], cache: str | None = None,
                   workers: int = 1, progress: bool = True, rebuild_cache: bool = False) -> dict:
    """Pre-process ``data`` with ``cfg`` where its cache lacks ``seqs``, and return ``{seq: SequencePairs}``
    (every consecutive pair, IMU normalised with ``norm_stats``). A stale cache is refused unless
    ``rebuild_cache`` (then rebuilt with every sequence it held)."""
    from transfusionodom.data.datamodule import imu_image_size
    from transfusionodom.data.windows import SequencePairs
    from transfusionodom.preprocess.cache import load_cache, preprocess
    from transfusionodom.preprocess.manifest import cache_dir_for, is_fresh, read_manifest
    from transfusionodom.preprocess.imu_image import ImuNormalizer

    data = Path(data)
    if not data.is_dir():
        raise UserError("data folder not found", data)
    cfg = config_mod.from_dict(config_mod.to_dict(cfg))  # a copy
    cfg.data.root, cfg.data.cache = str(data), cache or ""
    cfg.data.train_seqs, cfg.data.val_seqs = [], list(seqs)
    cache_dir = cache_dir_for(cfg)
    try:
        have = set(read_manifest(cache_dir)["sequences"])
    except UserError:
        have = set()
    if not set(seqs) <= have or not is_fresh(cache_dir, cfg, list(seqs)):
        preprocess(cfg, cache_dir, list(seqs), workers=workers, progress=progress, rebuild=rebuild_cache)
    skipped = set(read_manifest(cache_dir).get("skipped", []))
    if set(seqs) & skipped:
        raise UserError(f"sequences {sorted(set(seqs) & skipped)} could not be pre-processed (no IMU?)", data)
    cached = load_cache(cache_dir, cfg, list(seqs))
    normalizer = ImuNormalizer.from_dict(norm_stats) if norm_stats else ImuNormalizer.identity()
    return {seq: SequencePairs(cached[seq], modalities=tuple(cfg.data.modalities), normalizer=normalizer,
                               imu_size=imu_image_size(cfg), imu_channels=int(cfg.preprocess.imu_channels),
                               batched=True)
            for seq in seqs}


def predict_dataset(cfg, norm_stats: dict, data: str | Path, seqs: list[str], out: str | Path, fn: PairFn,
                    batch_size: int = 32, cache: str | None = None, workers: int = 1,
                    progress: bool = True, calibration=None, rebuild_cache: bool = False) -> dict[str, Path]:
    """Pre-process ``data`` with ``cfg``, predict ``seqs`` with ``fn``, write NN.txt, the sigma and
    the covariance files (module docstring) into ``out``; ``calibration`` scales the sigmas
    (a :class:`~transfusionodom.uncertainty.calibration.Calibration`; None: raw).

    Returns ``{seq: path of NN.txt}``. One writer at a time per ``out`` (a lock beside it).
    """
    from transfusionodom.fsutil import folder_lock

    data, out = Path(data), Path(out)
    with folder_lock(out, "prediction folder"):
        return _predict_locked(cfg, norm_stats, data, seqs, out, fn, batch_size, cache, workers, progress,
                               calibration, rebuild_cache)


def _predict_locked(cfg, norm_stats, data, seqs, out, fn, batch_size, cache, workers, progress, calibration,
                    rebuild_cache) -> dict[str, Path]:
    from transfusionodom import geometry
    from transfusionodom.fsutil import write_text
    from transfusionodom.io.formats import write_poses

    all_pairs = sequence_pairs(cfg, norm_stats, data, seqs, cache, workers, progress, rebuild_cache)
    written: dict[str, Path] = {}
    made: list[Path] = []          # files this call created: removed again if it fails half-way
    try:
        for seq in seqs:
            rel, s, lidar = predict_pairs(all_pairs[seq], fn, batch_size, desc=f"predict {seq}", progress=progress,
                                          with_lidar=True)
            if calibration is not None:   # the gyro-bias estimate (transfusionodom.uncertainty.bias)
                rel = calibration.correct(rel, None if lidar is None else lidar["theta"])
            poses = geometry.chain(rel)  # (N, 4, 4) LiDAR frame of frame 0
            Tr = _calib_tr(data, seq)
            if Tr is not None:
                poses = geometry.cam_from_velo(poses, Tr)
            texts = uncertainty_texts(seq, rel, s, calibration, None if lidar is None else lidar["sigma"])
            for name, text in [*texts.items(), (f"{seq}.txt", None)]:
                if not (out / name).exists():
                    made.append(out / name)
                if text is None:
                    written[seq] = write_poses(out / name, poses)
                else:
                    write_text(out / name, text)
    except BaseException:
        for p in made:
            p.unlink(missing_ok=True)
        raise
    return written


# --------------------------------------------------------------------------- streaming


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
    """

    def __init__(self, module, device: str | torch.device = "cpu", imu_history: int = 64, precision: str = "auto"):
        from transfusionodom.inference.export import OnnxModel
        from transfusionodom.preprocess.imu_image import ImuNormalizer
        from transfusionodom.preprocess.projection import ProjectionParams

        onnx = isinstance(module, OnnxModel)   # runs on the CPU in float32
        self.module = module if onnx else module.eval().to(device)
        self.device = device
        self.cfg = module.cfg
        stats = module.hparams.get("norm_stats") or None
        self.normalizer = ImuNormalizer.from_dict(stats) if stats else ImuNormalizer.identity()
        self.params = ProjectionParams.from_config(self.cfg.preprocess)
        self.imu_history = int(imu_history)
        self._fn = module.pair_fn() if onnx else model_pair_fn(self.module, device, precision)
        from transfusionodom.uncertainty.calibration import IDENTITY

        self.calibration = getattr(module, "calibration", None) or IDENTITY   # ONNX models: uncalibrated
        self.reset()

    @classmethod
    def from_checkpoint(cls, checkpoint: str | Path, device: str | torch.device = "cpu", **kw) -> "Predictor":
        return cls(load_module(checkpoint, device), device, **kw)

    @classmethod
    def from_onnx(cls, path: str | Path, **kw) -> "Predictor":
        """A model written by ``tfodom export`` (ONNX Runtime, CPU, float32)."""
        from transfusionodom.inference.export import OnnxModel

        return cls(OnnxModel(path), "cpu", **kw)

    def reset(self) -> None:
        """Start a new trajectory at the identity."""
        self._prev: Optional[dict[str, np.ndarray]] = None
        self._prev_time: Optional[float] = None
        self._imu = np.zeros((0, 7))
        self.pose = np.eye(4)
        self.covariance = np.zeros((6, 6))
        self._cross = np.zeros((6, 6))      # Cov(pose, the sequence's shared error): covariance.propagate
        from transfusionodom.uncertainty.bias import StreamingBias

        self._bias = StreamingBias(self.calibration.rotation_bias)   # the gyro-bias estimate, restarted

    def _maps(self, scan: np.ndarray) -> dict[str, np.ndarray]:
        from transfusionodom.preprocess import scan_maps

        m = scan_maps(np.asarray(scan, dtype=np.float32), self.params)
        # the cache stores (3, H, W) float16 maps
        return {"vertex": m.vertex.transpose(2, 0, 1).astype(np.float16).astype(np.float32),
                "normal": m.normal.transpose(2, 0, 1).astype(np.float16).astype(np.float32)}

    def _imu_window(self, t0: float, t1: float) -> tuple[np.ndarray, bool]:
        from transfusionodom.preprocess.imu_image import resample_imu, savgol_filter_stream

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
        from transfusionodom.data.datamodule import imu_image_size
        from transfusionodom.preprocess.imu_image import imu_image

        x: dict[str, torch.Tensor] = {}
        for m in ("vertex", "normal"):
            if m in self.cfg.data.modalities:
                x[m] = torch.from_numpy(np.concatenate([self._prev[m], cur[m]], 0))[None, None]  # (1, 1, 6, H, W)
        if "imu" in self.cfg.data.modalities:
            img = imu_image(self.normalizer(imu_win[None]), *imu_image_size(self.cfg),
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
        T, s, *lidar = self._fn({"inputs": self._inputs(cur, win)})
        from transfusionodom.uncertainty import covariance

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


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    model = parser.add_mutually_exclusive_group(required=True)
    model.add_argument("--checkpoint", help="a checkpoint of tfodom train (last.ckpt, best.ckpt)")
    model.add_argument("--onnx", help="a model.onnx written by tfodom export (ONNX Runtime, CPU, float32)")
    parser.add_argument("--data", required=True, help="dataset folder (KITTI layout or the Gazebo layout)")
    parser.add_argument("--seqs", nargs="+", required=True, help="sequences to predict, e.g. 09 10")
    parser.add_argument("--out", required=True, help="folder for NN.txt, NN_sigma.txt (calibrated), NN_sigma_raw.txt, "
                                                     "NN_cov.txt, NN_traj_cov.txt, NN_traj_sigma.txt")
    parser.add_argument("--batch-size", type=int, default=32, help="pairs per forward pass (default 32)")
    parser.add_argument("--cache", default=None, help="pre-processing cache folder (default DATA/cache/<key>)")
    parser.add_argument("--rebuild-cache", action="store_true",
                        help="rebuild a cache made with another pre-processing config or from changed inputs "
                             "(default: refuse it); every sequence it held is rebuilt")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    parser.add_argument("--workers", type=int, default=1, help="processes for pre-processing")
    parser.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                        help="auto (default: bf16 where the CPU/GPU runs it natively, fp16 on older GPUs, else "
                             "fp32), fp32 (as trained), bf16 / fp16 (BatchNorm folded, channels-last, autocast)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the network (slow first batch)")


def run(args: argparse.Namespace) -> int:
    if args.batch_size < 1:
        raise UserError("--batch-size must be >= 1", "tfodom predict")
    try:
        torch.device(args.device)
    except (RuntimeError, ValueError):
        raise UserError(f"--device {args.device!r} is not a device: cpu, cuda or cuda:N", "tfodom predict") from None
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {args.device}: no CUDA device here", "tfodom predict")
    if args.onnx:
        from transfusionodom.inference.export import OnnxModel

        if args.device != "cpu":
            raise UserError(f"--device {args.device}: --onnx runs on the CPU", args.onnx)
        module = OnnxModel(args.onnx)
        fn = module.pair_fn()
    else:
        module = load_module(args.checkpoint, args.device)
        fn = model_pair_fn(module, args.device, args.precision, args.compile)
    seqs = [s.zfill(2) if s.isdigit() else s for s in args.seqs]
    cal = getattr(module, "calibration", None)
    written = predict_dataset(module.cfg, module.hparams.get("norm_stats") or {}, args.data, seqs, args.out,
                              fn, args.batch_size, args.cache, args.workers, calibration=cal,
                              rebuild_cache=args.rebuild_cache)
    state = "uncalibrated sigmas" if cal is None or cal.is_identity else "calibrated sigmas"
    for seq, path in written.items():
        print(f"{seq}: {path}, {path.with_name(f'{seq}_sigma.txt')} ({state}) and the covariance files")
    return 0
