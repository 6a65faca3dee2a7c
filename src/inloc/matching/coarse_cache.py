"""A byte-bounded LRU of database images' ``CoarseCells`` (``matching.coarse_cache_mb``).

A batch of queries re-reads the same shortlisted images (~0.6 MB of coarse cells each at 640x480); keeping
the decoded cells saves the read and the float conversion. One object is shared by the Localizers of one
process (``Localizer.with_threads``), so they also share its byte count.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Callable

from .coarse_to_fine import CoarseCells


class CoarseCellsCache:
    """``get(i, load, max_bytes)``: image ``i``'s cells, from the cache or ``load()``; the least recently used
    are evicted beyond ``max_bytes`` (one entry always stays). Thread-safe: the coarse stage runs on threads."""

    def __init__(self) -> None:
        self.cells: OrderedDict[int, CoarseCells] = OrderedDict()
        self.nbytes = 0
        self._lock = threading.Lock()

    def get(self, i: int, load: Callable[[], CoarseCells], max_bytes: int) -> CoarseCells:
        """``max_bytes``: the caller's current budget (``matching.coarse_cache_mb``; a Localizer's config may
        be replaced between queries)."""
        with self._lock:
            if i in self.cells:
                self.cells.move_to_end(i)
                return self.cells[i]
        c = load()  # outside the lock: other threads' hits need not wait for this read
        with self._lock:
            if i not in self.cells:
                self.cells[i] = c
                self.nbytes += c.nbytes()
            while self.nbytes > max_bytes and len(self.cells) > 1:
                self.nbytes -= self.cells.popitem(last=False)[1].nbytes()
        return c
