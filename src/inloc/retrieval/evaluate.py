"""Retrieval evaluation: recall@N of shortlists against a geometric co-visibility ground truth.

Ground truth (``RetrievalGTConfig``): database image d is a positive of query q iff they are on the same
floor (floors have separate frames) and at least ``min_overlap`` of d's valid 3D points, sampled every
``sample_step`` pixels, satisfy all of
  * visible geometry: in front of q's camera and projecting inside q's image (reference pose);
  * similar viewpoint: the rays from q's and d's centres to the point differ by < ``max_angle_deg``;
  * similar scale: the point's distances to the two centres differ by at most a factor ``max_scale``.
The query has no depth, so occlusion is NOT tested: a point behind a wall in q's view counts if the two
viewpoints agree. The viewpoint and scale tests keep that rare in practice (the wall would have to hide
the surface from q while q and d look at it from nearly the same place). A database image without any
valid 3D point falls back to pose proximity (centres within ``fallback_distance_m`` and optical axes
within ``fallback_angle_deg``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from ..config import Config, RetrievalGTConfig
from ..datasets.imageio import write_text
from ..datasets.inloc_layout import read_inloc_layout
from ..datasets.model import DatabaseImage, Dataset, Query
from ..errors import InLocError
from . import make_global_describer
from .index import GlobalIndex

DEFAULT_NS = (1, 5, 10, 20, 50, 100)


def sample_points(db: DatabaseImage, step: int) -> np.ndarray:
    """(M, 3) valid world points of a database image on a ``step``-pixel grid."""
    xyz = db.load_xyz()[::step, ::step].reshape(-1, 3)
    return xyz[np.all(np.isfinite(xyz), axis=1)]


class CovisibilityGT:
    """Caches sampled database points once; ``overlaps(query)`` -> per-database-image visible fraction."""

    def __init__(self, dataset: Dataset, cfg: RetrievalGTConfig | None = None) -> None:
        self.cfg = cfg or RetrievalGTConfig()
        self.db = dataset.database
        pts = [sample_points(d, self.cfg.sample_step) for d in self.db]
        self.counts = np.array([len(p) for p in pts])
        self.owner = np.repeat(np.arange(len(self.db)), self.counts)
        self.points = np.concatenate(pts).astype(np.float64) if pts else np.zeros((0, 3))
        self.centers = np.array([d.pose.center for d in self.db]).reshape(-1, 3)
        self.axes = np.array([d.pose.R[2] for d in self.db]).reshape(-1, 3)  # optical axis in world
        self.floors = np.array([d.floor for d in self.db])

    def overlaps(self, q: Query) -> np.ndarray:
        """(n_db,) fraction in [0, 1] (fallback images: 1 or 0); 0 on other floors."""
        if q.pose is None:
            raise InLocError(f"query {q.name} has no reference pose")
        c = self.cfg
        R, t, cq = q.pose.R, q.pose.t, q.pose.center
        Xc = self.points @ R.T + t
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = q.camera.fx * Xc[:, 0] / z + q.camera.cx
            v = q.camera.fy * Xc[:, 1] / z + q.camera.cy
        inside = (z > 0) & (u >= -0.5) & (u < q.camera.width - 0.5) & (v >= -0.5) & (v < q.camera.height - 0.5)
        rq = self.points - cq
        rd = self.points - self.centers[self.owner]
        nq, nd = np.linalg.norm(rq, axis=1), np.linalg.norm(rd, axis=1)
        cos = np.einsum("ij,ij->i", rq, rd) / np.maximum(nq * nd, 1e-12)
        ok = inside & (cos >= np.cos(np.deg2rad(c.max_angle_deg)))
        ok &= (nq <= c.max_scale * nd) & (nd <= c.max_scale * nq)
        vis = np.bincount(self.owner[ok], minlength=len(self.db)) / np.maximum(self.counts, 1)
        nopts = self.counts == 0
        if nopts.any():
            dist = np.linalg.norm(self.centers[nopts] - cq, axis=1)
            ang = np.degrees(np.arccos(np.clip(self.axes[nopts] @ q.pose.R[2], -1, 1)))
            vis[nopts] = ((dist <= c.fallback_distance_m) & (ang <= c.fallback_angle_deg)).astype(float)
        if q.floor is not None:
            vis[self.floors != q.floor] = 0
        return vis

    def positives(self, q: Query) -> np.ndarray:
        return self.overlaps(q) >= self.cfg.min_overlap


def retrieval_recall(
    shortlists: Mapping[str, Sequence[str]],
    dataset: Dataset,
    Ns: Sequence[int] = DEFAULT_NS,
    cfg: RetrievalGTConfig | None = None,
    gt: CovisibilityGT | None = None,
) -> dict:
    """recall@N over queries that have a reference pose and at least one positive in the database.

    Returns ``{"recall": {N: fraction}, "recall_all": {N: fraction over all posed queries},
    "random": {N: expected recall of a random shortlist}, "n_queries", "n_no_positive",
    "first_positive_rank": {qname: 1-based rank or None}}``.
    """
    gt = gt or CovisibilityGT(dataset, cfg)
    index_of = {d.name: i for i, d in enumerate(dataset.database)}
    queries = {q.name: q for q in dataset.queries if q.pose is not None}
    ranks: dict[str, int | None] = {}
    chance: list[list[float]] = []
    n_no_pos = 0
    for name, short in shortlists.items():
        if name not in queries:
            continue
        pos = gt.positives(queries[name])
        if not pos.any():
            n_no_pos += 1
            continue
        unknown = [s for s in short if s not in index_of]
        if unknown:
            raise InLocError(f"shortlist of {name} names unknown database images, e.g. {unknown[0]!r}")
        hits = np.flatnonzero(pos[[index_of[s] for s in short]]) if len(short) else np.zeros(0, int)
        ranks[name] = int(hits[0]) + 1 if len(hits) else None
        chance.append([random_recall(int(pos.sum()), len(pos), int(N)) for N in Ns])
    n_eval = len(ranks)
    n_all = n_eval + n_no_pos
    rec = {int(N): (sum(r is not None and r <= N for r in ranks.values()) / n_eval if n_eval else 0.0) for N in Ns}
    rec_all = {N: (r * n_eval / n_all if n_all else 0.0) for N, r in rec.items()}
    chance_mean = np.mean(chance, axis=0) if chance else np.zeros(len(Ns))
    return {
        "recall": rec,
        "recall_all": rec_all,
        "random": dict(zip(rec, map(float, chance_mean))),
        "n_queries": n_eval,
        "n_no_positive": n_no_pos,
        "first_positive_rank": ranks,
    }


def random_recall(n_positive: int, n_db: int, N: int) -> float:
    """Chance that N random picks out of n_db include one of n_positive positives (hypergeometric)."""
    if n_positive <= 0:
        return 0.0
    if N >= n_db - n_positive + 1:
        return 1.0
    k = np.arange(N)
    return float(1 - np.prod((n_db - n_positive - k) / (n_db - k)))


def describe_database(dataset: Dataset, describer, progress: Callable | None = None) -> np.ndarray:
    """(N, D) database descriptors; fits the describer first (on the same images) when it needs it."""
    dataset.require_database()
    images = _LazyImages(dataset.database)
    if hasattr(describer, "fit_describe") and not getattr(describer, "fitted", True):
        return describer.fit_describe(images)
    wrap = progress or (lambda it, **kw: it)
    return np.stack([describer.describe(im) for im in wrap(images, desc="database")])


def shortlist_dataset(
    dataset: Dataset,
    cfg: Config,
    top_k: int | None = None,
    restrict_to_query_floor: bool = False,
    describer=None,
    database_descriptors: np.ndarray | None = None,
    progress: Callable | None = None,
) -> dict[str, list[str]]:
    """Describe (and fit) the database with the configured retriever, index it, shortlist every query."""
    desc = describer or make_global_describer(cfg)
    D = database_descriptors if database_descriptors is not None else describe_database(dataset, desc, progress)
    index = GlobalIndex(D.shape[1])
    index.add(D)
    floors = np.array([d.floor for d in dataset.database])
    k = top_k or cfg.retrieval.top_k
    wrap = progress or (lambda it, **kw: it)
    out: dict[str, list[str]] = {}
    for q in wrap(dataset.queries, desc="queries"):
        allowed = (floors == q.floor) if (restrict_to_query_floor and q.floor) else None
        ids, _ = index.search(desc.describe(q.load_image()), k, allowed)
        out[q.name] = [dataset.database[i].name for i in ids]
    return out


class _LazyImages:
    """Re-iterable sequence of database images, loaded on access (DenseVLAD.fit iterates twice)."""

    def __init__(self, db: list[DatabaseImage]) -> None:
        self.db = db

    def __len__(self) -> int:
        return len(self.db)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.db[i].load_image()

    def __iter__(self):
        return (d.load_image() for d in self.db)


def evaluate_retrieval_cli(
    root: str, cfg: Config, top_k: int | None = None, restrict_floor: bool = False, json_out: str | None = None
) -> str:
    """`inloc evaluate-retrieval`: read an InLoc layout, shortlist, score; returns the printed table."""
    ds = read_inloc_layout(root)
    if not any(q.pose is not None for q in ds.queries):
        raise InLocError("no query has a reference pose: nothing to evaluate", root)
    t0 = time.perf_counter()
    short = shortlist_dataset(ds, cfg, top_k, restrict_floor)
    secs = time.perf_counter() - t0
    r = retrieval_recall(short, ds, cfg=cfg.retrieval.gt)
    lines = [
        f"{cfg.retrieval.method}: {len(ds.database)} database images, {r['n_queries']} queries with a "
        f"positive ({r['n_no_positive']} without), {secs:.1f} s",
        "N       " + " ".join(f"{N:>6d}" for N in r["recall"]),
        "recall  " + " ".join(f"{v:6.3f}" for v in r["recall"].values()),
        "random  " + " ".join(f"{v:6.3f}" for v in r["random"].values()),
    ]
    if json_out:
        write_text(json_out, json.dumps({**r, "shortlists": short}, indent=1) + "\n")
    return "\n".join(lines)
