"""Acceptance: is the best pose convincing, or is the query reported "not localized" (with its evidence)?

No single threshold on one number is safe across scenes (PnP inlier ratios of wrong poses in
self-similar buildings are as high as those of right ones), so the rule combines:
  * gates on the best candidate: enough PnP inliers, a minimum inlier ratio, a minimum DensePV score,
    and a minimum COVERAGE: the fraction of a grid of query cells holding one of its PnP inliers
    (``inlier_spread``). A pose held by matches on a patch of the query is what a look-alike patch of
    another room gives; a right pose explains matches over the whole overlap;
  * the PV margin: its DensePV score must beat the best score of a pose that disagrees with it;
  * support from INDEPENDENT evidence: the top candidates that reach the same pose (within
    ``agree_position_m`` / ``agree_rotation_deg``) vote once per distinct database VIEW (``same_view``:
    images of one scan, i.e. the cutouts of a panorama, and database cameras within ``same_view_m`` and
    ``same_view_deg`` are one view, so neighbouring frames of one recording, which give near-identical right
    or wrong poses, are one vote, not five);
  * a pose without support from a second view is still accepted when its own evidence is strong
    (``strong_coverage``, ``strong_inlier_ratio`` or ``strong_pv_score``).
Every input is in the query's log (``CandidateResult.evidence``), so ``decide`` can be replayed offline
(benchmarks/unmapped.py). Defaults and their measured trade-off: see ``AcceptanceConfig``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..config import AcceptanceConfig
from ..geometry import Pose, pose_error


@dataclass(frozen=True)
class CandidateEvidence:
    pose: Pose | None
    n_inliers: int = 0
    inlier_ratio: float = 0.0
    pv_score: float = 0.0
    retrieval_score: float = 0.0
    db_name: str = ""
    floor: str | None = None  # poses of different floors live in different frames: they never agree
    db_pose: Pose | None = None  # the database image's camera: near-identical views are one vote
    scan: str | None = None  # the database image's scan (``distinct_views = "scan"``)
    coverage: float = 0.0  # fraction of query grid cells holding a PnP inlier (``inlier_spread``)
    hull: float = 0.0  # PnP inliers' convex hull area / query image area
    pv_mask_fraction: float = 0.0


def inlier_spread(q_xy: np.ndarray, width: int, height: int, grid: tuple[int, int]) -> tuple[float, float]:
    """(coverage, hull) of a pose's PnP inliers in the query: the fraction of a ``grid = (cols, rows)``
    of equal cells that hold at least one inlier, and the inliers' convex hull area over the image area.
    A right pose is supported by matches spread over the query's mapped surface; a wrong one from a
    look-alike structure by a patch of it."""
    xy = np.asarray(q_xy, np.float64).reshape(-1, 2)
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) == 0 or width <= 0 or height <= 0:
        return 0.0, 0.0
    cols, rows = grid
    cx = np.clip((xy[:, 0] + 0.5) * cols / width, 0, cols - 1).astype(int)  # pixel centres at integers
    cy = np.clip((xy[:, 1] + 0.5) * rows / height, 0, rows - 1).astype(int)
    coverage = len(np.unique(cy * cols + cx)) / (cols * rows)
    hull = 0.0
    if len(xy) >= 3:
        import cv2  # convex hull + polygon area: OpenCV's (collinear / duplicate points are fine)

        hull = float(cv2.contourArea(cv2.convexHull(xy.astype(np.float32)))) / (width * height)
    return float(coverage), hull


@dataclass(frozen=True)
class Decision:
    accepted: bool
    best_index: int | None  # the answer's candidate index (also when rejected: the evidence says why)
    reason: str | None  # None when accepted
    evidence: dict = field(default_factory=dict)


def best_candidate(candidates: Sequence[CandidateEvidence], use_pv: bool = True) -> int | None:
    """Highest DensePV score among candidates with a pose; by inliers without PV (or no positive score)."""
    idx = [i for i, c in enumerate(candidates) if c.pose is not None]
    if not idx:
        return None
    pv = np.array([candidates[i].pv_score for i in idx], float)
    use_pv = use_pv and bool(np.any(pv > 0))
    key = pv if use_pv else np.array([candidates[i].n_inliers for i in idx], float)
    return idx[int(np.argmax(key))]  # argmax: first of equals, i.e. the better DensePE rank


def agreeing(candidates: Sequence[CandidateEvidence], ref: int, cfg: AcceptanceConfig) -> list[int]:
    """Indices of candidates (``ref`` included) whose pose agrees with candidate ``ref``'s pose."""
    p0 = candidates[ref].pose
    out = []
    for i, c in enumerate(candidates):  # <= 10 candidates
        if c.pose is None or (None not in (c.floor, candidates[ref].floor) and c.floor != candidates[ref].floor):
            continue
        dt, dr = pose_error(p0, c.pose)
        if dt <= cfg.agree_position_m and dr <= cfg.agree_rotation_deg:
            out.append(i)
    return out


