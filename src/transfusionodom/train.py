"""Training with PyTorch Lightning: ``tfodom train --config CFG [key=value ...] [--out RUN] [--resume]``.

- :class:`OdometryModule` (the science): the network (``model_from_config``), the multi-task loss
  (:mod:`transfusionodom.loss`), AdamW with a warm-up + cosine schedule, one step function for
  training and validation, and the trajectory validation: every validation sequence is predicted
  pair by pair, chained from the identity and scored with the project's KITTI evaluator
  (``val/t_rel`` %, ``val/r_rel`` deg/100 m, in the LiDAR frame).
- :func:`build_trainer` (the engineering): devices, DDP, precision, TensorBoard, ``last.ckpt``
  every ``trainer.checkpoint_every_n_steps`` steps, ``best.ckpt`` by ``val/t_rel``, atomic
  checkpoint writes (:class:`AtomicCheckpointIO`).
- :class:`ResumableLoader`: a DataLoader whose order is a function of (seed, epoch, rank) and
  whose position inside the epoch is saved in ``last.ckpt``, so ``--resume`` continues mid-epoch
  with the very next batch (together with optimiser, scheduler, RNG and loop state).

Checkpoints hold only tensors and plain Python containers (the config as a dict, normalisation
statistics as lists): ``torch.load(path, weights_only=True)`` reads them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

import lightning as L
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities import rank_zero_warn

from transfusionodom import config as config_mod
from transfusionodom.config import Config
from transfusionodom.errors import UserError
from transfusionodom.fsutil import atomic_path, write_text
from transfusionodom.loss import AXES, NonFiniteLossError, OdometryLoss, check_finite

# Config keys that may differ between a checkpoint and the config that loads it: where and how
# the run executes, not what is learned.
RUNTIME_KEYS = ("trainer.", "data.root", "data.cache", "data.imu_root", "data.num_workers")


# --------------------------------------------------------------------------- config / checkpoints


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a.b.c": value}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(a: dict, b: dict, ignore: Iterable[str] = RUNTIME_KEYS) -> list[str]:
    """Keys (dotted) whose values differ between two config dicts, runtime keys ignored.

    A key present in only one of them (a config key added to tfodom after a checkpoint was
    written) counts as equal when the other side holds that key's default value.
    """
    fa, fb = flatten(a), flatten(b)
    defaults = flatten(config_mod.to_dict(Config()))
    ignore = tuple(ignore)
    keys = sorted(set(fa) | set(fb))
    out = []
    for k in keys:
        if k.startswith(ignore):
            continue
        va, vb = fa.get(k, defaults.get(k, "<missing>")), fb.get(k, defaults.get(k, "<missing>"))
        if va != vb:
            out.append(k)
    return out


def check_same_config(ckpt_cfg: dict, cfg: dict, path: object) -> None:
    """Refuse (UserError) a checkpoint whose config differs from ``cfg`` in a non-runtime key."""
    diff = config_differences(ckpt_cfg, cfg)
    if diff:
        fa, fb = flatten(ckpt_cfg), flatten(cfg)
        shown = "; ".join(f"{k}: checkpoint {fa.get(k, '<missing>')!r} vs config {fb.get(k, '<missing>')!r}"
                          for k in diff[:8])
        more = f" (+{len(diff) - 8} more)" if len(diff) > 8 else ""
        raise UserError(f"checkpoint was trained with another config; differing keys: {shown}{more}", path)


def read_checkpoint(path: str | Path) -> dict:
    """``torch.load(weights_only=True)`` of a checkpoint, with a UserError for a missing/bad file."""
    path = Path(path)
    if not path.is_file():
        raise UserError("checkpoint not found", path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated file, pickled code, not a checkpoint
        raise UserError(f"cannot read checkpoint ({exc.__class__.__name__}: {str(exc).splitlines()[0][:200]})",
                        path) from None
    if "state_dict" not in ckpt or "config" not in ckpt.get("hyper_parameters", {}):
        raise UserError("not a transfusionodom checkpoint (no state_dict / hyper_parameters.config)", path)
    return ckpt


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoints written to a temporary file beside the target and renamed onto it.

    Lightning 2.6's ``_atomic_save`` writes through an fsspec transaction whose temporary file
    lives in the system temp folder and is *moved* (a copy when /tmp is another file system), so
    a kill can leave a truncated ``last.ckpt``. Here the rename is on the same file system and
    therefore atomic.
    """

    def save_checkpoint(self, checkpoint: dict, path, storage_options=None) -> None:
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO takes no storage_options")
        with atomic_path(path) as tmp:
            torch.save(checkpoint, tmp)


