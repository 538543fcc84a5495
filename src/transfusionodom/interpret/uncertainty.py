"""Uncertainty evaluation (paper Fig. 12): relative-pose error against predicted sigma.

``tfodom uncertainty --pred PRED_DIR --gt GT_DIR --seq NN --out DIR``

For every pair i of a sequence the error of the predicted frame-to-frame (f2f)
pose against the ground-truth f2f pose is taken per axis, in the LiDAR
(Velodyne) frame: ``e = [t_pred - t_gt, euler_pred - euler_gt]`` (metres for
x, y, z; radians for roll, pitch, yaw, wrapped to (-pi, pi]). These are the six
numbers the network regresses and whose log-variances ``s = log sigma^2`` it
predicts, so ``e / sigma`` is standard normal when the sigmas are calibrated.

Outputs in DIR:

- ``NN_uncertainty.png`` (+ ``.pdf``): six panels, error over time with the
  predicted +-1 sigma band;
- ``NN_calibration.png`` (+ ``.pdf``): fraction of errors inside 1, 2, 3 sigma
  per axis against the Gaussian 68.3 / 95.4 / 99.7 %, and the Gaussian negative
  log-likelihood per axis;
- ``NN_reliability.png``: the continuous reliability diagram per axis (expected against observed
  coverage of the central p-interval, p in (0, 1)), raw network sigmas (``NN_sigma_raw.txt``,
  dashed) against the calibrated ones (``NN_sigma.txt``, solid);
- ``NN_drift.png`` (when ``NN_traj_sigma.txt`` exists): the position error of the chained
  trajectory against distance travelled, with the predicted drift envelope ``sqrt(trace Sigma_p)``
  (and twice it) from the first-order covariance propagation;
- ``NN_uncertainty.npz``: ``errors`` (N-1, 6), ``sigmas`` (N-1, 6), ``times`` (N-1,);
- ``NN_calibration.json``: what :func:`calibration` returns for the sigmas of ``NN_sigma.txt``, with
  ``raw`` (the same for ``NN_sigma_raw.txt``, when present) and ``drift`` (:func:`drift_summary`).

``NN_sigma.txt`` holds the calibrated sigmas when the checkpoint was calibrated
(:mod:`transfusionodom.uncertainty.calibration`); prediction folders written before that have no
``NN_sigma_raw.txt``, and their sigmas are evaluated as they are.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from transfusionodom.axes import AXES
from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_path, write_text
from transfusionodom.geometry import velo_from_cam
from transfusionodom.inference.outputs import read_sigmas
from transfusionodom.interpret.uncertainty_plots import (plot_calibration, plot_drift, plot_errors, plot_reliability,
                                                         save_figure)
from transfusionodom.io.formats import read_calib, read_poses, read_times
from transfusionodom.io.kitti_calib import kitti_tr
from transfusionodom.uncertainty.covariance import read_traj_sigma
from transfusionodom.uncertainty.poses import (pair_errors, pose_components, relative_errors,  # noqa: F401
                                               relative_poses)

SIGMA_LEVELS = (1, 2, 3)
RELIABILITY_P = tuple(round(0.05 * i, 2) for i in range(1, 20)) + (0.99,)
# the acceptance ranges for the calibrated 1 / 2 / 3 sigma coverage on unseen worlds
COVERAGE_RANGES = {"1": (0.60, 0.76), "2": (0.90, 0.98), "3": (0.985, 1.0)}


def gaussian_coverage(k: float) -> float:
    """P(|X| <= k sigma) for a zero-mean Gaussian X: 0.683, 0.954, 0.997 for k = 1, 2, 3."""
    return math.erf(k / math.sqrt(2.0))


# ----------------------------------------------------------------------------- statistics
def calibration(errors: np.ndarray, sigmas: np.ndarray, levels=SIGMA_LEVELS) -> dict:
    """Calibration of predicted standard deviations against observed errors.

    Args:
        errors: (N, 6) prediction minus ground truth, per axis (x, y, z, roll, pitch, yaw).
        sigmas: (N, 6) predicted standard deviations, same units, > 0.
        levels: the k of the "inside k sigma" fractions.

    Returns a JSON-ready dict::

        {"axes": [...], "n": N, "levels": [1, 2, 3],
         "expected": {"1": 0.683, ...},                    # Gaussian reference
         "inside": {"x": {"1": frac, "2": frac, "3": frac}, ..., "all": {...}},
         "nll": {"x": mean NLL, ..., "all": mean over axes},  # 0.5 log(2 pi s^2) + e^2 / (2 s^2), nats
         "rmse": {...}, "mean_sigma": {...},
         "z_std": {...},                                    # std of e / sigma (1 when calibrated)
         "reliability": {"p": [0.05, ..., 0.99], "x": [observed coverage of the central p-interval], ...}}

    Rows with a non-finite error or sigma are ignored.
    """
    e = np.asarray(errors, dtype=np.float64)
    s = np.asarray(sigmas, dtype=np.float64)
    if e.ndim != 2 or e.shape != s.shape:
        raise ValueError(f"errors {e.shape} and sigmas {s.shape} must both be (N, D)")
    axes = list(AXES) if e.shape[1] == len(AXES) else [f"axis{i}" for i in range(e.shape[1])]
    ok = np.all(np.isfinite(e) & np.isfinite(s) & (s > 0), axis=1)
    e, s = e[ok], s[ok]
    z = np.abs(e) / s if len(e) else np.zeros_like(e)
    nll = 0.5 * np.log(2.0 * np.pi * s**2) + 0.5 * z**2   # (N, D)
    out: dict = {
        "axes": axes,
        "n": int(len(e)),
        "levels": list(levels),
        "expected": {str(k): gaussian_coverage(k) for k in levels},
        "inside": {},
        "nll": {},
        "rmse": {},
        "mean_sigma": {},
        "z_std": {},
    }
    nan = float("nan")
    for j, name in enumerate(axes):
        out["inside"][name] = {str(k): float(np.mean(z[:, j] <= k)) if len(e) else nan for k in levels}
        out["nll"][name] = float(np.mean(nll[:, j])) if len(e) else nan
        out["rmse"][name] = float(np.sqrt(np.mean(e[:, j] ** 2))) if len(e) else nan
        out["mean_sigma"][name] = float(np.mean(s[:, j])) if len(e) else nan
        out["z_std"][name] = float(np.sqrt(np.mean((e[:, j] / s[:, j]) ** 2))) if len(e) else nan
    out["inside"]["all"] = {str(k): float(np.mean(z <= k)) if len(e) else nan for k in levels}
    out["nll"]["all"] = float(np.mean(nll)) if len(e) else nan
    # continuous reliability: |e| inside the central p-interval iff erf(|z| / sqrt 2) <= p
    u = np.vectorize(math.erf)(z / math.sqrt(2.0)) if len(e) else z
    out["reliability"] = {"p": list(RELIABILITY_P)}
    for j, name in enumerate(axes):
        out["reliability"][name] = [float(np.mean(u[:, j] <= p)) if len(e) else nan for p in RELIABILITY_P]
    return out


def drift_summary(gt_velo: np.ndarray, pred_velo: np.ndarray, traj_sigma: np.ndarray, points: int = 120) -> dict:
    """The chained trajectory's position error against the predicted drift envelope.

    Args:
        gt_velo, pred_velo: (N, 4, 4) poses in the LiDAR frame of the first scan.
        traj_sigma: (N, 4) ``NN_traj_sigma.txt`` (last column ``sqrt(trace Sigma_p)``, m).
        points: how many evenly spaced frames the returned curves keep (for plots and JSON).

    Returns ``{"distance_m", "error_m", "envelope_m": [...] (subsampled), "inside_1x", "inside_2x"
    (fraction of frames with error <= 1x / 2x the envelope), "final_error_m", "final_envelope_m"}``.
    """
    err = np.linalg.norm(pred_velo[:, :3, 3] - gt_velo[:, :3, 3], axis=1)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt_velo[:, :3, 3], axis=0), axis=1))])
    env = np.asarray(traj_sigma, dtype=np.float64)[:, 3]
    idx = np.unique(np.linspace(0, len(err) - 1, min(points, len(err))).round().astype(int))
    later = slice(1, None)   # frame 0 has no error and no envelope
    return {"distance_m": [float(v) for v in dist[idx]], "error_m": [float(v) for v in err[idx]],
            "envelope_m": [float(v) for v in env[idx]],
            "inside_1x": float(np.mean(err[later] <= env[later])) if len(err) > 1 else float("nan"),
            "inside_2x": float(np.mean(err[later] <= 2 * env[later])) if len(err) > 1 else float("nan"),
            "final_error_m": float(err[-1]), "final_envelope_m": float(env[-1])}


# ----------------------------------------------------------------------------- files
def _find_tr(gt_dir: Path, seq: str, pred_dir: Path) -> np.ndarray:
    """Velodyne-to-cam0 ``Tr``: DATA/sequences/NN/calib.txt beside GT_DIR, else KITTI's, else identity."""
    for cand in (gt_dir.parent / "sequences" / seq / "calib.txt", gt_dir / seq / "calib.txt",
                 pred_dir / f"{seq}_calib.txt"):
        if cand.is_file():
            return read_calib(cand)["Tr"]
    try:
        return kitti_tr(seq)
    except KeyError:
        return np.eye(4)


