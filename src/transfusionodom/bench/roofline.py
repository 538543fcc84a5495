"""A measured roofline for a training step (``tfodom bench --what step``).

The roofline time of a piece of work is the sum over its ATen operations of ``max(FLOPs / P, bytes / B)``:

- ``P``: the matrix-product figure of the number format the step runs in, timed in the same run
  (:func:`transfusionodom.bench.model.matmul_figures`);
- ``B``: the memory bandwidth timed in the same run (:func:`stream_bandwidth`: ``c = a + s b`` over three
  float32 arrays of 2^25 elements, 0.4 GB, far beyond any cache; 12 bytes an element; median of repeats);
- an operation's FLOPs: PyTorch's own formulas (``torch.utils.flop_counter.flop_registry``: convolutions,
  matrix products and attention, forward and backward); every other operation counts 0 FLOPs, which
  leaves it memory-bound at any of the few FLOPs a byte elementwise work does;
- an operation's bytes: each distinct tensor it reads or writes, once (elements x element size); views and
  allocations move nothing. That is the traffic if nothing stays in cache from one operation to the next.

So a step that keeps data in cache between operations can run faster than its roofline time, and the
share of the roofline time spent in operations whose bytes term is the larger says how memory-bound it is.
:class:`OpLedger` records the operations (a ``TorchDispatchMode``, so forward, backward and the optimiser's
foreach kernels are all seen); :func:`roofline` turns a ledger's counts into times.
"""

from __future__ import annotations

import time
from collections import defaultdict

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves
from torch.utils.flop_counter import flop_registry

NO_TRAFFIC = ("empty", "empty_like", "empty_strided", "new_empty", "new_empty_strided", "detach", "lift_fresh",
              "_local_scalar_dense", "set_", "resize_")


def stream_bandwidth(elements: int = 1 << 25, repeats: int = 5) -> float:
    """Bytes per second of ``torch.add(a, b, alpha=s, out=c)`` on float32 arrays of ``elements`` each
    (12 bytes an element: two read, one written), median of ``repeats`` after one warm-up."""
    a, b, c = torch.rand(elements), torch.rand(elements), torch.empty(elements)
    torch.add(a, b, alpha=0.5, out=c)
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        torch.add(a, b, alpha=0.5, out=c)
        times.append(time.perf_counter() - t0)
    times.sort()
    return 12.0 * elements / times[len(times) // 2]


class OpLedger(TorchDispatchMode):
    """Records (op name, FLOPs, bytes) of every ATen operation run while it is active; :meth:`close`
    files the operations since the last close under a phase name (``phases``: phase -> list)."""

    def __init__(self):
        super().__init__()
        self.pending: list[tuple[str, float, float]] = []
        self.phases: dict[str, list[tuple[str, float, float]]] = defaultdict(list)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        name = func._overloadpacket.__name__
        if getattr(func, "is_view", False) or name in NO_TRAFFIC:
            return out
        count = flop_registry.get(func._overloadpacket)
        flops = float(count(*args, **kwargs, out_val=out)) if count is not None else 0.0
        seen, nbytes = set(), 0
        for t in tree_leaves((args, kwargs, out)):
            if isinstance(t, torch.Tensor) and id(t) not in seen:
                seen.add(id(t))
                nbytes += t.numel() * t.element_size()
        self.pending.append((name, flops, float(nbytes)))
        return out

    def close(self, phase: str) -> None:
        self.phases[phase].extend(self.pending)
        self.pending = []


def roofline(ops, peak_flops: float, bandwidth: float) -> dict:
    """``{"s", "memory_bound_s", "flops", "bytes", "compute_s", "memory_s"}`` of a list of (name, FLOPs,
    bytes): the roofline time, the part of it in operations whose bytes term is the larger, the totals and
    each term summed alone. ``peak_flops`` in FLOP/s, ``bandwidth`` in bytes/s."""
    s = mem = flops = nbytes = 0.0
    for _, f, b in ops:
        tc, tm = f / peak_flops, b / bandwidth
        s += max(tc, tm)
        mem += tm if tm >= tc else 0.0
        flops, nbytes = flops + f, nbytes + b
    return {"s": s, "memory_bound_s": mem, "flops": flops, "bytes": nbytes,
            "compute_s": flops / peak_flops, "memory_s": nbytes / bandwidth}
