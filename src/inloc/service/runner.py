"""A bounded front for a non-thread-safe worker: one thread runs jobs, at most ``max_waiting`` wait.

The Localizer holds caches and open HDF5 handles and is not thread-safe, and one localization already
uses the machine's cores, so jobs run one at a time on ONE thread. Admission is counted: a job that would
exceed ``1 + max_waiting`` jobs in the system is refused at once (``QueueFull`` -> HTTP 503), so a burst
of clients never piles up requests, memory or latency behind the worker. ``reserve()`` takes the place
first and ``Slot.submit`` uses it later: the service admits a request BEFORE it reads or decodes anything.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable


def _lower_priority(nice: int) -> None:
    """Raise this thread's nice value by ``nice`` (Linux: per thread, inherited by the threads it starts), so
    the event loop thread wins the CPU (and the GIL's hand-over) over the work it queued."""
    if nice > 0 and hasattr(os, "setpriority"):
        try:
            os.setpriority(os.PRIO_PROCESS, 0, min(19, os.getpriority(os.PRIO_PROCESS, 0) + nice))
        except OSError:
            pass


class QueueFull(Exception):
    """The runner already holds its maximum of running + waiting jobs."""


class BoundedRunner:
    def __init__(self, max_waiting: int, name: str = "inloc-worker", nice: int = 0) -> None:
        if max_waiting < 0:
            raise ValueError(f"max_waiting must be >= 0, got {max_waiting}")
        self.capacity = 1 + int(max_waiting)
        self._pending = 0
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix=name, initializer=_lower_priority, initargs=(nice,)
        )

    @property
    def pending(self) -> int:
        """Jobs admitted and not finished (running + waiting)."""
        with self._lock:
            return self._pending

    def reserve(self) -> "Slot":
        """A place in the runner, taken now (QueueFull when there is none); ``submit`` a job through it or
        ``release`` it."""
        with self._lock:
            if self._pending >= self.capacity:
                raise QueueFull(f"{self._pending} requests in progress (limit {self.capacity})")
            self._pending += 1
        return Slot(self)

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Future:
        """Queue ``fn(*args, **kwargs)``; raises QueueFull instead of waiting when the runner is full."""
        return self.reserve().submit(fn, *args, **kwargs)

    def _submit_reserved(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Future:
        try:
            fut = self._pool.submit(fn, *args, **kwargs)
        except BaseException:
            self._release(None)
            raise
        fut.add_done_callback(self._release)
        return fut

    def _release(self, _fut: Future | None) -> None:
        with self._lock:
            self._pending -= 1

    def shutdown(self, wait: bool = True) -> None:
        self._pool.shutdown(wait=wait, cancel_futures=True)


class Slot:
    """A reserved place in a BoundedRunner: used once by ``submit`` or given back by ``release``."""

    def __init__(self, runner: BoundedRunner) -> None:
        self._runner, self._used = runner, False

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Future:
        if self._used:
            raise RuntimeError("slot already used")
        self._used = True
        return self._runner._submit_reserved(fn, *args, **kwargs)

    def release(self) -> None:
        if not self._used:
            self._used = True
            self._runner._release(None)
