"""SparsePE: sparse RootSIFT matching, spatial verification, re-ranking and P3P-LO-RANSAC (paper sec. 5.2).

The paper's baseline (after Philbin et al. 2007) uses affine-covariant Hessian-affine features described
by RootSIFT. No maintained Python package offers that detector, so we use OpenCV's SIFT (DoG, similarity
covariant only) as RootSIFT: expect somewhat fewer repeatable matches under strong viewpoint change than
the paper's features. As in the paper no ratio test is applied by default (``match_ratio = None``);
tentatives are mutual nearest neighbours. Spatial verification fits a fundamental matrix (or a homography)
with OpenCV's USAC (LO-RANSAC) to every shortlisted image, the shortlist is re-ranked by the number of
verified matches, and the same ``inloc.pose.pnp.estimate_pose`` as DensePE runs on the top ``pose_top``
candidates; the answer (without DensePV) is the pose with most P3P inliers.

Database features (keypoints, RootSIFT and the world point under each keypoint) are computed once
(``extract_database_features``) and cached in one HDF5 file, so neither SparsePE nor Direct 2D-3D reads
a database XYZ image at query time.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import h5py
import numpy as np

from ..config import BaselineConfig, Config
from ..datasets.imageio import atomic_path
from ..datasets.model import DatabaseImage
from ..errors import InLocError
from ..geometry import Camera, Pose
from ..pose.pnp import PoseEstimate, estimate_pose, estimate_pose_points, lift_points

CACHE_VERSION = 1


# ------------------------------------------------------------------------------------ features
@dataclass(frozen=True)
class SparseFeatures:
    """Keypoints of one image (pixel coordinates of the ORIGINAL image), their RootSIFT and, for database
    images, the world point at each keypoint (NaN where the image has no 3D there)."""

    xy: np.ndarray  # (N, 2) float32 (u, v), pixel-centre convention of inloc.geometry
    desc: np.ndarray  # (N, 128) float32 RootSIFT (unit L2 norm)
    size: tuple[int, int]  # (width, height) of the original image
    X: np.ndarray | None = None  # (N, 3) float32 world points (database images), NaN = none

    def __len__(self) -> int:
        return len(self.xy)


def rootsift(desc: np.ndarray) -> np.ndarray:
    """SIFT -> RootSIFT (Arandjelovic & Zisserman 2012): sqrt of the L1-normalised descriptor."""
    d = np.asarray(desc, np.float32).reshape(-1, 128)
    return np.sqrt(d / (np.abs(d).sum(axis=1, keepdims=True) + 1e-12))


def extract_sparse(img: np.ndarray, cfg: BaselineConfig) -> SparseFeatures:
    """OpenCV SIFT keypoints + RootSIFT of an RGB (or gray) uint8 image."""
    a = np.asarray(img)
    if a.ndim not in (2, 3) or a.size == 0:
        raise InLocError(f"extract_sparse: expected an HxW(x3) image, got shape {a.shape}")
    gray = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) if a.ndim == 3 else a
    gray = np.ascontiguousarray(gray.astype(np.uint8) if gray.dtype != np.uint8 else gray)
    h, w = gray.shape
    s = min(1.0, cfg.sift_max_side / max(h, w))
    if s < 1.0:  # antialiased downsampling, as for every other feature of the pipeline
        gray = cv2.resize(gray, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(
        nfeatures=int(cfg.sift_max_features), contrastThreshold=cfg.sift_contrast, edgeThreshold=cfg.sift_edge
    )
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or not kps:
        return SparseFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), (w, h))
    pts = np.array([k.pt for k in kps], np.float32)
    sx, sy = gray.shape[1] / w, gray.shape[0] / h
    xy = np.stack([(pts[:, 0] + 0.5) / sx - 0.5, (pts[:, 1] + 0.5) / sy - 0.5], axis=1).astype(np.float32)
    return SparseFeatures(xy, rootsift(desc), (w, h))


def features_signature(cfg: Config) -> str:
    """Hash of the parameters that change the cached features (SIFT, 3D lookup): a cache made with
    others is recomputed."""
    keys = ("sift_max_side", "sift_max_features", "sift_contrast", "sift_edge")
    d = {k: getattr(cfg.baselines, k) for k in keys} | {"xyz": cfg.pnp.xyz_interpolation, "v": CACHE_VERSION}
    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def _key(name: str) -> str:
    return name.replace("/", "|")  # HDF5 '/' would nest groups


def save_features(path: str | Path, feats: Mapping[str, SparseFeatures], signature: str = "") -> None:
    """Write features of many images to one HDF5 file (atomically: a crash leaves the old file)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["signature"] = signature
            for name, ft in feats.items():
                g = f.create_group(_key(name))
                g.attrs["name"] = name
                g.attrs["size"] = np.asarray(ft.size, np.int64)
                g.create_dataset("xy", data=ft.xy.astype(np.float32))
                g.create_dataset("desc", data=ft.desc.astype(np.float16))  # RootSIFT in [0, 1]: fp16 is enough
                if ft.X is not None:
                    g.create_dataset("X", data=ft.X.astype(np.float32))


