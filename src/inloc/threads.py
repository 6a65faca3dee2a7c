"""One helper: map a function over independent items on a few threads.

The per-candidate stages (XYZ loading + PnP, DensePV rendering + DenseRootSIFT) spend their time in
numpy, OpenCV, zlib and poselib calls that release the GIL, so two threads use the two cores without
the pickling cost of processes. Results keep the order of the items.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

A = TypeVar("A")
B = TypeVar("B")


def thread_map(fn: Callable[[A], B], items: Sequence[A], threads: int) -> list[B]:
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(min(threads, len(items))) as ex:
        return list(ex.map(fn, items))


def pin_library_threads() -> None:
    """One thread for the thread pools of BLAS, torch, faiss (OpenMP) and OpenCV in this process: the
    caller parallelises over independent items (``thread_map``, worker processes) instead, and pools nested
    in those threads oversubscribe the cores (measured on a loaded 2-core machine: faiss' OpenMP search 7x
    and numpy's (N, 3) @ (3, 3) through multi-threaded OpenBLAS 3x slower, wall)."""
    import cv2
    import faiss
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)  # BLAS (numpy's OpenBLAS) and OpenMP pools that threadpoolctl knows
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # torch is optional (the cnn extra)
        pass
