"""Training that talks in a log file (nohup, SLURM, CI): one line per validation, third-party noise off.

- :class:`ValidationLines`: a Lightning callback printing, after every validation, one flushed line
  ``step S/TOTAL: val t_rel X % (r_rel Y deg/100 m), loss L | elapsed H:MM:SS, left ~H:MM:SS``, and between
  validations at most one ``step S/TOTAL: train loss L | elapsed ..., left ...`` line a minute (``every_s``).
- :func:`quiet_third_party`: silences what this project's use of Lightning and torch causes and a
  user cannot act on (Lightning's litlogger tip, torch's ``LeafSpec`` deprecation reached through
  Lightning's own pytree code).
- :func:`hms`, :func:`max_time_seconds`: durations for those lines.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from typing import Callable, Optional

from lightning.pytorch.callbacks import Callback


def hms(seconds: float) -> str:
    """``H:MM:SS`` of a duration (``?`` when unknown)."""
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def max_time_seconds(max_time: Optional[str]) -> Optional[float]:
    """``trainer.max_time`` ``DD:HH:MM:SS`` (fewer fields: the last ones) -> seconds; None when unset."""
    if not max_time:
        return None
    parts = [float(p) for p in str(max_time).split(":")]
    scale = (86400.0, 3600.0, 60.0, 1.0)[-len(parts):]
    return sum(p * k for p, k in zip(parts, scale))


def time_left(step: int, total: Optional[int], elapsed: float, max_time_s: Optional[float]) -> float:
    """Seconds left: the steps left at the rate so far, capped by ``trainer.max_time``."""
    left = math.inf
    if total and total > 0 and step > 0:
        left = max(total - step, 0) * elapsed / step
    if max_time_s is not None:
        left = min(left, max(max_time_s - elapsed, 0.0))
    return left


def total_steps(trainer) -> Optional[int]:
    """The optimiser steps the run will take: ``max_steps``, else Lightning's estimate from the epochs."""
    if trainer.max_steps and trainer.max_steps > 0:
        return int(trainer.max_steps)
    try:
        est = trainer.estimated_stepping_batches
    except Exception:    # no loader length (an iterable dataset): unknown
        return None
    return int(est) if math.isfinite(est) else None


class ValidationLines(Callback):
    """After every validation (first process only), one line: step, val t_rel, elapsed, time left.

    ``log`` gets the line (default: ``print(..., flush=True)``); ``max_time`` is ``trainer.max_time``.
    ``lines`` keeps every line printed and ``last`` the latest metrics (step, t_rel, r_rel)."""

    def __init__(self, log: Optional[Callable[[str], None]] = None, max_time: Optional[str] = None,
                 every_s: float = 60.0):
        self.say = log or (lambda s: print(s, flush=True))
        self.every_s = float(every_s)
        self._last_line = 0.0
        self.max_time_s = max_time_seconds(max_time)
        self.start = None
        self.lines: list[str] = []
        self.last: dict = {}

    def on_train_start(self, trainer, pl_module) -> None:
        self.start = self._last_line = time.perf_counter()
        if trainer.is_global_zero:
            total = total_steps(trainer)
            limit = f", at most {hms(self.max_time_s)}" if self.max_time_s else ""
            self.say(f"training: {total if total else '?'} steps (from step {trainer.global_step}){limit}; "
                     f"a line after each validation{f' and every {self.every_s:.0f} s between them' if self.every_s > 0 else ''}")

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        now = time.perf_counter()
        if not trainer.is_global_zero or self.start is None or now - self._last_line < self.every_s:
            return
        step, total = int(trainer.global_step), total_steps(trainer)
        loss = trainer.callback_metrics.get("train/loss_step", trainer.callback_metrics.get("train/loss"))
        what = f"train loss {float(loss):.4g} " if loss is not None else ""
        elapsed = now - self.start
        self._last_line = now
        self.say(f"step {step}/{total if total else '?'}: {what}| elapsed {hms(elapsed)}, "
                 f"left ~{hms(time_left(step, total, elapsed, self.max_time_s))}")

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero or self.start is None:
            return
        m = trainer.callback_metrics
        step, total = int(trainer.global_step), total_steps(trainer)
        elapsed = time.perf_counter() - self.start

        def val(key):
            v = m.get(key)
            return float(v) if v is not None else float("nan")

        t_rel, r_rel, loss = val("val/t_rel"), val("val/r_rel"), val("val/loss")
        self.last = {"step": step, "t_rel": t_rel, "r_rel": r_rel}
        parts = [f"step {step}/{total if total else '?'}:"]
        if math.isfinite(t_rel):
            parts.append(f"val t_rel {t_rel:.2f} % (r_rel {r_rel:.2f} deg/100 m),")
        if math.isfinite(loss):
            parts.append(f"val loss {loss:.4g}")
        parts.append(f"| elapsed {hms(elapsed)}, left ~{hms(time_left(step, total, elapsed, self.max_time_s))}")
        line = " ".join(parts)
        self._last_line = time.perf_counter()
        self.lines.append(line)
        self.say(line)


class _DropMessages(logging.Filter):
    def __init__(self, *needles: str):
        super().__init__()
        self.needles = needles

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        return not any(n in msg for n in self.needles)


_QUIETED = False


def quiet_third_party() -> None:
    """Silence, once per process, the third-party messages that this project causes and a user cannot act
    on: Lightning's litlogger tip (a cloud-logging advertisement) and torch's deprecation of
    ``isinstance(treespec, LeafSpec)``, which Lightning's own code triggers. Other warnings stay."""
    global _QUIETED
    if _QUIETED:
        return
    _QUIETED = True
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*", category=FutureWarning)
    drop = _DropMessages("litlogger")
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        logging.getLogger(name).addFilter(drop)
