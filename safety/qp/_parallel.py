"""Launching the numba batch kernels: at most torch's thread count, one thread for small batches.

Waking the worker threads costs tens of µs, and milliseconds when another OpenMP pool or another
process holds a core, which small batches cannot amortise: below ``PARALLEL_MIN_BATCH`` items a
kernel runs on the calling thread alone.

Above it a kernel uses numba's thread count capped at ``torch.get_num_threads()``, so that one
setting (``torch.set_num_threads``, or :func:`marl_crowd.threads.set_thread_budget`) bounds every
pool in the process. Numba's ``omp`` threading layer shares torch's libgomp, and a parallel
region of more threads than cores are free stalls each barrier for a scheduler time slice while the
pool's spinning workers fight for the cores: two training runs with two threads each on two cores
ran at 4 % of their solo speed.

:func:`numba_threads` is the same rule for kernels launched elsewhere (the pedestrian models).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numba
import torch

PARALLEL_MIN_BATCH = 512

# Called (without arguments) before every launch through this module, on the launching thread;
# ``marl_crowd.threads`` installs its load-following thread budget here. It must be cheap.
before_launch: Callable[[], None] | None = None

_pool_lock = threading.Lock()
_pool_started = False


def ensure_pool() -> None:
    """Start numba's thread pool, keeping torch's thread count.

    With the ``omp`` layer numba starts its pool in torch's libgomp and sets that libgomp's thread
    count to ``NUMBA_NUM_THREADS`` (every core), which silently undid ``OMP_NUM_THREADS=1`` or an
    earlier ``torch.set_num_threads``; the count is put back here.
    """
    global _pool_started
    if _pool_started:
        return
    with _pool_lock:
        if _pool_started:
            return
        torch_threads = torch.get_num_threads()
        numba.get_num_threads()  # launches the pool on first call
        if torch.get_num_threads() != torch_threads:
            torch.set_num_threads(torch_threads)
        _pool_started = True


def kernel_threads(batch: int, min_batch: int = PARALLEL_MIN_BATCH) -> int:
    """Threads a parallel kernel over ``batch`` items gets on the calling thread: 1 below
    ``min_batch``, else numba's thread count capped at torch's."""
    if batch < min_batch:
        return 1
    ensure_pool()
    return max(1, min(numba.get_num_threads(), torch.get_num_threads()))


@contextmanager
def numba_threads(batch: int, min_batch: int = PARALLEL_MIN_BATCH) -> Iterator[int]:
    """Run the numba kernels launched in the block with :func:`kernel_threads` threads (numba's
    setting is thread-local and restored on exit); yields that count."""
    hook = before_launch
    if hook is not None:
        hook()
    ensure_pool()
    current = numba.get_num_threads()
    threads = 1 if batch < min_batch else max(1, min(current, torch.get_num_threads()))
    if threads == current:
        yield threads
        return
    numba.set_num_threads(threads)
    try:
        yield threads
    finally:
        numba.set_num_threads(current)


def launch(kernel: Callable, batch: int, *args) -> None:
    """Run ``kernel(*args, chunks)`` with ``chunks`` work slices, one per thread used."""
    with numba_threads(batch) as threads:
        kernel(*args, min(batch, threads))
