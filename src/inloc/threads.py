"""One helper: map a function over independent items on a few threads.

The per-candidate stages (XYZ loading + PnP, DensePV rendering + DenseRootSIFT) spend their time in
numpy, OpenCV, zlib and poselib calls that release the GIL, so two threads use the two cores without
the pickling cost of processes. Results keep the order of the items.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import cv2
import faiss
from threadpoolctl import threadpool_limits

A = TypeVar("A")
B = TypeVar("B")


_OMP_PINNED = False  # set by pin_library_threads: pool threads pin their own OpenMP settings too


def pin_this_thread() -> None:
    """After ``pin_library_threads``: pin the calling thread's OpenMP too (else nothing). OpenMP's thread
    count is a per-thread setting and a new thread starts with the default (all cores), so faiss' OpenMP
    search, its OpenBLAS and torch's MKL (which follow the calling thread's OpenMP count) would run
    multi-threaded in a pool thread or a batch's stream thread: oversubscribed cores, and sums rounded
    differently from the same call on a pinned thread (answers that depend on which thread ran the query)."""
    if _OMP_PINNED:
        faiss.omp_set_num_threads(1)
        torch = sys.modules.get("torch")  # MKL also follows the thread's own count (measured: 2 cores busy)
        if torch is not None:
            torch.set_num_threads(1)


def thread_map(
    fn: Callable[[A], B], items: Sequence[A], threads: int, cost: Callable[[A], float] | None = None
) -> list[B]:
    """``[fn(x) for x in items]`` on ``threads`` threads, each taking the next item when it is free.

    ``cost``: an estimate of each item's run time; the items then start in decreasing cost (longest first),
    so that no long item starts last while the other threads have nothing left (a shorter tail; the results
    are the same and keep the order of ``items``)."""
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    order = list(range(len(items)))
    if cost is not None:
        order.sort(key=lambda i: -cost(items[i]))  # stable: equal costs keep their order
    out: list = [None] * len(items)
    with ThreadPoolExecutor(min(threads, len(items)), initializer=pin_this_thread) as ex:
        for i, r in zip(order, ex.map(lambda i: fn(items[i]), order)):
            out[i] = r
    return out


def pin_library_threads() -> None:
    """One thread for the thread pools of BLAS, torch, faiss (OpenMP) and OpenCV in this process: the
    caller parallelises over independent items (``thread_map``, worker processes) instead, and pools nested
    in those threads oversubscribe the cores (measured on a loaded 2-core machine: faiss' OpenMP search 7x
    and numpy's (N, 3) @ (3, 3) through multi-threaded OpenBLAS 3x slower, wall)."""
    global _OMP_PINNED
    threadpool_limits(1)  # BLAS (numpy's OpenBLAS) and OpenMP pools that threadpoolctl knows
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)
    _OMP_PINNED = True
    torch = sys.modules.get("torch")  # not imported for this: the default pipeline runs without torch; the
    if torch is not None:  # modules that import it pin it then (``pin_this_thread``)
        torch.set_num_threads(1)
