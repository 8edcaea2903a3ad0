"""One CPU thread budget for the process: torch's intra-op threads and numba's kernels together.

Numba's ``omp`` threading layer binds to the libgomp torch loaded, so the two share one OpenMP
pool, whose idle workers spin (``GOMP_SPINCOUNT``, 300,000 by default) before they sleep. When two
processes each run two-thread parallel regions on two cores, every fork/join barrier waits for a
worker that the other process's spinning threads keep off its core: two training runs fell to a
small fraction of their solo speed. Starting numba's pool also set libgomp's thread count to
``NUMBA_NUM_THREADS``, undoing ``OMP_NUM_THREADS=1``, which is why that did not help while
``NUMBA_NUM_THREADS=1`` (one thread for both) did. With one thread each, two runs keep most of the
solo speed, but a run alone then loses its second core (the figures: ``docs/benchmarks.md``).

So the commands' default budget follows the load: it starts at torch's default thread count and,
sampling ``/proc/stat`` at most every :data:`SAMPLE_INTERVAL_S` seconds when a numba kernel is
launched (:func:`marl_crowd.safety.qp._parallel.numba_threads`), drops to the cores other processes
leave free (at least one) and comes back when they are idle again. A fixed budget turns this off.

A budget applies only where it is asked for, never on import: importing :mod:`marl_crowd` leaves
torch's thread count as it was and starts no thread (no numba pool, no load follower), so a program
that uses the package as a library keeps its own settings. It is asked for by

* ``--threads N|auto`` in the scripts (:func:`add_threads_argument`, :func:`apply_threads_argument`),
  whose default is ``MARL_CROWD_THREADS`` (``N`` or ``auto``; unset: ``auto``);
* :func:`apply_environment`: that variable, for a command without ``--threads``;
* :func:`set_thread_budget` and :func:`follow_load` in code.

Numba kernels never use more threads than torch (:mod:`marl_crowd.safety.qp._parallel` caps them at
``torch.get_num_threads()``), so calling ``torch.set_num_threads`` directly also bounds them, and
turns the load-following default off.
"""

from __future__ import annotations

import argparse
import math
import numbers
import os
import threading
import time

import numba
import torch

from marl_crowd.safety.qp import _parallel

ENV_VAR = "MARL_CROWD_THREADS"
AUTO = "auto"
#: Seconds between two load samples of the load-following default.
SAMPLE_INTERVAL_S = 0.5


def _max_threads() -> int:
    return os.cpu_count() or 1


def _validated(threads: object, name: str = "threads") -> int:
    limit = _max_threads()
    if isinstance(threads, bool) or not isinstance(threads, numbers.Integral) or not 1 <= int(threads) <= limit:
        raise ValueError(f"{name} must be an integer from 1 to {limit} (the CPU count), got {threads!r}")
    return int(threads)


def set_thread_budget(threads: int) -> None:
    """Use ``threads`` CPU threads: torch's intra-op count and the cap of every numba kernel
    (numba's count on the calling thread too, at most its pool size ``NUMBA_NUM_THREADS``).
    Turns the load-following default off."""
    threads = _validated(threads)
    _follower.stop()
    _parallel.ensure_pool()
    torch.set_num_threads(threads)
    # numba sets config's options dynamically
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]


def follow_load() -> None:
    """The default budget: torch's default thread count (at most the CPUs this process may use),
    less the cores other processes keep busy; the calling thread is the one whose kernels follow."""
    _parallel.ensure_pool()
    # capped at torch's count when launched; numba sets config's options dynamically
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
    _follower.start(_DEFAULT_THREADS)


def thread_budget() -> int | None:
    """The fixed budget in threads, or None while the budget follows the load."""
    return None if _follower.active else torch.get_num_threads()


def parse_threads(value: str | int, name: str = "threads") -> int | None:
    """``auto`` (or an empty string) -> None, else the validated thread count."""
    given = value
    try:
        if isinstance(value, str):
            text = value.strip().lower()
            if text in ("", AUTO):
                return None
            value = int(text)
        return _validated(value, name)
    except ValueError:
        raise ValueError(
            f"{name} must be an integer from 1 to {_max_threads()} (the CPU count) or '{AUTO}', got {given!r}"
        ) from None


def apply_threads(threads: int | None) -> None:
    """A fixed budget of ``threads``, or the load-following default for None."""
    if threads is None:
        follow_load()
    else:
        set_thread_budget(threads)