def load_features(path: str | Path, signature: str | None = None) -> dict[str, SparseFeatures]:
    """Read a features file; with ``signature``, raise if it was computed with other parameters."""
    path = Path(path)
    if not path.is_file():
        raise InLocError("sparse features file not found", path)
    try:
        with h5py.File(path, "r") as f:
            sig = f.attrs.get("signature")
            if signature is not None and sig != signature:
                raise InLocError(f"features were computed with other parameters ({sig} != {signature})", path)
            out = {}
            for g in f.values():
                out[str(g.attrs["name"])] = SparseFeatures(
                    g["xy"][()].astype(np.float32),
                    g["desc"][()].astype(np.float32),
                    tuple(int(v) for v in g.attrs["size"]),
                    g["X"][()] if "X" in g else None,
                )
            return out
    except (OSError, KeyError) as e:
        raise InLocError(f"corrupt sparse features file ({e})", path) from None


def database_features(d: DatabaseImage, cfg: Config) -> SparseFeatures:
    """SparseFeatures of one database image with the world point of every keypoint."""
    f = extract_sparse(d.load_image(), cfg.baselines)
    X, ok = lift_points(f.xy, d.load_xyz(), cfg.pnp.xyz_interpolation)
    X = X.astype(np.float32)
    X[~ok] = np.nan
    return SparseFeatures(f.xy, f.desc, f.size, X)


def extract_database_features(
    database: Sequence[DatabaseImage], cfg: Config, cache: str | Path | None = None, progress: bool = False
) -> dict[str, SparseFeatures]:
    """SparseFeatures (with 3D) of every database image, computed once: images already in ``cache`` are
    read back, missing ones extracted and the cache rewritten. A cache made with other parameters or
    unreadable is recomputed."""
    sig = features_signature(cfg)
    have: dict[str, SparseFeatures] = {}
    if cache is not None and Path(cache).is_file():
        try:
            have = load_features(cache, sig)
        except InLocError:
            have = {}  # stale parameters or corrupt: recompute everything
    todo = [d for d in database if d.name not in have]
    if todo:
        it = todo
        if progress:
            from tqdm import tqdm

            it = tqdm(todo, desc="sparse SIFT (database)")
        for d in it:
            have[d.name] = database_features(d, cfg)
        if cache is not None:
            save_features(cache, have, sig)
    return {d.name: have[d.name] for d in database}


# ------------------------------------------------------------------------------------ matching
_ROW_CHUNK = 2048  # query rows per similarity block: bounds memory to 2048 x N floats


