"""Verification of tentative matches by up to two RANSAC homographies, and shortlist re-ranking.

Paper rule (authors' code, expressed relative to image size, see ``HomographyConfig``): fit a homography
(query -> database) with RANSAC; inlier if the transfer error in the database image is below
``threshold_rel * database width``; accept it only with more than ``min_inliers_rel * fine_cells``
inliers, else the pair scores 0; remove its inliers and fit a second one under the same rule. Fewer than
``min_tentatives`` matches: no homography. The pair's score is the number of accepted inliers; the
shortlist is re-ranked by ``retrieval_weight * retrieval score + inliers``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..config import HomographyConfig
from ..errors import InLocError
from .coarse_to_fine import Matches

_METHODS = {"ransac": cv2.RANSAC, "usac": cv2.USAC_DEFAULT, "magsac": cv2.USAC_MAGSAC}


@dataclass
class HomographyResult:
    n_inliers: int  # inliers of the accepted homographies (0 if the first fails)
    inlier_mask: np.ndarray  # (M,) bool, union of the accepted homographies' inliers
    homographies: list[np.ndarray] = field(default_factory=list)  # accepted 3x3, query -> database
    raw_inliers: list[int] = field(default_factory=list)  # inliers of each fit, before the rule
    reason: str | None = None  # why nothing was accepted, if so


def _fit(src: np.ndarray, dst: np.ndarray, thr: float, cfg: HomographyConfig):
    try:
        H, mask = cv2.findHomography(
            src.astype(np.float64),
            dst.astype(np.float64),
            _METHODS[cfg.method],
            thr,
            maxIters=int(cfg.ransac_iters),
            confidence=float(cfg.confidence),
        )
    except cv2.error:
        return None, None
    if H is None or mask is None or not np.all(np.isfinite(H)):
        return None, None
    return H, mask.ravel().astype(bool)


def _fit_capped(src: np.ndarray, dst: np.ndarray, thr: float, cfg: HomographyConfig):
    """``_fit`` on at most ``cfg.max_tentatives`` of the matches (evenly spread over their order, which is
    the query grid's: the subset covers the image as the whole set does), with the inliers of the found
    homography counted over all of them (transfer error <= thr, as OpenCV's RANSAC tests)."""
    if cfg.max_tentatives <= 0 or len(src) <= cfg.max_tentatives:
        return _fit(src, dst, thr, cfg)
    sub = np.linspace(0, len(src) - 1, cfg.max_tentatives).round().astype(np.int64)
    H, _ = _fit(src[sub], dst[sub], thr, cfg)
    if H is None:
        return None, None
    p = np.c_[src, np.ones(len(src))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(p[:, :2] / p[:, 2:] - dst, axis=1)
    return H, np.isfinite(err) & (err <= thr)


def verify(
    matches: Matches, q_size: tuple[int, int], db_size: tuple[int, int], fine_cells: int, cfg: HomographyConfig
) -> HomographyResult:
    """Homography verification of ``matches`` (sizes are (w, h); ``fine_cells`` sets the accept count)."""
    M = len(matches)
    res = HomographyResult(0, np.zeros(M, bool))
    if not cfg.enabled:
        res.reason = "disabled"
        return res
    thr = cfg.threshold_rel * float(db_size[0])
    min_inl = cfg.min_inliers_rel * float(fine_cells)
    remaining = np.arange(M)
    for k in range(cfg.max_homographies):
        if len(remaining) < max(4, cfg.min_tentatives):
            res.reason = res.reason or "too few tentative matches"
            break
        H, mask = _fit_capped(
            matches.q_xy[remaining].astype(np.float64), matches.db_xy[remaining].astype(np.float64), thr, cfg
        )
        if H is None:
            res.reason = res.reason or "ransac failed"
            break
        n = int(mask.sum())
        res.raw_inliers.append(n)
        if n <= min_inl:
            res.reason = res.reason or f"homography {k + 1} has {n} <= {min_inl:.0f} inliers"
            break
        res.homographies.append(H)
        res.inlier_mask[remaining[mask]] = True
        remaining = remaining[~mask]
    res.n_inliers = int(res.inlier_mask.sum())
    if res.homographies:
        res.reason = None
    return res


def inlier_matches(
    matches: Matches, q_size: tuple[int, int], db_size: tuple[int, int], fine_cells: int, cfg: HomographyConfig
) -> Matches:
    """The matches a fresh :func:`verify` keeps (union of its accepted homographies' inliers): the
    authors' P3P input (``pnp.input = "homography_inliers"``). Empty when no homography is accepted, as
    in the authors' code (the candidate then gets no pose); all of them when verification is disabled.
    Run on the FINE matches even when the shortlist was re-ranked on coarse ones (``rerank_level``):
    coarse inliers are other points, and one RANSAC per pose candidate is cheap next to matching."""
    if not cfg.enabled:
        return matches
    return matches.subset(verify(matches, q_size, db_size, fine_cells, cfg).inlier_mask)


def rerank(retrieval_scores: np.ndarray, n_inliers: np.ndarray, cfg: HomographyConfig) -> np.ndarray:
    """Indices of the ``cfg.rerank_top`` best candidates by ``weight * score + inliers`` (stable)."""
    s = np.asarray(retrieval_scores, np.float64).reshape(-1)
    n = np.asarray(n_inliers, np.float64).reshape(-1)
    if s.shape != n.shape:
        raise InLocError(f"rerank: {len(s)} retrieval scores but {len(n)} inlier counts")
    order = np.argsort(-(cfg.retrieval_weight * s + n), kind="stable")
    return order[: cfg.rerank_top]