# --------------------------------------------------------------------------- resumable data order


class EpochSampler(Sampler[int]):
    """Indices of one rank's share of an epoch: a permutation of (seed, epoch), or in order.

    The order depends only on ``seed``, ``epoch`` (``set_epoch``, called by Lightning), ``rank``
    and ``world``; the list is padded by wrapping so every rank gets ``ceil(n / world)``.
    :meth:`resume` skips the first indices of one epoch (used once, after loading a checkpoint).
    """

    def __init__(self, n: int, shuffle: bool, seed: int = 0, rank: int = 0, world: int = 1):
        self.n, self.shuffle, self.seed, self.rank, self.world = n, shuffle, seed, rank, world
        self.epoch = 0
        self._resume: Optional[tuple[int, int]] = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def resume(self, epoch: int, skip: int) -> None:
        self._resume = (int(epoch), int(skip))

    def __len__(self) -> int:
        return math.ceil(self.n / self.world) if self.n else 0

    def indices(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        total = len(self) * self.world
        order = (order * (total // max(self.n, 1) + 1))[:total] if self.n else []
        return order[self.rank::self.world]

    def __iter__(self):
        idx = self.indices()
        if self._resume is not None:
            epoch, skip = self._resume
            self._resume = None
            if epoch == self.epoch:
                idx = idx[skip:]
        return iter(idx)


class ResumableLoader(DataLoader):
    """DataLoader with a :class:`EpochSampler` and ``state_dict`` / ``load_state_dict``.

    Lightning stores ``state_dict()`` in ``last.ckpt`` (``loops.fit_loop.state_dict.combined_loader``)
    and calls ``load_state_dict`` on resume; :class:`LoaderPosition` keeps ``position`` (batches
    trained on in this epoch) current, since Lightning pre-fetches one batch ahead.
    """

    def __init__(self, dataset: Dataset, batch_size: int, shuffle: bool, seed: int = 0, rank: int = 0,
                 world: int = 1, num_workers: int = 0, collate_fn: Optional[Callable] = None,
                 drop_last: bool = False):
        sampler = EpochSampler(len(dataset), shuffle, seed, rank, world)  # type: ignore[arg-type]
        super().__init__(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                         collate_fn=collate_fn, drop_last=drop_last,
                         generator=torch.Generator().manual_seed(seed),  # keep the global RNG untouched
                         persistent_workers=False)
        self.position = 0

    def state_dict(self) -> dict:
        return {"epoch": int(self.sampler.epoch), "position": int(self.position)}  # type: ignore[attr-defined]

    def load_state_dict(self, state: dict) -> None:
        self.position = int(state["position"])
        self.sampler.resume(state["epoch"], self.position * int(self.batch_size or 1))  # type: ignore[attr-defined]


def _loaders(obj) -> list:
    if isinstance(obj, DataLoader):
        return [obj]
    if isinstance(obj, dict):
        return [x for v in obj.values() for x in _loaders(v)]
    if isinstance(obj, (list, tuple)):
        return [x for v in obj for x in _loaders(v)]
    return []


class LoaderPosition(Callback):
    """Keeps :attr:`ResumableLoader.position` equal to the batches completed in this epoch.

    Runs before the checkpoint callbacks (Lightning calls ModelCheckpoint last).
    """

    def _set(self, trainer, value: Optional[int]) -> None:
        for dl in _loaders(trainer.train_dataloader):
            if isinstance(dl, ResumableLoader):
                dl.position = value

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        # not called when Lightning resumes in the middle of an epoch: the loaded position stays
        self._set(trainer, 0)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._set(trainer, batch_idx + 1)


# --------------------------------------------------------------------------- RNG state (plain containers)


def get_rng_state() -> dict:
    """Global RNG states of torch, NumPy and Python as tensors / lists (weights_only-safe)."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
        "python": {"version": py_state[0], "state": list(py_state[1]), "gauss": py_state[2]},
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))


# --------------------------------------------------------------------------- the LightningModule


def _to_list(x):
    if isinstance(x, dict):
        return {k: _to_list(v) for k, v in x.items()}
    if isinstance(x, (np.ndarray, torch.Tensor)):
        return np.asarray(x).tolist()
    if isinstance(x, (list, tuple)):
        return [_to_list(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def flatten_inputs(inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """{modality: (B, W, C, H, W)} -> {modality: (B*W, C, H, W)}."""
    return {k: v.flatten(0, 1) for k, v in inputs.items()}


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Learning-rate multiplier: linear warm-up, then cosine to 0 at step ``total``;
    constant after warm-up when ``total`` is 0 (a run bounded only by time)."""
    if step < warmup:
        return (step + 1) / warmup
    if total <= 0:
        return 1.0
    p = min(1.0, (step - warmup) / max(total - warmup, 1))
    return 0.5 * (1.0 + math.cos(math.pi * p))


class OdometryModule(L.LightningModule):
    """TransFusionOdom + multi-task loss + AdamW/cosine, trained on window batches.

    Args:
        config: the run's :class:`Config` or its plain-dict form (as stored in checkpoints).
        norm_stats: the IMU normalisation statistics of the training cache (plain lists);
            stored in every checkpoint so prediction normalises new data identically.
        val_gt: optional ``{seq: (N, 4, 4)}`` ground-truth poses (LiDAR frame) of the validation
            sequences; without it the GT trajectory is chained from the pairs' GT f2f.
    """

    def __init__(self, config: Config | dict, norm_stats: Optional[dict] = None):
        super().__init__()
        cfg_dict = config_mod.to_dict(config) if isinstance(config, Config) else dict(config)
        self.cfg: Config = config_mod.from_dict(cfg_dict)
        cfg_dict = config_mod.to_dict(self.cfg)  # resolved (rotation_dim filled in)
        self.save_hyperparameters({"config": cfg_dict, "norm_stats": _to_list(norm_stats or {})})
        from transfusionodom.model.network import model_from_config

        self.model = model_from_config(self.cfg)
        self.criterion = OdometryLoss(self.cfg.loss)
        self._val_pairs: list[tuple[torch.Tensor, ...]] = []
        self._rng_to_restore: Optional[dict] = None

    # ---- the science

    def forward(self, inputs: dict[str, torch.Tensor]) -> dict:
        return self.model(inputs)

    def predict_pairs(self, inputs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """inputs {modality: (N, C, H, W)} -> relative poses (N, 4, 4) float64 and bounded s (N, 6)."""
        return self.pairs_from_output(self.model(inputs))

    def pairs_from_output(self, out: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """A model output -> relative poses (N, 4, 4) float64 and bounded s (N, 6)."""
        return self.criterion.relative_poses(out, torch.float64), self.criterion.log_var(out)

    def shared_step(self, batch: dict, batch_idx: int, stage: str) -> torch.Tensor:
        """One window batch -> loss; logs every term under ``stage/``."""
        inputs = flatten_inputs(batch["inputs"])  # (B*W, C, H, W)
        if stage == "train":
            inputs = self.drop_imu(inputs)
        out = self.model(inputs)  # (B*W, ...)
        terms = self.criterion(out, batch["f2f"], batch["f2g"], batch.get("valid"))
        check_finite(terms, self.global_step, batch_idx)
        B = batch["f2f"].shape[0]
        on_step = stage == "train"
        kw = dict(on_step=on_step, on_epoch=True, batch_size=B, sync_dist=not on_step, add_dataloader_idx=False)
        self.log(f"{stage}/loss", terms["loss"], prog_bar=True, **kw)
        for k, v in terms.items():
            if k != "loss":
                self.log(f"{stage}/{k}", v, **kw)
        return terms["loss"]

    def drop_imu(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``data.imu_dropout``: each pair's IMU image zeroed with that probability."""
        p = float(self.cfg.data.imu_dropout)
        if p <= 0 or "imu" not in inputs:
            return inputs
        imu = inputs["imu"]
        keep = (torch.rand(imu.shape[0], device=imu.device) >= p).to(imu.dtype)
        return dict(inputs, imu=imu * keep.view(-1, *([1] * (imu.dim() - 1))))

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        return self.shared_step(batch, batch_idx, "train")

    def validation_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        if dataloader_idx == 0:
            self.shared_step(batch, batch_idx, "val")
            return
        # dataloader 1: consecutive pairs of the validation sequences, for val/t_rel and val/r_rel
        T, s = self.predict_pairs(flatten_inputs(batch["inputs"]))  # (B, 4, 4), (B, 6)
        seq_ids = torch.as_tensor([self.cfg.data.val_seqs.index(str(x)) for x in batch["seq"]], device=T.device)
        self._val_pairs.append((seq_ids, batch["start"].to(T.device), T, batch["f2f"].flatten(0, 1).double()))

    def on_validation_epoch_start(self) -> None:
        self._val_pairs = []

    def on_validation_epoch_end(self) -> None:
        if not self._val_pairs:
            return
        seq, idx, T, G = (torch.cat(x) for x in zip(*self._val_pairs))
        self._val_pairs = []
        if self.trainer.world_size > 1:  # every rank predicted its share: gather them all
            seq, idx, T, G = (self.all_gather(x).flatten(0, 1) for x in (seq, idx, T, G))
        metrics = trajectory_metrics(seq.cpu().numpy(), idx.cpu().numpy(), T.cpu().numpy(), G.cpu().numpy())
        if metrics:
            t_rel = float(np.mean([m["t_rel"] for m in metrics.values()]))
            r_rel = float(np.mean([m["r_rel"] for m in metrics.values()]))
            self.log("val/t_rel", t_rel, sync_dist=False, prog_bar=True)
            self.log("val/r_rel", r_rel, sync_dist=False)
            for sid, m in metrics.items():
                name = self.cfg.data.val_seqs[sid]
                self.log(f"val/t_rel_{name}", m["t_rel"], sync_dist=False)

    # ---- optimiser and schedule

    def configure_optimizers(self):
        o = self.cfg.optim
        if o.optimizer != "adamw":
            raise UserError(f"optim.optimizer={o.optimizer!r}: only 'adamw' is implemented", "config")
        groups = [{"params": [p for p in self.model.parameters() if p.requires_grad], "weight_decay": o.weight_decay}]
        loss_params = list(self.criterion.parameters())
        if loss_params:  # learned s_x, s_q: no weight decay (it would pull them to sigma = 1)
            groups.append({"params": loss_params, "weight_decay": 0.0})
        opt = torch.optim.AdamW(groups, lr=o.lr)
        if o.scheduler == "none":
            return opt
        total = self._total_steps()
        warm = int(o.warmup_steps)
        if total <= 0:
            rank_zero_warn("no step or epoch bound (a pure trainer.max_time budget): the cosine schedule "
                 "has no end to decay towards, so the learning rate stays at optim.lr after warm-up")
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: lr_factor(step, warm, total))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def _total_steps(self) -> int:
        """Optimiser steps of the whole run, for the cosine schedule; 0 when the run has no
        step or epoch bound (only ``trainer.max_time``).

        Computed from the data module's dataset length rather than with
        ``trainer.estimated_stepping_batches``: that property builds and pre-fetches the train
        loader before Lightning restores the loader state of a checkpoint, which would make a
        mid-epoch ``--resume`` start the epoch from its first batch again.
        """
        t = self.trainer
        dm = getattr(t, "datamodule", None)
        unbounded = not (t.max_epochs and t.max_epochs > 0) and not (t.max_steps and t.max_steps > 0)
        if unbounded:
            return 0
        if not isinstance(dm, WindowData):
            return max(int(t.estimated_stepping_batches), 1)
        per_rank = math.ceil(len(dm.train) / t.world_size)  # type: ignore[arg-type]
        drop_last = len(dm.train) > dm.batch_size * t.world_size  # type: ignore[arg-type]
        batches = per_rank // dm.batch_size if drop_last else math.ceil(per_rank / dm.batch_size)
        per_epoch = batches / max(int(t.accumulate_grad_batches), 1)
        steps = [math.ceil(per_epoch * t.max_epochs)] if t.max_epochs and t.max_epochs > 0 else []
        if t.max_steps and t.max_steps > 0:
            steps.append(int(t.max_steps))
        return max(min(steps), 1)

    # ---- resume: RNG and config checks

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["rng_states"] = get_rng_state()

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        check_same_config(checkpoint["hyper_parameters"]["config"], self.hparams["config"], "checkpoint")
        self._rng_to_restore = checkpoint.get("rng_states")

    def on_train_start(self) -> None:
        # restore the RNG exactly as it was when the checkpoint was taken (after loops, loaders
        # and optimisers are restored; nothing draws from the global RNG before the next step)
        if self._rng_to_restore is not None:
            set_rng_state(self._rng_to_restore)
            self._rng_to_restore = None


def trajectory_metrics(seq: np.ndarray, idx: np.ndarray, T: np.ndarray, G: np.ndarray) -> dict[int, dict]:
    """Chain predicted (T) and ground-truth (G) f2f poses per sequence; KITTI metrics per sequence.

    ``seq`` (M,) sequence ids, ``idx`` (M,) pair indices (duplicates from DDP padding are dropped),
    ``T``, ``G`` (M, 4, 4). A sequence too short for KITTI's 100-800 m segments is scored on
    segments of 10-80 m instead (``short_segments`` is then True in its entry); for one shorter
    than that, ``t_rel`` is the end-point drift (100 * |error of the last position| / path length)
    and ``r_rel`` the end rotation error per 100 m.
    """
    from transfusionodom import geometry
    from transfusionodom.metrics import KITTI_LENGTHS, evaluate_sequence

    out: dict[int, dict] = {}
    for sid in np.unique(seq):
        sel = np.nonzero(seq == sid)[0]
        order = sel[np.argsort(idx[sel], kind="stable")]
        _, first = np.unique(idx[order], return_index=True)
        order = order[first]
        pred = geometry.chain(T[order])
        gt = geometry.chain(G[order])
        m = evaluate_sequence(gt, pred)
        m["short_segments"] = False
        if not m.get("segments", 0):
            m = evaluate_sequence(gt, pred, lengths=tuple(L / 10.0 for L in KITTI_LENGTHS))
            m["short_segments"] = True
        if not m.get("segments", 0) or not np.isfinite(m["t_rel"]):
            length = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
            if length <= 0:
                continue
            E = np.linalg.solve(pred[-1], gt[-1])
            angle = float(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
            m = {"t_rel": 100.0 * float(np.linalg.norm(E[:3, 3])) / length,
                 "r_rel": np.degrees(angle) / length * 100.0, "segments": 0, "short_segments": True}
        out[int(sid)] = m
    return out


# --------------------------------------------------------------------------- data


class WindowData(L.LightningDataModule):
    """Resumable, rank-sharded loaders over given datasets.

    Args:
        train: dataset of window dicts (the batch contract of docs/ARCHITECTURE.md, unbatched).
        val: dataset of validation windows (loss terms) or None.
        val_pairs: dataset of validation pairs (window of 1, ``seq`` and ``start`` set) or None.
    """

    def __init__(self, train: Dataset, val: Optional[Dataset], val_pairs: Optional[Dataset], batch_size: int,
                 seed: int = 0, num_workers: int = 0, collate_fn: Optional[Callable] = None,
                 pair_batch_size: Optional[int] = None):
        super().__init__()
        self.train, self.val, self.val_pairs = train, val, val_pairs
        self.batch_size, self.seed, self.num_workers = batch_size, seed, num_workers
        self.collate_fn = collate_fn
        self.pair_batch_size = pair_batch_size or max(batch_size * 4, 1)

    def _rank(self) -> tuple[int, int]:
        t = self.trainer
        return (t.global_rank, t.world_size) if t is not None else (0, 1)

    def train_dataloader(self):
        rank, world = self._rank()
        drop_last = len(self.train) > self.batch_size * world  # type: ignore[arg-type]
        return ResumableLoader(self.train, self.batch_size, True, self.seed, rank, world, self.num_workers,
                               self.collate_fn, drop_last=drop_last)

    def val_dataloader(self):
        rank, world = self._rank()
        loaders = []
        for ds, bs in ((self.val, self.batch_size), (self.val_pairs, self.pair_batch_size)):
            if ds is None or len(ds) == 0:  # type: ignore[arg-type]
                loaders.append([])
                continue
            loaders.append(DataLoader(ds, batch_size=bs, sampler=EpochSampler(len(ds), False, 0, rank, world),
                                      num_workers=self.num_workers, collate_fn=self.collate_fn))
        return [dl for dl in loaders] if any(isinstance(d, DataLoader) for d in loaders) else []


def build_data(cfg: Config, norm_stats: Optional[dict] = None, workers: int = 1) -> tuple[WindowData, dict]:
    """The project's cache and datasets for ``cfg`` -> (:class:`WindowData`, IMU normalisation stats).

    Builds (or refreshes) the pre-processing cache of the train + val sequences first
    (:func:`transfusionodom.data.ensure_cache`). ``norm_stats`` (from a checkpoint) replaces the
    statistics fitted on the training split.
    """
    from torch.utils.data import ConcatDataset

    from transfusionodom.data.datamodule import TFOdomDataModule, ensure_cache
    from transfusionodom.data.windows import collate_windows

    cache = ensure_cache(cfg, workers=workers)
    dm = TFOdomDataModule(cfg, normalization_stats=norm_stats, cache_dir=cache)
    dm.setup()
    if dm.train_set is None:
        raise UserError("no training sequences left (data.train_seqs)", cache)
    pairs = [dm.pairs_dataset(s) for s in dm.val_seqs]
    val_pairs = ConcatDataset(pairs) if pairs else None
    data = WindowData(dm.train_set, dm.val_set, val_pairs, batch_size=int(cfg.optim.batch_size), seed=cfg.seed,
                      num_workers=int(cfg.data.num_workers), collate_fn=collate_windows,
                      pair_batch_size=int(cfg.optim.batch_size) * int(cfg.data.window))
    return data, dm.normalization_stats


# --------------------------------------------------------------------------- trainer


def resolve_precision(precision: str, accelerator: str) -> str:
    """``trainer.precision`` -> Lightning's precision; ``auto`` is chosen by the hardware and said
    in one line (:func:`transfusionodom.precision.training_precision`)."""
    from transfusionodom.precision import announce, training_precision

    return announce(training_precision(precision, accelerator), "training")


def build_trainer(cfg: Config, run_dir: str | Path, callbacks: Iterable[Callback] = (), logger: bool = True,
                  validate_trajectory: bool = True, **overrides) -> L.Trainer:
    """The Lightning Trainer for ``cfg.trainer``, writing into ``run_dir``.

    ``run_dir/checkpoints/last.ckpt`` every ``trainer.checkpoint_every_n_steps`` optimiser steps,
    ``run_dir/checkpoints/best.ckpt`` (lowest ``val/t_rel``), ``run_dir/tensorboard/``.
    """
    t = cfg.trainer
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "checkpoints"
    last = ModelCheckpoint(dirpath=ckpt_dir, filename="step{step}", save_top_k=0, save_last=True,
                           every_n_train_steps=max(int(t.checkpoint_every_n_steps), 1),
                           auto_insert_metric_name=False)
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
        enable_model_summary=False, num_sanity_val_steps=0,
    )
    kwargs.update(overrides)
    return L.Trainer(**kwargs)


def start_head_at_prior(module: OdometryModule, train: Optional[Dataset]) -> bool:
    """Start the pose head at the training split's mean motion, per-axis spread and matching
    log-variances (:meth:`OdometryLoss.prior`); a no-op for datasets that are not window datasets."""
    targets = getattr(train, "f2f_targets", None)
    if targets is None or not len(train):
        return False
    prior = module.criterion.prior(torch.from_numpy(targets()))
    module.model.head.set_prior(prior["translation"], prior["rotation"], prior["log_var"],
                                prior["translation_scale"], prior["rotation_scale"])
    return True


def fit(cfg: Config, run_dir: str | Path, data: L.LightningDataModule, norm_stats: Optional[dict] = None,
        resume: bool = False, callbacks: Iterable[Callback] = (), logger: bool = True,
        **trainer_overrides) -> tuple[OdometryModule, L.Trainer]:
    """Train ``cfg`` on ``data`` into ``run_dir`` (resolved config, stats, logs, checkpoints)."""
    run_dir = Path(run_dir)
    last = run_dir / "checkpoints" / "last.ckpt"
    ckpt_path = None
    if resume:
        if not last.is_file():
            raise UserError("--resume: no checkpoints/last.ckpt in the run directory", run_dir)
        ckpt = read_checkpoint(last)
        check_same_config(ckpt["hyper_parameters"]["config"], config_mod.to_dict(cfg), last)
        norm_stats = ckpt["hyper_parameters"].get("norm_stats") or norm_stats
        ckpt_path = str(last)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    module = OdometryModule(cfg, norm_stats)
    if not resume:
        start_head_at_prior(module, getattr(data, "train", None))
    has_pairs = getattr(data, "val_pairs", None) is not None and trainer_overrides.get("limit_val_batches") != 0
    trainer = build_trainer(cfg, run_dir, callbacks, logger, validate_trajectory=has_pairs, **trainer_overrides)
    if trainer.is_global_zero:
        config_mod.save_config(module.cfg, run_dir / "config.yaml")
        write_text(run_dir / "norm_stats.json", json.dumps(module.hparams["norm_stats"], indent=1) + "\n")
    try:
        trainer.fit(module, datamodule=data, ckpt_path=ckpt_path, weights_only=True)
    except NonFiniteLossError as exc:
        raise UserError(str(exc), run_dir) from None
    return module, trainer


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="YAML config (a path, or a packaged name: small.yaml, paper.yaml); "
                                         "with --resume defaults to RUN_DIR/config.yaml")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. trainer.max_epochs=5")
    parser.add_argument("--out", help="run directory (default runs/<config name>)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from RUN_DIR/checkpoints/last.ckpt (optimiser, scheduler, RNG, data position)")


def run(args: argparse.Namespace) -> int:
    if args.config is None and not args.resume:
        raise UserError("--config is required (or --resume with --out RUN_DIR)", "tfodom train")
    if args.config is None:
        if not args.out:
            raise UserError("--resume without --config needs --out RUN_DIR", "tfodom train")
        cfg_path = Path(args.out) / "config.yaml"
    else:
        cfg_path = Path(args.config)
    cfg = config_mod.load_config(cfg_path, args.overrides)
    run_dir = Path(args.out) if args.out else Path("runs") / Path(cfg_path).stem
    if not args.resume and (run_dir / "checkpoints" / "last.ckpt").exists():
        raise UserError("run directory already holds checkpoints; use --resume or another --out", run_dir)
    stats = None
    if args.resume:  # normalise the data exactly as the interrupted run did
        stats = read_checkpoint(run_dir / "checkpoints" / "last.ckpt")["hyper_parameters"].get("norm_stats") or None
    data, norm_stats = build_data(cfg, norm_stats=stats)
    module, trainer = fit(cfg, run_dir, data, norm_stats, resume=args.resume)
    best = trainer.checkpoint_callbacks[-1].best_model_path if trainer.checkpoint_callbacks else ""
    print(f"run directory: {run_dir}")
    if best:
        print(f"best checkpoint: {best}")
    return 0
