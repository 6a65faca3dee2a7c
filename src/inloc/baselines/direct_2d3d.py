"""Direct 2D-3D matching baseline (paper sec. 5.2, a variation of Sattler et al.'s active search).

Every database RootSIFT keypoint with a 3D point (XYZ at the keypoint's pixel, nearest; NaN dropped)
becomes one 3D descriptor of a single faiss index. Each query descriptor is matched to its nearest 3D
descriptor (1-NN, no ratio test: the paper found it lowered performance); the ``direct_top_images``
database images receiving most matches are pooled and one P3P-LO-RANSAC runs on all their matches.

Differences to the paper: OpenCV SIFT instead of affine-covariant features (see ``sparse_pe``), exact
faiss search by default (the paper used FLANN; ``direct_index`` takes any faiss index_factory string),
and pooling is restricted to the floor of the best image, since floors have separate coordinate frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import faiss
import numpy as np

from ..config import Config
from ..datasets.model import DatabaseImage
from ..errors import InLocError
from ..geometry import Camera, Pose
from ..pose.pnp import PoseEstimate, estimate_pose_points, lift_points
from .sparse_pe import SparseFeatures


@dataclass
class Direct2D3DResult:
    estimate: PoseEstimate | None  # None if no pose was tried
    images: list[int]  # database indices whose matches were pooled
    match_counts: list[int]  # matches per pooled image
    n_matches: int  # query descriptors matched (before pooling)
    floor: str | None
    reason: str = ""
    time_s: dict[str, float] = field(default_factory=dict)

    @property
    def pose(self) -> Pose | None:
        return None if self.estimate is None else self.estimate.pose


class Direct2D3D:
    """``Direct2D3D(cfg).fit(database, db_feats).localize(query_feats, query_camera)``."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.index: faiss.Index | None = None
        self.X = np.zeros((0, 3), np.float32)
        self.image_of = np.zeros(0, np.int64)
        self.floors: list[str] = []

    def fit(self, database: Sequence[DatabaseImage], db_feats: Mapping[str, SparseFeatures]) -> "Direct2D3D":
        """Lift every database keypoint to 3D and index the descriptors that have a point."""
        descs, Xs, owners = [], [], []
        for i, d in enumerate(database):
            f = db_feats[d.name]
            if len(f) == 0:
                continue
            X = f.X
            if X is None:  # features without cached 3D: read the XYZ image
                X, ok = lift_points(f.xy, d.load_xyz(), self.cfg.pnp.xyz_interpolation)
                X = np.where(ok[:, None], X, np.nan)
            ok = np.isfinite(X).all(axis=1)
            descs.append(f.desc[ok])
            Xs.append(X[ok])
            owners.append(np.full(int(ok.sum()), i))
        if not descs or sum(len(x) for x in Xs) == 0:
            raise InLocError("Direct 2D-3D: no database keypoint has a 3D point")
        D = np.ascontiguousarray(np.concatenate(descs), np.float32)
        self.X = np.concatenate(Xs).astype(np.float32)
        self.image_of = np.concatenate(owners).astype(np.int64)
        self.floors = [d.floor for d in database]
        self.index = faiss.index_factory(D.shape[1], self.cfg.baselines.direct_index, faiss.METRIC_L2)
        if not self.index.is_trained:
            self.index.train(D)
        self.index.add(D)
        return self

    def __len__(self) -> int:
        return len(self.X)

    def localize(self, query: SparseFeatures, query_camera: Camera) -> Direct2D3DResult:
        """1-NN of every query descriptor, pool the top images' matches, one P3P-LO-RANSAC."""
        if self.index is None:
            raise InLocError("Direct2D3D.localize called before fit")
        t0 = time.perf_counter()
        if len(query) == 0:
            return Direct2D3DResult(None, [], [], 0, None, "no query features")
        _, nn = self.index.search(np.ascontiguousarray(query.desc, np.float32), 1)
        nn = nn[:, 0]
        qi = np.flatnonzero(nn >= 0)
        owner = self.image_of[nn[qi]]
        counts = np.bincount(owner, minlength=len(self.floors))
        best_floor = self.floors[int(np.argmax(counts))]
        same = np.array([f == best_floor for f in self.floors])
        ranked = np.argsort(-np.where(same, counts, -1), kind="stable")
        top = [int(i) for i in ranked[: self.cfg.baselines.direct_top_images] if counts[i] > 0 and same[i]]
        sel = np.isin(owner, top)
        q_xy, X = query.xy[qi[sel]], self.X[nn[qi[sel]]]
        t1 = time.perf_counter()
        est = estimate_pose_points(q_xy, X, query_camera, self.cfg.pnp)
        t2 = time.perf_counter()
        return Direct2D3DResult(
            est,
            top,
            [int(counts[i]) for i in top],
            len(qi),
            best_floor,
            est.reason if est.pose is None else "",
            {"match": t1 - t0, "pose": t2 - t1},
        )