def same_view(a: CandidateEvidence, b: CandidateEvidence, cfg: AcceptanceConfig) -> bool:
    """Are two candidates' database images one view for the vote (``acceptance.distinct_views``)?
    "image": only the same image; "scan": the same scan; "pose": cameras within ``same_view_m`` and
    ``same_view_deg`` (optical axes) of each other on one floor: near-duplicate images give near-identical
    (right or wrong) poses, so their agreement is not independent evidence; "scan_or_pose": either (the
    cutouts of one panorama are one capture whatever their directions: 30 deg apart they overlap by half
    and carry one scan's points; an RGB-D frame is its own scan, so there it is "pose")."""
    if a.db_name == b.db_name:
        return True
    mode = cfg.distinct_views
    same_scan = a.scan is not None and a.scan == b.scan
    if mode == "scan":
        return same_scan
    if mode == "scan_or_pose" and same_scan:
        return True
    if mode == "image":
        return False
    if a.db_pose is None or b.db_pose is None or a.floor != b.floor:  # "pose" / "scan_or_pose"
        return False
    dt, _ = pose_error(a.db_pose, b.db_pose)
    axis = np.clip(float(a.db_pose.R[2] @ b.db_pose.R[2]), -1.0, 1.0)  # optical axes in the world
    return dt <= cfg.same_view_m and np.degrees(np.arccos(axis)) <= cfg.same_view_deg


def n_views(candidates: Sequence[CandidateEvidence], members: Sequence[int], cfg: AcceptanceConfig) -> int:
    """How many distinct views the candidates ``members`` come from: greedily (in the given order, best
    first) each candidate whose database view is not ``same_view`` as an already counted one adds a vote,
    i.e. the size of a maximal set of pairwise distinct views. (Not connected components: a recording's
    frames chain into one component over metres, and views metres apart ARE independent.)"""
    counted: list[int] = []
    for i in members:
        if not any(same_view(candidates[i], candidates[j], cfg) for j in counted):
            counted.append(i)
    return len(counted)


def decide(candidates: Sequence[CandidateEvidence], cfg: AcceptanceConfig, use_pv: bool = True) -> Decision:
    """Pick the best candidate and decide whether to trust it (see the module docstring).

    ``use_pv=False`` (DensePV disabled): the best is the candidate with most inliers and the PV-score
    criteria are skipped.
    """
    best = best_candidate(candidates, use_pv)
    if best is None:
        return Decision(False, None, "no candidate produced a pose", {"n_candidates": len(candidates)})
    b = candidates[best]
    support = sorted(agreeing(candidates, best, cfg), key=lambda i: i != best)  # the answer's view first
    n_support = n_views(candidates, support, cfg)  # votes: distinct database views, not images
    others = [c.pv_score for i, c in enumerate(candidates) if c.pose is not None and i not in support]
    runner_up = max(others) if others else 0.0
    ev = {
        "best_index": best,
        "db_name": b.db_name,
        "n_inliers": int(b.n_inliers),
        "inlier_ratio": float(b.inlier_ratio),
        "pv_score": float(b.pv_score),
        "retrieval_score": float(b.retrieval_score),
        "n_agreeing": len(support),
        "n_agreeing_views": n_support,
        "coverage": float(b.coverage),
        "hull": float(b.hull),
        "pv_mask_fraction": float(b.pv_mask_fraction),
        "agreeing": [candidates[i].db_name for i in support],
        "runner_up_pv_score": float(runner_up),  # best score among poses that disagree with the answer
        "pv_margin": float(b.pv_score / runner_up) if runner_up > 0 else None,  # None: no rival pose
        "n_with_pose": sum(c.pose is not None for c in candidates),
    }
    if not cfg.enabled:
        return Decision(True, best, None, ev)
    reason = None
    pv_gate = use_pv and any(c.pv_score > 0 for c in candidates)
    strong_pv = pv_gate and b.pv_score >= cfg.strong_pv_score
    strong = strong_pv or b.inlier_ratio >= cfg.strong_inlier_ratio or b.coverage >= cfg.strong_coverage
    if b.n_inliers < cfg.min_inliers:
        reason = f"{b.n_inliers} PnP inliers < acceptance.min_inliers={cfg.min_inliers}"
    elif b.inlier_ratio < cfg.min_inlier_ratio:
        reason = f"inlier ratio {b.inlier_ratio:.3f} < acceptance.min_inlier_ratio={cfg.min_inlier_ratio}"
    elif b.coverage < cfg.min_coverage:
        reason = (
            f"PnP inliers cover {b.coverage:.3f} of the query's grid cells < acceptance.min_coverage={cfg.min_coverage}"
        )
    elif use_pv and b.pv_score < cfg.min_pv_score:
        reason = f"DensePV score {b.pv_score:.3f} < acceptance.min_pv_score={cfg.min_pv_score}"
    elif pv_gate and b.pv_score < cfg.min_pv_margin * runner_up:
        reason = (
            f"DensePV score {b.pv_score:.3f} not above {cfg.min_pv_margin} x the best disagreeing "
            f"pose's {runner_up:.3f}"
        )
    elif n_support < cfg.min_agreeing and not strong:
        reason = (
            f"lone pose: {len(support)} of {ev['n_with_pose']} candidate poses agree, from {n_support} "
            f"distinct view(s) (< acceptance.min_agreeing={cfg.min_agreeing}), and none of its DensePV "
            f"score {b.pv_score:.3f}, inlier ratio {b.inlier_ratio:.3f}, coverage {b.coverage:.3f} is strong"
        )
    return Decision(reason is None, best, reason, ev)
