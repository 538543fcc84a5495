"""Data loading with exact resume: the data order is a function of (seed, epoch, rank) and the
position inside the epoch, the loop and the global RNG are saved in ``last.ckpt``, so ``--resume``
continues mid-epoch with the very next batch.

- :class:`EpochSampler`: one rank's share of an epoch, a permutation of (seed, epoch), skippable.
- :class:`ResumableLoader`: a DataLoader with that sampler and ``state_dict`` / ``load_state_dict``.
- :class:`LoaderPosition`: the callback that keeps the loader's position current.
- :func:`get_rng_state` / :func:`set_rng_state`: torch, NumPy and Python RNG as plain containers.
- :class:`WindowData`: the one LightningDataModule (resumable, rank-sharded loaders over given datasets);
  :func:`build_data` makes it from the project's cache (:class:`~transfusionodom.data.splits.CacheSplits`).
"""

from __future__ import annotations

import math
import random
from typing import Callable, Optional

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Sampler

from transfusionodom.config import Config
from transfusionodom.data.splits import CacheSplits
from transfusionodom.data.windows import collate_windows
from transfusionodom.errors import UserError
from transfusionodom.preprocess.cache import ensure_cache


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


# --------------------------------------------------------------------------- data


def per_device_batch(global_batch: int, world_size: int) -> int:
    """Windows per device and step for a global batch of ``global_batch`` windows (``optim.batch_size``,
    the paper's 16 on one GPU) split over ``world_size`` processes (devices x nodes).

    The configured batch is the global one, so the learning rate means the same on any number of
    devices; a batch the devices cannot share evenly is a :class:`UserError`.
    """
    if world_size < 1:
        raise ValueError(f"world size must be >= 1, got {world_size}")
    if global_batch < 1 or global_batch % world_size:
        raise UserError(f"optim.batch_size={global_batch} is the global batch and must split evenly over the "
                        f"{world_size} training processes (devices x nodes); choose a multiple of {world_size}",
                        "optim.batch_size")
    return global_batch // world_size


class WindowData(L.LightningDataModule):
    """Resumable, rank-sharded loaders over given datasets.

    Args:
        train: dataset of window dicts (the batch contract of docs/ARCHITECTURE.md, unbatched).
        val: dataset of validation windows (loss terms) or None.
        val_pairs: dataset of validation pairs (window of 1, ``seq`` and ``start`` set) or None.
        batch_size: the GLOBAL batch in windows; each of the trainer's processes loads
            :attr:`batch_size` = ``batch_size / world_size`` (:func:`per_device_batch`).
    """

    def __init__(self, train: Dataset, val: Optional[Dataset], val_pairs: Optional[Dataset], batch_size: int,
                 seed: int = 0, num_workers: int = 0, collate_fn: Optional[Callable] = None,
                 pair_batch_size: Optional[int] = None):
        super().__init__()
        self.train, self.val, self.val_pairs = train, val, val_pairs
        self.global_batch_size, self.seed, self.num_workers = int(batch_size), seed, num_workers
        self.collate_fn = collate_fn
        self.pair_batch_size = pair_batch_size or max(batch_size * 4, 1)

    def _rank(self) -> tuple[int, int]:
        t = self.trainer
        return (t.global_rank, t.world_size) if t is not None else (0, 1)

    @property
    def batch_size(self) -> int:
        """Windows per process and step: the global batch over the trainer's world size."""
        return per_device_batch(self.global_batch_size, self._rank()[1])

    def train_dataloader(self):
        rank, world = self._rank()
        drop_last = len(self.train) > self.global_batch_size  # type: ignore[arg-type]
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


def build_data(cfg: Config, norm_stats: Optional[dict] = None, workers: int = 1,
               rebuild_cache: bool = False) -> tuple[WindowData, dict]:
    """The project's cache and datasets for ``cfg`` -> (:class:`WindowData`, IMU normalisation stats).

    Builds (or refreshes) the pre-processing cache of the train + val sequences first
    (:func:`transfusionodom.preprocess.cache.ensure_cache`); the datasets are those of
    :class:`~transfusionodom.data.splits.CacheSplits`. ``norm_stats`` (from a checkpoint) replaces the
    statistics fitted on the training split. A cache made with another config or from changed inputs
    is refused unless ``rebuild_cache``.
    """
    cache = ensure_cache(cfg, [*cfg.data.train_seqs, *cfg.data.val_seqs], workers=workers, rebuild=rebuild_cache)
    dm = CacheSplits(cfg, normalization_stats=norm_stats, cache_dir=cache)
    dm.setup()
    if dm.train_set is None:
        raise UserError("no training sequences left (data.train_seqs)", cache)
    pairs = [dm.pairs_dataset(s) for s in dm.val_seqs]
    val_pairs = ConcatDataset(pairs) if pairs else None
    # every training pair (views of the cached arrays): calibration.fit_on=train+val, and the ICP's
    # rotation offset of the gyro-bias estimate (training.trainer.offset_pairs)
    cal_seqs = calibration_train_seqs(dm.train_seqs, int(getattr(cfg.calibration, "train_worlds", 0) or 0))
    train_pairs = ConcatDataset([dm.pairs_dataset(s) for s in cal_seqs]) if cal_seqs else None
    data = WindowData(dm.train_set, dm.val_set, val_pairs, batch_size=int(cfg.optim.batch_size), seed=cfg.seed,
                      num_workers=int(cfg.data.num_workers), collate_fn=collate_windows,
                      pair_batch_size=int(cfg.optim.batch_size) * int(cfg.data.window))
    data.train_pairs = train_pairs
    data.train_pair_seqs = list(cal_seqs)
    return data, dm.normalization_stats


def calibration_train_seqs(train_seqs, worlds: int) -> list[str]:
    """The training sequences whose pairs the calibration reads (``calibration.train_worlds``): all when
    ``worlds`` is 0 or not fewer than them, else ``worlds`` of them evenly spread, in order."""
    seqs = list(train_seqs)
    if worlds <= 0 or worlds >= len(seqs):
        return seqs
    picks = np.unique(np.linspace(0, len(seqs) - 1, worlds).round().astype(int))
    return [seqs[int(k)] for k in picks]
