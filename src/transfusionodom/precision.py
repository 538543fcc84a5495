"""Which number format to compute in, chosen by the hardware the run lands on.

``precision: auto`` (the default of ``trainer.precision``, ``tfodom predict --precision``,
``tfodom bench --precision`` and :class:`~transfusionodom.inference.predict.Predictor`) picks

- bfloat16 where the device runs it natively: a CPU with AMX or AVX512-BF16, a CUDA GPU with
  bf16 support (Ampere and later),
- float16 with loss scaling (``16-mixed``) on older CUDA GPUs,
- float32 otherwise (a CPU with AVX2 only emulates bf16: a matmul ran ~200x slower there).

The detection runs at run time, never from a list of machines: CPU instruction sets from
``torch.cpu._is_amx_tile_supported()`` / ``_is_avx512_bf16_supported()`` or, where those are
missing, the flags of ``/proc/cpuinfo``; CUDA from ``torch.cuda.is_bf16_supported()``. One line
on stderr says what was chosen and why; an explicit bf16 on a CPU that emulates it warns once
with the measured slow-down. Explicit values always win.
"""

from __future__ import annotations

import functools
import os
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Callable, Optional

# Lightning's precision strings this project accepts in ``trainer.precision`` (plus "auto")
TRAINING_PRECISIONS = ("auto", "32-true", "bf16-mixed", "16-mixed", "bf16-true", "16-true", "64-true",
                       "32", "16", "bf16", "64")
# inference paths of tfodom predict / Predictor (fp16 only on CUDA)
INFERENCE_PRECISIONS = ("auto", "fp32", "bf16", "fp16")
ISA_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx")


class EmulatedPrecisionWarning(UserWarning):
    """bf16 was asked for on a CPU that has no bf16 instructions (it runs, very slowly)."""


@dataclass(frozen=True)
class CpuInfo:
    """The CPU's model name and which of :data:`ISA_FLAGS` it has."""

    model: str
    flags: dict

    @property
    def native_bf16(self) -> bool:
        """bf16 matrix products run in hardware (AMX tiles or AVX512-BF16)."""
        return bool(self.flags.get("amx") or self.flags.get("avx512_bf16"))

    def describe(self) -> str:
        """e.g. ``AMD EPYC (avx2; no avx512f, avx512_bf16, amx)``."""
        have = [f for f in ISA_FLAGS if self.flags.get(f)]
        lack = [f for f in ISA_FLAGS if not self.flags.get(f)]
        return (f"{self.model} ({', '.join(have) or 'none of ' + '/'.join(ISA_FLAGS)}"
                + (f"; no {', '.join(lack)})" if lack else ")"))


def _proc_cpuinfo() -> tuple[str, set[str]]:
    model, flags = "", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and not model:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    return model, flags


@functools.lru_cache(maxsize=1)
def cpu_info() -> CpuInfo:
    """The CPU this process runs on (cached). torch's own checks first, /proc/cpuinfo as fallback."""
    import platform

    import torch

    model, proc = _proc_cpuinfo()

    def torch_says(name: str, proc_flags: tuple[str, ...]) -> bool:
        fn = getattr(torch.cpu, name, None)
        if fn is not None:
            try:
                return bool(fn())
            except Exception:  # pragma: no cover - a torch build without the check
                pass
        return any(f in proc for f in proc_flags)

    flags = {
        "avx2": torch_says("_is_avx2_supported", ("avx2",)),
        "avx512f": torch_says("_is_avx512_supported", ("avx512f",)),
        "avx512_bf16": torch_says("_is_avx512_bf16_supported", ("avx512_bf16",)),
        "amx": torch_says("_is_amx_tile_supported", ("amx_tile",)),
    }
    return CpuInfo(model or platform.processor() or platform.machine() or "unknown CPU", flags)


def cuda_status() -> Optional[tuple[str, bool]]:
    """(GPU name, bf16 supported) of CUDA device 0, or None without CUDA."""
    import torch

    if not torch.cuda.is_available():
        return None
    return torch.cuda.get_device_name(0), bool(torch.cuda.is_bf16_supported())


