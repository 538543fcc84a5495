"""Datasets over the pre-processing cache (windows, pairs) and the Lightning data module.

    WindowDataset(seqs, window, stride, modalities, normalizer, ...)  -> batch-dict samples
    SequencePairs(seq, ...)                 every pair of one sequence (prediction)
    collate_windows(items)                  the batch dict (also passes pre-batched dicts through)
    relative_targets(poses, start, window)  f2f, f2g of a window
    fit_normalizer(seqs)                    IMU statistics of the training split
    TFOdomDataModule(cfg)                   Lightning data module; ensure_cache(cfg) builds the cache
    bench_loader(cache_dir)                 pairs/s from the cache
"""

from transfusionodom.data.windows import (
    SequencePairs,
    WindowDataset,
    collate_windows,
    fit_normalizer,
    relative_targets,
)


def __getattr__(name):
    # the data module pulls in lightning: import it only when asked for
    if name in ("TFOdomDataModule", "ensure_cache"):
        from transfusionodom.data import datamodule

        return getattr(datamodule, name)
    if name == "bench_loader":
        from transfusionodom.bench.loader import bench_loader

        return bench_loader
    raise AttributeError(name)


__all__ = ["SequencePairs", "TFOdomDataModule", "WindowDataset", "bench_loader", "collate_windows",
           "ensure_cache", "fit_normalizer", "relative_targets"]
