"""The IMU rate a model was trained at, and a warning when it predicts on another.

The IMU image resamples every pair's samples to a fixed number of rows, so a model runs on any rate;
but a 10 Hz IMU (KITTI sync's OXTS: one sample a scan) gives it a nearly constant image where it was
trained on ten samples a pair. ``tfodom train`` stores the training data's rate in the normaliser
statistics (``norm_stats["imu_rate_hz"]``, kept in the checkpoint and ``RUN_DIR/norm_stats.json``);
``tfodom predict`` warns once, with both rates, when the data's rate differs by more than
:data:`RATE_TOLERANCE`.

- :func:`imu_rate_hz`: the rate of one IMU stream (1 / median sample spacing);
- :func:`dataset_imu_rate`: the median rate over a few sequences of a data set (None without an IMU);
- :func:`rate_mismatch`: the warning's text, or None; :func:`warn_imu_rate`: warn once;
- :func:`set_imu_regime`: a model with sparse-IMU gains (``PoseHead.sparse_imu``) uses them on data whose
  IMU runs at or below :data:`~transfusionodom.preprocess.imu_image.SPARSE_IMU_HZ` (KITTI sync: 10 Hz);
  :func:`use_imu_regime` does it for a data set and says so on stderr.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import numpy as np

from transfusionodom.errors import UserError
from transfusionodom.io.sources import open_sequence
from transfusionodom.preprocess.imu_image import SPARSE_IMU_HZ
from transfusionodom.preprocess.manifest import source_options

RATE_TOLERANCE = 1.25      # a ratio of the two rates beyond this (either way) is warned about
RATE_KEY = "imu_rate_hz"
_warned: set = set()


def imu_rate_hz(imu: Optional[np.ndarray]) -> Optional[float]:
    """Samples per second of (M, 7) rows ``[t, ...]``: 1 / the median positive spacing; None when unknown."""
    if imu is None or len(imu) < 2:
        return None
    dt = np.diff(np.asarray(imu, dtype=np.float64)[:, 0])
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if len(dt) else None


def dataset_imu_rate(cfg, root: str | Path, seqs, max_seqs: int = 3) -> Optional[float]:
    """Median IMU rate (Hz) over the first ``max_seqs`` of ``seqs`` of the data set at ``root`` read as
    ``cfg.data`` says (source, IMU source); None without an IMU (``data.imu_source=none``, no stream)."""
    if getattr(cfg.data, "imu_source", "none") == "none":
        return None
    rates = []
    for s in list(seqs)[:max_seqs]:
        try:
            seq = open_sequence(cfg.data.source, root, s, **source_options(cfg))
        except UserError:
            continue          # a sequence that does not open: the command reports it where it reads it
        r = imu_rate_hz(seq.imu)
        if r is not None:
            rates.append(r)
    return float(np.median(rates)) if rates else None


def rate_mismatch(trained_hz: Optional[float], data_hz: Optional[float]) -> Optional[str]:
    """The warning when the two rates differ by more than :data:`RATE_TOLERANCE`; None when they agree or
    one is unknown (a checkpoint from before the rate was stored)."""
    if not trained_hz or not data_hz:
        return None
    ratio = data_hz / trained_hz
    if 1.0 / RATE_TOLERANCE <= ratio <= RATE_TOLERANCE:
        return None
    return (f"the IMU here runs at {data_hz:.3g} Hz, the model was trained on {trained_hz:.3g} Hz: its IMU image "
            f"holds {ratio:.2g}x the samples of a training pair, so the IMU branch sees inputs unlike its "
            "training data (expect a larger error; train or fine-tune at this rate: tfodom train --init)")


def warn_imu_rate(norm_stats: Optional[dict], cfg, root: str | Path, seqs,
                  data_hz: Optional[float] = None) -> Optional[str]:
    """Warn once per process (both rates in the message) when the data's IMU rate (``data_hz`` when the
    caller has it, else read from ``root``) differs from the checkpoint's, one line on stderr; returns the
    message or None."""
    trained = (norm_stats or {}).get(RATE_KEY)
    if not trained:
        return None
    msg = rate_mismatch(float(trained), dataset_imu_rate(cfg, root, seqs) if data_hz is None else data_hz)
    if msg and msg not in _warned:
        _warned.add(msg)
        print(f"tfodom: warning: {msg}", file=sys.stderr, flush=True)
    return msg


def set_imu_regime(model, data_hz: Optional[float]) -> bool:
    """Switch ``model``'s head (a :class:`~transfusionodom.model.network.TransFusionOdom`) to its sparse-IMU
    gains when it has them and ``data_hz`` <= SPARSE_IMU_HZ, else to the gains of the IMU as recorded;
    returns whether the sparse ones are on."""
    head = model.head
    sparse = bool(float(getattr(head, "sparse_fitted", 0.0))) and data_hz is not None and data_hz <= SPARSE_IMU_HZ
    head.sparse_imu = sparse
    return sparse


def use_imu_regime(module, root: str | Path, seqs, quiet: bool = False,
                   data_hz: Optional[float] = None) -> Optional[float]:
    """:func:`set_imu_regime` for the data set at ``root`` (its median IMU rate over ``seqs``, or ``data_hz``
    when the caller has read it), one line on stderr when the sparse gains are on (unless ``quiet``);
    returns the rate (None without an IMU)."""
    hz = dataset_imu_rate(module.cfg, root, seqs) if data_hz is None else data_hz
    if set_imu_regime(module.model, hz) and not quiet:
        print(f"tfodom: the IMU of {root} runs at {hz:.3g} Hz: the model uses its sparse-IMU gains (fitted on its "
              "training pairs cut to one IMU sample a scan)", file=sys.stderr, flush=True)
    return hz
