"""The paper's experiments as commands: ``tfodom experiment ablation|rotation|modalities``, and
``tfodom experiment learning-curve`` (:mod:`.learning_curve`, not in the paper).

    tfodom experiment ablation   [--budget 2m] [--config small] [--data DIR] [--out DIR] [--cases ...]
    tfodom experiment rotation   ...   (16 rotation combinations x L1/L2 = 32 cases)
    tfodom experiment modalities ...   (the generalisation table; simulated with the camera on)

Each writes into ``--out`` (default ``runs/experiments/<name>``): ``<name>.md`` (our table beside
the paper's numbers, the scale it ran at, versions), ``<name>.json`` (every case's record: status,
exact config and overrides, seed, steps, metrics, loss curves; plus versions and the machine),
``<name>.html`` (the same with figures inline), the figure(s) ``<name>_*.png``, and per case
``cases/<case>/run`` (the training run) and ``cases/<case>/pred`` (predicted trajectories).

Modules: :mod:`.run_context` (stage log, budgets, threads, provenance), :mod:`.splits` (which
worlds train, validate, test), :mod:`.simulate` (the small default dataset), :mod:`.cases` (one
case: config, cache, training, prediction), :mod:`.scoring` (metrics of a case), :mod:`.ablation`,
:mod:`.rotation`, :mod:`.modalities` (case lists, paper numbers, tables, figures), :mod:`.table`
(one table experiment end to end), :mod:`.summary` (writing the outputs), :mod:`.recipe` (the demo's
learned models, which the learning curve trains too). The command's options live in
:mod:`transfusionodom.cli.experiment`; this package's import stays light (the command's ``--help``).
"""

from __future__ import annotations

EXPERIMENTS = ("ablation", "rotation", "modalities")     # the paper's tables
LEARNING_CURVE = "learning-curve"

__all__ = ["EXPERIMENTS", "LEARNING_CURVE"]
