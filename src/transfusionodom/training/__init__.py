"""Training with PyTorch Lightning: ``tfodom train`` (:mod:`.trainer`).

- :mod:`.module`: :class:`OdometryModule`, the LightningModule (the science: step, loss, metrics).
- :mod:`.loaders`: data loading with exact resume (sampler, loader, position, RNG state), the data module.
- :mod:`.checkpoints`: reading, atomic writing and config checks of checkpoints.
- :mod:`.trainer`: the Trainer factory, :func:`fit` and the command.
"""

# The documented Python entry points (docs/training.md), kept here for user scripts:
from transfusionodom.data.loaders import build_data  # noqa: F401  (user scripts: train.build_data(cfg))
from transfusionodom.training.module import OdometryModule  # noqa: F401  (user scripts load checkpoints with it)
from transfusionodom.training.trainer import fit  # noqa: F401  (user scripts: train.fit(cfg, run_dir, data, ...))
