"""Global-descriptor index (faiss): exact inner product over L2-normalised floats, or Hamming over bits.

Scores are "higher is better" in both cases: cosine similarity for floats; for bits
``1 - 2 * hamming / n_bits`` (the cosine of the +-1 sign vectors). Saved as the descriptors themselves
(h5py) and rebuilt on load, so a round trip gives bit-identical search results.
"""

from __future__ import annotations

from pathlib import Path

import faiss
import h5py
import numpy as np

from ..datasets.imageio import atomic_path
from ..errors import InLocError

FORMAT = "inloc.globalindex/1"


def pack_signs(descs: np.ndarray) -> np.ndarray:
    """(N, D) float -> (N, ceil(D/8)) uint8 packed sign bits (bit = d > 0)."""
    d = np.atleast_2d(np.asarray(descs))
    return np.packbits(d > 0, axis=1)


class GlobalIndex:
    """Exact top-k search; ``binary=True`` expects packed bits (``pack_signs``) with ``dim`` bits."""

    def __init__(self, dim: int, binary: bool = False) -> None:
        if dim <= 0 or (binary and dim % 8):
            raise InLocError(f"invalid index dimension {dim}" + (" (binary: a multiple of 8)" if binary else ""))
        self.dim, self.binary = int(dim), bool(binary)
        self._data: list[np.ndarray] = []
        self._index = faiss.IndexBinaryFlat(self.dim) if binary else faiss.IndexFlatIP(self.dim)

    def __len__(self) -> int:
        return int(self._index.ntotal)

    def _prepare(self, x: np.ndarray, what: str) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x))
        if self.binary:
            if x.dtype != np.uint8 or x.shape[1] != self.dim // 8:
                raise InLocError(f"{what}: expected (N, {self.dim // 8}) uint8 packed bits, got {x.dtype} {x.shape}")
            return np.ascontiguousarray(x)
        if x.shape[1] != self.dim:
            raise InLocError(f"{what}: expected (N, {self.dim}) descriptors, got {x.shape}")
        x = np.asarray(x, np.float32)
        if not np.all(np.isfinite(x)):
            raise InLocError(f"{what}: descriptors contain NaN or inf")
        return np.ascontiguousarray(x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12))

    def add(self, descs: np.ndarray) -> None:
        """Append (N, D) descriptors (ids continue from ``len(self)``)."""
        x = self._prepare(descs, "GlobalIndex.add")
        self._index.add(x)
        self._data.append(x)

    def descriptors(self) -> np.ndarray:
        if not self._data:
            return np.zeros((0, self.dim // 8 if self.binary else self.dim), np.uint8 if self.binary else np.float32)
        if len(self._data) > 1:
            self._data = [np.concatenate(self._data)]
        return self._data[0]

    def search(self, q: np.ndarray, k: int, allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top-k (indices, scores), best first; (D,) -> (k',) arrays, (N, D) -> (N, k').

        ``allowed`` (bool, one per indexed item) restricts the search (e.g. to one floor);
        k' = min(k, number of allowed items).
        """
        single = np.asarray(q).ndim == 1
        x = self._prepare(q, "GlobalIndex.search")
        n = len(self)
        params = None
        n_allowed = n
        if allowed is not None:
            allowed = np.asarray(allowed, bool)
            if allowed.shape != (n,):
                raise InLocError(f"allowed mask has shape {allowed.shape}, index holds {n} items")
            ids = np.flatnonzero(allowed).astype(np.int64)
            n_allowed = len(ids)
            if self.binary:
                params = faiss.SearchParameters(sel=faiss.IDSelectorBatch(ids))
        kk = int(min(k, n_allowed))
        if kk <= 0:
            I, S = np.zeros((len(x), 0), np.int64), np.zeros((len(x), 0), np.float32)
        elif allowed is not None and not self.binary:
            # faiss' flat IP search with an ID selector skips BLAS (3x slower than no restriction in
            # benchmarks/RESULTS.md): brute-force over the allowed rows instead
            D, I = faiss.knn(x, np.ascontiguousarray(self.descriptors()[ids]), kk, metric=faiss.METRIC_INNER_PRODUCT)
            I = ids[I]
            S = D.astype(np.float32)
        else:
            D, I = self._index.search(x, kk, params=params)
            I = I.astype(np.int64)
            S = (1 - 2 * D.astype(np.float32) / self.dim) if self.binary else D.astype(np.float32)
        return (I[0], S[0]) if single else (I, S)

    def save(self, path: str | Path) -> None:
        with atomic_path(path) as tmp:
            with h5py.File(tmp, "w") as f:
                f.attrs["format"] = FORMAT
                f.attrs["dim"] = self.dim
                f.attrs["binary"] = self.binary
                f.create_dataset("descriptors", data=self.descriptors())

    @classmethod
    def load(cls, path: str | Path) -> "GlobalIndex":
        p = Path(path)
        if not p.is_file():
            raise InLocError("index file not found", p)
        try:
            with h5py.File(p, "r") as f:
                if f.attrs.get("format") != FORMAT:
                    raise InLocError(f"not a GlobalIndex file (format {f.attrs.get('format')!r})", p)
                obj = cls(int(f.attrs["dim"]), bool(f.attrs["binary"]))
                data = f["descriptors"][()]
        except (OSError, KeyError) as e:
            raise InLocError(f"cannot read index file ({e})", p) from None
        if len(data):
            obj._index.add(np.ascontiguousarray(data))  # stored already normalised / packed
            obj._data = [data]
        return obj
