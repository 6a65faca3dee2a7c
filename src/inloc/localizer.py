"""Orchestration, and only that: ``build_database`` and ``Localizer``.

Data flow per query (paper sec. 4): global descriptor -> top-k shortlist (retrieval) -> dense coarse-to-fine
matching + homography verification of every shortlisted image -> re-rank (retrieval score + inliers) ->
top-n -> one P3P-LO-RANSAC per candidate -> DensePV score per candidate pose -> best pose -> acceptance rule
-> ``LocalizationResult`` (localized | rejected | failed) holding every stage's evidence.
"""
from __future__ import annotations

import json
import time
import traceback
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from tqdm import tqdm

from .config import Config, get_config
from .datasets.imageio import atomic_path, write_text
from .datasets.model import DatabaseImage, Dataset, Query
from .datasets.results import write_results
from .datasets.source import SourceSpec, load_source, make_spec
from .errors import InLocError
from .features.grids import extract_grids, for_storage, grids_from_cnn_maps
from .geometry import Camera, Pose
from .matching.coarse_to_fine import Matches, coarse_matches, match_coarse_to_fine
from .matching.homography import rerank, verify
from .pose.pnp import estimate_pose, estimate_pose_points, lift_points
from .retrieval import load_global_describer, make_global_describer
from .retrieval.index import GlobalIndex
from .store import Store
from .threads import thread_map
from .verify.acceptance import CandidateEvidence, decide, inlier_spread
from .verify.points import CandidatePoints, shuffled
from .verify.pv import verify_candidates

STATUSES = ("localized", "rejected", "failed")


# --------------------------------------------------------------------------------------- results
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
    db_pose: Pose | None = None      # the database image's camera pose (are two candidates distinct views?)
    db_floor: str | None = None
    db_scan: str | None = None
    inlier_coverage: float = 0.0     # fraction of the query's acceptance.coverage_grid cells holding a PnP inlier
    inlier_hull: float = 0.0         # convex hull area of the PnP inliers / query image area
    pv_mask_fraction: float = 0.0    # fraction of the query the DensePV rendering covers

    def to_json(self) -> dict:
        d = asdict(self)
        d["pose"] = _pose_json(self.pose)
        d["db_pose"] = _pose_json(self.db_pose)
        return d

    def evidence(self) -> CandidateEvidence:
        """What the acceptance rule sees of this candidate (also from a log: ``decide`` replays)."""
        return CandidateEvidence(self.pose, self.n_inliers, self.inlier_ratio, self.pv_score, self.retrieval_score,
                                 self.db_name, self.db_floor, db_pose=self.db_pose, scan=self.db_scan,
                                 coverage=self.inlier_coverage, hull=self.inlier_hull,
                                 pv_mask_fraction=self.pv_mask_fraction)


