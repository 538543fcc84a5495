"""Loading a trained model for inference: :func:`load_module`.

A checkpoint of ``tfodom train`` is a weights-only dict (``hyper_parameters`` with the config and
the IMU normalisation statistics, ``state_dict``, and, once calibrated, ``calibration``:
:mod:`transfusionodom.uncertainty.calibration`).
"""

from __future__ import annotations

from pathlib import Path

import torch

from transfusionodom.errors import UserError
from transfusionodom.training.checkpoints import load_weights, read_checkpoint
from transfusionodom.training.module import OdometryModule
from transfusionodom.uncertainty.calibration import checkpoint_calibration


def load_module(checkpoint: str | Path, device: str | torch.device = "cpu") -> OdometryModule:
    """OdometryModule from a checkpoint (weights_only load), in eval mode on ``device``, with the
    checkpoint's sigma calibration as ``module.calibration`` (the identity when it has none)."""
    ckpt = read_checkpoint(checkpoint)
    hp = ckpt["hyper_parameters"]
    module = OdometryModule(hp["config"], hp.get("norm_stats") or None)
    load_weights(module, ckpt["state_dict"], checkpoint)
    try:
        module.calibration = checkpoint_calibration(ckpt)   # identity when the checkpoint has none
    except ValueError as exc:
        raise UserError(f"bad calibration entry ({exc})", checkpoint) from None
    return module.eval().to(device)
