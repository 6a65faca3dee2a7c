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