def _read_times(gt_dir: Path, seq: str, n: int) -> np.ndarray:
    cand = gt_dir.parent / "sequences" / seq / "times.txt"
    if cand.is_file():
        t = read_times(cand)
        if len(t) == n:
            return t
    return np.arange(n) * 0.1


def error_offset(errors: np.ndarray) -> dict[str, float]:
    """Per axis, the mean of a sequence's f2f errors as a fraction of their RMS (-1..1; 0 for errors
    that change sign at random, +-1 for a constant offset such as an uncorrected gyro bias x the scan
    interval). A per-pair sigma cannot cover an offset that differs between sequences; the chained
    drift envelope covers it only where the calibration carries a shared error per sequence
    (``sequence_var``, :func:`transfusionodom.uncertainty.covariance.propagate`'s ``bias_cov``)."""
    e = np.asarray(errors, dtype=np.float64)
    rms = np.sqrt(np.nanmean(e ** 2, axis=0))
    mean = np.nanmean(e, axis=0)
    return {a: float(m / r) if r > 0 else 0.0 for a, m, r in zip(AXES, mean, rms)}


# ----------------------------------------------------------------------------- plots
def evaluate_sequence(pred_dir: Path, gt_dir: Path, seq: str, out_dir: Path, pdf: bool = False) -> dict:
    """Compute errors, sigmas and calibration of one sequence and write figures + data to ``out_dir``."""
    pred_cam, _ = read_poses(pred_dir / f"{seq}.txt")
    gt_cam, _ = read_poses(gt_dir / f"{seq}.txt")
    if len(pred_cam) != len(gt_cam):
        raise UserError(f"{len(pred_cam)} predicted poses but {len(gt_cam)} ground-truth poses",
                        pred_dir / f"{seq}.txt")
    if len(gt_cam) < 2:
        raise UserError("need at least two poses", gt_dir / f"{seq}.txt")
    sig = read_sigmas(pred_dir / f"{seq}_sigma.txt", len(gt_cam) - 1)
    raw_path = pred_dir / f"{seq}_sigma_raw.txt"
    raw_sig = read_sigmas(raw_path, len(gt_cam) - 1) if raw_path.is_file() else None
    Tr = _find_tr(gt_dir, seq, pred_dir)
    pred_velo, gt_velo = velo_from_cam(pred_cam, Tr), velo_from_cam(gt_cam, Tr)
    err = relative_errors(pred_velo, gt_velo)
    times = _read_times(gt_dir, seq, len(gt_cam))[1:]
    cal = calibration(err, sig)
    cal["seq"] = seq
    cal["raw"] = calibration(err, raw_sig) if raw_sig is not None else None
    cal["offset"] = error_offset(err)
    traj_path = pred_dir / f"{seq}_traj_sigma.txt"
    cal["drift"] = None
    if traj_path.is_file():
        ts = read_traj_sigma(traj_path)
        if len(ts) != len(gt_cam):
            raise UserError(f"{len(ts)} lines but the trajectory has {len(gt_cam)} poses", traj_path)
        cal["drift"] = drift_summary(gt_velo, pred_velo, ts)
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / f"{seq}_uncertainty.npz") as tmp:
        np.savez(tmp, errors=err, sigmas=sig, times=times, axes=np.array(AXES))
    write_text(out_dir / f"{seq}_calibration.json", json.dumps(cal, indent=2) + "\n")
    figs = save_figure(plot_errors(times, err, sig, f"Sequence {seq}: f2f error and predicted ±1σ (LiDAR frame)"),
                       out_dir / f"{seq}_uncertainty.png", pdf)
    figs += save_figure(plot_calibration(cal, f"Sequence {seq}: uncertainty calibration"),
                        out_dir / f"{seq}_calibration.png", pdf)
    figs += save_figure(plot_reliability(cal, cal["raw"], f"Sequence {seq}: reliability, calibrated vs raw sigmas"),
                        out_dir / f"{seq}_reliability.png", pdf)
    if cal["drift"] is not None:
        figs += save_figure(plot_drift(cal["drift"], f"Sequence {seq}"), out_dir / f"{seq}_drift.png", pdf)
    cal["figures"] = [str(p) for p in figs]
    return cal


