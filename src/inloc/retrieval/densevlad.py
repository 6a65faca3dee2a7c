"""DenseVLAD (Torii et al., "24/7 place recognition by view synthesis", CVPR 2015): training-free retrieval.

describe_raw: image -> long side ``max_side`` -> gray -> dense RootSIFT at several bin sizes (one grid step)
-> low-contrast descriptors dropped -> hard assignment to a k-means vocabulary (faiss) -> VLAD (sum of
residuals per word) -> intra-normalisation -> signed power normalisation -> L2.
describe: raw -> PCA-whitening learned on the database VLADs -> L2.

Whitening keeps at most ``n_database - 1`` dimensions: the centred database VLADs span no more, and the
remaining directions would be divided by ~zero eigenvalues (pure noise).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import cv2
import faiss
import h5py
import numpy as np
import scipy.sparse

from ..config import DenseVLADConfig
from ..datasets.imageio import atomic_path
from ..errors import InLocError
from ..features.dense_sift import SiftMemo, SiftRequest, to_gray
from ..threads import thread_map

FORMAT = "inloc.densevlad/1"


def resize_max_side(img: np.ndarray, max_side: int) -> np.ndarray:
    """Antialiased downscale so that the long side is <= ``max_side`` (never upscales)."""
    h, w = img.shape[:2]
    s = max_side / max(h, w)
    if s >= 1:
        return img
    return cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


ROW = np.dtype("V512")  # one 128-float descriptor as one item: numpy copies kept items ~2x faster than rows


def l2_rows(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


class DenseVLAD:
    """Training-free global descriptor; ``fit`` learns the vocabulary and whitening on database images."""

    def __init__(self, cfg: DenseVLADConfig | None = None) -> None:
        self.cfg = cfg or DenseVLADConfig()
        self.centers: np.ndarray | None = None  # (K, 128) float32
        self.pca_mean: np.ndarray | None = None  # (K*128,)
        self.pca_proj: np.ndarray | None = None  # (K*128, d): eigenvectors / sqrt(eigenvalues)
        self._index: faiss.IndexFlatL2 | None = None

    # ------------------------------------------------------------------ local features
    def sift_requests(self, rgb: np.ndarray) -> list[SiftRequest]:
        """The dense SIFT computations of :meth:`local_descriptors` (for ``SiftMemo.prefetch``)."""
        a = np.asarray(rgb)
        if a.ndim not in (2, 3) or min(a.shape[:2]) < 8:
            raise InLocError(f"DenseVLAD expects an HxW(x3) image, got shape {a.shape}")
        gray = to_gray(resize_max_side(a, self.cfg.max_side))
        return [(gray, b, self.cfg.step, b * self.cfg.smooth_ratio) for b in self.cfg.bin_sizes]

    def local_descriptors(self, rgb: np.ndarray, memo: SiftMemo | None = None, threads: int = 1) -> np.ndarray:
        """(N, 128) float32 dense RootSIFT of all scales, low-contrast cells removed (``memo``: shared with
        the dense grids of the same image; ``threads``: the scales' dense SIFT not in ``memo`` and their
        copies on that many threads, the same array)."""
        memo = memo or SiftMemo()
        reqs = self.sift_requests(rgb)
        memo.prefetch(reqs, threads)
        scales = [memo.rootsift(*req) for req in reqs]
        keeps = [d.norm.ravel() >= self.cfg.contrast_threshold for d in scales]
        counts = [int(k.sum()) for k in keeps]
        out = np.empty((sum(counts), 128), np.float32)
        rows = out.view(ROW)[:, 0]
        ends = np.cumsum(counts)

        def copy(s: int) -> None:  # each scale's kept rows into its own slice: no concatenation copy
            items = np.ascontiguousarray(scales[s].desc, np.float32).reshape(-1, 128).view(ROW)[:, 0]
            np.compress(keeps[s], items, out=rows[ends[s] - counts[s] : ends[s]])

        thread_map(copy, list(range(len(scales))), threads)  # (the first touch of ``out``'s pages too)
        return out

    # ------------------------------------------------------------------ VLAD
    @property
    def fitted(self) -> bool:
        return self.centers is not None

    @property
    def raw_dim(self) -> int:
        return self.cfg.vocab_size * 128

    @property
    def dim(self) -> int:
        if self.pca_proj is not None:
            return int(self.pca_proj.shape[1])
        return self.raw_dim

    def _require_fitted(self) -> None:
        if not self.fitted:
            raise InLocError("DenseVLAD has no vocabulary: call fit(database images) or load(path) first")

    def _words(self) -> faiss.IndexFlatL2:
        if self._index is None:
            self._index = faiss.IndexFlatL2(128)
            self._index.add(np.ascontiguousarray(self.centers, np.float32))
        return self._index

    def vlad(self, desc: np.ndarray, threads: int = 1) -> np.ndarray:
        """(N, 128) local descriptors -> (K*128,) intra-, power- and L2-normalised VLAD (``threads``: the word
        assignment split into row blocks, the same words)."""
        self._require_fitted()
        K = len(self.centers)
        v = np.zeros((K, 128), np.float32)
        if len(desc):
            desc, words = np.ascontiguousarray(desc, np.float32), self._words()
            # row blocks cut at multiples of faiss' own query block (its BLAS products are then the same)
            bs = faiss.cvar.distance_compute_blas_query_bs
            per = -(-len(desc) // (bs * max(1, threads))) * bs
            a = np.concatenate(
                thread_map(
                    lambda s: words.search(desc[s : s + per], 1)[1][:, 0], list(range(0, len(desc), per)), threads
                )
            )
            onehot = scipy.sparse.csr_matrix((np.ones(len(a), np.float32), (a, np.arange(len(a)))), shape=(K, len(a)))
            counts = np.bincount(a, minlength=K).astype(np.float32)
            v = np.asarray(onehot @ desc, np.float32) - counts[:, None] * self.centers  # residual sums
        v = l2_rows(v)  # intra-normalisation
        v = np.sign(v) * np.abs(v) ** self.cfg.power_norm  # signed power normalisation
        v = v.ravel()
        return (v / max(float(np.linalg.norm(v)), 1e-12)).astype(np.float32)

    def describe_raw(self, rgb: np.ndarray, memo: SiftMemo | None = None, threads: int = 1) -> np.ndarray:
        """(K*128,) unit-norm VLAD before PCA-whitening."""
        return self.vlad(self.local_descriptors(rgb, memo, threads), threads)

    def whiten(self, raw: np.ndarray) -> np.ndarray:
        """Raw VLAD(s) (D,) or (N, D) -> whitened, L2-normalised (identity when whitening is off)."""
        raw = np.asarray(raw, np.float32)
        if self.pca_proj is None:
            return l2_rows(raw).astype(np.float32)
        return l2_rows((raw - self.pca_mean) @ self.pca_proj).astype(np.float32)

    def describe(self, rgb: np.ndarray, memo: SiftMemo | None = None, threads: int = 1) -> np.ndarray:
        """(D,) float32 unit-norm global descriptor."""
        return self.whiten(self.describe_raw(rgb, memo, threads))

    # ------------------------------------------------------------------ learning
    def fit(self, images: Iterable[np.ndarray]) -> "DenseVLAD":
        """Learn the vocabulary (faiss k-means on sampled descriptors) and the PCA-whitening.

        ``images`` is iterated twice when it is re-iterable (a list, or a lazy sequence that loads on
        access); a one-shot iterator is first materialised as reduced gray images.
        """
        images = self._reiterable(images)
        count = self._fit_vocabulary(images)
        if self.cfg.whiten:
            chosen = self._whiten_choice(count)
            self.fit_whitening(np.stack([self.describe_raw(im) for im, c in zip(images, chosen) if c]))
        return self

    def fit_describe(self, images: Iterable[np.ndarray]) -> np.ndarray:
        """``fit`` and return the (N, D) database descriptors, computing each raw VLAD once."""
        images = self._reiterable(images)
        count = self._fit_vocabulary(images)
        raws = np.stack([self.describe_raw(im) for im in images])
        if self.cfg.whiten:
            self.fit_whitening(raws[self._whiten_choice(count)])
        return self.whiten(raws)

    # ---------------------------------------------------- the build's steps (``GlobalDescriber``)
    @property
    def learn_images(self) -> int:
        """Database images (evenly spread) the vocabulary is learned on (``vocab_images``)."""
        return int(self.cfg.vocab_images)

    def learn(self, images: Sequence[np.ndarray]) -> None:
        """Learn the vocabulary (whitening is learned later, from the stored raw VLADs)."""
        self._fit_vocabulary(images)

    def learn_whitening(self, raws: np.ndarray) -> bool:
        """PCA-whitening from the (N, D) raw database VLADs (a seeded sample of ``whiten_train`` of them);
        False (nothing learned) when whitening is off."""
        if not self.cfg.whiten:
            return False
        self.fit_whitening(raws[self._whiten_choice(len(raws))])
        return True

    def _reiterable(self, images: Iterable[np.ndarray]) -> Iterable[np.ndarray]:
        if isinstance(images, Iterator):
            return [to_gray(resize_max_side(np.asarray(im), self.cfg.max_side)) for im in images]
        return images

    def _whiten_choice(self, count: int) -> np.ndarray:
        chosen = np.ones(count, bool)
        if count > self.cfg.whiten_train:
            chosen[:] = False
            rng = np.random.default_rng(self.cfg.seed + 1)
            chosen[rng.choice(count, self.cfg.whiten_train, replace=False)] = True
        return chosen

    def _fit_vocabulary(self, images: Iterable[np.ndarray]) -> int:
        n = len(images) if hasattr(images, "__len__") else None
        per_image = max(1, -(-self.cfg.train_descriptors // n)) if n else 2000
        rng = np.random.default_rng(self.cfg.seed)
        sample, count = [], 0
        for im in images:
            d = self.local_descriptors(im)
            count += 1
            if len(d) > per_image:
                d = d[rng.choice(len(d), per_image, replace=False)]
            sample.append(d)
        if count == 0:
            raise InLocError("DenseVLAD.fit: no database images")
        X = np.concatenate(sample)
        if len(X) > self.cfg.train_descriptors:
            X = X[rng.choice(len(X), self.cfg.train_descriptors, replace=False)]
        if len(X) < self.cfg.vocab_size:
            raise InLocError(f"DenseVLAD.fit: {len(X)} descriptors cannot train {self.cfg.vocab_size} words")
        km = faiss.Kmeans(
            128,
            self.cfg.vocab_size,
            niter=self.cfg.kmeans_iters,
            seed=self.cfg.seed,
            max_points_per_centroid=max(256, len(X) // self.cfg.vocab_size + 1),
        )
        km.train(np.ascontiguousarray(X, np.float32))
        self.centers = km.centroids.astype(np.float32)
        self._index = None
        self.pca_mean = self.pca_proj = None
        return count

    def fit_whitening(self, raws: np.ndarray) -> "DenseVLAD":
        """PCA-whitening from (N, D) raw database VLADs; keeps min(pca_dim, N - 1, rank) dimensions."""
        raws = np.asarray(raws, np.float64)
        n = len(raws)
        if n < 2:
            raise InLocError("DenseVLAD whitening needs at least 2 database images")
        mean = raws.mean(0)
        Xc = raws - mean
        if n <= Xc.shape[1]:  # Gram trick: eigen-decompose N x N, not D x D
            evals, U = np.linalg.eigh(Xc @ Xc.T)
            order = np.argsort(evals)[::-1]
            evals, U = evals[order], U[:, order]
            keep = evals > evals[0] * 1e-9
            evals, U = evals[keep], U[:, keep]
            V = Xc.T @ U / np.sqrt(evals)  # unit eigenvectors of Xc^T Xc
        else:
            evals, V = np.linalg.eigh(Xc.T @ Xc)
            order = np.argsort(evals)[::-1]
            evals, V = evals[order], V[:, order]
        d = int(min(self.cfg.pca_dim, n - 1, int((evals > evals[0] * 1e-9).sum())))
        lam = evals[:d] / (n - 1)
        lam = np.maximum(lam, self.cfg.whiten_reg * lam[0])
        self.pca_mean = mean.astype(np.float32)
        self.pca_proj = (V[:, :d] / np.sqrt(lam)).astype(np.float32)
        return self

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        self._require_fitted()
        with atomic_path(path) as tmp:
            with h5py.File(tmp, "w") as f:
                f.attrs["format"] = FORMAT
                f.attrs["config"] = json.dumps(dataclasses.asdict(self.cfg))
                f.create_dataset("centers", data=self.centers)
                if self.pca_proj is not None:
                    f.create_dataset("pca_mean", data=self.pca_mean)
                    f.create_dataset("pca_proj", data=self.pca_proj)

    @classmethod
    def load(cls, path: str | Path) -> "DenseVLAD":
        """A fitted DenseVLAD (config, vocabulary, whitening) from ``save``'s file."""
        p = Path(path)
        if not p.is_file():
            raise InLocError("DenseVLAD file not found", p)
        try:
            with h5py.File(p, "r") as f:
                if f.attrs.get("format") != FORMAT:
                    raise InLocError(f"not a DenseVLAD file (format {f.attrs.get('format')!r})", p)
                d = json.loads(f.attrs["config"])
                cfg = DenseVLADConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
                obj = cls(cfg)
                obj.centers = f["centers"][()]
                if "pca_proj" in f:
                    obj.pca_mean, obj.pca_proj = f["pca_mean"][()], f["pca_proj"][()]
        except (OSError, KeyError, TypeError) as e:
            raise InLocError(f"cannot read DenseVLAD file ({e})", p) from None
        if obj.centers.shape != (cfg.vocab_size, 128):
            raise InLocError(f"vocabulary has shape {obj.centers.shape}, config says {cfg.vocab_size}x128", p)
        return obj