def match_descriptors(q_desc: np.ndarray, db_desc: np.ndarray, cfg: BaselineConfig) -> np.ndarray:
    """Tentative matches (M, 2) = (query index, database index): nearest neighbours by inner product of
    the unit RootSIFT vectors (= L2), optionally mutual and/or with Lowe's ratio test on L2 distances."""
    q = np.ascontiguousarray(q_desc, np.float32)
    d = np.ascontiguousarray(db_desc, np.float32)
    if len(q) == 0 or len(d) == 0:
        return np.zeros((0, 2), np.int64)
    nn = np.empty(len(q), np.int64)
    s1 = np.empty(len(q), np.float32)
    s2 = np.full(len(q), -np.inf, np.float32)
    col_best = np.full(len(d), -np.inf, np.float32)
    col_arg = np.zeros(len(d), np.int64)
    for a in range(0, len(q), _ROW_CHUNK):  # blocks of rows, each one BLAS product
        S = q[a : a + _ROW_CHUNK] @ d.T
        r = np.arange(len(S))
        nn[a : a + len(S)] = S.argmax(axis=1)
        s1[a : a + len(S)] = S[r, nn[a : a + len(S)]]
        if cfg.match_ratio is not None and len(d) >= 2:
            s2[a : a + len(S)] = np.partition(S, len(d) - 2, axis=1)[:, len(d) - 2]
        cb = S.argmax(axis=0)
        better = S[cb, np.arange(len(d))] > col_best
        col_best[better] = S[cb, np.arange(len(d))][better]
        col_arg[better] = cb[better] + a
    keep = np.ones(len(q), bool)
    if cfg.match_ratio is not None:  # squared L2 of unit vectors = 2 - 2 sim
        d1, d2 = np.sqrt(np.maximum(0, 2 - 2 * s1)), np.sqrt(np.maximum(0, 2 - 2 * s2))
        keep &= d1 < cfg.match_ratio * d2
    if cfg.match_mutual:
        keep &= col_arg[nn] == np.arange(len(q))
    qi = np.flatnonzero(keep)
    return np.stack([qi, nn[qi]], axis=1).astype(np.int64)


@dataclass
class VerifyResult:
    n_inliers: int
    inlier_mask: np.ndarray  # (M,) bool over the tentatives
    model: np.ndarray | None  # 3x3 F or H (query -> database, in the coordinates used), None if failed


def spatial_verify(
    q_xy: np.ndarray, db_xy: np.ndarray, q_size: tuple[int, int], db_size: tuple[int, int], cfg: BaselineConfig
) -> VerifyResult:
    """Fundamental matrix or homography by OpenCV USAC (LO-RANSAC with SPRT; plain RANSAC was 10x slower
    on unrelated pairs) on tentatives; fewer than ``verify_min_inliers`` verified -> 0.

    The query points are scaled to the database image's width so one relative threshold serves both.
    """
    M = len(q_xy)
    none = VerifyResult(0, np.zeros(M, bool), None)
    min_pts = 8 if cfg.verify_model == "fundamental" else 4
    if M < max(min_pts, cfg.verify_min_inliers):
        return none
    s = db_size[0] / q_size[0]
    src = np.ascontiguousarray(np.asarray(q_xy, np.float64) * s)
    dst = np.ascontiguousarray(np.asarray(db_xy, np.float64))
    thr = cfg.verify_threshold_rel * db_size[0]
    cv2.setRNGSeed(cfg.seed)
    if cfg.verify_model == "fundamental":
        model, mask = cv2.findFundamentalMat(src, dst, cv2.USAC_DEFAULT, thr, cfg.verify_confidence, cfg.verify_iters)
        if model is not None and model.shape != (3, 3):  # several solutions stacked: keep the first
            model = model[:3]
    elif cfg.verify_model == "homography":
        model, mask = cv2.findHomography(
            src, dst, cv2.USAC_DEFAULT, thr, maxIters=cfg.verify_iters, confidence=cfg.verify_confidence
        )
    else:
        raise InLocError(f"unknown baselines.verify_model {cfg.verify_model!r} (fundamental | homography)")
    if model is None or mask is None:
        return none
    inl = mask.ravel().astype(bool)
    if inl.sum() < cfg.verify_min_inliers:
        return none
    return VerifyResult(int(inl.sum()), inl, model)


# ------------------------------------------------------------------------------------ SparsePE
@dataclass
class SparseCandidate:
    """Evidence for one shortlisted database image."""

    db_index: int  # index into the database list
    name: str
    retrieval_rank: int
    retrieval_score: float
    n_tentatives: int
    n_verified: int
    q_xy: np.ndarray  # verified matches (query pixels)
    db_xy: np.ndarray  # ... and database pixels
    X: np.ndarray | None  # ... and their cached world points (None: read the XYZ image)
    estimate: PoseEstimate | None = None  # once a pose was tried


