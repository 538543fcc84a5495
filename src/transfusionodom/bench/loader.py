"""Loader throughput from a cache: ``bench_loader(cache_dir)`` -> pairs per second (for ``tfodom bench``)."""

from __future__ import annotations

import time
from pathlib import Path

from torch.utils.data import DataLoader

from transfusionodom.data.windows import WindowDataset, collate_windows, tune_malloc, worker_init
from transfusionodom.preprocess.cache import load_cache


def bench_loader(cache_dir: str | Path, num_workers: int = 0, batch_size: int = 16, window: int = 8,
                 stride: int = 1, modalities=("vertex", "normal", "imu"), seconds: float = 5.0,
                 max_batches: int = 200, batched: bool | None = None, imu_channels: int = 1) -> float:
    """Pairs per second delivered by a shuffled training loader over every sequence of ``cache_dir``.

    Times whole batches (after one warm-up batch, so worker start-up is excluded)
    for about ``seconds`` or ``max_batches``; a pair is one (frame i, frame i+1) of a
    window, so a batch holds ``batch_size * window`` pairs. ``batched`` (default: as
    the data module, True with ``num_workers=0`` only) writes whole batches in place;
    False is the per-sample path with torch's collate (``collate_windows`` in both cases).
    """
    if batched is None:
        batched = num_workers == 0
    tune_malloc()
    seqs = load_cache(cache_dir)
    ds = WindowDataset(seqs, window=window, stride=stride, modalities=modalities, drop_invalid=False,
                       require_poses=False, imu_channels=imu_channels, batched=batched)
    if len(ds) == 0:
        raise ValueError(f"{cache_dir}: no window of {window} pairs to time")
    dl = DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=num_workers, collate_fn=collate_windows,
                    persistent_workers=num_workers > 0, worker_init_fn=worker_init if num_workers else None)
    pairs, n, t0 = 0, 0, None
    while True:
        for batch in dl:
            if t0 is None:                      # warm-up batch
                t0 = time.perf_counter()
                continue
            pairs += batch["valid"].numel()
            n += 1
            if n >= max_batches or time.perf_counter() - t0 >= seconds:
                return pairs / (time.perf_counter() - t0)
