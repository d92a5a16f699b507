"""Torch's CPU thread count chosen from the cores other processes leave free.

Torch's OpenMP pool spins on every core it was given. When another process already keeps one of
two cores busy, two torch threads fight it for that core and a fusion step that takes 13 ms
alone takes 56 ms (measured with ``bench/fusion.py``; one thread: 14 ms). Open3D slows down
by a third in the same situation. :class:`ThreadGovernor` measures, from the CPU times the
operating system reports (psutil), how much CPU *other* processes used over the last interval,
and gives torch the cores that are left (at least one, at most the cores this process may run
on). It re-measures at most every ``interval_s`` seconds, so calling :meth:`ThreadGovernor.update`
once per frame costs a clock read.

The commands apply it through the ``threads`` setting of every primary config: ``auto`` (this
governor, re-evaluated as frames stream), an integer (that many threads, fixed) or ``null``
(torch's own default, every core).

:func:`tune_allocator` keeps glibc's ``malloc`` from handing each multi-megabyte temporary back
to the operating system and faulting it in again: a frame's fusion allocates and frees its
working tensors chunk after chunk, and with glibc's defaults a 640x480 frame into a 240x240x96
field took 0.56 s (280 000 page faults for 7 frames) against 0.36 s (800) with the allocator
tuned (one thread, ``bench/field.py``'s set-up). The commands apply it at start
(``UNIFFIELD_MALLOC=default`` leaves glibc's defaults).

>>> gov = ThreadGovernor(interval_s=0.05)
>>> 1 <= gov.threads <= available_cores()
True
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import psutil
import torch

from uniffield.errors import ConfigError

log = logging.getLogger(__name__)


#: ``mallopt`` parameters: allocations up to this size come from the heap, not fresh ``mmap``s,
#: and up to ``TRIM_THRESHOLD`` of freed heap memory is kept for reuse.
MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = 1 << 30


def tune_allocator() -> bool:
    """Tune glibc's ``malloc`` for large, short-lived tensors (see the module docstring).

    Returns whether it was applied: not off glibc (macOS, musl), nor with
    ``UNIFFIELD_MALLOC=default``. The process's resident memory then stays near its peak after
    large frees (up to :data:`TRIM_THRESHOLD` more than it would otherwise hold).
    """
    if os.environ.get("UNIFFIELD_MALLOC", "tuned").strip().lower() == "default":
        return False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's malloc.h
        ok = libc.mallopt(m_mmap_threshold, MMAP_THRESHOLD) == 1
        return bool(libc.mallopt(m_trim_threshold, TRIM_THRESHOLD) == 1 and ok)
    except (OSError, AttributeError):
        return False


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity; all cores where that is unknown)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def _busy_seconds(cores: list[int] | None) -> float:
    """CPU seconds all processes have spent on ``cores`` (all when None) since boot."""
    per_cpu = psutil.cpu_times(percpu=True)
    chosen = per_cpu if cores is None else [per_cpu[i] for i in cores if i < len(per_cpu)]
    return sum(
        t.user + t.nice + t.system + getattr(t, "irq", 0.0) + getattr(t, "softirq", 0.0)
        for t in chosen
    )


def _own_seconds(proc: psutil.Process) -> float:
    t = proc.cpu_times()
    return t.user + t.system + t.children_user + t.children_system


class ThreadGovernor:
    """Keeps ``torch.get_num_threads()`` at the number of cores other processes leave free.

    Args:
        interval_s: the shortest time between two measurements (and the length of the first one,
            taken when the governor is built).
        max_threads: upper bound (default: the cores this process may run on).
        apply: set torch's thread count (False: only compute :attr:`threads`, for tests).
    """

    def __init__(
        self, interval_s: float = 1.0, max_threads: int | None = None, apply: bool = True
    ) -> None:
        if not interval_s > 0:
            raise ConfigError(f"threads: interval_s must be > 0, got {interval_s}")
        self.interval_s = float(interval_s)
        self.max_threads = max(1, int(max_threads or available_cores()))
        self.apply = bool(apply)
        self._proc = psutil.Process()
        try:
            self._cores: list[int] | None = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            self._cores = None
        #: CPU cores other processes used on average over the last measurement.
        self.others_busy = 0.0
        self.threads = self.max_threads
        self._mark()
        time.sleep(min(self.interval_s, 0.1))  # the first measurement
        self._measure()

    def _mark(self) -> None:
        self._t = time.perf_counter()
        self._busy = _busy_seconds(self._cores)
        self._own = _own_seconds(self._proc)

    def _measure(self) -> None:
        t, busy, own = self._t, self._busy, self._own
        self._mark()
        wall = self._t - t
        if wall <= 0:
            return
        others = max(0.0, (self._busy - busy) - (self._own - own)) / wall
        self.others_busy = others
        free = self.max_threads - others
        # a core counts as free when others use less than a quarter of it
        threads = int(min(self.max_threads, max(1, int(free + 0.75))))
        if threads != self.threads:
            log.debug("threads: %d -> %d (others busy %.2f cores)", self.threads, threads, others)
        self.threads = threads
        if self.apply and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)

    def update(self) -> int:
        """Re-measure when ``interval_s`` has passed since the last measurement; the threads."""
        if time.perf_counter() - self._t >= self.interval_s:
            self._measure()
        return self.threads


_CURRENT: ThreadGovernor | None = None


def tick() -> int:
    """Let the governor of the running command (``threads=auto``) re-measure when it is due; the
    thread count torch uses now. Called once per frame by the commands' frame loop."""
    return _CURRENT.update() if _CURRENT is not None else torch.get_num_threads()


def configure_threads(value: Any, key: str = "threads") -> ThreadGovernor | None:
    """Apply a ``threads`` setting: ``"auto"`` starts a :class:`ThreadGovernor` that :func:`tick`
    updates (and returns it), an integer >= 1 fixes torch's thread count, ``None`` leaves torch's
    default.

    Raises:
        ConfigError: naming ``key`` for anything else.
    """
    global _CURRENT
    _CURRENT = None
    if value is None:
        return None
    if isinstance(value, str) and value.strip().lower() == "auto":
        _CURRENT = ThreadGovernor()
        return _CURRENT
    number = not isinstance(value, bool) and isinstance(value, int | float)
    if not number or int(value) != value or int(value) < 1:
        raise ConfigError(f"{key}: expected auto, null or a number of threads >= 1, got {value!r}")
    torch.set_num_threads(int(value))
    return None
