"""The paper's comparison (Table 1, Figure 5) on any built database: one call, one table, one plot.

Rows (``ROWS``; ``G`` is the built database's global descriptor, DenseVLAD or NetVLAD):
  direct            Direct 2D-3D matching
  bow_sparse        BoW (DisLoc family) + SparsePE
  bow_sparse_pv     BoW + SparsePE + DensePV
  global_sparse     G + SparsePE
  global_sparse_pv  G + SparsePE + DensePV
  global_dense      G + DensePE
  global_dense_pv   G + DensePE + DensePV (InLoc)
Every row answers with its best pose (the paper always answers): by DensePV score in the ``_pv`` rows,
by P3P inliers otherwise (``inloc.verify.acceptance.best_candidate``); the acceptance rule is not applied,
so "failures" are queries for which no pose at all was found. The database's sparse SIFT features are
computed once and cached in ``<db>/baselines/``; the G + DensePE rows come from one Localizer run with
DensePV on (the DensePE answer is its best candidate by inliers).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..config import Config, get_config
from ..datasets.imageio import write_text
from ..datasets.model import Query
from ..datasets.results import write_results
from ..errors import InLocError
from ..evaluation.metrics import EvalReport, evaluate
from ..geometry import Pose
from ..verify.acceptance import CandidateEvidence, best_candidate
from ..verify.pv import verify_candidates
from .bow import BoWRetriever
from .direct_2d3d import Direct2D3D
from .sparse_pe import SparsePEResult, extract_database_features, extract_sparse, features_signature, sparse_pe

ROWS = ("direct", "bow_sparse", "bow_sparse_pv", "global_sparse", "global_sparse_pv", "global_dense", "global_dense_pv")
_LABELS = {
    "direct": "Direct 2D-3D",
    "bow_sparse": "BoW+SparsePE",
    "bow_sparse_pv": "BoW+SparsePE+DensePV",
    "global_sparse": "{G}+SparsePE",
    "global_sparse_pv": "{G}+SparsePE+DensePV",
    "global_dense": "{G}+DensePE",
    "global_dense_pv": "{G}+DensePE+DensePV (InLoc)",
}


def row_label(row: str, cfg: Config) -> str:
    g = "NetVLAD" if cfg.retrieval.method == "netvlad" else "DenseVLAD"
    return _LABELS[row].format(G=g)


@dataclass
class AblationResult:
    rows: list[str]
    labels: dict[str, str]
    estimates: dict[str, dict[str, Pose | None]]  # row -> query -> pose
    reports: dict[str, EvalReport]
    time_s: dict[str, float]  # row -> seconds per query (stage times of that row)
    table: str  # markdown
    out_dir: Path | None = None
    extra: dict = field(default_factory=dict)


def _shortlist(loc, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Localizer's own retrieval shortlist (top_k database indices, scores) for one query image."""
    short = loc.shortlist(rgb)
    return np.array([i for i, _, _ in short], np.int64), np.array([s for _, _, s in short], np.float32)


def _bow_for(path: Path, cfg: Config, db, db_feats) -> BoWRetriever:
    """The BoW retriever cached at ``path`` if it fits these parameters and this database, else fit + save."""
    if path.is_file():
        try:
            bow = BoWRetriever.load(path, cfg)
            if bow.n_images == len(db):
                return bow
        except InLocError:
            pass
    bow = BoWRetriever(cfg).fit([db_feats[d.name].desc for d in db])
    bow.save(path)
    return bow


def _pick(poses: Sequence[Pose | None], inliers: Sequence[int], pv: Sequence[float] | None) -> Pose | None:
    ev = [
        CandidateEvidence(p, int(n), 0.0, float(s))
        for p, n, s in zip(poses, inliers, pv if pv is not None else [0.0] * len(poses))
    ]
    i = best_candidate(ev)
    return None if i is None else ev[i].pose


def _sparse_answers(
    loc, rgb: np.ndarray, query: Query, r: SparsePEResult, with_pv: bool
) -> tuple[Pose | None, Pose | None, float]:
    """(SparsePE pose, SparsePE+DensePV pose, seconds of DensePV)."""
    posed = r.posed
    plain = r.pose
    if not with_pv:
        return plain, None, 0.0
    t = time.perf_counter()
    poses = [c.estimate.pose for c in posed]
    pvs = verify_candidates(
        rgb, query.camera, poses, lambda i: loc.points_for(loc.db[posed[i].db_index], poses[i]), loc.config.pv
    )
    best = _pick(poses, [c.estimate.n_inliers for c in posed], [p.score for p in pvs])
    return plain, best, time.perf_counter() - t


