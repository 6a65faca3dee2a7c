"""The progressive search over a query's shortlist (``homography.rerank_first``): head first, tail if needed.

Verifying (homographies), posing and scoring the whole top-k shortlist is the query's main cost, and most
queries are answered by the head of the shortlist. The search therefore runs in stages:

1. the head: verify the first ``rerank_first`` shortlisted images, pose their best ``early_top`` candidates;
   when no ``early_min_agreeing`` of those poses agree (``acceptance.agreeing``,
   which DensePV does not change), no early answer is possible: DensePV is skipped and the search goes on;
   else DensePV scores them and the acceptance rule decides: an accepted answer with at least
   ``early_min_agreeing`` agreeing candidates stops the search;
2. the whole shortlist, as without staging (the head's verifications, matches and poses are reused).

``rerank_first`` = 0, or a shortlist no longer than it: one stage, the whole shortlist (the paper).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

from .config import AcceptanceConfig, HomographyConfig
from .verify.acceptance import CandidateEvidence, Decision, agreeing


@dataclass(frozen=True)
class Stage:
    """One stage of the search: verify the first ``n`` shortlisted images, then pose and score the best
    ``top`` of them (None: ``homography.rerank_top``); ``final``: the last stage (its decision stands)."""

    n: int
    top: int | None
    final: bool


@dataclass(frozen=True)
class ProgressiveSearch:
    """The stages of one query's search and the rules between them (module docstring)."""

    first: int  # homography.rerank_first: images of the head stage (0 = no head stage)
    early_top: int  # homography.early_top: candidates the head stage poses
    min_agreeing: int  # homography.early_min_agreeing: agreeing candidates an early answer needs

    @classmethod
    def of(cls, cfg: HomographyConfig) -> "ProgressiveSearch":
        return cls(cfg.rerank_first, cfg.early_top, cfg.early_min_agreeing)

    def stages(self, n_shortlist: int) -> list[Stage]:
        """The stages for a shortlist of ``n_shortlist`` images (the last one covers all of them)."""
        if 0 < self.first < n_shortlist:
            return [Stage(self.first, self.early_top, False), Stage(n_shortlist, None, True)]
        return [Stage(n_shortlist, None, True)]

    def worth_scoring(
        self, stage: Stage, evidence: Callable[[], Sequence[CandidateEvidence]], acceptance: AcceptanceConfig
    ) -> bool:
        """Should DensePV score this stage's candidates? Always in the final stage; in the head only when an
        early answer is possible: ``min_agreeing`` poses that agree (``evidence()`` is called only then)."""
        if stage.final:
            return True
        ev = list(evidence())
        return any(
            len(agreeing(ev, i, acceptance)) >= self.min_agreeing for i, e in enumerate(ev) if e.pose is not None
        )

    def stops(self, stage: Stage, decision: Decision) -> bool:
        """Does the search end after ``stage`` with ``decision``? After the final stage, or with an accepted
        answer of at least ``min_agreeing`` agreeing candidates."""
        return stage.final or (decision.accepted and decision.evidence.get("n_agreeing", 0) >= self.min_agreeing)
