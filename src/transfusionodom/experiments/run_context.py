"""The run context of an experiment or the demo: what ran where, with how many threads, for how long.

- :class:`Stages`: one progress line per stage with the elapsed time; their durations (s).
- :func:`quiet_lightning`: Lightning's info lines and harmless warnings off the stage log.
- :class:`Budget` / :func:`parse_budget`: ``"2m"`` minutes, ``"90s"`` seconds, ``"3e"`` epochs,
  ``"200st"`` optimiser steps per case, turned into Lightning Trainer limits.
- :func:`provenance`: versions (torch, lightning, package), git commit, machine; :func:`machine_line`.
- :func:`busy_cores` / :func:`set_threads`: cores other processes keep busy; torch threads.
"""

from __future__ import annotations

import os
import platform
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from transfusionodom import __version__
from transfusionodom.errors import UserError

# --------------------------------------------------------------------------- progress


class Stages:
    """Prints ``[name] stage k: title ...`` / ``... done in X s (total Y s)`` and keeps the durations."""

    def __init__(self, name: str, stream=None):
        self.name, self.t0 = name, time.perf_counter()
        self.stream = stream or sys.stdout
        self.durations: dict[str, float] = {}
        self._k = 0

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def log(self, msg: str) -> None:
        print(f"[{self.name} {self.elapsed():7.1f} s] {msg}", file=self.stream, flush=True)

    def run(self, title: str, fn: Callable, *args, **kwargs):
        self._k += 1
        self.log(f"stage {self._k}: {title} ...")
        t = time.perf_counter()
        how = "failed after"
        try:
            result = fn(*args, **kwargs)
            how = "done in"
            return result
        except KeyboardInterrupt:
            how = "interrupted after"
            raise
        finally:
            dt = time.perf_counter() - t
            self.durations[title] = self.durations.get(title, 0.0) + dt
            self.log(f"stage {self._k}: {title} {how} {dt:.1f} s")


def quiet_lightning() -> None:
    """Keep Lightning's info lines (GPU available, tips) and known harmless warnings off the stage log."""
    import logging
    import warnings

    import lightning.pytorch  # noqa: F401  (it sets its loggers to INFO on import: import first)

    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)
    for pat in (".*smaller than the logging interval.*", ".*LeafSpec.*", ".*Total length of .* across ranks is zero.*",
                ".*does not have many workers.*"):
        warnings.filterwarnings("ignore", message=pat)


# --------------------------------------------------------------------------- budgets

_BUDGET = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:e[0-9]+)?)\s*(m|min|s|sec|e|ep|epochs?|st|steps?)\s*$", re.I)


@dataclass(frozen=True)
class Budget:
    """Training budget per case: ``kind`` in seconds | epochs | steps, and its ``value``.

    ``cap_s`` (seconds, optional) bounds any budget in wall-clock time as a safety net.
    """

    kind: str
    value: float
    cap_s: Optional[float] = None

    def __str__(self) -> str:
        if self.kind == "seconds":
            return f"{self.value / 60:.3g} min" if self.value >= 60 else f"{self.value:.3g} s"
        cap = f", at most {self.cap_s:.0f} s" if self.cap_s else ""
        return f"{int(self.value)} {self.kind}{cap}"

    def trainer_overrides(self) -> dict:
        """Keyword arguments for ``lightning.Trainer`` (through ``train.fit``)."""
        kw: dict = {}
        cap = self.cap_s
        if self.kind == "seconds":
            kw.update(max_time=timedelta(seconds=float(self.value)), max_epochs=-1, max_steps=-1)
        elif self.kind == "epochs":
            kw.update(max_epochs=int(self.value), max_steps=-1)
        elif self.kind == "steps":
            kw.update(max_steps=int(self.value), max_epochs=-1)
        if cap is not None and self.kind != "seconds":
            kw["max_time"] = timedelta(seconds=float(cap))
        return kw


def parse_budget(text: str) -> Budget:
    """``2m`` / ``1.5min`` minutes, ``90s`` seconds, ``3e`` / ``3epochs`` epochs, ``200st`` / ``200steps``."""
    m = _BUDGET.match(str(text))
    if not m:
        raise UserError(f"budget {text!r} is not like 2m (minutes), 90s (seconds), 3e (epochs) or 200st (steps)")
    v, unit = float(m.group(1)), m.group(2).lower()
    if v <= 0:
        raise UserError(f"budget {text!r} must be positive")
    if unit in ("m", "min"):
        return Budget("seconds", v * 60.0)
    if unit in ("s", "sec"):
        return Budget("seconds", v)
    if unit.startswith("e"):
        return Budget("epochs", max(1, int(round(v))))
    return Budget("steps", max(1, int(round(v))))


# --------------------------------------------------------------------------- provenance


def git_commit(start: Path | None = None) -> Optional[str]:
    """The git commit of the source tree (with ``+dirty`` when it has changes), or None."""
    start = start or Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=start, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=start,
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def machine() -> dict:
    """CPU model, cores, memory and GPU of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = None
    try:
        mem_gb = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    gpu = None
    try:
        import torch

        if torch.cuda.is_available():
            gpu = f"{torch.cuda.device_count()} x {torch.cuda.get_device_name(0)}"
    except Exception:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gb": mem_gb, "gpu": gpu,
            "platform": platform.platform(), "python": platform.python_version(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}


def provenance() -> dict:
    import lightning
    import torch

    return {"transfusionodom": __version__, "torch": torch.__version__, "lightning": lightning.__version__,
            "numpy": np.__version__, "git_commit": git_commit(), "machine": machine(),
            "torch_threads": torch.get_num_threads(), "command": " ".join(sys.argv),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def machine_line(p: dict) -> str:
    m = p["machine"]
    dev = m["gpu"] or "no GPU"
    return (f"{m['cpu']}, {m['cores']} cores, {m['memory_gb']} GiB, {dev}; torch {p['torch']} "
            f"({p['torch_threads']} threads), lightning {p['lightning']}, transfusionodom {p['transfusionodom']}, "
            f"commit {p['git_commit'] or 'unknown'}")


# --------------------------------------------------------------------------- threads


def busy_cores(interval: float = 0.5) -> float:
    """Cores kept busy by other processes right now: the machine's CPU time over ``interval``
    seconds (``/proc/stat``; this process is idle meanwhile), or the 1-minute load average where
    there is no ``/proc/stat``. The load average lags by about a minute (a finished job or
    ``pip install`` still counts), so it is only the fallback."""

    def sample():
        with open("/proc/stat") as f:
            v = [float(x) for x in f.readline().split()[1:]]
        idle = v[3] + (v[4] if len(v) > 4 else 0.0)          # idle + iowait
        return sum(v[:8]) - idle, sum(v[:8])

    try:
        b0, t0 = sample()
        time.sleep(interval)
        b1, t1 = sample()
        return (os.cpu_count() or 1) * (b1 - b0) / max(t1 - t0, 1e-9)
    except (OSError, ValueError, IndexError):
        try:
            return float(os.getloadavg()[0])
        except OSError:
            return 0.0


def set_threads(threads: int | None = None) -> int:
    """torch intra-op threads: ``threads``, or (None / 0) the cores other processes leave free
    (:func:`busy_cores`, at least one): a thread on a core another process keeps busy slows every
    step down."""
    import torch

    cores = os.cpu_count() or 1
    if not threads:
        threads = max(1, cores - int(round(busy_cores())))
    torch.set_num_threads(int(threads))
    return int(threads)

