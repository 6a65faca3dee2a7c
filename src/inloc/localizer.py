"""Orchestration, and only that: ``build_database`` and ``Localizer``.

Data flow per query (paper sec. 4): global descriptor -> top-k shortlist (retrieval) -> dense coarse-to-fine
matching + homography verification of every shortlisted image -> re-rank (retrieval score + inliers) ->
top-n -> one P3P-LO-RANSAC per candidate -> DensePV score per candidate pose -> best pose -> acceptance rule
-> ``LocalizationResult`` (localized | rejected | failed) holding every stage's evidence.
"""
from __future__ import annotations

import copy
import multiprocessing
import queue
import threading
import time
import traceback
from collections import OrderedDict
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
from tqdm import tqdm

from .config import Config, get_config
from .datasets.imageio import atomic_path, write_text
from .datasets.model import DatabaseImage, Dataset, Query
from .datasets.results import write_results
from .datasets.source import SourceSpec, load_source, make_spec
from .errors import InLocError
from .features.dense_sift import SiftMemo
from .features.grids import DenseGrids, extract_grids, for_storage, grids_from_cnn_maps
from .features.grids import sift_requests as grid_sift_requests
from .geometry import Camera, Pose, pose_error
from .matching.coarse_to_fine import (CoarseCells, Matches, coarse_cell_matches, coarse_mutual_nn_many,
                                      match_coarse_to_fine)
from .matching.homography import inlier_matches, rerank, verify
from .pose.pnp import PoseEstimate, estimate_pose, estimate_pose_points, lift_points
from .retrieval import load_global_describer, make_global_describer
from .retrieval.densevlad import DenseVLAD, resize_max_side
from .retrieval.index import GlobalIndex
from .store import Store
from .runlog import TASK_FAILED
from .threads import pin_library_threads, pin_this_thread, thread_map
from .verify.acceptance import CandidateEvidence, agreeing, decide, inlier_spread
from .verify.points import CandidatePoints, bin_points, check_scans, shuffled
from .verify.pv import PVResult, verify_candidates
from .verify.render import render_camera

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
    """The VGG16/NetVLAD network when the config needs it (paper preset), else None. ONE instance serves
    the dense features and the global describer (``make_global_describer(cfg, cnn)``)."""
    if config.retrieval.method == "netvlad" or config.dense.kind == "vgg16":
        from .features.vgg16 import load_netvlad

        return load_netvlad(config.retrieval.netvlad_weights, config.retrieval.netvlad_format)
    return None


def cnn_input(rgb: np.ndarray, config: Config) -> np.ndarray:
    """The image the CNN sees: long side at most ``image.max_side`` (antialiased), as the authors resize
    4032x3024 queries to 1600x1200; feature cells still map to ORIGINAL pixels (``grids_from_cnn_maps``)."""
    return resize_max_side(np.asarray(rgb), config.image.max_side)


def describe_image(rgb: np.ndarray, config: Config, describer, cnn, raw: bool, threads: int = 1) -> tuple:
    """(dense grids, global descriptor) of one image; one CNN pass serves both when a CNN is used, and
    without one the dense SIFT computations the two share are done once (``SiftMemo``), all of them first,
    on ``threads`` threads (the same values)."""
    glob = None
    if cnn is not None:
        maps = cnn.forward_all(cnn_input(rgb, config))
        g = grids_from_cnn_maps(maps["conv3"], maps["conv5"], (rgb.shape[1], rgb.shape[0]), config.dense) \
            if config.dense.kind == "vgg16" else extract_grids(rgb, config.dense)
        glob = np.asarray(maps["global"], np.float32) if config.retrieval.method == "netvlad" else None
    memo = SiftMemo()
    vlad = glob is None and isinstance(describer, DenseVLAD)
    if threads > 1:
        memo.prefetch((grid_sift_requests(rgb, config.dense) if cnn is None else [])
                      + (describer.sift_requests(rgb) if vlad else []), threads)
    if cnn is None:
        g = extract_grids(rgb, config.dense, memo=memo)
    if glob is None:
        kw = {"memo": memo, "threads": threads} if vlad else {}
        glob = describer.describe_raw(rgb, **kw) if raw else describer.describe(rgb, **kw)
    return g, glob