def run_ablation(
    db_dir: str | Path,
    queries: Sequence[Query],
    reference: dict[str, Pose],
    out_dir: str | Path | None = None,
    config: Config | str | None = None,
    floors: dict[str, str] | None = None,
    rows: Sequence[str] | None = None,
    dataset=None,
    progress: bool = True,
) -> AblationResult:
    """Run the chosen ``rows`` on ``queries`` against the database built in ``db_dir``; evaluate against
    ``reference``; write table.md / table.csv / curves.png / per-row results under ``out_dir``."""
    from tqdm import tqdm

    from ..localizer import Localizer

    rows = list(rows or ROWS)
    bad = [r for r in rows if r not in ROWS]
    if bad:
        raise InLocError(f"unknown ablation rows {bad}; choose from {list(ROWS)}")
    if not queries:
        raise InLocError("ablation: no queries")
    if not reference:
        raise InLocError("ablation: no reference poses to evaluate against")
    cfg = get_config(config) if isinstance(config, str) else config
    loc = Localizer(db_dir, cfg, dataset=dataset)
    # the Localizer run scores DensePV only if that row is asked (a new Config: the caller's is not touched)
    loc.config = cfg = loc.config.replace(**{"pv.enabled": "global_dense_pv" in rows})
    sparse_rows = {"direct", "bow_sparse", "bow_sparse_pv", "global_sparse", "global_sparse_pv"} & set(rows)
    timing = {r: 0.0 for r in rows}
    errors: list[str] = []
    extra: dict = {"errors": errors}

    # ---- database side, once: sparse features (cached), BoW, 3D descriptor index
    t = time.perf_counter()
    db_feats = {}
    if sparse_rows:
        cache = Path(db_dir) / "baselines" / "sparse_features.h5"
        db_feats = extract_database_features(loc.db, cfg, cache, progress=progress)
    extra["db_sparse_features_s"] = time.perf_counter() - t
    bow = d23 = None
    if {"bow_sparse", "bow_sparse_pv"} & set(rows):
        t = time.perf_counter()
        bow = _bow_for(Path(db_dir) / "baselines" / f"bow_{features_signature(cfg)}.npz", cfg, loc.db, db_feats)
        extra["bow_fit_s"] = time.perf_counter() - t
    if "direct" in rows:
        t = time.perf_counter()
        d23 = Direct2D3D(cfg).fit(loc.db, db_feats)
        extra["direct_fit_s"] = time.perf_counter() - t

    est: dict[str, dict[str, Pose | None]] = {r: {} for r in rows}
    for q in tqdm(queries, desc="ablation", disable=not progress):
        try:
            if q.camera is None:
                raise InLocError(q.problem or "no camera", q.image_path)
            rgb = q.load_image()
        except InLocError as e:  # an unreadable query is a miss of every row, not the end of the run
            errors.append(f"query {q.name}: {e}")
            for r in rows:
                est[r][q.name] = None
            continue
        qf = None
        if sparse_rows:
            t = time.perf_counter()
            qf = extract_sparse(rgb, cfg.baselines)
            t_feat = time.perf_counter() - t
            for r in sparse_rows:
                timing[r] += t_feat
        if d23 is not None:
            t = time.perf_counter()
            try:
                est["direct"][q.name] = d23.localize(qf, q.camera).pose
            except InLocError as e:  # one bad query is a failure of that row, not of the run
                est["direct"][q.name] = None
                errors.append(f"direct {q.name}: {e}")
            timing["direct"] += time.perf_counter() - t
        for prefix, active in (
            ("bow", bow is not None),
            ("global", bool({"global_sparse", "global_sparse_pv"} & set(rows))),
        ):
            if not active:
                continue
            t = time.perf_counter()
            try:
                idx, sc = bow.search(qf.desc, cfg.retrieval.top_k) if prefix == "bow" else _shortlist(loc, rgb)
                r = sparse_pe(qf, q.camera, idx, loc.db, db_feats, cfg, sc)
                t_sp = time.perf_counter() - t
                plain, with_pv, t_pv = _sparse_answers(loc, rgb, q, r, f"{prefix}_sparse_pv" in rows)
            except InLocError as e:
                errors.append(f"{prefix}_sparse {q.name}: {e}")
                t_sp, plain, with_pv, t_pv = time.perf_counter() - t, None, None, 0.0
            for name, pose, dt in ((f"{prefix}_sparse", plain, t_sp), (f"{prefix}_sparse_pv", with_pv, t_sp + t_pv)):
                if name in rows:
                    est[name][q.name] = pose
                    timing[name] += dt
        if {"global_dense", "global_dense_pv"} & set(rows):
            t = time.perf_counter()
            res = loc.localize(q)
            dt = time.perf_counter() - t
            c = res.candidates
            if res.status == "failed" and not c:
                errors.append(f"localizer {q.name}: {res.reason}")
            pv_time = res.timings.get("pv", 0.0)
            if "global_dense" in rows:
                est["global_dense"][q.name] = _pick([x.pose for x in c], [x.n_inliers for x in c], None)
                timing["global_dense"] += dt - pv_time
            if "global_dense_pv" in rows:
                est["global_dense_pv"][q.name] = _pick(
                    [x.pose for x in c], [x.n_inliers for x in c], [x.pv_score for x in c]
                )
                timing["global_dense_pv"] += dt

    labels = {r: row_label(r, cfg) for r in rows}
    reports = {r: evaluate(est[r], reference, floors, cfg.evaluation) for r in rows}
    per_query = {r: timing[r] / len(queries) for r in rows}
    table = format_ablation_table(rows, labels, reports, per_query)
    res = AblationResult(rows, labels, est, reports, per_query, table, None, extra)
    if out_dir is not None:
        res.out_dir = write_ablation(res, out_dir, cfg)
    return res


