"""One query's intermediate results (``QueryState``) and its per-stage wall times (``StageTimer``): what the
``Localizer``'s stage methods read and fill in, in order."""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np

from .config import Config
from .datasets.model import DatabaseImage
from .features.grids import DenseGrids
from .geometry import Camera
from .matching.coarse_to_fine import CoarseCells, Matches
from .pose.pnp import PoseEstimate
from .results import CandidateResult
from .verify.acceptance import inlier_spread
from .verify.pv import PVResult


class StageTimer:
    """Wall seconds per pipeline stage: ``with timer("pnp"): ...`` (a stage may be entered repeatedly)."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - t


@dataclass
class QueryState:
    """One query's intermediate results, stage by stage; ``k`` (shortlist position) keys every stage."""

    rgb: np.ndarray
    camera: Camera
    grids: DenseGrids  # the query's dense grids
    idx: np.ndarray  # shortlist: database indices in retrieval order
    scores: np.ndarray  # ... and their retrieval scores
    n_h: np.ndarray = None  # homography inliers per shortlisted image, -1 = not verified
    cells: CoarseCells | None = None  # the query's coarse cells (coarse re-ranking)
    coarse: dict[int, np.ndarray] = field(default_factory=dict)  # coarse mutual-NN pairs found re-ranking
    fine: dict[int, Matches] = field(default_factory=dict)  # fine matches of candidates
    pnp_in: dict[int, Matches] = field(default_factory=dict)  # the matches each P3P got (pnp.input)
    poses: dict[int, PoseEstimate] = field(default_factory=dict)  # P3P-LO-RANSAC per candidate
    pv: dict[int, PVResult] = field(default_factory=dict)  # DensePV per candidate

    def __post_init__(self) -> None:
        if self.n_h is None:
            self.n_h = np.full(len(self.idx), -1, np.int64)

    def candidates(self, order: np.ndarray, db: Sequence[DatabaseImage], cfg: Config) -> list[CandidateResult]:
        """The ranked candidates with every stage's evidence (what the log keeps and ``decide`` sees)."""
        out = []
        for k in (int(k) for k in order):
            est, d = self.poses[k], db[int(self.idx[k])]
            cov, hull = inlier_spread(
                est.q_xy[est.inlier_mask] if est.ok else np.zeros((0, 2)),
                self.camera.width,
                self.camera.height,
                cfg.acceptance.coverage_grid,
            )
            pv = self.pv.get(k)
            out.append(
                CandidateResult(
                    db_name=d.name,
                    retrieval_rank=k,
                    retrieval_score=float(self.scores[k]),
                    n_tentatives=int(len(self.fine[k].q_xy)),
                    n_homography_inliers=int(self.n_h[k]),
                    rerank_score=float(cfg.homography.retrieval_weight * self.scores[k] + self.n_h[k]),
                    pose=est.pose,
                    n_inliers=int(est.n_inliers),
                    inlier_ratio=float(est.inlier_ratio),
                    pnp_reason=est.reason,
                    pv_score=float(pv.score) if pv is not None else 0.0,
                    db_pose=d.pose,
                    db_floor=d.floor,
                    db_scan=d.scan,
                    inlier_coverage=cov,
                    inlier_hull=hull,
                    pv_mask_fraction=float(pv.mask_fraction) if pv is not None else 0.0,
                )
            )
        return out