def build_database(source: str | Path | SourceSpec | Dataset, config: Config | str = "default",
                   out_dir: str | Path = "db", shard_size: int = 32, progress: bool = True,
                   max_shards: int | None = None, map_shards=None, workers: int = 1) -> Store:
    """Compute and persist everything localization needs. Resumable: re-running the same call after an
    interruption continues with the first missing shard. ``max_shards`` stops early (tests of resumption).

    ``source`` is a dataset folder (InLoc layout or RGB-D frames; auto-detected), a ``SourceSpec``, or an
    in-memory ``Dataset`` (then it is not re-openable by path: pass the same Dataset to ``Localizer``).
    ``map_shards(tasks, config, describer)`` may compute the shards elsewhere (``inloc.distributed``): it
    gets ``[(shard index, [DatabaseImage])]`` and yields ``(shard index, records)`` in any order.
    ``workers`` > 1 (without ``map_shards``): shards and scan points are computed by that many local
    processes (the same store, bit for bit: every record is computed alone).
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
    check_scans(dataset, config.pv)  # a missing scan fails here, before hours of features
    db = dataset.database
    config.save(store.config_path)
    if spec is not None:
        store.write_json(store.source_path, spec.to_dict())
    store.write_json(store.names_path, [{"name": d.name, "floor": d.floor, "scan": d.scan} for d in db])
    store.write_json(store.root / "build.json", {"shard_size": shard_size, "n_images": len(db),
                                                 "source": spec is not None})  # in-memory: no source.json

    cnn = load_cnn(config)
    if cnn is not None:
        store.pin_weights(cnn.source)  # localizing with another weights file is refused (``check_weights``)
    describer = _vocabulary_describer(config, store, db, progress, cnn)
    n_shards = (len(db) + shard_size - 1) // shard_size
    todo = [i for i in range(n_shards) if not store.shard_path(i).is_file()]
    if max_shards is not None:
        todo = todo[:max_shards]
    tasks = [(i, db[i * shard_size:(i + 1) * shard_size]) for i in todo]
    with _worker_pool(workers if map_shards is None else 1) as pool:
        if map_shards is not None:
            mapper = map_shards
        elif pool is not None:
            mapper = lambda ts, cfg, desc: _pool_shards(pool, ts, cfg, desc)  # noqa: E731
        else:
            mapper = lambda ts, cfg, desc: _local_shards(ts, cfg, desc, cnn)  # noqa: E731
        bar = tqdm(total=len(db), desc="features", disable=not progress,
                   initial=(n_shards - len(todo)) * shard_size)
        for i, recs in mapper(tasks, config, describer):  # the caller's process is the only writer
            store.write_shard(i, recs)
            bar.update(len(recs))
        bar.close()
        if any(not store.shard_path(i).is_file() for i in range(n_shards)):
            return store  # stopped early: unfinished, resumable
        _store_scan_points(store, dataset, config, progress, pool)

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


def _store_scan_points(store: Store, dataset: Dataset, config: Config, progress: bool, pool=None) -> None:
    """Every database scan's shuffled DensePV points into the store (``verify.points``); resumable."""
    if not config.pv.enabled:
        return
    names = [s for s in dict.fromkeys(d.scan for d in dataset.database if d.scan) if s in dataset.scans]
    todo = [s for s in names if not store.has_points(s)]
    scans = [dataset.scans[s] for s in todo]
    cap = [config.pv.max_points] * len(todo)
    points = pool.map(_scan_points, scans, cap) if pool is not None else map(_scan_points, scans, cap)
    for s, pts in tqdm(zip(todo, points), total=len(todo), desc="scan points", disable=not progress):
        store.write_points(s, *pts)
    if config.pv.cull_grid > 0:  # culling cells (``verify.points.Cells``), also for scans stored before them
        for s in tqdm([s for s in names if store.has_points(s) and store.read_cells(s) is None],
                      desc="scan cells", disable=not progress):
            store.write_cells(s, bin_points(store.read_points(s)[0], config.pv.cull_grid).arrays())


def _scan_points(scan, cap: int):
    return shuffled(*scan.load(), cap=cap)


