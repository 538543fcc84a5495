"""Prediction of whole sequences: trajectories (KITTI format) with per-axis sigmas and covariances.

:func:`predict_dataset` (``tfodom predict``) pre-processes a dataset folder through the project's cache
(with the checkpoint's pre-processing config), runs every consecutive pair of each sequence, chains the
relative poses from the identity and writes

- ``OUT/NN.txt``: KITTI poses (12 numbers a line, one line per frame); in the cam0 frame for
  KITTI-layout data (``Tr`` of ``DATA/sequences/NN/calib.txt``), else in the LiDAR frame; for a
  checkpoint whose calibration holds a gyro-bias estimate (:mod:`transfusionodom.uncertainty.bias`: models
  with both priors) the relative rotations are chained with the running bias estimate removed;
- the sigma and covariance files of :mod:`transfusionodom.inference.outputs`.

This module also gathers the names users import for inference: :func:`load_module`
(:mod:`.checkpoint`), :data:`PairFn`, :func:`model_pair_fn` (``priors_only``: the fitted priors alone),
:func:`has_priors`, :func:`check_priors_only`, :func:`predict_pairs`, :func:`sequence_pairs` (:mod:`.runner`), :func:`sigma_text`, :func:`uncertainty_texts`, :func:`read_sigmas` (:mod:`.outputs`) and
the streaming :class:`Predictor` (:mod:`.stream`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from transfusionodom import geometry
from transfusionodom.errors import UserError
from transfusionodom.fsutil import folder_lock, write_text
from transfusionodom.inference.checkpoint import load_module  # noqa: F401  (re-exported)
from transfusionodom.inference.outputs import (CAL_NOTE, RAW_NOTE, SIGMA_HEADER, read_sigmas,  # noqa: F401
                                               sigma_text, uncertainty_texts)
from transfusionodom.inference.runner import (PairFn, check_priors_only, has_priors, model_pair_fn,  # noqa: F401
                                               predict_pairs, sequence_pairs)
from transfusionodom.inference.stream import Predictor, StreamResult  # noqa: F401
from transfusionodom.io.formats import read_calib, write_poses


def _calib_tr(data: Path, seq: str) -> Optional[np.ndarray]:
    """The ``Tr`` of ``data/sequences/seq/calib.txt`` (LiDAR -> cam0), None without the file."""
    calib = data / "sequences" / seq / "calib.txt"
    return read_calib(calib)["Tr"] if calib.is_file() else None


def predict_dataset(cfg, norm_stats: dict, data: str | Path, seqs: list[str], out: str | Path, fn: PairFn,
                    batch_size: int = 32, cache: str | None = None, workers: int = 1,
                    progress: bool = True, calibration=None, rebuild_cache: bool = False,
                    priors_out: str | Path | None = None) -> dict[str, Path]:
    """Pre-process ``data`` with ``cfg``, predict ``seqs`` with ``fn``, write NN.txt, the sigma and
    the covariance files (module docstring) into ``out``; ``calibration`` scales the sigmas
    (a :class:`~transfusionodom.uncertainty.calibration.Calibration`; None: raw). ``priors_out``: also
    write the priors-alone prediction of the same pass there (``fn`` from ``model_pair_fn(...,
    with_priors_only=True)``), as ``tfodom predict --priors-only`` would.

    Returns ``{seq: path of NN.txt}``. One writer at a time per ``out`` (a lock beside it).
    """
    data, out = Path(data), Path(out)
    with folder_lock(out, "prediction folder"):
        return _predict_locked(cfg, norm_stats, data, seqs, out, fn, batch_size, cache, workers, progress,
                               calibration, rebuild_cache, None if priors_out is None else Path(priors_out))


def _write_prediction(out: Path, seq: str, data: Path, rel, s, lidar, calibration, made: list) -> Path:
    """One sequence's poses (cam0 where a calib.txt gives Tr), sigma and covariance files into ``out``."""
    if calibration is not None:   # the gyro-bias estimate (transfusionodom.uncertainty.bias)
        rel = calibration.correct(rel, None if lidar is None else lidar.get("theta"))
    bad = np.nonzero(~(np.isfinite(rel).all(axis=(1, 2)) & np.isfinite(s).all(axis=1)))[0]
    if bad.size:   # never a NaN into a trajectory: the inputs of these pairs were not finite
        raise UserError(f"sequence {seq}: the prediction of {bad.size} pairs is not finite (first: pair "
                        f"{int(bad[0])}); their inputs hold NaN or inf (tfodom inspect {data})", data)
    poses = geometry.chain(rel)  # (N, 4, 4) LiDAR frame of frame 0
    Tr = _calib_tr(data, seq)
    if Tr is not None:
        poses = geometry.cam_from_velo(poses, Tr)
    texts = uncertainty_texts(seq, rel, s, calibration, None if lidar is None else lidar.get("sigma"))
    written = None
    for name, text in [*texts.items(), (f"{seq}.txt", None)]:
        if not (out / name).exists():
            made.append(out / name)
        if text is None:
            written = write_poses(out / name, poses)
        else:
            write_text(out / name, text)
    return written


def _predict_locked(cfg, norm_stats, data, seqs, out, fn, batch_size, cache, workers, progress, calibration,
                    rebuild_cache, priors_out) -> dict[str, Path]:
    all_pairs = sequence_pairs(cfg, norm_stats, data, seqs, cache, workers, progress, rebuild_cache)
    written: dict[str, Path] = {}
    made: list[Path] = []          # files this call created: removed again if it fails half-way
    try:
        for seq in seqs:
            rel, s, lidar = predict_pairs(all_pairs[seq], fn, batch_size, desc=f"predict {seq}", progress=progress,
                                          with_lidar=True)
            written[seq] = _write_prediction(out, seq, data, rel, s, lidar, calibration, made)
            if priors_out is not None:
                if not lidar or "T_priors" not in lidar:
                    raise ValueError("priors_out needs fn = model_pair_fn(..., with_priors_only=True) of a model with priors")
                priors_out.mkdir(parents=True, exist_ok=True)
                _write_prediction(priors_out, seq, data, lidar["T_priors"], s, lidar, calibration, made)
    except BaseException:
        for p in made:
            p.unlink(missing_ok=True)
        raise
    return written
