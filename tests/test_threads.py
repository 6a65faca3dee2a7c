"""Library thread pools: a pool thread computes what the pinned calling thread computes."""

from __future__ import annotations

import faiss
import numpy as np
import torch

from inloc.threads import pin_library_threads, thread_map


def test_pool_threads_compute_bit_for_bit_like_the_pinned_thread():
    """OpenMP thread counts are per thread: unpinned, a pool thread ran faiss' search and torch's products
    multi-threaded, with sums rounded differently (a batch's answers depended on which thread ran them)."""
    pin_library_threads()
    rng = np.random.default_rng(0)
    x = rng.random((3 * 4096, 128), dtype=np.float32)
    words = faiss.IndexFlatL2(128)
    words.add(rng.random((128, 128), dtype=np.float32))
    a = torch.from_numpy(rng.random((8, 400, 128), dtype=np.float32))

    def work(_: int) -> tuple[np.ndarray, np.ndarray]:
        return words.search(x, 1)[0], torch.bmm(a, a.transpose(1, 2)).numpy()

    here = work(0)
    for dist, prod in thread_map(work, [0, 1], 2):
        assert np.array_equal(dist, here[0])
        assert np.array_equal(prod, here[1])


def test_thread_map_starts_the_costliest_items_first_and_keeps_the_order():
    """``cost``: items start longest first (a shorter tail on two threads); results stay in item order."""
    import threading
    import time

    started: list[int] = []
    lock = threading.Lock()

    def work(x: int) -> int:
        with lock:
            started.append(x)
        time.sleep(0.02)  # the first two are both running before either finishes
        return x * x

    items = [3, 9, 1, 7, 5]
    assert thread_map(work, items, 2, cost=lambda x: x) == [x * x for x in items]
    # two at a time: which of a pair appends first is a race, the pairs are not
    assert [set(started[:2]), set(started[2:4]), started[4]] == [{9, 7}, {5, 3}, 1]
    started.clear()
    assert thread_map(work, items, 2) == [x * x for x in items]
    assert [set(started[:2]), set(started[2:4]), started[4]] == [{3, 9}, {1, 7}, 5]  # no cost: items' order
    assert thread_map(work, items, 1, cost=lambda x: x) == [x * x for x in items]  # one thread: in order
