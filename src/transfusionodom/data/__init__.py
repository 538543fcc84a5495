"""Datasets over the pre-processing cache (windows, pairs) and the Lightning data module.

    WindowDataset(seqs, window, stride, modalities, normalizer, ...)  -> batch-dict samples
    SequencePairs(seq, ...)                 every pair of one sequence (prediction)
    collate_windows(items)                  the batch dict (also passes pre-batched dicts through)
    relative_targets(poses, start, window)  f2f, f2g of a window
    fit_normalizer(seqs)                    IMU statistics of the training split
    CacheSplits(cfg)                        train / val datasets of the cache; ensure_cache(cfg) builds the cache
    WindowData / build_data(cfg)            the Lightning data module (data.loaders)
"""

from transfusionodom.data.windows import (
    SequencePairs,
    WindowDataset,
    collate_windows,
    fit_normalizer,
    relative_targets,
)


def __getattr__(name):
    # the cache splits and the data module pull in the pre-processing: import them only when asked for
    if name in ("CacheSplits", "ensure_cache"):
        from transfusionodom.data import datamodule

        return getattr(datamodule, name)
    if name in ("WindowData", "build_data"):
        from transfusionodom.data import loaders

        return getattr(loaders, name)
    raise AttributeError(name)


__all__ = ["CacheSplits", "SequencePairs", "WindowData", "WindowDataset", "build_data", "collate_windows",
           "ensure_cache", "fit_normalizer", "relative_targets"]