@dataclass
class LocalizationResult:
    query: str
    status: str                                   # "localized" | "rejected" | "failed"
    pose: Pose | None = None                      # best pose (kept for rejected queries too, as evidence)
    db_name: str | None = None                    # database image of the best pose
    reason: str | None = None                     # why rejected / failed
    candidates: list[CandidateResult] = field(default_factory=list)
    shortlist: list[tuple[str, float]] = field(default_factory=list)
    inlier_q_xy: np.ndarray | None = None         # best candidate's PnP inliers: query pixels
    inlier_db_xy: np.ndarray | None = None        # ... and the matching database pixels
    evidence: dict = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    camera: Camera | None = None                  # the query camera used

    @property
    def localized(self) -> bool:
        return self.status == "localized"

    def to_json(self) -> dict:
        return {
            "query": self.query, "status": self.status, "pose": _pose_json(self.pose), "db_name": self.db_name,
            "reason": self.reason, "candidates": [c.to_json() for c in self.candidates],
            "shortlist": [[n, float(s)] for n, s in self.shortlist],
            "inlier_q_xy": None if self.inlier_q_xy is None else np.round(self.inlier_q_xy, 2).tolist(),
            "inlier_db_xy": None if self.inlier_db_xy is None else np.round(self.inlier_db_xy, 2).tolist(),
            "evidence": _jsonable(self.evidence), "timings": self.timings,
            "camera": None if self.camera is None else asdict(self.camera),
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
        return cls(d["query"], d["status"], _pose_from_json(d.get("pose")), d.get("db_name"), d.get("reason"),
                   cands, [tuple(x) for x in d.get("shortlist", [])], arr(d.get("inlier_q_xy")),
                   arr(d.get("inlier_db_xy")), d.get("evidence", {}), d.get("timings", {}),
                   Camera(**d["camera"]) if d.get("camera") else None)


def _pose_json(p: Pose | None) -> dict | None:
    return None if p is None else {"q": p.quaternion.tolist(), "t": p.t.tolist()}


def _pose_from_json(d: dict | None) -> Pose | None:
    return None if d is None else Pose.from_qt(d["q"], d["t"])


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


# ------------------------------------------------------------------------------------------ build
def _check_same_config(store: Store, config: Config) -> None:
    if store.config_path.is_file():
        old = store.read_config().to_dict()
        new = config.to_dict()
        feat = lambda d: (d["retrieval"]["method"], d["retrieval"]["densevlad"], d["dense"], d["image"])  # noqa: E731
        if feat(old) != feat(new):  # query-time settings (top_k, thresholds) may change freely
            raise InLocError("an unfinished or finished build with different feature settings is here; "
                             "use another --out or delete it", store.root)


def load_cnn(config: Config):
    """The VGG16/NetVLAD network when the config needs it (paper preset), else None."""
    if config.retrieval.method == "netvlad" or config.dense.kind == "vgg16":
        from .features.vgg16 import load_netvlad

        return load_netvlad(config.retrieval.netvlad_weights, config.retrieval.netvlad_format)
    return None


def describe_image(rgb: np.ndarray, config: Config, describer, cnn, raw: bool) -> tuple:
    """(dense grids, global descriptor) of one image; one CNN pass serves both when a CNN is used."""
    if cnn is not None:
        maps = cnn.forward_all(rgb)
        g = grids_from_cnn_maps(maps["conv3"], maps["conv5"], (rgb.shape[1], rgb.shape[0]), config.dense) \
            if config.dense.kind == "vgg16" else extract_grids(rgb, config.dense)
        glob = np.asarray(maps["global"], np.float32) if config.retrieval.method == "netvlad" else None
    else:
        g = extract_grids(rgb, config.dense)
        glob = None
    if glob is None:
        glob = describer.describe_raw(rgb) if raw else describer.describe(rgb)
    return g, glob


def build_database(source: str | Path | SourceSpec | Dataset, config: Config | str = "default",
                   out_dir: str | Path = "db", shard_size: int = 32, progress: bool = True,
                   max_shards: int | None = None, map_shards=None) -> Store:
    """Compute and persist everything localization needs. Resumable: re-running the same call after an
    interruption continues with the first missing shard. ``max_shards`` stops early (tests of resumption).

    ``source`` is a dataset folder (InLoc layout or RGB-D frames; auto-detected), a ``SourceSpec``, or an
    in-memory ``Dataset`` (then it is not re-openable by path: pass the same Dataset to ``Localizer``).
    ``map_shards(tasks, config, describer)`` may compute the shards elsewhere (``inloc.distributed``): it
    gets ``[(shard index, [DatabaseImage])]`` and yields ``(shard index, records)`` in any order.
    """
    config = get_config(config) if isinstance(config, str) else config
    store = Store(out_dir)
    store.root.mkdir(parents=True, exist_ok=True)
    _check_same_config(store, config)
    if isinstance(source, Dataset):
        dataset, spec = source, None
    else:
        spec = source if isinstance(source, SourceSpec) else make_spec(source)
        dataset = load_source(spec)
    dataset.require_database()
    db = dataset.database
    config.save(store.config_path)
    if spec is not None:
        store.write_json(store.source_path, spec.to_dict())
    store.write_json(store.names_path, [{"name": d.name, "floor": d.floor, "scan": d.scan} for d in db])
    store.write_json(store.root / "build.json", {"shard_size": shard_size, "n_images": len(db)})

    cnn = load_cnn(config)
    describer = _vocabulary_describer(config, store, db, progress)
    n_shards = (len(db) + shard_size - 1) // shard_size
    todo = [i for i in range(n_shards) if not store.shard_path(i).is_file()]
    if max_shards is not None:
        todo = todo[:max_shards]
    tasks = [(i, db[i * shard_size:(i + 1) * shard_size]) for i in todo]
    mapper = map_shards or (lambda ts, cfg, desc: ((i, compute_shard(imgs, cfg, desc, cnn)) for i, imgs in ts))
    bar = tqdm(total=len(db), desc="features", disable=not progress, initial=(n_shards - len(todo)) * shard_size)
    for i, recs in mapper(tasks, config, describer):  # the caller's process is the only writer
        store.write_shard(i, recs)
        bar.update(len(recs))
    bar.close()
    if any(not store.shard_path(i).is_file() for i in range(n_shards)):
        return store  # stopped early: unfinished, resumable
    _store_scan_points(store, dataset, config, progress)

    names, raws = [], []
    for i in range(n_shards):
        n, r = store.read_shard_globals(i)
        names += n
        raws.append(r)
    if names != [d.name for d in db]:
        raise InLocError("feature shards do not match the dataset (was the dataset changed?); rebuild", store.root)
    raw = np.concatenate(raws)
    if config.retrieval.method == "densevlad" and config.retrieval.densevlad.whiten:
        describer.fit_whitening(raw[describer._whiten_choice(len(raw))])
        describer.save(store.describer_path)
    glob = describer.whiten(raw) if config.retrieval.method == "densevlad" else raw
    with atomic_path(store.global_path) as tmp:
        import h5py

        with h5py.File(tmp, "w") as f:
            f.create_dataset("global", data=glob)
    index = GlobalIndex(glob.shape[1])
    index.add(glob)
    index.save(store.index_path)
    write_text(store.complete_path, time.strftime("%Y-%m-%dT%H:%M:%S") + "\n")
    return store


def _store_scan_points(store: Store, dataset: Dataset, config: Config, progress: bool) -> None:
    """Every database scan's shuffled DensePV points into the store (``verify.points``); resumable."""
    if not config.pv.enabled:
        return
    names = [s for s in dict.fromkeys(d.scan for d in dataset.database if d.scan) if s in dataset.scans]
    for s in tqdm([s for s in names if not store.has_points(s)], desc="scan points", disable=not progress):
        store.write_points(s, *shuffled(*dataset.scans[s].load(), cap=config.pv.max_points))


def _vocabulary_describer(config: Config, store: Store, db: Sequence[DatabaseImage], progress: bool):
    """The global describer ready to give raw descriptors: for DenseVLAD, its vocabulary is learned on
    (a spread sample of) the database first and saved, so a resumed build reuses it."""
    describer = make_global_describer(config)
    if config.retrieval.method != "densevlad":
        return describer
    if store.describer_path.is_file():
        return type(describer).load(store.describer_path)
    n = min(len(db), config.retrieval.densevlad.vocab_images)
    sample = np.unique(np.linspace(0, len(db) - 1, n).round().astype(int))
    describer._fit_vocabulary(list(_iter_images(db, sample, progress, "vocabulary")))
    describer.save(store.describer_path)
    return describer


def compute_shard(images: Sequence[DatabaseImage], config: Config, describer, cnn=None) -> list[tuple]:
    """Feature records (name, dense grids, raw global descriptor, world points at the fine cell centres)
    of a run of database images (``Store.write_shard``)."""
    if cnn is None and (config.retrieval.method == "netvlad" or config.dense.kind == "vgg16"):
        cnn = load_cnn(config)
    out = []
    for d in images:
        g, glob = describe_image(d.load_image(), config, describer, cnn, raw=True)
        X, ok = lift_points(g.fine_xy, d.load_xyz(), "nearest")
        X[~ok] = np.nan
        out.append((d.name, for_storage(g, config.dense.storage_dtype), glob, X.astype(np.float32)))
    return out


def _iter_images(db: Sequence[DatabaseImage], idx: Iterable[int], progress: bool, desc: str):
    idx = list(idx)
    for i in tqdm(idx, desc=desc, disable=not progress):
        yield db[i].load_image()


# ------------------------------------------------------------------------------------- localize
class Localizer:
    """Localize query images against a built database (``build_database``)."""

    def __init__(self, db_dir: str | Path, config: Config | str | None = None,
                 dataset: Dataset | None = None) -> None:
        self.store = Store(db_dir)
        self.store.require_complete()
        built = self.store.read_config()
        cfg = built if config is None else (get_config(config) if isinstance(config, str) else config)
        # Feature settings are fixed at build time: always use the built ones.
        cfg.retrieval.method, cfg.retrieval.densevlad = built.retrieval.method, built.retrieval.densevlad
        cfg.dense, cfg.image = built.dense, built.image
        self.config = cfg
        if dataset is None:
            dataset = load_source(self.store.read_source())
        self.dataset = dataset
        self.names = [r["name"] for r in self.store.read_names()]
        by_name = dataset.db_by_name()
        missing = [n for n in self.names if n not in by_name]
        if missing:
            raise InLocError(f"{len(missing)} database images of the store are not in the dataset "
                             f"(first: {missing[0]})", self.store.root)
        self.db = [by_name[n] for n in self.names]
        self.floors = np.array([d.floor for d in self.db])
        self.shard_size = int(self.store.read_json(self.store.root / "build.json")["shard_size"])
        self.cnn = load_cnn(cfg)
        self.describer = load_global_describer(cfg, self.store.describer_path) \
            if cfg.retrieval.method == "densevlad" else make_global_describer(cfg)
        self.index = GlobalIndex.load(self.store.index_path)
        self._points = CandidatePoints(dataset.scans, self.db, cfg.pv, stored=self.store.read_points)
        self._coarse_cache: OrderedDict[int, object] = OrderedDict()
        self._coarse_bytes = 0

    def points_for(self, db_image: DatabaseImage, pose: Pose | None) -> tuple[np.ndarray, np.ndarray]:
        """The coloured points DensePV renders for a candidate (config ``pv.point_source``)."""
        return self._points(db_image, pose)

    def search(self, global_descriptor: np.ndarray, floor: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top-k database indices and retrieval scores for a query's global descriptor (``floor``, or the
        config's ``retrieval.restrict_to_floor``, restricts the search to that floor)."""
        floor = floor or self.config.retrieval.restrict_to_floor
        allowed = None if floor is None else (self.floors == floor)
        idx, scores = self.index.search(global_descriptor, min(self.config.retrieval.top_k, len(self.db)),
                                        allowed=allowed)
        idx, scores = np.asarray(idx).ravel(), np.asarray(scores).ravel()
        keep = idx >= 0
        return idx[keep], scores[keep]

    def shortlist(self, query: Query | np.ndarray, floor: str | None = None) -> list[tuple[int, str, float]]:
        """Retrieval only: the top-k (database index, name, score) for a query (or its RGB image), the
        shortlist ``localize`` starts from. Baselines use it to share the retrieval stage."""
        rgb = query.load_image() if isinstance(query, Query) else np.asarray(query)
        if self.cnn is not None and self.config.retrieval.method == "netvlad":
            glob = np.asarray(self.cnn.forward_all(rgb)["global"], np.float32)
        else:
            glob = self.describer.describe(rgb)
        idx, scores = self.search(glob, floor)
        return [(int(i), self.names[i], float(s)) for i, s in zip(idx, scores)]

    def _coarse_grids(self, i: int):
        """Coarse-only grids of database image ``i`` through a byte-bounded LRU (``matching.coarse_cache_mb``)."""
        cache = self._coarse_cache
        if i in cache:
            cache.move_to_end(i)
            return cache[i]
        g = self.store.read_grids(i, self.shard_size, coarse_only=True)
        cache[i] = g
        self._coarse_bytes += g.nbytes()
        while self._coarse_bytes > self.config.matching.coarse_cache_mb * 2**20 and cache:
            self._coarse_bytes -= cache.popitem(last=False)[1].nbytes()
        return g

    def _fine_points(self, i: int, m: Matches) -> np.ndarray | None:
        """The matches' 3D points from the store's fine-cell XYZ when that equals the XYZ-map lookup
        (unrefined matches sit on fine cell centres; nearest lookup), else None."""
        if m.db_idx is None or self.config.matching.refine != "none" or self.config.pnp.xyz_interpolation != "nearest":
            return None
        X = self.store.read_fine_xyz(i, self.shard_size)
        return None if X is None or len(X) <= (int(m.db_idx.max()) if len(m.db_idx) else -1) else X[m.db_idx]

    # ------------------------------------------------------------------------------ localize
    def localize(self, query: Query, floor: str | None = None) -> LocalizationResult:
        """Never raises for a bad query: returns a 'failed' result with the reason."""
        try:
            res = self._localize(query, floor)
        except InLocError as e:
            res = LocalizationResult(query.name, "failed", reason=str(e))
        except Exception as e:  # a bug or a library failure must not kill a batch
            res = LocalizationResult(query.name, "failed", reason=f"{type(e).__name__}: {e}",
                                     evidence={"traceback": traceback.format_exc(limit=5)})
        res.camera = query.camera
        return res

    def _localize(self, query: Query, floor: str | None) -> LocalizationResult:
        cfg = self.config
        T: dict[str, float] = {}
        t0 = time.perf_counter()
        rgb = query.load_image()
        cam = query.camera
        if (cam.width, cam.height) != (rgb.shape[1], rgb.shape[0]):
            raise InLocError(f"query image is {rgb.shape[1]}x{rgb.shape[0]} but its camera is "
                             f"{cam.width}x{cam.height} (wrong intrinsics?)", query.image_path)
        T["load"] = time.perf_counter() - t0

        t = time.perf_counter()
        qgrids, qglob = describe_image(rgb, cfg, self.describer, self.cnn, raw=False)
        T["features"] = time.perf_counter() - t

        t = time.perf_counter()
        idx, scores = self.search(qglob, floor)
        T["retrieval"] = time.perf_counter() - t
        shortlist = [(self.names[i], float(s)) for i, s in zip(idx, scores)]
        if len(idx) == 0:
            return LocalizationResult(query.name, "failed", reason="retrieval returned no candidates",
                                      timings=T)

        # dense matching + homography verification of every shortlisted image
        t_match = t_h = 0.0
        coarse_only = cfg.homography.rerank_level == "coarse"
        matches: dict[int, Matches] = {}
        n_h = np.zeros(len(idx), int)
        for k, i in enumerate(idx):
            t = time.perf_counter()
            dbg = self._coarse_grids(int(i)) if coarse_only else self.store.read_grids(int(i), self.shard_size)
            m = coarse_matches(qgrids, dbg) if coarse_only else match_coarse_to_fine(qgrids, dbg, cfg.matching)
            t_match += time.perf_counter() - t
            t = time.perf_counter()
            cells = len(dbg.coarse) if coarse_only else len(dbg.fine)
            n_h[k] = verify(m, qgrids.image_size, dbg.image_size, cells, cfg.homography).n_inliers
            t_h += time.perf_counter() - t
            if not coarse_only:
                matches[k] = m
        order = np.asarray(rerank(scores, n_h, cfg.homography))[: cfg.homography.rerank_top]
        if coarse_only:  # the fine level, for the candidates that get a pose
            t = time.perf_counter()
            for k in order:
                matches[int(k)] = match_coarse_to_fine(qgrids, self.store.read_grids(int(idx[k]), self.shard_size),
                                                       cfg.matching)
            t_match += time.perf_counter() - t
        T["matching"], T["homography"] = t_match, t_h

        # one P3P-LO-RANSAC per re-ranked candidate
        t = time.perf_counter()
        def pose_of(k: int):
            m, i = matches[int(k)], int(idx[k])
            X = self._fine_points(i, m)
            if X is not None:
                return estimate_pose_points(m.q_xy, X, cam, cfg.pnp)
            return estimate_pose(m.q_xy, m.db_xy, self.db[i].load_xyz(), cam, cfg.pnp)

        estimates = thread_map(pose_of, list(order), cfg.num_threads)
        cands = []
        for k, est in zip(order, estimates):
            d = self.db[int(idx[k])]
            cov, hull = inlier_spread(est.q_xy[est.inlier_mask] if est.ok else np.zeros((0, 2)), cam.width,
                                      cam.height, cfg.acceptance.coverage_grid)
            cands.append(CandidateResult(
                d.name, int(k), float(scores[k]), int(len(matches[int(k)].q_xy)), int(n_h[k]),
                float(cfg.homography.retrieval_weight * scores[k] + n_h[k]), est.pose, int(est.n_inliers),
                float(est.inlier_ratio), est.reason, db_pose=d.pose, db_floor=d.floor, db_scan=d.scan,
                inlier_coverage=cov, inlier_hull=hull))
        T["pnp"] = time.perf_counter() - t

        # DensePV
        t = time.perf_counter()
        if cfg.pv.enabled:
            poses = [c.pose for c in cands]
            pvs = verify_candidates(rgb, cam, poses, lambda j: self.points_for(self.db[int(idx[order[j]])], poses[j]),
                                    cfg.pv, cfg.num_threads)
            for c, pv in zip(cands, pvs):
                c.pv_score, c.pv_mask_fraction = float(pv.score), float(pv.mask_fraction)
        T["pv"] = time.perf_counter() - t

        dec = decide([c.evidence() for c in cands], cfg.acceptance, use_pv=cfg.pv.enabled)
        T["total"] = time.perf_counter() - t0
        res = LocalizationResult(query.name, "failed", candidates=cands, shortlist=shortlist,
                                 evidence=dict(dec.evidence), timings=T)
        if dec.best_index is None:
            res.reason = dec.reason or "no candidate produced a pose"
            return res
        best = cands[dec.best_index]
        est = estimates[dec.best_index]
        res.pose, res.db_name = best.pose, best.db_name
        if est.ok and est.lifted is not None:
            m = matches[int(order[dec.best_index])]
            res.inlier_q_xy = est.q_xy[est.inlier_mask]
            res.inlier_db_xy = m.db_xy[est.lifted][est.inlier_mask]
        res.status = "localized" if dec.accepted else "rejected"
        res.reason = None if dec.accepted else dec.reason
        return res

    def localize_batch(self, queries: Sequence[Query], results_path: str | Path | None = None,
                       log_path: str | Path | None = None, progress: bool = True) -> list[LocalizationResult]:
        """Localize many queries. One failure never stops the batch. Writes the submission file
        (localized queries only, as the benchmark expects), a JSON-lines log of every query's evidence
        and the config used. Resumable: queries already in the log are not run again."""
        log_path = Path(log_path) if log_path else (Path(results_path).with_suffix(".log.jsonl")
                                                    if results_path else None)
        done: dict[str, LocalizationResult] = {}
        if log_path is not None and log_path.is_file():
            for line in log_path.read_text().splitlines():
                if line.strip():
                    r = LocalizationResult.from_json(json.loads(line))
                    done[r.query] = r
        results = []
        fh = open(log_path, "a") if log_path is not None else None
        try:
            for q in tqdm(queries, desc="localize", disable=not progress):
                if q.name in done:
                    results.append(done[q.name])
                    continue
                r = self.localize(q)
                results.append(r)
                if fh is not None:
                    fh.write(json.dumps(r.to_json()) + "\n")
                    fh.flush()
        finally:
            if fh is not None:
                fh.close()
        if results_path is not None:
            write_results(results_path, {r.query: r.pose for r in results if r.localized})
            self.config.save(Path(results_path).with_suffix(".config.json"))
        return results


def read_log(path: str | Path) -> list[LocalizationResult]:
    p = Path(path)
    if not p.is_file():
        raise InLocError("log file not found", p)
    return [LocalizationResult.from_json(json.loads(l)) for l in p.read_text().splitlines() if l.strip()]


def queries_from_images(paths: Sequence[Path], camera_for) -> list[Query]:
    """Queries from plain image files; ``camera_for(path) -> Camera`` gives each one's intrinsics."""
    return [Query(p.name, p, camera_for(p)) for p in paths]
