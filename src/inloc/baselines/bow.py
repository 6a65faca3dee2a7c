"""Bag-of-visual-words retrieval in the DisLoc family (Arandjelovic & Zisserman, ACCV 2014).

Implemented (vectorised numpy + faiss):
  * visual vocabulary: faiss k-means over a sample of database RootSIFT descriptors
    (``bow_vocab_size`` words, capped at 1/16 of the sample; the paper's DisLoc used 200K words);
  * Hamming embedding (Jegou et al. ECCV 2008): a random orthogonal projection to ``bow_he_bits``
    dimensions, binarised against per-word, per-bit medians learned on the training sample; a query and
    a database descriptor match if they share the word and their Hamming distance is at most
    ``bow_he_threshold``, with weight ``exp(-h^2 / sigma^2)`` (Jegou et al. 2009's weighted HE);
  * intra-image burstiness (Jegou et al. CVPR 2009): all matches of one query descriptor in one database
    image of total weight S contribute sqrt(S) instead of S, so repeated structures (text, fabric, tiles)
    do not dominate the vote;
  * tf-idf: each match is weighted by idf(word)^2 (idf = log((N + 1) / df), never 0 on small databases);
    scores are divided by the L2 norms of the query's and the image's (burstiness-normalised) tf-idf
    vectors.
Not implemented: DisLoc's adaptive per-descriptor weights from the local density of descriptor space
(the "distinctiveness" it is named for), multiple assignment, inter-image burstiness and any spatial
re-ranking inside retrieval (SparsePE does the spatial verification afterwards).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Sequence

import faiss
import numpy as np

from ..config import BaselineConfig, Config
from ..datasets.imageio import atomic_path
from ..errors import InLocError

_PAIR_CHUNK = 4_000_000  # (query descriptor, database descriptor) pairs scored at once: bounds memory


def _per_word_median(z: np.ndarray, words: np.ndarray, n_words: int) -> np.ndarray:
    """(n_words, D) median of the rows of ``z`` assigned to each word (global median where none)."""
    counts = np.bincount(words, minlength=n_words)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tau = np.tile(np.median(z, axis=0), (n_words, 1)).astype(np.float32)
    has = counts > 0
    lo = starts[has] + (counts[has] - 1) // 2
    hi = starts[has] + counts[has] // 2
    for b in range(z.shape[1]):  # one sort per bit (64), grouped by word
        order = np.lexsort((z[:, b], words))
        zs = z[order, b]
        tau[has, b] = 0.5 * (zs[lo] + zs[hi])
    return tau


class BoWRetriever:
    """``BoWRetriever(cfg).fit(db_descriptors).search(query_descriptors, k) -> (indices, scores)``."""

    def __init__(self, cfg: Config | BaselineConfig):
        self.cfg: BaselineConfig = cfg.baselines if isinstance(cfg, Config) else cfg
        self.n_images = 0
        self.centroids: np.ndarray | None = None

    # ------------------------------------------------------------------------------------ fit
    def fit(self, db_descriptors: Sequence[np.ndarray]) -> "BoWRetriever":
        """Learn the vocabulary and HE thresholds on the database and build the inverted file."""
        c = self.cfg
        if c.bow_he_bits % 8 or not 8 <= c.bow_he_bits <= 128:
            raise InLocError(f"baselines.bow_he_bits must be a multiple of 8 in [8, 128], got {c.bow_he_bits}")
        descs = [np.asarray(d, np.float32).reshape(-1, 128) for d in db_descriptors]
        self.n_images = len(descs)
        if self.n_images == 0:
            raise InLocError("BoWRetriever.fit: no database images")
        D = np.concatenate(descs)
        if len(D) < 16:
            raise InLocError(f"BoWRetriever.fit: only {len(D)} database descriptors in total")
        image_of = np.repeat(np.arange(self.n_images), [len(d) for d in descs])
        rng = np.random.default_rng(c.seed)
        sample = D[rng.choice(len(D), min(len(D), c.bow_train_descriptors), replace=False)]
        k = int(max(1, min(c.bow_vocab_size, len(sample) // 16)))
        km = faiss.Kmeans(
            128,
            k,
            niter=c.bow_kmeans_iters,
            seed=c.seed,
            verbose=False,
            min_points_per_centroid=16,
            max_points_per_centroid=max(256, len(sample) // k + 1),
        )
        km.train(np.ascontiguousarray(sample))
        self.centroids = km.centroids.copy()
        self._quantizer = faiss.IndexFlatL2(128)
        self._quantizer.add(self.centroids)
        self.n_words = k
        # Hamming embedding: random orthogonal projection, per-word medians on the training sample
        Q, _ = np.linalg.qr(rng.standard_normal((128, 128)))
        self.P = Q[: c.bow_he_bits].astype(np.float32)
        self.tau = _per_word_median(sample @ self.P.T, self._assign(sample), k)
        words = self._assign(D)
        sig = self._signatures(D, words)
        order = np.argsort(words, kind="stable")
        self.inv_image = image_of[order]
        self.inv_sig = sig[order]
        counts = np.bincount(words, minlength=k)
        self.offsets = np.concatenate([[0], np.cumsum(counts)])
        # tf-idf: document frequency per word, image norms of the (burstiness-normalised) tf-idf vectors
        pair, tf = np.unique(words * self.n_images + image_of, return_counts=True)
        pw, pimg = pair // self.n_images, pair % self.n_images
        df = np.bincount(pw, minlength=k)
        self.idf = np.log((self.n_images + 1) / np.maximum(df, 1)).astype(np.float64)  # > 0 even in every image
        tf_eff = np.sqrt(tf) if c.bow_burstiness else tf.astype(np.float64)
        self.db_norm = np.sqrt(np.bincount(pimg, weights=(tf_eff * self.idf[pw]) ** 2, minlength=self.n_images))
        return self

    _STATE = ("centroids", "P", "tau", "inv_image", "inv_sig", "offsets", "idf", "db_norm")

    def save(self, path: str | Path) -> None:
        """The fitted retriever (vocabulary, HE, inverted file) as one .npz, written atomically."""
        if self.centroids is None:
            raise InLocError("BoWRetriever.save called before fit")
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(
                    fh,
                    n_images=self.n_images,
                    config=json.dumps(dataclasses.asdict(self.cfg)),
                    **{k: getattr(self, k) for k in self._STATE},
                )

    @classmethod
    def load(cls, path: str | Path, cfg: Config | BaselineConfig) -> "BoWRetriever":
        """A retriever saved by ``save``; raises if it was fitted with other BoW parameters."""
        path = Path(path)
        if not path.is_file():
            raise InLocError("BoW retriever file not found", path)
        self = cls(cfg)
        try:
            with np.load(path) as z:
                saved = json.loads(str(z["config"]))
                for k in saved:
                    if k.startswith("bow_") and saved[k] != getattr(self.cfg, k):
                        raise InLocError(f"BoW retriever was fitted with {k}={saved[k]}", path)
                for k in self._STATE:
                    setattr(self, k, z[k])
                self.n_images = int(z["n_images"])
        except (OSError, ValueError, KeyError) as e:
            raise InLocError(f"corrupt BoW retriever file ({e})", path) from None
        self.n_words = len(self.centroids)
        self._quantizer = faiss.IndexFlatL2(128)
        self._quantizer.add(np.ascontiguousarray(self.centroids, np.float32))
        return self

    def _assign(self, X: np.ndarray) -> np.ndarray:
        return self._quantizer.search(np.ascontiguousarray(X, np.float32), 1)[1][:, 0].astype(np.int64)

    def _signatures(self, X: np.ndarray, words: np.ndarray) -> np.ndarray:
        bits = (X @ self.P.T) > self.tau[words]
        return np.packbits(bits, axis=1)  # (N, bits/8) uint8

    # ------------------------------------------------------------------------------------ search
    def scores(self, q_desc: np.ndarray) -> np.ndarray:
        """Similarity of the query to every database image (n_images,)."""
        if self.centroids is None:
            raise InLocError("BoWRetriever.search called before fit")
        c = self.cfg
        q = np.asarray(q_desc, np.float32).reshape(-1, 128)
        out = np.zeros(self.n_images)
        if len(q) == 0:
            return out
        qw = self._assign(q)
        qsig = self._signatures(q, qw)
        cnt = self.offsets[qw + 1] - self.offsets[qw]
        # query norm: its own tf-idf vector, same burstiness treatment as the database side
        qtf = np.bincount(qw, minlength=self.n_words)
        qtf_eff = np.sqrt(qtf) if c.bow_burstiness else qtf.astype(np.float64)
        q_norm = np.sqrt(((qtf_eff * self.idf) ** 2).sum())
        # chunks of query descriptors bounded by the number of pairs they expand to
        csum = np.cumsum(cnt)
        cuts = np.searchsorted(csum, np.arange(1, csum[-1] // _PAIR_CHUNK + 1) * _PAIR_CHUNK) + 1
        edges = np.unique(np.clip(np.concatenate([[0], cuts, [len(q)]]), 0, len(q)))
        for a, b in zip(edges[:-1], edges[1:]):
            sl = np.arange(a, b)
            n = cnt[sl]
            if n.sum() == 0:
                continue
            pq = np.repeat(sl, n)
            pdb = np.repeat(self.offsets[qw[sl]], n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
            h = np.bitwise_count(qsig[pq] ^ self.inv_sig[pdb]).sum(axis=1, dtype=np.int64)
            ok = h <= c.bow_he_threshold
            pq, pdb, h = pq[ok], pdb[ok], h[ok]
            w = np.exp(-(h.astype(np.float64) ** 2) / c.bow_he_sigma**2)
            img = self.inv_image[pdb]
            if c.bow_burstiness:  # matches of one query descriptor in one image: S -> sqrt(S)
                key, inv = np.unique(pq * self.n_images + img, return_inverse=True)
                S = np.bincount(inv, weights=w)
                w, pq, img = np.sqrt(S), key // self.n_images, key % self.n_images
            out += np.bincount(img, weights=w * self.idf[qw[pq]] ** 2, minlength=self.n_images)
        return out / np.maximum(self.db_norm * q_norm, 1e-12)

    def search(self, q_desc: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` most similar database images: (indices, scores), best first."""
        s = self.scores(q_desc)
        k = min(int(k), self.n_images)
        idx = np.argsort(-s, kind="stable")[:k]
        return idx, s[idx]