@contextmanager
def _worker_pool(workers: int) -> Iterator[ProcessPoolExecutor | None]:
    """``workers`` > 1: a pool of that many local processes (spawned: no forked torch / OpenMP state),
    each with its libraries' thread pools pinned to one thread; else None."""
    if workers <= 1:
        yield None
        return
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=pin_library_threads) as pool:
        yield pool


def _pool_shards(pool: ProcessPoolExecutor, tasks, config: Config, describer):
    """``map_shards`` on a local process pool: (shard index, records) as shards finish."""
    futures = {pool.submit(compute_shard, imgs, config, describer): i for i, imgs in tasks}
    for f in as_completed(futures):
        yield futures[f], f.result()


def _vocabulary_describer(config: Config, store: Store, db: Sequence[DatabaseImage], progress: bool, cnn=None):
    """The global describer ready to give raw descriptors: for DenseVLAD, its vocabulary is learned on
    (a spread sample of) the database first and saved, so a resumed build reuses it."""
    describer = make_global_describer(config, cnn)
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
    of a run of database images (``Store.write_shard``). Every image is tried: one InLocError lists all the
    images of the shard that could not be read."""
    if cnn is None and (config.retrieval.method == "netvlad" or config.dense.kind == "vgg16"):
        cnn = getattr(describer, "model", None) or load_cnn(config)  # a shipped NetVLAD describer's network
    out, bad = [], []
    for d in images:
        try:
            rgb, xyz = d.load_image(), d.load_xyz()
        except InLocError as e:
            bad.append(str(e))
            continue
        g, glob = describe_image(rgb, config, describer, cnn, raw=True)
        X, ok = lift_points(g.fine_xy, xyz, "nearest")
        X[~ok] = np.nan
        out.append((d.name, for_storage(g, config.dense.storage_dtype), glob, X.astype(np.float32)))
    if bad:
        raise InLocError("\n  ".join(bad))
    return out


def _local_shards(tasks, config: Config, describer, cnn):
    """The in-process ``map_shards``: every shard is computed; the bad images of all of them are reported
    together at the end (the good shards are written by then, so a fixed re-run resumes)."""
    bad = []
    for i, imgs in tasks:
        try:
            recs = compute_shard(imgs, config, describer, cnn)
        except InLocError as e:
            bad.append(str(e))
            continue
        yield i, recs
    if bad:
        raise InLocError("database images that cannot be read (fix or remove them, then run the build again; "
                         "finished shards are kept):\n  " + "\n  ".join(bad))


def _iter_images(db: Sequence[DatabaseImage], idx: Iterable[int], progress: bool, desc: str):
    idx = list(idx)
    for i in tqdm(idx, desc=desc, disable=not progress):
        try:
            yield db[i].load_image()
        except InLocError:  # an unreadable image is reported with all the others by the feature shards
            continue


# ------------------------------------------------------------------------------------- localize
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
class _QueryState:
    """One query's intermediate results, stage by stage; ``k`` (shortlist position) keys every stage."""

    rgb: np.ndarray
    camera: Camera
    grids: DenseGrids                     # the query's dense grids
    idx: np.ndarray                       # shortlist: database indices in retrieval order
    scores: np.ndarray                    # ... and their retrieval scores
    n_h: np.ndarray = None                # homography inliers per shortlisted image, -1 = not verified
    pruned: set = field(default_factory=set)              # skipped by homography.prune (cannot reach the top)
    cells: CoarseCells | None = None      # the query's coarse cells (coarse re-ranking)
    coarse: dict[int, np.ndarray] = field(default_factory=dict)    # coarse mutual-NN pairs found re-ranking
    fine: dict[int, Matches] = field(default_factory=dict)         # fine matches of candidates
    pnp_in: dict[int, Matches] = field(default_factory=dict)       # the matches each P3P got (pnp.input)
    poses: dict[int, PoseEstimate] = field(default_factory=dict)   # P3P-LO-RANSAC per candidate
    pv: dict[int, PVResult] = field(default_factory=dict)          # DensePV per candidate

    def __post_init__(self) -> None:
        if self.n_h is None:
            self.n_h = np.full(len(self.idx), -1, np.int64)


