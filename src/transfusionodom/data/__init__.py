"""Datasets over the pre-processing cache: windows, pairs, the train / val splits.

    WindowDataset(seqs, window, stride, modalities, normalizer, ...)  -> batch-dict samples
    SequencePairs(seq, ...)                 every pair of one sequence (prediction)
    collate_windows(items)                  the batch dict (also passes pre-batched dicts through)
    relative_targets(poses, start, window)  f2f, f2g of a window
    fit_normalizer(seqs)                    IMU statistics of the training split
    CacheSplits(cfg)                        train / val datasets of the cache (built on request by
                                            transfusionodom.preprocess.cache.ensure_cache)

The Lightning data module (:class:`~transfusionodom.data.loaders.WindowData`, made from the cache by
:func:`~transfusionodom.data.loaders.build_data`) is in :mod:`transfusionodom.data.loaders`.
"""

from transfusionodom.data.splits import CacheSplits
from transfusionodom.data.windows import (
    SequencePairs,
    WindowDataset,
    collate_windows,
    fit_normalizer,
    relative_targets,
)


__all__ = ["CacheSplits", "SequencePairs", "WindowDataset", "collate_windows", "fit_normalizer", "relative_targets"]
