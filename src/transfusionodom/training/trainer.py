"""The engineering of training: the Lightning Trainer and ``fit`` (``tfodom train``: :mod:`transfusionodom.cli.train`).

- :func:`build_trainer`: devices, DDP, precision, TensorBoard, ``last.ckpt`` every
  ``trainer.checkpoint_every_n_steps`` steps, ``best.ckpt`` by ``val/t_rel``, atomic checkpoint
  writes (:class:`~transfusionodom.training.checkpoints.AtomicCheckpointIO`).
- :func:`fit`: train a config on a data module into a run directory (resolved config, IMU
  normalisation statistics, logs, checkpoints); ``resume`` continues from ``last.ckpt``; ``after_fit``
  runs at the end of training, in the run directory's lock (``tfodom train`` passes
  :func:`transfusionodom.inference.calibrate.calibrate_after_fit`, the sigma calibration).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

import lightning as L
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ModelCheckpoint

from transfusionodom import config as config_mod
from transfusionodom.config import Config
from transfusionodom.data.loaders import LoaderPosition, per_device_batch
from transfusionodom.errors import UserError
from transfusionodom.fsutil import folder_lock, write_text
from transfusionodom.precision import announce, training_precision
from transfusionodom.training.checkpoints import (AtomicCheckpointIO, LastCheckpoint, check_same_config, load_weights,
                                                  newest_checkpoint, read_checkpoint, remove_partial_writes)
from transfusionodom.training.loss import NonFiniteLossError
from transfusionodom.training.module import OdometryModule
from transfusionodom.training.prior_fit import fit_prior_gain, start_head_at_prior
from transfusionodom.training.progress import ValidationLines, quiet_third_party

# (cfg, run_dir, data module, trainer) -> anything: run by fit at the end of training
AfterFit = Callable[[Config, Path, L.LightningDataModule, L.Trainer], Any]


def resolve_precision(precision: str, accelerator: str) -> str:
    """``trainer.precision`` -> Lightning's precision; ``auto`` is chosen by the hardware and said
    in one line (:func:`transfusionodom.precision.training_precision`)."""
    return announce(training_precision(precision, accelerator), "training")


class StepTimer(Callback):
    """Lightning callback: wall time of each optimiser step (``times``: batch start to batch end, for budgets
    and reports) and the time each step started (``starts``: their gaps hold everything between steps too)."""

    def __init__(self):
        self.times: list[float] = []
        self.starts: list[float] = []
        self._t = None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self._t = time.perf_counter()
        self.starts.append(self._t)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if self._t is not None:
            self.times.append(time.perf_counter() - self._t)


def build_trainer(cfg: Config, run_dir: str | Path, callbacks: Iterable[Callback] = (), logger: bool = True,
                  validate_trajectory: bool = True, **overrides) -> L.Trainer:
    """The Lightning Trainer for ``cfg.trainer``, writing into ``run_dir``.

    ``run_dir/checkpoints/last.ckpt`` every ``trainer.checkpoint_every_n_steps`` optimiser steps and
    after every validation (:class:`~transfusionodom.training.checkpoints.LastCheckpoint`),
    ``run_dir/checkpoints/best.ckpt`` (lowest ``val/t_rel``), ``run_dir/tensorboard/``.
    """
    quiet_third_party()
    t = cfg.trainer
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "checkpoints"
    last = LastCheckpoint(ckpt_dir / "last.ckpt", int(t.checkpoint_every_n_steps))
    best = ModelCheckpoint(dirpath=ckpt_dir, filename="best", monitor="val/t_rel", mode="min", save_top_k=1,
                           auto_insert_metric_name=False, enable_version_counter=False,
                           save_on_train_epoch_end=False)  # after each validation
    cbs: list[Callback] = [LoaderPosition(), last, *([best] if validate_trajectory else []), *callbacks]
    if cfg.optim.ema_decay > 0:
        # Lightning's EMA: validation runs on the averaged weights and every checkpoint's
        # state_dict holds them (the raw weights go to current_model_state for --resume)
        from lightning.pytorch.callbacks import EMAWeightAveraging

        cbs.append(EMAWeightAveraging(decay=float(cfg.optim.ema_decay)))
    tb = False
    if logger:
        from lightning.pytorch.loggers import TensorBoardLogger

        tb = TensorBoardLogger(save_dir=str(run_dir), name="tensorboard", version="")
        cbs.append(LearningRateMonitor(logging_interval="step"))
    kwargs: dict[str, Any] = dict(
        accelerator=t.accelerator, devices=t.devices, num_nodes=t.num_nodes, strategy=t.strategy,
        precision=resolve_precision(t.precision, t.accelerator), max_epochs=t.max_epochs, max_steps=t.max_steps,
        max_time=t.max_time, log_every_n_steps=t.log_every_n_steps,
        check_val_every_n_epoch=None if t.val_check_interval else t.check_val_every_n_epoch,
        val_check_interval=int(t.val_check_interval) if t.val_check_interval else None,
        deterministic=t.deterministic,
        gradient_clip_val=cfg.optim.grad_clip or None, default_root_dir=str(run_dir), logger=tb,
        callbacks=cbs, plugins=[AtomicCheckpointIO()], use_distributed_sampler=False,
        # no Lightning default checkpoint (it writes in on_train_epoch_end, where a resume is not exact)
        enable_checkpointing=any(isinstance(c, ModelCheckpoint) for c in cbs),
        enable_model_summary=False, num_sanity_val_steps=0,
    )
    kwargs.update(overrides)
    return L.Trainer(**kwargs)


def fit(cfg: Config, run_dir: str | Path, data: L.LightningDataModule, norm_stats: Optional[dict] = None,
        resume: bool = False, callbacks: Iterable[Callback] = (), logger: bool = True,
        log: Optional[Callable[[str], None]] = None, after_fit: Optional[AfterFit] = None,
        init: Optional[tuple[dict, Path]] = None, refit_prior_gains: bool = True,
        **trainer_overrides) -> tuple[OdometryModule, L.Trainer]:
    """Train ``cfg`` on ``data`` into ``run_dir`` (resolved config, stats, logs, checkpoints).

    ``optim.batch_size`` is the global batch, split over the trainer's processes
    (:func:`~transfusionodom.data.loaders.per_device_batch`; refused before anything is written
    when it does not split evenly); ``log`` (e.g. ``print``) gets one line with the global batch,
    the per-device batch and the learning rate. ``after_fit(cfg, run_dir, data, trainer)``: run in every
    training process once training has ended (e.g.
    :func:`transfusionodom.inference.calibrate.calibrate_after_fit`, the sigma calibration of
    ``tfodom train``); None: nothing. ``init = (state_dict, path)``: a new run starts from these weights
    (``tfodom train --init``; the caller checks the network with
    :func:`~transfusionodom.training.checkpoints.check_same_model`) instead of the data's prior, and the
    priors' gains are refitted on ``data``'s training split unless ``refit_prior_gains`` is False."""
    run_dir = Path(run_dir)
    if not _launched_worker():   # the processes DDP starts share the first one's lock
        with folder_lock(run_dir, "run directory"):
            return _fit_locked(cfg, run_dir, data, norm_stats, resume, callbacks, logger, after_fit, log,
                               trainer_overrides, init, refit_prior_gains)
    return _fit_locked(cfg, run_dir, data, norm_stats, resume, callbacks, logger, after_fit, log, trainer_overrides,
                       init, refit_prior_gains)


def _launched_worker() -> bool:
    """True in a training process other than the first (DDP ranks, other nodes, SLURM tasks)."""
    return any(os.environ.get(k, "0") not in ("", "0") for k in ("RANK", "LOCAL_RANK", "NODE_RANK", "SLURM_PROCID"))


def _fit_locked(cfg, run_dir: Path, data, norm_stats, resume, callbacks, logger, after_fit, log, trainer_overrides,
                init=None, refit_prior_gains=True):
    remove_partial_writes(run_dir / "checkpoints")   # temporary files of a writer killed mid-write
    ckpt_path = None
    if resume:
        ckpt_path = newest_checkpoint(run_dir)
        ckpt = read_checkpoint(ckpt_path)
        check_same_config(ckpt["hyper_parameters"]["config"], config_mod.to_dict(cfg), ckpt_path)
        norm_stats = ckpt["hyper_parameters"].get("norm_stats") or norm_stats
    elif any((run_dir / "checkpoints").glob("*.ckpt")):
        raise UserError("run directory already holds checkpoints; use --resume or another --out", run_dir)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    module = OdometryModule(cfg, norm_stats)
    if resume:
        load_weights(module, ckpt["state_dict"], ckpt_path)   # refuse weights that do not fit before Lightning
        del ckpt
    elif init is not None:
        load_weights(module, init[0], init[1])
        line = start_from_weights(module, getattr(data, "train", None), refit_prior_gains)
        if log is not None and line:
            log(f"--init {init[1]}: {line}")
    else:
        start_head_at_prior(module, getattr(data, "train", None))
    has_pairs = getattr(data, "val_pairs", None) is not None and trainer_overrides.get("limit_val_batches") != 0
    if log is not None:   # a line per validation; the progress bar only on a terminal (a log file gets the lines)
        callbacks = [*callbacks, ValidationLines(log, cfg.trainer.max_time)]
        trainer_overrides.setdefault("enable_progress_bar", sys.stdout.isatty())
    trainer = build_trainer(cfg, run_dir, callbacks, logger, validate_trajectory=has_pairs, **trainer_overrides)
    per_device = per_device_batch(int(cfg.optim.batch_size), trainer.world_size)
    if log is not None and trainer.is_global_zero:
        log(batch_line(cfg, trainer.world_size, per_device))
    fresh_files = []
    if trainer.is_global_zero:
        if not resume:
            fresh_files = _clear_failed_start(run_dir)
        config_mod.save_config(module.cfg, run_dir / "config.yaml")
        write_text(run_dir / "norm_stats.json", json.dumps(module.hparams["norm_stats"], indent=1) + "\n")
    try:
        trainer.fit(module, datamodule=data, ckpt_path=str(ckpt_path) if ckpt_path else None, weights_only=True)
    except NonFiniteLossError as exc:
        _undo_failed_start(run_dir, fresh_files, resume)
        raise UserError(str(exc), run_dir) from None
    except BaseException:
        _undo_failed_start(run_dir, fresh_files, resume)
        raise
    if after_fit is not None:
        after_fit(cfg, run_dir, data, trainer)
    return module, trainer


def start_from_weights(module: OdometryModule, train, refit_prior_gains: bool = True) -> str:
    """After loading a checkpoint's weights into a new run: refit the priors' gains on ``train`` (the
    decoders' correction scale is kept, the decoders were trained with it; the held-out correction gate is
    reset to keep all of the correction); returns a line saying what."""
    head = module.model.head
    if not getattr(head, "prior", False):
        return "weights loaded (the model has no prior)"
    head.correction_kept.fill_(1.0)      # the decoders train in full; the gate is fitted again after training
    before = [round(float(v), 3) for v in head.prior_gain]
    if not refit_prior_gains or train is None or not len(train):
        return f"weights loaded, prior gains kept {before}"
    keep = head.correction_scale.clone()
    fit_prior_gain(module, train)
    head.correction_scale.copy_(keep)
    return f"weights loaded, prior gains refitted on the new training data: {before} -> " \
           f"{[round(float(v), 3) for v in head.prior_gain]}"


# what a fresh start writes into a run directory before its first checkpoint
_START_FILES = ("config.yaml", "norm_stats.json", "tensorboard")


def _clear_failed_start(run_dir: Path) -> list[Path]:
    """A fresh start into a run directory without checkpoints: remove what an earlier start that failed
    (or was killed) before its first checkpoint wrote, so its TensorBoard file is not mixed with this one's."""
    if not ((run_dir / "config.yaml").is_file() and (run_dir / "norm_stats.json").is_file()):
        return [run_dir / n for n in _START_FILES if not (run_dir / n).exists()]
    for name in _START_FILES:
        p = run_dir / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    return [run_dir / n for n in _START_FILES]


def _undo_failed_start(run_dir: Path, files: list[Path], resume: bool) -> None:
    """A fresh start that failed before its first checkpoint leaves nothing behind (resumed runs keep all)."""
    if resume or not files or any((run_dir / "checkpoints").glob("*.ckpt")):
        return
    for p in files:
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    for d in (run_dir / "checkpoints", run_dir):
        try:
            d.rmdir()        # only when empty
        except OSError:
            pass


def batch_line(cfg: Config, world_size: int, per_device: int) -> str:
    """The line ``tfodom train`` prints: global batch (windows and pairs), its split, learning rate."""
    b, w = int(cfg.optim.batch_size), int(cfg.data.window)
    return (f"batch: {b} windows ({b * w} pairs) a step globally = {per_device} per process x {world_size} "
            f"process(es); learning rate {cfg.optim.lr:g} (optim.lr, not scaled: the batch is global)")