@dataclass
class _CoarseCache:
    """Byte-bounded LRU of database images' ``CoarseCells`` (``matching.coarse_cache_mb``); one object, so that
    the Localizers sharing it (``Localizer._with_threads``) also share its byte count."""
    cells: OrderedDict = field(default_factory=OrderedDict)
    nbytes: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class Localizer:
    """Localize query images against a built database (``build_database``)."""

    def __init__(self, db_dir: str | Path, config: Config | str | None = None,
                 dataset: Dataset | None = None) -> None:
        self.store = Store(db_dir)
        self.store.require_complete()
        built = self.store.read_config()
        cfg = built if config is None else (get_config(config) if isinstance(config, str) else config)
        # Feature settings are fixed at build time: always use the built ones (in a new Config: the
        # caller's object is never modified).
        cfg = cfg.replace(**{"retrieval.method": built.retrieval.method, "retrieval.densevlad": built.retrieval.densevlad,
                             "dense": built.dense, "image": built.image})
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
        if self.cnn is not None:
            self.store.check_weights(self.cnn.source)
        self.describer = load_global_describer(cfg, self.store.describer_path) \
            if cfg.retrieval.method == "densevlad" else make_global_describer(cfg, self.cnn)
        self.index = GlobalIndex.load(self.store.index_path)
        self._points = CandidatePoints(dataset.scans, self.db, cfg.pv, stored=self.store.read_points,
                                       stored_cells=self.store.read_cells)
        self._coarse = _CoarseCache()
        if cfg.pin_library_threads:
            pin_library_threads()

    def close(self) -> None:
        """Close the store's open files (also on leaving a ``with Localizer(...) as loc:`` block)."""
        self.store.close()

    def __enter__(self) -> "Localizer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def points_for(self, db_image: DatabaseImage, pose: Pose | None,
                   camera: Camera | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The coloured points DensePV renders for a candidate (config ``pv.point_source``); with the render
        ``camera``, only those that can appear in its image (``pv.cull_grid``)."""
        return self._points(db_image, pose, camera)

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
            glob = np.asarray(self.cnn.forward_all(cnn_input(rgb, self.config))["global"], np.float32)
        else:
            glob = self.describer.describe(rgb)
        idx, scores = self.search(glob, floor)
        return [(int(i), self.names[i], float(s)) for i, s in zip(idx, scores)]

    def _coarse_cells(self, i: int) -> CoarseCells:
        """Coarse-level matching input of database image ``i`` through a byte-bounded LRU
        (``matching.coarse_cache_mb``); thread-safe (the coarse stage runs on several threads)."""
        lru = self._coarse
        with lru.lock:
            if i in lru.cells:
                lru.cells.move_to_end(i)
                return lru.cells[i]
        c = CoarseCells.of(self.store.read_grids(i, self.shard_size, coarse_only=True))
        with lru.lock:
            if i not in lru.cells:
                lru.cells[i] = c
                lru.nbytes += c.nbytes()
            while lru.nbytes > self.config.matching.coarse_cache_mb * 2**20 and len(lru.cells) > 1:
                lru.nbytes -= lru.cells.popitem(last=False)[1].nbytes()
        return c

    def _with_threads(self, n: int) -> "Localizer":
        """This Localizer with ``num_threads = n``: the same store, database, models and caches (all
        thread-safe), so a second stream of queries in this process starts warm."""
        other = copy.copy(self)
        other.config = self.config.replace(num_threads=n)
        return other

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
        pin_this_thread()  # whichever thread calls (a batch stream, the service): the same sums
        try:
            res = self._localize(query, floor)
        except InLocError as e:
            res = LocalizationResult(query.name, "failed", reason=str(e))
        except Exception as e:  # a bug or a library failure must not kill a batch
            res = LocalizationResult(query.name, "failed", reason=f"{type(e).__name__}: {e}",
                                     evidence={"traceback": traceback.format_exc(limit=5)})
        try:  # the camera of the pixels the pose and inliers refer to (scaled when image.max_side shrank it)
            res.camera = query.working_camera(self.config.image.max_side)
        except InLocError:
            res.camera = None
        return res

    def _localize(self, query: Query, floor: str | None) -> LocalizationResult:
        """The pipeline, one stage per method; ``_QueryState`` carries the typed intermediate results."""
        cfg = self.config
        timer = StageTimer()
        t0 = time.perf_counter()
        with timer("load"):
            rgb, cam = query.load(cfg.image.max_side)  # size checked against the camera; shrunk to image.max_side
        with timer("features"):
            grids, glob = self._features(rgb)
        with timer("retrieval"):
            idx, scores = self.search(glob, floor)
        shortlist = [(self.names[i], float(s)) for i, s in zip(idx, scores)]
        if len(idx) == 0:
            return LocalizationResult(query.name, "failed", reason="retrieval returned no candidates",
                                      timings=timer.timings)
        st = _QueryState(rgb, cam, grids, idx, scores)
        # progressive re-ranking (homography.rerank_first): the head of the shortlist first, the rest only
        # when its answer is not convincing
        n_first = cfg.homography.rerank_first
        stages = [n_first, len(idx)] if 0 < n_first < len(idx) else [len(idx)]
        for n in stages:
            self._verify_shortlist(st, n, timer)
            # a first stage poses only its best early_top candidates (reused if the full stage follows)
            order = self._ranked(st, cfg.homography.early_top if n < stages[-1] else None)
            with timer("matching"):
                self._fine_matches(st, order)
            with timer("pnp"):
                self._poses(st, order)
            if n < stages[-1] and not self._may_stop_early(st, order):
                continue  # no early answer possible: the head's DensePV would be wasted
            with timer("pv"):
                self._densepv(st, order)
            cands = self._candidates(st, order)
            dec = self._decide(cands)
            if n == stages[-1] or (dec.accepted and dec.evidence.get("n_agreeing", 0)
                                   >= cfg.homography.early_min_agreeing):
                break
        timer.timings["total"] = time.perf_counter() - t0
        res = LocalizationResult(query.name, "failed", candidates=cands, shortlist=shortlist,
                                 evidence={**dec.evidence, "n_verified": int(np.sum(st.n_h >= 0))},
                                 timings=timer.timings)
        if dec.best_index is None:
            res.reason = dec.reason or "no candidate produced a pose"
            return res
        k = int(order[dec.best_index])
        best, est = cands[dec.best_index], st.poses[k]
        res.pose, res.db_name = best.pose, best.db_name
        if est.ok and est.lifted is not None:
            res.inlier_q_xy = est.q_xy[est.inlier_mask]
            res.inlier_db_xy = st.pnp_in[k].db_xy[est.lifted][est.inlier_mask]
        res.status = "localized" if dec.accepted else "rejected"
        res.reason = None if dec.accepted else dec.reason
        return res

    # ------------------------------------------------------------------------------ stages
    def _features(self, rgb: np.ndarray):
        """(dense grids, global descriptor) of the query (their dense SIFT on ``num_threads`` threads)."""
        return describe_image(rgb, self.config, self.describer, self.cnn, raw=False, threads=self.config.num_threads)

    def _verify_shortlist(self, st: "_QueryState", n: int, timer: "StageTimer") -> None:
        """Homography inliers of the first ``n`` shortlisted images not yet verified (``st.n_h``).

        ``rerank_level = "coarse"``: batched coarse mutual NN, then one homography verification per image;
        with ``homography.prune`` images are verified in decreasing order of the best re-rank score they
        could reach (every tentative an inlier) and the rest is skipped once the top ``rerank_top`` beat
        it. ``"fine"`` (paper): coarse-to-fine matches of every image, verified on the fine level.
        """
        cfg = self.config
        todo = [k for k in range(n) if st.n_h[k] < 0 and k not in st.pruned]
        if not todo:
            return
        thr = cfg.num_threads
        if cfg.homography.rerank_level != "coarse":
            def fine_verified(k: int) -> int:
                dbg = self.store.read_grids(int(st.idx[k]), self.shard_size, fine_float16=True)
                m = match_coarse_to_fine(st.grids, dbg, cfg.matching)
                st.fine[k] = m
                return verify(m, st.grids.image_size, dbg.image_size, len(dbg.fine), cfg.homography).n_inliers
            with timer("matching"):  # matching and verification interleave per image here
                st.n_h[todo] = thread_map(fine_verified, todo, thr)
            return
        with timer("matching"):
            if st.cells is None:
                st.cells = CoarseCells.of(st.grids)
            cells = thread_map(lambda k: self._coarse_cells(int(st.idx[k])), todo, thr)
            b = max(1, cfg.matching.coarse_batch)
            chunks = [cells[s:s + b] for s in range(0, len(cells), b)]
            gemm = cfg.matching.coarse_gemm
            pairs = [p for ch in thread_map(lambda ch: coarse_mutual_nn_many(st.cells, ch, b, gemm), chunks, thr)
                     for p in ch]
            st.coarse.update((k, pr) for k, (pr, _) in zip(todo, pairs))  # the fine level starts from them
        with timer("homography"):
            matches = {k: coarse_cell_matches(st.grids, pr, c.all_xy, sim) for k, c, (pr, sim)
                       in zip(todo, cells, pairs)}
            cell_of = dict(zip(todo, cells))

            def inliers(k: int) -> int:
                c = cell_of[k]
                return verify(matches[k], st.grids.image_size, c.image_size, c.n_cells, cfg.homography).n_inliers

            if not cfg.homography.prune:
                st.n_h[todo] = thread_map(inliers, todo, thr)
                return
            w = cfg.homography.retrieval_weight
            bound = {k: w * float(st.scores[k]) + len(matches[k]) for k in todo}
            queue = sorted(todo, key=lambda k: (-bound[k], k))
            step = max(1, 2 * thr)
            for s in range(0, len(queue), step):
                wave = queue[s:s + step]
                done = np.flatnonzero(st.n_h >= 0)
                top = np.sort(w * st.scores[done] + st.n_h[done])[::-1]
                R = cfg.homography.rerank_top
                if len(top) >= R and top[R - 1] > bound[wave[0]]:
                    st.pruned.update(queue[s:])  # none of these can enter the top R
                    break
                st.n_h[wave] = thread_map(inliers, wave, thr)

    def _ranked(self, st: "_QueryState", top: int | None = None) -> np.ndarray:
        """Shortlist positions of the top ``top`` (default ``rerank_top``) verified images, best first."""
        ver = np.flatnonzero(st.n_h >= 0)
        order = ver[np.asarray(rerank(st.scores[ver], st.n_h[ver], self.config.homography), int)]
        return order if top is None else order[:top]

    def _may_stop_early(self, st: "_QueryState", order: np.ndarray) -> bool:
        """Can the head's answer stop the search? It needs ``early_min_agreeing`` candidates whose poses agree
        (``acceptance.agreeing``), which DensePV does not change: without such a group, skip the head's DensePV
        (``homography.early_skip_pv``) and go on with the whole shortlist."""
        cfg = self.config
        if not cfg.homography.early_skip_pv:
            return True
        ev = [c.evidence() for c in self._candidates(st, order)]
        need = cfg.homography.early_min_agreeing
        return any(len(agreeing(ev, i, cfg.acceptance)) >= need for i, e in enumerate(ev) if e.pose is not None)

    def _fine_matches(self, st: "_QueryState", order: np.ndarray) -> None:
        todo = [int(k) for k in order if int(k) not in st.fine]
        # fine level read as stored (float16 by default): the matcher converts only the cells it compares
        # longest first: the fine level's cost grows with the coarse pairs it starts from
        ms = thread_map(lambda k: match_coarse_to_fine(
            st.grids, self.store.read_grids(int(st.idx[k]), self.shard_size, fine_float16=True),
            self.config.matching, st.coarse.get(k)), todo, self.config.num_threads,
            cost=lambda k: len(st.coarse.get(k, ())))
        st.fine.update(zip(todo, ms))

    def _poses(self, st: "_QueryState", order: np.ndarray) -> None:
        """One P3P-LO-RANSAC per candidate (3D from the store's fine-cell XYZ, or the XYZ map)."""
        cfg = self.config

        def pose_of(k: int) -> PoseEstimate:
            m, i = st.fine[k], int(st.idx[k])
            if cfg.pnp.input == "homography_inliers":  # authors: a fresh verification of the fine matches
                d = self.db[i]
                m = inlier_matches(m, st.grids.image_size, (d.camera.width, d.camera.height),
                                   self.store.fine_cells(i, self.shard_size), cfg.homography)
            st.pnp_in[k] = m
            X = self._fine_points(i, m)
            if X is not None:
                return estimate_pose_points(m.q_xy, X, st.camera, cfg.pnp)
            return estimate_pose(m.q_xy, m.db_xy, self.db[i].load_xyz(), st.camera, cfg.pnp)

        todo = [int(k) for k in order if int(k) not in st.poses]
        # longest first: a P3P-LO-RANSAC's cost grows with its matches
        st.poses.update(zip(todo, thread_map(pose_of, todo, cfg.num_threads, cost=lambda k: len(st.fine[k].q_xy))))

    def _densepv(self, st: "_QueryState", order: np.ndarray) -> None:
        """DensePV of the candidates' poses; with ``pv.dedup_*`` a pose that agrees with an already scored
        one (same floor) shares its rendering and score instead of being rendered again."""
        cfg = self.config
        if not cfg.pv.enabled:
            return
        todo = [int(k) for k in order if int(k) not in st.pv]
        dedup = cfg.pv.dedup_position_m > 0
        render: list[int] = []
        share: dict[int, int] = {}
        for k in todo:
            p = st.poses[k].pose
            rep = None
            if dedup and p is not None:
                floor = self.db[int(st.idx[k])].floor
                for j in [*st.pv, *render]:
                    pj = st.poses[j].pose
                    if pj is not None and self.db[int(st.idx[j])].floor == floor:
                        dt, dr = pose_error(pj, p)
                        if dt <= cfg.pv.dedup_position_m and dr <= cfg.pv.dedup_rotation_deg:
                            rep = j
                            break
            if rep is None:
                render.append(k)
            else:
                share[k] = rep
        poses = [st.poses[k].pose for k in render]
        cam = render_camera(st.camera, cfg.pv)
        pvs = verify_candidates(st.rgb, st.camera, poses,
                                lambda j: self.points_for(self.db[int(st.idx[render[j]])], poses[j], cam),
                                cfg.pv, cfg.num_threads)
        st.pv.update(zip(render, pvs))
        for k, rep in share.items():
            st.pv[k] = st.pv[rep]

    def _candidates(self, st: "_QueryState", order: np.ndarray) -> list[CandidateResult]:
        """The ranked candidates with every stage's evidence (what the log keeps and ``decide`` sees)."""
        cfg = self.config
        out = []
        for k in (int(k) for k in order):
            est, d = st.poses[k], self.db[int(st.idx[k])]
            cov, hull = inlier_spread(est.q_xy[est.inlier_mask] if est.ok else np.zeros((0, 2)), st.camera.width,
                                      st.camera.height, cfg.acceptance.coverage_grid)
            pv = st.pv.get(k)
            out.append(CandidateResult(
                db_name=d.name, retrieval_rank=k, retrieval_score=float(st.scores[k]),
                n_tentatives=int(len(st.fine[k].q_xy)), n_homography_inliers=int(st.n_h[k]),
                rerank_score=float(cfg.homography.retrieval_weight * st.scores[k] + st.n_h[k]),
                pose=est.pose, n_inliers=int(est.n_inliers), inlier_ratio=float(est.inlier_ratio),
                pnp_reason=est.reason, pv_score=float(pv.score) if pv is not None else 0.0,
                db_pose=d.pose, db_floor=d.floor, db_scan=d.scan, inlier_coverage=cov, inlier_hull=hull,
                pv_mask_fraction=float(pv.mask_fraction) if pv is not None else 0.0))
        return out

    def _decide(self, cands: list[CandidateResult]):
        return decide([c.evidence() for c in cands], self.config.acceptance, use_pv=self.config.pv.enabled)

    def localize_batch(self, queries: Sequence[Query], results_path: str | Path | None = None,
                       log_path: str | Path | None = None, progress: bool = True,
                       workers: int = 1) -> list[LocalizationResult]:
        """Localize many queries. One failure never stops the batch (a query that cannot be read gets its
        'failed' record with the reason). Writes the submission file (localized queries only, as the
        benchmark expects; rewritten whole, atomically, at the end), a JSON-lines log of every query's
        evidence (appended and flushed as each query finishes; locked against a second writer) and the
        config used. Resumable: queries already in the log are not run again (an interrupt loses nothing
        finished). ``workers`` > 1: that many streams on ``num_threads=1``, this process and ``workers - 1``
        local processes with their own Localizer (results identical to one process; the log is in
        completion order)."""
        from .runlog import RunLog

        log_path = Path(log_path) if log_path else (Path(results_path).with_suffix(".log.jsonl")
                                                    if results_path else None)
        log = RunLog(log_path) if log_path is not None else None
        done = dict(log.done) if log is not None else {}
        todo = [q for q in queries if q.name not in done]
        bar = tqdm(total=len(todo), desc="localize", disable=not progress)
        try:
            for r in self._run_queries(todo, workers):
                done[r.query] = r
                if log is not None:
                    log.write(r)
                bar.update(1)
            results = [done[q.name] for q in queries]
            if results_path is not None:
                write_results(results_path, {r.query: r.pose for r in results if r.localized})
                self.config.save(Path(results_path).with_suffix(".config.json"))
        finally:
            bar.close()
            if log is not None:
                log.close()
        return results

    def _run_queries(self, queries: Sequence[Query], workers: int) -> Iterator[LocalizationResult]:
        """Results of ``queries`` as they finish: here, or on ``workers`` streams: this process (a thread on
        this Localizer's caches with ``num_threads=1``: it starts at once, while the others start up) and
        ``workers - 1`` local processes. Each stream takes the next query when it is free."""
        if workers <= 1 or len(queries) <= 1:
            yield from (self.localize(q) for q in queries)
            return
        cfg = self.config.replace(num_threads=1)
        todo, lock = iter(queries), threading.Lock()
        done: queue.Queue = queue.Queue()
        stop = threading.Event()

        def take() -> Query | None:
            with lock:
                return None if stop.is_set() else next(todo, None)

        def local() -> None:  # this process's stream
            loc = self._with_threads(1)  # this Localizer's caches, warm when it has localized before
            while (q := take()) is not None:
                done.put(loc.localize(q))
            done.put(None)

        def remote(f, q: Query) -> None:  # a worker's query finished: its result, then its next query
            try:
                r = LocalizationResult.from_json(f.result())
            except Exception as e:  # a lost worker process: that query fails (re-run on resume)
                r = LocalizationResult(q.name, "failed", reason=f"worker process failed: {type(e).__name__}: {e}",
                                       evidence={TASK_FAILED: True})
            done.put(r)
            submit()

        def submit() -> None:
            q = take()
            if q is None:
                done.put(None)
                return
            try:
                pool.submit(_worker_localize, q).add_done_callback(lambda f, q=q: remote(f, q))
            except RuntimeError as e:  # the pool is broken or shut down: this query fails, the stream ends
                done.put(LocalizationResult(q.name, "failed", reason=f"worker pool failed: {e}",
                                            evidence={TASK_FAILED: True}))
                done.put(None)

        n_proc = min(workers, len(queries)) - 1
        with ProcessPoolExecutor(n_proc, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_init_worker, initargs=(str(self.store.root), cfg, self.dataset)) as pool:
            streams = 2 * n_proc  # two queries queued per process: it never waits for the next one
            for _ in range(streams):
                submit()
            here = threading.Thread(target=local, daemon=True)
            here.start()
            streams += 1
            try:
                while streams:
                    r = done.get()
                    if r is None:
                        streams -= 1
                    else:
                        yield r
            finally:  # also when the consumer stops early: no new query starts
                stop.set()
                here.join()


_WORKER: dict[str, Localizer] = {}


def _init_worker(db_dir: str, config: Config, dataset: Dataset) -> None:
    """Process-pool initializer: this worker's Localizer (library thread pools pinned by it)."""
    _WORKER["loc"] = Localizer(db_dir, config, dataset=dataset)


def _worker_localize(query: Query) -> dict:
    return _WORKER["loc"].localize(query).to_json()


def read_log(path: str | Path) -> list[LocalizationResult]:
    """The records of a run log (``inloc.runlog``; a last line cut short by a kill is ignored)."""
    from .runlog import read_log as _read

    return _read(path)


def queries_from_images(paths: Sequence[Path], camera_for) -> list[Query]:
    """Queries from plain image files; ``camera_for(path) -> Camera`` gives each one's intrinsics."""
    return [Query(p.name, p, camera_for(p)) for p in paths]