def apply_environment() -> None:
    """Apply ``MARL_CROWD_THREADS`` (a thread count or ``auto``; unset: ``auto``), as a command
    without ``--threads`` does; a bad value raises ValueError naming the variable and its allowed
    values, and changes nothing."""
    apply_threads(parse_threads(os.environ.get(ENV_VAR, AUTO), ENV_VAR))


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    """``--threads N|auto``; default: ``MARL_CROWD_THREADS``, else ``auto``."""

    def threads_type(text: str) -> int | None:
        try:
            return parse_threads(text, ENV_VAR if isinstance(text, _FromEnvironment) else "--threads")
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    # argparse converts a text default with ``type`` when the option is not given: its error then names the variable
    default = _FromEnvironment(os.environ.get(ENV_VAR, AUTO))
    parser.add_argument(
        "--threads",
        type=threads_type,
        default=default,
        metavar="N|auto",
        help=f"CPU threads for torch and numba together, 1 to {_max_threads()}, or '{AUTO}': "
        f"the cores other processes leave free (default: ${ENV_VAR}, else '{AUTO}')",
    )


class _FromEnvironment(str):
    """The text of ``MARL_CROWD_THREADS``, as the default of ``--threads``."""


def apply_threads_argument(args: argparse.Namespace) -> None:
    """Apply ``args.threads`` from :func:`add_threads_argument`."""
    apply_threads(args.threads)


def next_thread_count(current: int, ceiling: int, free: float) -> int:
    """The load-following budget's next thread count, from ``current`` threads and ``free`` cores
    (those other processes left idle over the last interval): one thread less per half core taken,
    one more per three quarters of a core free, between 1 and ``ceiling``."""
    if free < current - 0.5:
        return max(1, min(current, math.floor(free + 0.5)))
    if free >= current + 0.75:
        return max(1, min(ceiling, math.floor(free + 0.25)))
    return current


class _LoadFollower:
    """Sets torch's thread count on the launching thread to the cores other processes leave free.

    Other processes' load is the CPU time of this process's CPUs (``/proc/stat``) less this
    process's own (``time.process_time``) over the last sample interval. It drops a thread when
    more than half of a core is taken, and adds one back when three quarters of a core are free.
    """

    def __init__(self) -> None:
        self.active = False
        self.owner = 0
        self.ceiling = 1
        self.current = 1
        self.cpus: list[int] = []
        self._next = 0.0
        self._last: tuple[float, float, float] | None = None

    def start(self, threads: int) -> None:
        self.stop()
        try:
            self.cpus = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            self.cpus = list(range(_max_threads()))
        self.ceiling = max(1, min(threads, len(self.cpus)))
        self.owner = threading.get_ident()
        torch.set_num_threads(self.ceiling)
        self.current = self.ceiling
        self._last = self._sample()
        if self._last is None or self.ceiling == 1:
            return  # no /proc/stat (not Linux), or nothing to adapt: a fixed budget
        self._next = time.monotonic() + SAMPLE_INTERVAL_S
        self.active = True
        _parallel.before_launch = self.tick

    def stop(self) -> None:
        self.active = False
        if _parallel.before_launch == self.tick:
            _parallel.before_launch = None

    def _sample(self) -> tuple[float, float, float] | None:
        """(wall s, busy CPU s of our CPUs, own CPU s), or None where /proc/stat cannot be read."""
        try:
            with open("/proc/stat", "rb") as f:
                lines = f.read().split(b"\n")
        except OSError:
            return None
        wanted, busy = {f"cpu{c}".encode() for c in self.cpus}, 0
        for line in lines[1:]:
            fields = line.split()
            if fields and fields[0] in wanted:
                # user nice system idle iowait irq softirq steal: all but idle and iowait are busy
                try:
                    ticks = [int(x) for x in fields[1:9]]
                except ValueError:
                    return None
                busy += sum(ticks) - ticks[3] - ticks[4]
        return time.monotonic(), busy / _CLOCK_TICKS, time.process_time()

    def tick(self) -> None:
        now = time.monotonic()
        if now < self._next or threading.get_ident() != self.owner:
            return
        self._next = now + SAMPLE_INTERVAL_S
        if torch.get_num_threads() != self.current:  # someone set torch's count: theirs to keep
            self.stop()
            return
        sample, last = self._sample(), self._last
        if sample is None or last is None or sample[0] - last[0] <= 0:
            return
        self._last = sample
        others = max(0.0, (sample[1] - last[1]) - (sample[2] - last[2])) / (sample[0] - last[0])
        target = next_thread_count(self.current, self.ceiling, len(self.cpus) - others)
        if target != self.current:
            torch.set_num_threads(target)
            self.current = target


try:
    _CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
except (AttributeError, ValueError, OSError):
    _CLOCK_TICKS = 100

_follower = _LoadFollower()
# torch's thread count when this module is first imported (its default: OMP_NUM_THREADS, else the core
# count, unless the program set one before), the ceiling of the load-following budget; only read here
_DEFAULT_THREADS = torch.get_num_threads()
