"""One query's intermediate results (``QueryState``) and its per-stage wall times (``StageTimer``): what the
``Localizer``'s stage methods read and fill in, in order."""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from .features.grids import DenseGrids
from .geometry import Camera
from .matching.coarse_to_fine import CoarseCells, Matches
from .pose.pnp import PoseEstimate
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
