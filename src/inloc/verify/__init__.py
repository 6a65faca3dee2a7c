"""Pose verification by view synthesis (DensePV) and the acceptance rule."""

from .acceptance import CandidateEvidence, Decision, decide
from .pv import PVResult, pv_score, select_best, verify_candidates
from .render import Rendering, render_points, render_scale

__all__ = [
    "CandidateEvidence",
    "Decision",
    "decide",
    "PVResult",
    "pv_score",
    "select_best",
    "verify_candidates",
    "Rendering",
    "render_points",
    "render_scale",
]
