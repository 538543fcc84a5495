"""The cached train / val splits of a config, with the IMU normaliser of the train split.

    splits = CacheSplits(cfg)             # reads only the cache (cfg.data.cache or the default key folder)
    splits.setup()
    splits.train_set, splits.val_set      # WindowDatasets (training stride cfg.data.stride; val stride = window)
    splits.normalization_stats            # {"mean": [6], "std": [6], "channels": [...]}: store it with the model
    splits.pairs_dataset(seq)             # every pair of one cached sequence (prediction)

The one Lightning data module over these datasets is :class:`~transfusionodom.data.loaders.WindowData`
(:func:`~transfusionodom.data.loaders.build_data`). The cache is never built implicitly;
:func:`transfusionodom.preprocess.cache.ensure_cache` does that on request.
"""

from __future__ import annotations

from pathlib import Path

from transfusionodom.errors import UserError
from transfusionodom.io.sources import warn
from transfusionodom.preprocess.cache import load_cache
from transfusionodom.preprocess.imu_image import ImuNormalizer, imu_input_size
from transfusionodom.preprocess.manifest import cache_dir_for, read_manifest
from transfusionodom.data.windows import SequencePairs, WindowDataset, fit_normalizer, tune_malloc


class CacheSplits:
    """Windows of ``cfg.data.window`` pairs from the cache; training windows every ``cfg.data.stride`` pairs.

    Validation windows do not overlap (stride = window). Windows with a pair the IMU
    does not cover are left out of both when "imu" is a modality. Sequences the cache
    skipped (no IMU, e.g. KITTI 03) are dropped with a warning.

    Args:
        cfg: the :class:`~transfusionodom.config.Config`.
        normalization_stats: IMU normaliser to use instead of fitting one on the train
            split (e.g. the one stored in a checkpoint).
        cache_dir: the cache folder (default: :func:`cache_dir_for`).
        check_sources: refuse the cache when its input files changed (needs the data).
    """

    def __init__(self, cfg, normalization_stats: dict | None = None, cache_dir: str | Path | None = None,
                 check_sources: bool = True):
        self.cfg = cfg
        self.cache_dir = Path(cache_dir) if cache_dir else cache_dir_for(cfg)
        self.check_sources = check_sources
        self._stats = normalization_stats
        self.normalizer: ImuNormalizer | None = None
        self.train_set: WindowDataset | None = None
        self.val_set: WindowDataset | None = None
        self.cached = {}

    def _split(self, names, skipped) -> list[str]:
        out = []
        for s in names:
            if s in skipped:
                warn(f"sequence {s} left out: the cache skipped it ({self.cache_dir})")
            else:
                out.append(s)
        return out

    def setup(self, stage: str | None = None) -> None:
        if self.cached:
            return
        tune_malloc()
        m = read_manifest(self.cache_dir)
        skipped = set(m.get("skipped", []))
        train = self._split(self.cfg.data.train_seqs, skipped)
        val = self._split(self.cfg.data.val_seqs, skipped)
        self.train_seqs, self.val_seqs = train, val
        self.cached = load_cache(self.cache_dir, self.cfg, list(dict.fromkeys(train + val)), self.check_sources)
        mods = tuple(self.cfg.data.modalities)
        if self._stats is not None:
            self.normalizer = ImuNormalizer.from_dict(self._stats)
        elif "imu" in mods and train:
            self.normalizer = fit_normalizer(self.cached[s] for s in train)
        else:
            self.normalizer = ImuNormalizer.identity()
        # whole batches in place in the main process; per-sample + torch's collate in workers
        # (measured faster there: the collate writes straight into shared memory)
        self.batched = int(self.cfg.data.num_workers) == 0
        common = dict(modalities=mods, normalizer=self.normalizer, imu_size=imu_input_size(self.cfg),
                      imu_channels=int(self.cfg.preprocess.imu_channels), batched=self.batched)
        W = int(self.cfg.data.window)
        if train:
            self.train_set = WindowDataset({s: self.cached[s] for s in train}, W, int(self.cfg.data.stride),
                                           reverse=bool(self.cfg.data.augment_reverse),
                                           mirror=bool(self.cfg.data.augment_mirror), **common)
            if len(self.train_set) == 0:
                raise UserError(f"no training window of {W} pairs in sequences {train}", self.cache_dir)
        if val:
            self.val_set = WindowDataset({s: self.cached[s] for s in val}, W, W, **common)

    @property
    def normalization_stats(self) -> dict:
        """The IMU normaliser (train-split statistics) as a dict; store it with the model."""
        if self.normalizer is None:
            self.setup()
        return self.normalizer.to_dict()

    def state_dict(self) -> dict:
        return {"normalization_stats": self.normalization_stats} if self.normalizer is not None else {}

    def load_state_dict(self, state: dict) -> None:
        if "normalization_stats" in state:
            self._stats = state["normalization_stats"]
            self.normalizer = ImuNormalizer.from_dict(self._stats)

    def pairs_dataset(self, seq: str) -> SequencePairs:
        """Every pair of one cached sequence (W = 1 samples), for prediction."""
        self.setup()
        if seq not in self.cached:
            self.cached.update(load_cache(self.cache_dir, self.cfg, [seq], self.check_sources))
        return SequencePairs(self.cached[seq], modalities=tuple(self.cfg.data.modalities),
                             normalizer=self.normalizer, imu_size=imu_input_size(self.cfg),
                             imu_channels=int(self.cfg.preprocess.imu_channels),
                             batched=int(self.cfg.data.num_workers) == 0)
