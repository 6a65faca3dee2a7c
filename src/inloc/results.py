"""What localization returns: ``LocalizationResult`` (one query) and ``CandidateResult`` (one re-ranked
database image), with their JSON form (one line of the run log, ``inloc.runlog``; ``from_json`` reads it back).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .geometry import Camera, Pose
from .verify.acceptance import CandidateEvidence

STATUSES = ("localized", "rejected", "failed")


@dataclass
class CandidateResult:
    """Evidence for one re-ranked database image."""

    db_name: str
    retrieval_rank: int
    retrieval_score: float
    n_tentatives: int
    n_homography_inliers: int
    rerank_score: float
    pose: Pose | None = None
    n_inliers: int = 0
    inlier_ratio: float = 0.0
    pnp_reason: str | None = None
    pv_score: float = 0.0
    # acceptance evidence (issue 17), in the log so that ``decide`` can be replayed offline
    db_pose: Pose | None = None  # the database image's camera pose (are two candidates distinct views?)
    db_floor: str | None = None
    db_scan: str | None = None
    inlier_coverage: float = 0.0  # fraction of the query's acceptance.coverage_grid cells holding a PnP inlier
    inlier_hull: float = 0.0  # convex hull area of the PnP inliers / query image area
    pv_mask_fraction: float = 0.0  # fraction of the query the DensePV rendering covers

    def to_json(self) -> dict:
        d = asdict(self)
        d["pose"] = _pose_json(self.pose)
        d["db_pose"] = _pose_json(self.db_pose)
        return d

    def evidence(self) -> CandidateEvidence:
        """What the acceptance rule sees of this candidate (also from a log: ``decide`` replays)."""
        return CandidateEvidence(
            self.pose,
            self.n_inliers,
            self.inlier_ratio,
            self.pv_score,
            self.retrieval_score,
            self.db_name,
            self.db_floor,
            db_pose=self.db_pose,
            scan=self.db_scan,
            coverage=self.inlier_coverage,
            hull=self.inlier_hull,
            pv_mask_fraction=self.pv_mask_fraction,
        )


@dataclass
class LocalizationResult:
    query: str
    status: str  # "localized" | "rejected" | "failed"
    pose: Pose | None = None  # best pose (kept for rejected queries too, as evidence)
    db_name: str | None = None  # database image of the best pose
    reason: str | None = None  # why rejected / failed
    candidates: list[CandidateResult] = field(default_factory=list)
    shortlist: list[tuple[str, float]] = field(default_factory=list)
    inlier_q_xy: np.ndarray | None = None  # best candidate's PnP inliers: query pixels
    inlier_db_xy: np.ndarray | None = None  # ... and the matching database pixels
    evidence: dict = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    camera: Camera | None = None  # the query camera used
    camera_source: str | None = None  # where it came from: given | exif | layout | dataset | default ...
    query_sha256: str | None = None  # sha256 of the query's image file (the run log: resume)

    def __repr__(self) -> str:  # short: the inlier arrays and candidates are thousands of numbers
        pos = None if self.pose is None else "(" + ", ".join(f"{v:.3f}" for v in self.pose.center) + ")"
        n = self.candidates[0].n_inliers if self.candidates else 0
        best = next((c for c in self.candidates if c.db_name == self.db_name), None)
        n = best.n_inliers if best is not None else n
        return (
            f"LocalizationResult(query={self.query!r}, status={self.status!r}, db_name={self.db_name!r}, "
            f"position={pos}, n_inliers={n}, reason={self.reason!r})"
        )

    @property
    def localized(self) -> bool:
        return self.status == "localized"

    def to_json(self) -> dict:
        return {
            "query": self.query,
            "status": self.status,
            "pose": _pose_json(self.pose),
            "db_name": self.db_name,
            "reason": self.reason,
            "candidates": [c.to_json() for c in self.candidates],
            "shortlist": [[n, float(s)] for n, s in self.shortlist],
            "inlier_q_xy": None if self.inlier_q_xy is None else np.round(self.inlier_q_xy, 2).tolist(),
            "inlier_db_xy": None if self.inlier_db_xy is None else np.round(self.inlier_db_xy, 2).tolist(),
            "evidence": _jsonable(self.evidence),
            "timings": self.timings,
            "camera": None if self.camera is None else asdict(self.camera),
            "camera_source": self.camera_source,
            "query_sha256": self.query_sha256,
        }

    @classmethod
    def from_json(cls, d: dict) -> "LocalizationResult":
        cands = []
        for c in d.get("candidates", []):
            c = dict(c)
            c["pose"] = _pose_from_json(c.get("pose"))
            c["db_pose"] = _pose_from_json(c.get("db_pose"))
            cands.append(CandidateResult(**c))
        arr = lambda v: None if v is None else np.asarray(v, float).reshape(-1, 2)  # noqa: E731
        return cls(
            d["query"],
            d["status"],
            _pose_from_json(d.get("pose")),
            d.get("db_name"),
            d.get("reason"),
            cands,
            [tuple(x) for x in d.get("shortlist", [])],
            arr(d.get("inlier_q_xy")),
            arr(d.get("inlier_db_xy")),
            d.get("evidence", {}),
            d.get("timings", {}),
            Camera(**d["camera"]) if d.get("camera") else None,
            d.get("camera_source"),
            d.get("query_sha256"),
        )


def _pose_json(p: Pose | None) -> dict | None:
    """A pose as in the service's answers: world->camera quaternion (w, x, y, z) and translation."""
    return None if p is None else {"q_wxyz": p.quaternion.tolist(), "t": p.t.tolist()}


def _pose_from_json(d: dict | None) -> Pose | None:
    """Reads ``{"q_wxyz", "t"}`` and the older logs' ``{"q", "t"}``."""
    return None if d is None else Pose.from_qt(d["q_wxyz"] if "q_wxyz" in d else d["q"], d["t"])


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Pose):
        return _pose_json(o)
    return o