def _cells(rep: EvalReport, cfg_th: list[tuple[float, float]]) -> list[str]:
    s = rep.overall
    fmt_m = lambda v: "inf" if np.isinf(v) else "-" if np.isnan(v) else f"{v:.3f}"  # noqa: E731
    fmt_d = lambda v: "inf" if np.isinf(v) else "-" if np.isnan(v) else f"{v:.2f}"  # noqa: E731
    return [f"{100 * s.recall[t]:.1f}" for t in cfg_th] + [
        fmt_m(s.median_position_m),
        fmt_d(s.median_rotation_deg),
        fmt_m(s.median_position_m_localized),
        fmt_d(s.median_rotation_deg_localized),
        str(s.n - s.n_localized),
    ]


def _header(reports: dict[str, EvalReport]) -> tuple[list[str], list[tuple[float, float]]]:
    th = next(iter(reports.values())).thresholds
    return (
        [
            "method",
            "n",
            *[f"{d:g}m,{a:g}deg %" for d, a in th],
            "med pos m",
            "med rot deg",
            "med pos m (loc)",
            "med rot deg (loc)",
            "failures",
            "s/query",
        ],
        th,
    )


def format_ablation_table(
    rows: Sequence[str], labels: dict[str, str], reports: dict[str, EvalReport], per_query_s: dict[str, float]
) -> str:
    """Markdown table, one line per row (recall over all queries; failures count as misses / inf)."""
    head, th = _header(reports)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [labels[r], str(reports[r].overall.n), *_cells(reports[r], th), f"{per_query_s[r]:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_ablation(res: AblationResult, out_dir: str | Path, cfg: Config) -> Path:
    """table.md, table.csv, curves.png, results/<row>.txt, errors.json and the config used."""
    from ..evaluation.plots import plot_recall_curves

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "table.md", res.table + "\n")
    head, th = _header(res.reports)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["row", *head])
    for r in res.rows:
        w.writerow([r, res.labels[r], res.reports[r].overall.n, *_cells(res.reports[r], th), f"{res.time_s[r]:.3f}"])
    write_text(out / "table.csv", buf.getvalue())
    plot_recall_curves({res.labels[r]: res.reports[r] for r in res.rows}, out / "curves.png")
    for r in res.rows:
        write_results(out / "results" / f"{r}.txt", {k: p for k, p in res.estimates[r].items() if p is not None})
    finite = lambda v: v if not isinstance(v, float) or np.isfinite(v) else None  # noqa: E731  (JSON has no inf)
    errors = {
        r: [{k: finite(v) for k, v in dataclasses.asdict(e).items()} for e in res.reports[r].rows] for r in res.rows
    }
    write_text(
        out / "errors.json",
        json.dumps({"labels": res.labels, "errors": errors, "extra": res.extra}, indent=1, default=float) + "\n",
    )
    cfg.save(out / "config.json")
    return out