def matmul_gflops(dtype, n: int = 4096, repeats: int = 5) -> float:
    """GFLOP/s of an ``n x n`` matrix product (2 n^3 FLOPs) in ``dtype`` on the CPU (median of
    ``repeats`` after one warm-up)."""
    import torch

    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    times.sort()
    return 2 * n**3 / times[len(times) // 2] / 1e9


@functools.lru_cache(maxsize=1)
def bf16_slowdown(n: int = 256) -> float:
    """How many times slower a bf16 matmul runs than a fp32 one here (measured once, ~0.1 s
    where bf16 is emulated)."""
    import torch

    return matmul_gflops(torch.float32, n, 3) / max(matmul_gflops(torch.bfloat16, n, 1), 1e-9)


_warned: set = set()
_announced: set = set()


def warn_emulated_bf16(what: str) -> None:
    """Warn once per process that bf16 was asked for on a CPU that emulates it."""
    if "bf16" in _warned:
        return
    _warned.add("bf16")
    cpu = cpu_info()
    warnings.warn(f"{what}: bf16 was asked for, but this CPU ({cpu.describe()}) has no AMX or AVX512-BF16 "
                  f"and emulates it: a 256^2 bf16 matmul ran {bf16_slowdown():.0f}x slower than fp32 here. "
                  f"Use precision auto (or fp32 / 32-true) for speed.", EmulatedPrecisionWarning, stacklevel=3)


@dataclass(frozen=True)
class Choice:
    """A resolved precision and why (``requested`` as given, ``precision`` what runs)."""

    requested: str
    precision: str
    reason: str

    def line(self, what: str) -> str:
        if self.requested == "auto":
            return f"{what} precision: auto -> {self.precision} ({self.reason})"
        return f"{what} precision: {self.precision} ({self.reason})"


def _auto(cuda: bool, on_native_gpu: str, on_old_gpu: str, on_native_cpu: str, otherwise: str) -> tuple[str, str]:
    """The auto rule shared by training and inference -> (precision, reason)."""
    if cuda:
        name, bf16 = cuda_status() or ("CUDA device", False)
        if bf16:
            return on_native_gpu, f"{name} supports bf16"
        return on_old_gpu, f"{name} has no bf16: fp16 with loss scaling"
    cpu = cpu_info()
    if cpu.native_bf16:
        how = "AMX" if cpu.flags.get("amx") else "AVX512-BF16"
        return on_native_cpu, f"CPU {cpu.model} runs bf16 natively ({how})"
    return otherwise, f"CPU {cpu.model} has no AMX or AVX512-BF16, bf16 would be emulated"


def _uses_cuda(device_or_accelerator: str) -> bool:
    d = str(device_or_accelerator)
    if d == "auto":
        return cuda_status() is not None
    return d.startswith("cuda") or d == "gpu"


def training_precision(requested: str, accelerator: str = "auto") -> Choice:
    """``trainer.precision`` -> the Lightning precision string to train with.

    ``auto``: ``bf16-mixed`` (CUDA with bf16, or a CPU with AMX / AVX512-BF16), ``16-mixed``
    (older CUDA GPUs), else ``32-true``. An explicit bf16 on a GPU without bf16 becomes
    ``16-mixed``; on a CPU that emulates bf16 it stays, with a warning (once).
    """
    requested = str(requested)
    cuda = _uses_cuda(accelerator)
    if requested == "auto":
        precision, reason = _auto(cuda, "bf16-mixed", "16-mixed", "bf16-mixed", "32-true")
        return Choice(requested, precision, reason)
    if requested.startswith("bf16"):
        if cuda and not (cuda_status() or ("", False))[1]:
            return Choice(requested, "16-mixed", "set explicitly; this GPU has no bf16, fp16 with loss scaling instead")
        if not cuda and not cpu_info().native_bf16:
            warn_emulated_bf16("trainer.precision")
    return Choice(requested, requested, "set explicitly")


def inference_precision(requested: str, device: str = "cpu") -> Choice:
    """``--precision`` of prediction -> ``fp32``, ``bf16`` or ``fp16`` (CUDA only).

    ``auto``: bf16 where the device runs it natively, fp16 on older CUDA GPUs, else fp32.
    """
    requested = str(requested)
    cuda = _uses_cuda(device)
    if requested == "auto":
        precision, reason = _auto(cuda, "bf16", "fp16", "bf16", "fp32")
        return Choice(requested, precision, reason)
    if requested == "bf16" and not cuda and not cpu_info().native_bf16:
        warn_emulated_bf16("precision")
    return Choice(requested, requested, "set explicitly")


def announce(choice: Choice, what: str, log: Optional[Callable[[str], None]] = None) -> str:
    """Print ``choice.line(what)`` once per process (rank 0 only) and return ``choice.precision``."""
    line = choice.line(what)
    rank0 = os.environ.get("RANK", "0") == "0" and os.environ.get("LOCAL_RANK", "0") == "0"
    if line not in _announced and rank0:
        _announced.add(line)
        (log or (lambda s: print(s, file=sys.stderr, flush=True)))(line)
    return choice.precision
