"""Binarized dense features (paper sec. 5.3): sign bits packed 8 per byte, Hamming mutual-NN matching.

RootSIFT is non-negative, so its plain sign is all ones; ``threshold="mean"`` takes the sign of
``d - mean(d)`` per descriptor instead (training-free; the paper's CNN features use ``"zero"``).
Hamming distances use ``np.bitwise_count`` (vectorised popcount) on XOR-ed packed bytes; the
all-against-all coarse level uses faiss' binary flat index when the arrays are large.
"""

from __future__ import annotations

import numpy as np

from ..errors import InLocError

_FAISS_MIN_PAIRS = 10_000  # above this many pairs faiss' binary index beats numpy (30x at 1000^2)
_CHUNK_BYTES = 64 << 20  # memory bound of one numpy XOR block


def binarize(desc: np.ndarray, threshold: str = "zero") -> np.ndarray:
    """(N, D) float descriptors -> (N, ceil(D/8)) packed uint8 sign bits."""
    d = np.asarray(desc, dtype=np.float32)
    if d.ndim != 2:
        raise InLocError(f"binarize expects (N, D) descriptors, got shape {d.shape}")
    if threshold == "mean":
        d = d - d.mean(axis=1, keepdims=True)
    elif threshold != "zero":
        raise InLocError(f"unknown binarization threshold {threshold!r} (use 'zero' or 'mean')")
    return np.packbits(d > 0, axis=1)


def _words(x: np.ndarray) -> np.ndarray:
    """Packed bytes viewed as uint64 words when the code length allows (8x fewer XOR / popcount ops)."""
    if x.shape[-1] % 8 == 0:
        return np.ascontiguousarray(x).view(np.uint64)
    return x


def hamming_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """All-pairs Hamming distances (Na, Nb) int32 between packed codes (broadcasts leading dims)."""
    a, b = _words(a), _words(b)
    return np.bitwise_count(np.bitwise_xor(a[..., :, None, :], b[..., None, :, :])).sum(-1, dtype=np.int32)


def _nn_numpy(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest neighbour of each row of ``a`` in ``b`` and each row of ``b`` in ``a`` (chunked)."""
    rows = max(1, _CHUNK_BYTES // max(1, len(b) * a.shape[1]))
    nn_ab = np.empty(len(a), np.int64)
    d_ab = np.empty(len(a), np.int32)
    best_ba = np.full(len(b), np.iinfo(np.int32).max, np.int32)
    nn_ba = np.zeros(len(b), np.int64)
    for s in range(0, len(a), rows):  # memory-bounded blocks of rows, not a per-descriptor loop
        D = hamming_distances(a[s : s + rows], b)
        nn_ab[s : s + rows] = D.argmin(1)
        d_ab[s : s + rows] = D.min(1)
        col_arg = D.argmin(0)
        col_min = D[col_arg, np.arange(len(b))]
        better = col_min < best_ba
        best_ba[better] = col_min[better]
        nn_ba[better] = col_arg[better] + s
    return nn_ab, d_ab, nn_ba


def _nn_faiss(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import faiss

    bits = a.shape[1] * 8
    ib = faiss.IndexBinaryFlat(bits)
    ib.add(np.ascontiguousarray(b))
    d_ab, nn_ab = ib.search(np.ascontiguousarray(a), 1)
    ia = faiss.IndexBinaryFlat(bits)
    ia.add(np.ascontiguousarray(a))
    _, nn_ba = ia.search(np.ascontiguousarray(b), 1)
    return nn_ab[:, 0].astype(np.int64), d_ab[:, 0].astype(np.int32), nn_ba[:, 0].astype(np.int64)


def hamming_mutual_nn(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours under Hamming distance between packed codes ``a`` (Na,B), ``b`` (Nb,B).

    Returns (index into a, index into b, Hamming distance), one row per mutual pair.
    """
    a = np.asarray(a, np.uint8)
    b = np.asarray(b, np.uint8)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise InLocError(f"hamming_mutual_nn: incompatible code arrays {a.shape} and {b.shape}")
    if len(a) == 0 or len(b) == 0:
        e = np.zeros(0, np.int64)
        return e, e.copy(), np.zeros(0, np.int32)
    nn = _nn_faiss if len(a) * len(b) >= _FAISS_MIN_PAIRS else _nn_numpy
    nn_ab, d_ab, nn_ba = nn(a, b)
    ia = np.nonzero(nn_ba[nn_ab] == np.arange(len(a)))[0]
    return ia, nn_ab[ia], d_ab[ia]
