"""Training with PyTorch Lightning (``tfodom train``: :mod:`transfusionodom.cli.train`).

- :mod:`.module`: :class:`OdometryModule`, the LightningModule (the science: step, loss, metrics).
- :mod:`.loss`: the multi-task loss.
- :mod:`.checkpoints`: reading, atomic writing and config checks of checkpoints.
- :mod:`.trainer`: the Trainer factory and :func:`fit`.

Data loading with exact resume is :mod:`transfusionodom.data.loaders`; the sigma calibration after
training is :func:`transfusionodom.inference.calibrate.calibrate_after_fit` (``fit(..., after_fit=...)``).
"""

# The documented Python entry points (docs/training.md), kept here for user scripts:
from transfusionodom.data.loaders import build_data  # noqa: F401  (user scripts: train.build_data(cfg))
from transfusionodom.training.module import OdometryModule  # noqa: F401  (user scripts load checkpoints with it)
from transfusionodom.training.trainer import fit  # noqa: F401  (user scripts: train.fit(cfg, run_dir, data, ...))
