"""Acceptance: is the best pose convincing, or is the query reported "not localized" (with its evidence)?

No single threshold on one number is safe across scenes (PnP inlier ratios of wrong poses in
self-similar buildings are as high as those of right ones), so the rule combines:
  * gates on the best candidate: enough PnP inliers, a minimum inlier ratio, a minimum DensePV score;
  * support: how many of the top candidates (distinct database images) reached the same pose (within
    ``agree_position_m`` and ``agree_rotation_deg``); independent views voting for one pose is strong
    evidence, a lone winner among scattered poses is weak;
  * a lone winner is still accepted when its own evidence is strong (``strong_pv_score`` or
    ``strong_inlier_ratio``).
Defaults and their measured trade-off: see ``AcceptanceConfig``.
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
    floor: str | None = None     # poses of different floors live in different frames: they never agree


@dataclass(frozen=True)
class Decision:
    accepted: bool
    best_index: int | None       # the answer's candidate index (also when rejected: the evidence says why)
    reason: str | None           # None when accepted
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


def decide(candidates: Sequence[CandidateEvidence], cfg: AcceptanceConfig, use_pv: bool = True) -> Decision:
    """Pick the best candidate and decide whether to trust it (see the module docstring).

    ``use_pv=False`` (DensePV disabled): the best is the candidate with most inliers and the PV-score
    criteria are skipped.
    """
    best = best_candidate(candidates, use_pv)
    if best is None:
        return Decision(False, None, "no candidate produced a pose", {"n_candidates": len(candidates)})
    b = candidates[best]
    support = agreeing(candidates, best, cfg)
    others = [c.pv_score for i, c in enumerate(candidates) if c.pose is not None and i not in support]
    runner_up = max(others) if others else 0.0
    ev = {
        "best_index": best, "db_name": b.db_name, "n_inliers": int(b.n_inliers),
        "inlier_ratio": float(b.inlier_ratio), "pv_score": float(b.pv_score),
        "retrieval_score": float(b.retrieval_score), "n_agreeing": len(support),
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
    if b.n_inliers < cfg.min_inliers:
        reason = f"{b.n_inliers} PnP inliers < acceptance.min_inliers={cfg.min_inliers}"
    elif b.inlier_ratio < cfg.min_inlier_ratio:
        reason = f"inlier ratio {b.inlier_ratio:.3f} < acceptance.min_inlier_ratio={cfg.min_inlier_ratio}"
    elif use_pv and b.pv_score < cfg.min_pv_score:
        reason = f"DensePV score {b.pv_score:.3f} < acceptance.min_pv_score={cfg.min_pv_score}"
    elif pv_gate and b.pv_score < cfg.min_pv_margin * runner_up:
        reason = (f"DensePV score {b.pv_score:.3f} not above {cfg.min_pv_margin} x the best disagreeing "
                  f"pose's {runner_up:.3f}")
    elif len(support) < cfg.min_agreeing and not strong_pv and b.inlier_ratio < cfg.strong_inlier_ratio:
        reason = (f"lone pose: {len(support)} of {ev['n_with_pose']} candidate poses agree "
                  f"(< acceptance.min_agreeing={cfg.min_agreeing}) and neither its DensePV score "
                  f"{b.pv_score:.3f} nor its inlier ratio {b.inlier_ratio:.3f} is strong")
    return Decision(reason is None, best, reason, ev)
