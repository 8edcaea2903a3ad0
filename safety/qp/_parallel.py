"""Launching the batch kernels: parallel for large batches, on the calling thread for small ones.

Waking the worker threads costs tens of µs, and milliseconds when another OpenMP pool (torch's) or
another process holds a core, which small batches cannot amortise.
"""

from __future__ import annotations

from collections.abc import Callable

import numba

PARALLEL_MIN_BATCH = 512


def launch(kernel: Callable, batch: int, *args) -> None:
    """Run ``kernel(*args, chunks)`` with ``chunks`` work slices, one per thread used."""
    threads = numba.get_num_threads()
    if batch >= PARALLEL_MIN_BATCH or threads == 1:
        kernel(*args, min(batch, threads))
        return
    numba.set_num_threads(1)  # thread-local in numba: restored below
    try:
        kernel(*args, min(batch, 1))
    finally:
        numba.set_num_threads(threads)
