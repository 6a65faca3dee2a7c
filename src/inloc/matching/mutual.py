"""Mutual nearest neighbours in stacks of similarity matrices: the numpy path and its compiled twin
(``inloc.kernels``), used by the coarse level and the fine windows of ``inloc.matching.coarse_to_fine``."""

from __future__ import annotations

import numpy as np

from .. import kernels

_NEG = -1e9  # similarity of invalid entries (padding, masked cells)


def mutual_best(S: np.ndarray, mutual: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest neighbours in a stack of similarity matrices ``S`` (B, Na, Nb); entries <= _NEG / 2 are
    invalid (padding, masked cells). Returns (b, i, j, sim): row i of matrix b pairs with its best column j
    (first on ties) when the pair is mutual (i is column j's best row, the first on ties), rows in order.

    numpy, not torch: torch's CPU argmax measured ~5x slower than numpy's along the last axis, and an
    argmax along the strided middle axis is replaced by a max + comparison (same pairs)."""
    ab = S.argmax(axis=2)  # (B, Na) best column per row
    best = np.take_along_axis(S, ab[..., None], 2)[..., 0]
    ok = best > _NEG / 2
    if mutual:
        ok &= best >= np.take_along_axis(S.max(axis=1), ab, 1)  # the row holds its column's maximum
    b, i = np.nonzero(ok)
    j = ab[b, i]
    if mutual and len(b):  # equal maxima in one column: only the first row is that column's best
        _, first = np.unique(b * S.shape[2] + j, return_index=True)
        if len(first) < len(b):
            first.sort()
            b, i, j = b[first], i[first], j[first]
    return b, i, j, best[b, i]


@kernels.jit
def _mutual_kernel(S, vq, vd, want_mutual, neg_half):
    """Compiled twin of ``masked_mutual_best``: ``mutual_best`` of ``S`` with rows ``~vq`` and columns ``~vd``
    treated as invalid (as the numpy path after masking them with _NEG): each valid row's first best column,
    kept when it is also the column's best and the column's first such row; the first best entry's value."""
    nb, na, nd = S.shape
    ob, oi, oj = np.empty(nb * na, np.int64), np.empty(nb * na, np.int64), np.empty(nb * na, np.int64)
    osim = np.empty(nb * na, S.dtype)
    colmax, taken, row = np.empty(nd, S.dtype), np.zeros(nd, np.bool_), np.empty(nd, S.dtype)
    ninf = np.float32(-np.inf)
    n = 0
    for b in range(nb):
        for j in range(nd):
            colmax[j] = ninf
            taken[j] = False
        if want_mutual:  # branch-free max over the valid entries: the loop vectorises
            for i in range(na):
                if vq[b, i]:
                    for j in range(nd):
                        colmax[j] = max(colmax[j], S[b, i, j] if vd[b, j] else ninf)
        for i in range(na):
            if not vq[b, i]:
                continue
            best = ninf
            for j in range(nd):
                row[j] = S[b, i, j] if vd[b, j] else ninf
                best = max(best, row[j])
            if not best > neg_half:
                continue
            j = 0
            while row[j] != best:  # the first best column (as argmax)
                j += 1
            if want_mutual:
                if row[j] < colmax[j] or taken[j]:
                    continue
                taken[j] = True
            ob[n], oi[n], oj[n], osim[n] = b, i, j, row[j]
            n += 1
    return ob[:n], oi[:n], oj[:n], osim[:n]


def masked_mutual_best(
    S: np.ndarray, valid_rows: np.ndarray, valid_cols: np.ndarray, mutual: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``mutual_best`` of ``S`` (B, Na, Nb) with its invalid rows / columns (``valid_*`` False) set to _NEG
    (in place), or the same result from the compiled kernel without writing them."""
    if kernels.enabled():
        return _mutual_kernel(S, valid_rows, valid_cols, mutual, np.float32(_NEG / 2))
    S[~valid_rows] = _NEG  # invalid query cells (rows)...
    np.copyto(S, np.float32(_NEG), where=~valid_cols[:, None, :])  # ...and database cells (columns)
    return mutual_best(S, mutual)
