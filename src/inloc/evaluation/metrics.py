"""Localization metrics as the InLoc and 7-Scenes benchmarks report them.

* Errors per query: position = distance between camera centres (m), rotation = angle of R_ref^T R_est (deg).
* A query of the reference with no estimate (missing or ``None``) is a FAILURE: it is a miss at every
  threshold and has infinite error. ``median_*`` include failures as +inf (so more than half failed ->
  inf); ``median_*_localized`` is the median over localized queries only. Never is a failure dropped.
* Recall at (d, a) = fraction of ALL reference queries with position error <= d AND rotation <= a.
* Groups: ``"all"`` plus one per floor/scene when ``floors`` is given (queries without a floor are in
  ``"all"`` only). Estimates for names absent from the reference are ignored and counted (``n_extra``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import EvalConfig
from ..datasets.results import read_results
from ..datasets.source import load_source, make_spec
from ..errors import InLocError
from ..geometry import Pose, pose_error

ALL = "all"


@dataclass(frozen=True)
class QueryError:
    name: str
    floor: str | None
    localized: bool
    position_m: float  # inf when not localized
    rotation_deg: float  # inf when not localized


@dataclass(frozen=True)
class GroupSummary:
    n: int
    n_localized: int
    recall: dict[tuple[float, float], float]  # (metres, degrees) -> fraction in [0, 1]
    median_position_m: float  # failures count as +inf
    median_rotation_deg: float
    median_position_m_localized: float  # localized queries only (nan if none)
    median_rotation_deg_localized: float
    curve_m: np.ndarray  # distance thresholds 0..curve_max_m
    curve_recall: np.ndarray  # recall at (d, curve angle) for each d


@dataclass
class EvalReport:
    rows: list[QueryError]
    groups: dict[str, GroupSummary]  # "all" first, then floors sorted
    thresholds: list[tuple[float, float]]
    curve_deg: float
    n_extra: int = 0  # estimates whose name is not in the reference
    meta: dict = field(default_factory=dict)

    @property
    def overall(self) -> GroupSummary:
        return self.groups[ALL]


def query_errors(
    estimates: dict[str, Pose | None], reference: dict[str, Pose], floors: dict[str, str] | None = None
) -> list[QueryError]:
    """One row per reference query (reference order); missing/None estimates are failures."""
    floors = floors or {}
    rows = []
    for name, ref in reference.items():
        est = estimates.get(name)
        if est is None:
            rows.append(QueryError(name, floors.get(name), False, np.inf, np.inf))
        else:
            dp, dr = pose_error(ref, est)
            rows.append(QueryError(name, floors.get(name), True, dp, dr))
    return rows


def thresholds_of(cfg: EvalConfig) -> list[tuple[float, float]]:
    """The (metres, degrees) pairs reported: the InLoc ones, then the fine (7-Scenes) one."""
    th = [(float(d), float(cfg.threshold_deg)) for d in cfg.thresholds_m]
    fine = (float(cfg.fine_threshold[0]), float(cfg.fine_threshold[1]))
    return th + ([fine] if fine not in th else [])


def summarize(rows: list[QueryError], cfg: EvalConfig) -> GroupSummary:
    pos = np.array([r.position_m for r in rows], dtype=float)
    rot = np.array([r.rotation_deg for r in rows], dtype=float)
    loc = np.array([r.localized for r in rows], dtype=bool)
    n = len(rows)
    recall = {(d, a): float(np.mean((pos <= d) & (rot <= a))) if n else 0.0 for d, a in thresholds_of(cfg)}
    curve_m = np.linspace(0.0, cfg.curve_max_m, cfg.curve_points)
    ok_rot = rot <= cfg.threshold_deg
    curve = np.mean((pos[None, :] <= curve_m[:, None]) & ok_rot[None, :], axis=1) if n else np.zeros_like(curve_m)
    med = lambda a: float(np.median(a)) if len(a) else float("nan")  # noqa: E731
    return GroupSummary(n, int(loc.sum()), recall, med(pos), med(rot), med(pos[loc]), med(rot[loc]), curve_m, curve)


def evaluate(
    estimates: dict[str, Pose | None],
    reference: dict[str, Pose],
    floors: dict[str, str] | None = None,
    cfg: EvalConfig | None = None,
) -> EvalReport:
    """Per-query errors and summary tables ("all" + per floor) of ``estimates`` against ``reference``."""
    cfg = cfg or EvalConfig()
    if not reference:
        raise InLocError("evaluation: the reference has no poses")
    rows = query_errors(estimates, reference, floors)
    groups = {ALL: summarize(rows, cfg)}
    for f in sorted({r.floor for r in rows if r.floor is not None}):
        groups[f] = summarize([r for r in rows if r.floor == f], cfg)
    n_extra = sum(1 for k in estimates if k not in reference)
    return EvalReport(rows, groups, thresholds_of(cfg), float(cfg.threshold_deg), n_extra)


def _fmt_m(v: float) -> str:
    return "inf" if np.isinf(v) else "-" if np.isnan(v) else f"{v * 100:.1f}cm" if v < 1 else f"{v:.2f}m"


def _fmt_deg(v: float) -> str:
    return "inf" if np.isinf(v) else "-" if np.isnan(v) else f"{v:.2f}"


def format_table(report: EvalReport) -> str:
    """Plain-text table: one line per group with recalls (%) and medians (all / localized only)."""
    th_cols = [f"{d:g}m,{a:g}°" for d, a in report.thresholds]
    head = ["group", "n", "loc%", *th_cols, "med pos", "med rot°", "med pos(loc)", "med rot°(loc)"]
    lines = [head]
    for g, s in report.groups.items():
        lines.append(
            [
                g,
                str(s.n),
                f"{100 * s.n_localized / max(s.n, 1):.1f}",
                *[f"{100 * s.recall[t]:.1f}" for t in report.thresholds],
                _fmt_m(s.median_position_m),
                _fmt_deg(s.median_rotation_deg),
                _fmt_m(s.median_position_m_localized),
                _fmt_deg(s.median_rotation_deg_localized),
            ]
        )
    widths = [max(len(r[i]) for r in lines) for i in range(len(head))]
    out = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in lines]
    notes = ["recall = % of all reference queries; failures count as misses and as inf in 'med'"]
    if report.n_extra:
        notes.append(f"{report.n_extra} estimate(s) not in the reference were ignored")
    return "\n".join(out + notes)


# ------------------------------------------------------------------------------- I/O at the edge
def read_floors(path: str | Path) -> dict[str, str]:
    """``name floor`` per line."""
    path = Path(path)
    if not path.is_file():
        raise InLocError("floors file not found", path)
    out = {}
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        p = line.split()
        if not p or p[0].startswith("#"):
            continue
        if len(p) != 2:
            raise InLocError(f"line {ln}: expected 'name floor'", path)
        out[p[0]] = p[1]
    return out


def load_reference(ref: str | Path, frames: str | None = None, **rgbd) -> tuple[dict[str, Pose], dict[str, str]]:
    """Reference poses (+ floors) from a results-format file, an InLoc-layout folder
    (``query/reference_poses.txt`` [+ ``query/floors.txt``]) or an RGB-D frames folder (``frames``
    = ``START:STOP:STEP``; colour-camera poses: ``rgbd`` names the calibration as for ``make_spec``, e.g.
    ``camera="7scenes"`` or ``registered=True``; without one a frames folder is refused, never guessed)."""

    ref = Path(ref)
    if ref.is_file():
        return read_results(ref), {}
    if not ref.is_dir():
        raise InLocError("reference not found (expected a results file or a dataset folder)", ref)
    rp = ref / "query" / "reference_poses.txt"
    if rp.is_file():
        fl = ref / "query" / "floors.txt"
        return read_results(rp), (read_floors(fl) if fl.is_file() else {})
    if (ref / "database" / "cutouts").is_dir():
        raise InLocError("InLoc layout without query/reference_poses.txt: no reference poses", ref)

    ds = load_source(make_spec(ref, kind="rgbd", frames=frames, **rgbd), as_queries=True)
    return ds.reference_poses(), {q.name: q.floor for q in ds.queries if q.floor}
