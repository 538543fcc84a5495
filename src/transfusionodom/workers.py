"""Worker processes that stop with their parent: pools for ``simulate`` and ``preprocess``.

- :func:`worker_signals`: run first in every worker: Ctrl-C is left to the parent (which stops
  the pool, so one line is printed, not a traceback per worker), and on Linux the worker gets
  SIGTERM when its parent dies, even by SIGKILL.
- :func:`process_pool`: a spawn-context ``ProcessPoolExecutor`` whose workers are terminated
  (not waited for) when the body raises, e.g. on SIGTERM or Ctrl-C in the parent, so that the
  temporary output folder can be removed while nothing writes into it any more.
"""

from __future__ import annotations

import contextlib
import signal
from typing import Callable, Iterator, Optional


def worker_signals() -> None:
    """Ignore SIGINT; ask the kernel for SIGTERM when the parent process dies (Linux)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux
        pass


def _init(initializer: Optional[Callable], initargs: tuple) -> None:
    worker_signals()
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def process_pool(workers: int, ctx, initializer: Optional[Callable] = None, initargs: tuple = ()) -> Iterator:
    """A ``ProcessPoolExecutor`` (multiprocessing context ``ctx``) that terminates its workers when the
    body raises anything (an error, Ctrl-C, :class:`~transfusionodom.errors.Terminated`)."""
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init, initargs=(initializer, initargs))
    try:
        yield pool
    except BaseException:
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def pool_initializer(initializer: Optional[Callable] = None) -> Callable[[], None]:
    """For ``multiprocessing.Pool(initializer=...)``: :func:`worker_signals`, then ``initializer``."""
    return _PoolInit(initializer)


class _PoolInit:
    def __init__(self, initializer):
        self.initializer = initializer

    def __call__(self) -> None:
        _init(self.initializer, ())