@dataclass
class SparsePEResult:
    candidates: list[SparseCandidate]  # re-ranked: most verified matches first
    best: int | None  # index into candidates of the answer, None if no pose
    reason: str = ""  # why no pose, if best is None
    time_s: dict[str, float] = field(default_factory=dict)

    @property
    def pose(self) -> Pose | None:
        return None if self.best is None else self.candidates[self.best].estimate.pose

    @property
    def posed(self) -> list[SparseCandidate]:
        """Candidates with an estimated pose (what DensePV would verify)."""
        return [c for c in self.candidates if c.estimate is not None and c.estimate.pose is not None]


def verify_shortlist(
    query: SparseFeatures,
    shortlist: Sequence[int],
    database: Sequence[DatabaseImage],
    db_feats: Mapping[str, SparseFeatures],
    cfg: BaselineConfig,
    scores: Sequence[float] | None = None,
) -> list[SparseCandidate]:
    """Match + spatially verify every shortlisted image; return them re-ranked by verified matches
    (ties keep the retrieval order)."""
    out = []
    for rank, i in enumerate(shortlist):
        d = database[int(i)]
        f = db_feats[d.name]
        m = match_descriptors(query.desc, f.desc, cfg)
        v = spatial_verify(query.xy[m[:, 0]], f.xy[m[:, 1]], query.size, f.size, cfg)
        mm = m[v.inlier_mask]
        out.append(
            SparseCandidate(
                int(i),
                d.name,
                rank,
                float(scores[rank]) if scores is not None else 0.0,
                len(m),
                v.n_inliers,
                query.xy[mm[:, 0]],
                f.xy[mm[:, 1]],
                None if f.X is None else f.X[mm[:, 1]],
            )
        )
    order = sorted(range(len(out)), key=lambda j: (-out[j].n_verified, out[j].retrieval_rank))
    return [out[j] for j in order]


def sparse_pe(
    query: SparseFeatures,
    query_camera: Camera,
    shortlist: Sequence[int],
    database: Sequence[DatabaseImage],
    db_feats: Mapping[str, SparseFeatures],
    cfg: Config,
    scores: Sequence[float] | None = None,
) -> SparsePEResult:
    """SparsePE for one query: verify + re-rank ``shortlist`` (database indices, retrieval order), then
    P3P-LO-RANSAC on the verified matches of the top ``cfg.baselines.pose_top`` candidates."""
    b = cfg.baselines
    t0 = time.perf_counter()
    cands = verify_shortlist(query, shortlist, database, db_feats, b, scores)
    t1 = time.perf_counter()
    for c in cands[: b.pose_top]:
        if c.n_verified == 0:
            continue  # not verified: no 2D-3D evidence worth a RANSAC
        c.estimate = (
            estimate_pose_points(c.q_xy, c.X, query_camera, cfg.pnp)
            if c.X is not None
            else estimate_pose(c.q_xy, c.db_xy, database[c.db_index].load_xyz(), query_camera, cfg.pnp)
        )
    t2 = time.perf_counter()
    posed = [j for j, c in enumerate(cands) if c.estimate is not None and c.estimate.pose is not None]
    timing = {"verify": t1 - t0, "pose": t2 - t1}
    if not posed:
        reason = (
            "no shortlisted image passed spatial verification"
            if not any(c.n_verified for c in cands)
            else "P3P-LO-RANSAC failed on every verified candidate"
        )
        return SparsePEResult(cands, None, reason if cands else "empty shortlist", timing)
    best = max(posed, key=lambda j: (cands[j].estimate.n_inliers, -j))
    return SparsePEResult(cands, best, "", timing)


__all__ = [
    "SparseFeatures",
    "rootsift",
    "extract_sparse",
    "features_signature",
    "save_features",
    "load_features",
    "database_features",
    "extract_database_features",
    "estimate_pose_points",
    "match_descriptors",
    "VerifyResult",
    "spatial_verify",
    "SparseCandidate",
    "SparsePEResult",
    "verify_shortlist",
    "sparse_pe",
]
