"""numba's kernel compilations in this process, so that rates and ETAs can leave them out.

The first run after a clone (or an edit of a kernel) stalls 10-20 s compiling numba's kernels;
training iterations, the evaluation's progress bar and rollout.py's throughput would otherwise
count that stall as simulation time (an ETA of hours on the first step).
"""

from __future__ import annotations

import time

import numba.core.event

from marl_crowd.distributed import current_launch


class KernelCompiles(numba.core.event.Listener):
    """numba's kernel compilations in this process, as wall-clock intervals (``time.time()``, the
    clock of rsl-rl's iteration times). numba reports only real compilations: a kernel it cached
    on disk on an earlier run loads without one. The first compilation says so on stdout, since
    the first run after a clone or an edit stalls 10-20 s in its first iteration."""

    def __init__(self, announce: bool) -> None:
        self.intervals: list[tuple[float, float]] = []
        self.announce = announce
        self._depth = 0  # a kernel compiles the kernels it calls inside its own compilation
        self._start = 0.0

    def on_start(self, event: numba.core.event.Event) -> None:
        if self._depth == 0:
            if self.announce:
                print("compiling kernels (first run only: numba caches them) ...", flush=True)
                self.announce = False
            self._start = time.time()
        self._depth += 1

    def on_end(self, event: numba.core.event.Event) -> None:
        self._depth -= 1
        if self._depth == 0:
            self.intervals.append((self._start, time.time()))

    def seconds(self, start: float, end: float) -> float:
        """Seconds spent compiling between ``start`` and ``end``."""
        return sum(max(0.0, min(b, end) - max(a, start)) for a, b in self.intervals)


_compiles: KernelCompiles | None = None


def kernel_compiles() -> KernelCompiles:
    """The process's one :class:`KernelCompiles`, registered with numba on the first call (only
    rank 0 announces)."""
    global _compiles
    if _compiles is None:
        _compiles = KernelCompiles(announce=current_launch().is_main)
        numba.core.event.register("numba:compile", _compiles)
    return _compiles
