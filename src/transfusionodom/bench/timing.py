"""Timing a call for ``tfodom bench``: :func:`time_calls` runs it ``repeats`` times and returns the seconds
of each call; the benchmarks take the median or the best of them."""

from __future__ import annotations

import time
from typing import Callable, Optional


def time_calls(fn: Callable[[], object], repeats: int, warmup: int = 0,
               budget_s: Optional[float] = None) -> list[float]:
    """Seconds of each of ``repeats`` calls of ``fn`` (at least one), after ``warmup`` untimed calls;
    stops repeating once the timed calls took ``budget_s`` (so that a slow mode cannot take minutes)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if budget_s is not None and sum(times) >= budget_s:
            break
    return times


def upper_median(times: list[float]) -> float:
    """The middle value of ``times`` (the upper one of the two middle values of an even count)."""
    ts = sorted(times)
    return ts[len(ts) // 2]
